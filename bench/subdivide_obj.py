"""Midpoint-subdivides an OBJ mesh (positions and triangles only) k times (x4 triangles each):
a large scan of the same surface for sizing runs. Usage: subdivide_obj.py IN.obj OUT.obj K"""
import sys

import numpy as np


def read(path):
    v, f = [], []
    for line in open(path):
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            ids = [int(c.split("/")[0]) - 1 for c in line.split()[1:]]
            f.extend([ids[0], ids[i], ids[i + 1]] for i in range(1, len(ids) - 1))
    return np.array(v), np.array(f, dtype=np.int64)


def subdivide(v, f):
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mid = len(v) + inv.reshape(3, -1).T  # per face: ids of the midpoints of edges 01, 12, 20
    v2 = np.vstack([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f.T
    ab, bc, ca = mid.T
    f2 = np.concatenate([np.stack(t, axis=1) for t in ([a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca])])
    return v2, f2


if __name__ == "__main__":
    v, f = read(sys.argv[1])
    for _ in range(int(sys.argv[3])):
        v, f = subdivide(v, f)
    with open(sys.argv[2], "w") as out:
        out.write("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v.tolist()))
        out.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f.tolist()))
    print(f"{len(v)} vertices, {len(f)} triangles")
