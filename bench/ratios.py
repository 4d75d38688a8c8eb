#!/usr/bin/env python3
"""Ratio table of fr against the peers, from the JSON files of bench/compare.sh.

    python bench/ratios.py target/bench/results  > target/bench/ratios.md

Times are medians of the interleaved repetitions. fr's kernel time is the tool's own timing
("self_timed": process start and file IO excluded, as the peers' timers exclude Python's
conversions); the whole-process wall time is given too. ratio = peer time / fr time (> 1: fr
is faster). The "what must hold" targets of issue 7 are checked where they apply.
"""
import json
import os
import sys


def load(d, name):
    p = os.path.join(d, name + ".json")
    return json.load(open(p)) if os.path.exists(p) else None


def ms(s):
    return "—" if s is None else (f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s")


def ext(res, name="fr"):
    for r in res["results"]:
        if r.get("kind") == "external" and r["peer"] == name:
            return r
    return None


def ftime(r):
    if r is None or r.get("error"):
        return None
    st = r.get("self_timed") or r["wall"]
    return st["median_s"]


def main(d):
    rows, env = [], None
    out = []
    for tag in ("50k", "500k"):
        res = load(d, f"icp_{tag}")
        if not res:
            continue
        env = env or res.get("env")
        o3d = next(r for r in res["results"] if r["peer"] == "open3d")
        fr = ext(res)
        t_fr, t_o = ftime(fr), o3d["total"]["median_s"]
        iters = o3d.get("iterations", 30)
        target = "≥ 2×" if tag == "500k" else ""
        ok = (t_o / t_fr >= 2) if (tag == "500k" and t_fr) else None
        err = fr.get("vs_open3d", {}) if fr else {}
        rows.append((f"ICP {res['inputs'].get('n_source', '')}→{res['inputs'].get('n_target', '')} pts, 30 it (per it)" if 'inputs' in res else f"ICP {tag}",
                     f"{ms(t_fr / iters) if t_fr else '—'} (wall {ms(fr['wall']['median_s'] / iters) if fr else '—'})",
                     f"Open3D {ms(t_o / iters)}", t_o / t_fr if t_fr else None, target, ok,
                     f"ΔT vs Open3D: rot {err.get('rot_err_deg', float('nan')):.1e}°, trans {err.get('trans_err', float('nan')):.1e}"))
    res = load(d, "tps")
    if res:
        env = env or res.get("env")
        for row in res["results"]:
            k, v = row["K"], row["V"]
            np_t = row["evaluate"].get("numpy", {}).get("median_s")
            np_s = row["solve"].get("numpy", {}).get("median_s", 0.0)
            exts = {e["peer"]: e for e in row.get("external", [])}
            for name in ("fr", "fr_f32"):
                e = exts.get(name)
                t = ftime(e)
                rep = (e or {}).get("reported") or {}
                warp = rep.get("warp_seconds")
                target, ok = "", None
                if k == 1000 and v == 1_000_000:
                    target = "warp ≤ 0.5 s"
                    ok = warp is not None and warp <= 0.5
                rows.append((f"TPS K={k} V={v} fit+warp ({name})", f"{ms(t)} (warp {ms(warp)}, last call)",
                             f"numpy {ms(np_s + np_t) if np_t else '—'}", (np_s + np_t) / t if (t and np_t) else None, target, ok,
                             (f"max |Δ| vs numpy {e.get('max_abs_diff_vs_numpy', float('nan')):.1e}" if name == "fr" else
                              f"max |Δ| vs fr f64 {rep.get('max_abs_diff_vs_f64') or float('nan'):.1e}") if e else ""))
    for tag in ("50k", "500k"):
        res = load(d, f"raycast_{tag}")
        if not res:
            continue
        env = env or res.get("env")
        o3d = next(r for r in res["results"] if r["peer"] == "open3d")
        fr = ext(res)
        t_fr, t_o = ftime(fr), o3d["query"]["median_s"]
        n = res["inputs"]["n_rays"]
        target = "≥ 1×" if tag == "500k" else ""
        ok = (t_o / t_fr >= 1) if (tag == "500k" and t_fr) else None
        rep = (fr or {}).get("reported") or {}
        rows.append((f"Ray casts, {res['inputs']['faces']} tris, {n} rays (build)",
                     f"{n / t_fr / 1e6:.3f} Mrays/s ({ms(rep.get('build_seconds'))})" if t_fr else "—",
                     f"Open3D {n / t_o / 1e6:.3f} Mrays/s ({ms(o3d['build']['median_s'])})", t_o / t_fr if t_fr else None, target, ok,
                     f"hit mismatches {fr.get('hit_mask_mismatch_vs_ref')}, max |Δt| {fr.get('max_abs_t_diff_vs_ref', float('nan')):.1e}" if fr else ""))
    for tag in ("50k", "500k"):
        res = load(d, f"closest_{tag}")
        if not res:
            continue
        env = env or res.get("env")
        o3d = next(r for r in res["results"] if r["peer"] == "open3d_points")
        fr = ext(res)
        t_fr, t_o = ftime(fr), o3d["query"]["median_s"]
        n = o3d["n_query_timed"]
        target = "≥ 1×" if tag == "500k" else ""
        ok = (t_o / t_fr >= 1) if (tag == "500k" and t_fr) else None
        rep = (fr or {}).get("reported") or {}
        rows.append((f"Closest points, {res['inputs']['faces']} tris, {n} queries (build)",
                     f"{n / t_fr / 1e6:.3f} Mq/s ({ms(rep.get('build_seconds'))})" if t_fr else "—",
                     f"Open3D {n / t_o / 1e6:.3f} Mq/s ({ms(o3d['build']['median_s'])})", t_o / t_fr if t_fr else None, target, ok,
                     f"max |Δd| vs Open3D {fr.get('max_abs_diff_vs_open3d', float('nan')):.1e}" if fr else ""))
    reg = load(d, "register")
    if reg:
        f, t = reg["fr"], reg["nricp"]
        ratio = t["seconds_median"] / f["seconds_median"]
        ok = ratio >= 20 and f["surface_error_mean"] <= t["surface_error_mean"]
        rows.append((f"Register ICT→Lee ({reg['pair']})", f"{ms(f['seconds_median'])}, err {f['surface_error_mean']:.4g}",
                     f"trimesh nricp_amberg {ms(t['seconds_median'])}, err {t['surface_error_mean']:.4g}", ratio, "≥ 20×, err ≤", ok,
                     f"surface error = {reg['error_measure']}"))
    if env:
        out.append(f"Machine: {env.get('cpu_model')}, {env.get('cpu_count')} CPUs ({env.get('cpus_allowed')} allowed), "
                   f"{env.get('platform')}; loadavg at start {env.get('loadavg')}, other CPU busy {env.get('other_cpu_busy_at_start')}")
        out.append("")
    out.append("| benchmark | fr (median) | peer (median) | ratio peer/fr | target | met | agreement |")
    out.append("|---|---|---|---|---|---|---|")
    for name, a, b, r, target, ok, agree in rows:
        out.append(f"| {name} | {a} | {b} | {'—' if r is None else f'{r:.2f}×'} | {target} | {'' if ok is None else ('yes' if ok else 'NO')} | {agree} |")
    print("\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "target/bench/results")
