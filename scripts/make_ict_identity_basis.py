#!/usr/bin/env python3
"""Writes the ICT face model's 40 identity modes as a GLB of morph targets, so `fr register
--src-basis` can read them like any glTF morph-target set.

    python3 scripts/make_ict_identity_basis.py ../shared/data/ict_face/ict_face_model.npz \
        assets/ict_face/ict_face_identity.glb

Input: the ICT-FaceKit model (MIT) as numpy arrays (`neutral` 9409×3, `triangles`,
`identity_modes` 40×9409×3, cm; coefficients ~ N(0, 1)). Output: one mesh with the neutral
positions (vertex order = ict_face_neutral.obj), its triangles, and one morph target per mode
(`identity_00` … `identity_39`, names in `mesh.extras.targetNames`), float32, little-endian.
Needs numpy only.
"""
import json
import struct
import sys

import numpy as np


def main(src, dst):
    m = np.load(src)
    pos = np.ascontiguousarray(m["neutral"], dtype="<f4")
    tri = np.ascontiguousarray(m["triangles"], dtype="<u4")
    modes = np.ascontiguousarray(m["identity_modes"], dtype="<f4")
    n = pos.shape[0]
    assert modes.shape[1:] == (n, 3) and tri.max() < n

    blobs, views, accessors = [], [], []
    offset = 0

    def add(arr, target, comp, kind, minmax):
        nonlocal offset
        b = arr.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(b), **({"target": target} if target else {})})
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(arr.shape[0]), "type": kind}
        if minmax:
            acc["min"] = [float(x) for x in arr.min(0)]
            acc["max"] = [float(x) for x in arr.max(0)]
        accessors.append(acc)
        blobs.append(b)
        offset += len(b)
        return len(accessors) - 1

    a_pos = add(pos, 34962, 5126, "VEC3", True)
    a_idx = add(tri.reshape(-1), 34963, 5125, "SCALAR", False)
    targets = [{"POSITION": add(modes[k], 34962, 5126, "VEC3", True)} for k in range(modes.shape[0])]
    names = [f"identity_{k:02d}" for k in range(modes.shape[0])]
    gltf = {
        "asset": {"version": "2.0", "generator": "fr scripts/make_ict_identity_basis.py"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "ict_face_identity"}],
        "meshes": [{
            "name": "ict_face_identity",
            "primitives": [{"attributes": {"POSITION": a_pos}, "indices": a_idx, "mode": 4, "targets": targets}],
            "weights": [0.0] * len(targets),
            "extras": {"targetNames": names},
        }],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": offset}],
    }
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    bin_ = b"".join(blobs)
    bin_ += b"\0" * (-len(bin_) % 4)
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(bin_))
    out += struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(bin_), 0x004E4942) + bin_
    with open(dst + ".tmp", "wb") as f:
        f.write(out)
    import os
    os.replace(dst + ".tmp", dst)
    print(f"{dst}: {n} vertices, {tri.shape[0]} triangles, {len(targets)} morph targets, {len(out)} bytes")


if __name__ == "__main__":
    main(*sys.argv[1:3])
