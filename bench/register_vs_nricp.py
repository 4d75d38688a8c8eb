#!/usr/bin/env python3
"""`fr register` ICT -> Lee Perry-Smith against trimesh.registration.nricp_amberg, same pair.

Run with the peers' venv (bench/compare.sh does):
    ../shared/peers/venv/bin/python bench/register_vs_nricp.py --fr target/release/fr --work /tmp/reg

fr: the whole `fr register` process (automatic alignment, landmark search, TPS, refinement,
reading and writing files), wall time, `--repeats` runs, median.
nricp_amberg: the library call only (trimesh's defaults), with the help fr does not get: the
source pre-aligned by the similarity (Umeyama) through the 14 hand-picked Lee landmarks, and those
landmarks as its landmark term. Median of `--nricp-repeats` runs.

Surface error, the same function for both outputs: the distance from each output vertex to
the target surface (Open3D RaycastingScene.compute_distance, float32), in the target's units and
relative to its bbox diagonal, over (a) every source vertex and (b) the face region: the source
vertices inside the box of the 68 source landmarks grown by 10 % (defined on the source alone, so
identical for both). Also the landmark error: distance of the 14 landmark vertices to the given
target landmark positions. Prints one JSON object.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def read_obj(path):
    """Positions and triangles of an OBJ in file vertex order (`v` and `f` lines; polygons fanned)."""
    import trimesh
    v, f = [], []
    for line in open(path):
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(t.split("/")[0]) for t in line.split()[1:]]
            idx = [i - 1 if i > 0 else len(v) + i for i in idx]
            f.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return trimesh.Trimesh(np.array(v, np.float64), np.array(f, np.int64), process=False)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fr", required=True)
    ap.add_argument("--assets", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "assets"))
    ap.add_argument("--work", default="/tmp/fr_reg_bench")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--nricp-repeats", type=int, default=1)
    a = ap.parse_args()
    import open3d as o3d
    import trimesh
    from trimesh.registration import nricp_amberg

    src_p = os.path.join(a.assets, "ict_face/ict_face_neutral.obj")
    tgt_p = os.path.join(a.assets, "lee_perry_smith/lee_perry_smith.obj")
    slm_p = os.path.join(a.assets, "ict_face/landmarks.json")
    tlm_p = os.path.join(a.assets, "lee_perry_smith/landmarks_approx.json")
    src = read_obj(src_p)
    tgt = read_obj(tgt_p)
    slm = {l["name"]: l["vertex"] for l in json.load(open(slm_p))["landmarks"]}
    tlm = {l["name"]: l["position"] for l in json.load(open(tlm_p))["landmarks"]}
    names = [n for n in tlm if n in slm]
    s_idx = np.array([slm[n] for n in names])
    t_pos = np.array([tlm[n] for n in names], dtype=np.float64)
    sv = np.asarray(src.vertices, dtype=np.float64)
    diag = float(np.linalg.norm(tgt.bounds[1] - tgt.bounds[0]))

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(tgt.vertices, np.float32)), o3d.core.Tensor(np.asarray(tgt.faces, np.uint32)))
    lm_all = sv[np.array(list(slm.values()))]
    lo, hi = lm_all.min(0), lm_all.max(0)
    pad = 0.1 * (hi - lo)
    face = np.all((sv >= lo - pad) & (sv <= hi + pad), axis=1)

    def error(v):
        d = scene.compute_distance(o3d.core.Tensor(v.astype(np.float32))).numpy().astype(np.float64)
        lmerr = np.linalg.norm(v[s_idx] - t_pos, axis=1)
        return {"surface_error_mean": float(d[face].mean()), "surface_error_median": float(np.median(d[face])),
                "surface_error_p95": float(np.percentile(d[face], 95)), "surface_error_mean_all_vertices": float(d.mean()),
                "surface_error_mean_rel_diag": float(d[face].mean() / diag), "landmark_error_mean": float(lmerr.mean())}

    # ---- fr
    os.makedirs(a.work, exist_ok=True)
    out = os.path.join(a.work, "fr_out")
    cmd = [a.fr, "register", "--src", src_p, "--tgt", tgt_p, "--src-landmarks", slm_p, "--out", out, "--quiet"]
    import resource
    times, cpu = [], []

    def run_fr():
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)

    # Interleaved: half of fr's runs before each nricp run, half after, so that drifting load
    # from other processes hits both alike.
    half = max(1, a.repeats // 2)
    for _ in range(half):
        run_fr()
    fitted = read_obj(os.path.join(out, "registered.obj"))
    fr = {"cmd": " ".join(cmd), **error(np.asarray(fitted.vertices, np.float64))}
    try:
        rep = json.load(open(os.path.join(out, "report.json")))
        fr["report_total_seconds"] = rep.get("total_seconds")
    except Exception:
        pass

    # ---- nricp_amberg: pre-aligned by the landmark similarity, landmarks as its landmark term
    P, Q = sv[s_idx], t_pos
    mp, mq = P.mean(0), Q.mean(0)
    U, S, Vt = np.linalg.svd((Q - mq).T @ (P - mp))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / ((P - mp) ** 2).sum()
    pre = trimesh.Trimesh((s * (R @ (sv - mp).T)).T + mq, src.faces, process=False)
    ntimes, ncpu, res = [], [], None
    for i in range(a.nricp_repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = nricp_amberg(pre, tgt, source_landmarks=s_idx, target_positions=t_pos)
        ntimes.append(time.perf_counter() - t0)
        ncpu.append(time.process_time() - c0)
        for _ in range(max(1, a.repeats - half) if i == a.nricp_repeats - 1 else half):
            run_fr()
    fr.update({"seconds_median": float(np.median(times)), "seconds": times, "cpu_seconds_median": float(np.median(cpu)), "cpu_seconds": cpu})
    nr = {"seconds_median": float(np.median(ntimes)), "seconds": ntimes, "cpu_seconds_median": float(np.median(ncpu)), "call": "trimesh.registration.nricp_amberg(prealigned, target, source_landmarks, target_positions), default steps",
          **error(np.asarray(res, np.float64)), "prealigned": error(np.asarray(pre.vertices))}
    print(json.dumps({"loadavg_end": os.getloadavg(), "pair": "ICT neutral (9409 v) -> Lee Perry-Smith scan (8838 v)", "target_diagonal": diag,
                      "face_region_vertices": int(face.sum()), "landmarks": len(names),
                      "error_measure": "mean distance of the face-region output vertices to the target surface (Open3D compute_distance)",
                      "fr": fr, "nricp": nr, "trimesh": trimesh.__version__}, indent=1))


if __name__ == "__main__":
    main()
