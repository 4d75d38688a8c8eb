#!/usr/bin/env python3
"""Writes fr's built-in face prior (`assets/prior/ict_face_prior.bin`) from the ICT-FaceKit model:
the neutral template (positions, triangles), its 68 iBUG landmark vertices, and its 40 identity
modes and 53 expression blendshapes as one linear basis.

    python3 scripts/make_face_prior.py ../shared/data/ict_face/ict_face_model.npz assets/prior/ict_face_prior.bin

Format (little-endian), read by `fr_core::io::prior`:
  b"FRPRIOR1", u32 vertices n, u32 triangles m, u32 landmarks l, u32 modes k,
  f32[n][3] positions, u32[m][3] triangles,
  l × (u32 vertex, u16 name length, name bytes UTF-8),
  k × (u16 name length, name bytes, f32 scale, i16[n][3] deltas): delta = scale · q.
Deltas are quantised per mode to 16 bits (scale = max |delta| / 32767: at most 0.02 µm off on the
ICT model's cm-sized modes), which halves the size of a float copy. Needs numpy only.
"""
import struct
import sys

import numpy as np


def main(src, dst):
    m = np.load(src)
    pos = np.ascontiguousarray(m["neutral"], dtype="<f4")
    tri = np.ascontiguousarray(m["triangles"], dtype="<u4")
    n = pos.shape[0]
    assert tri.max() < n
    lms = [(int(v), f"ibug_{i}") for i, v in enumerate(m["landmarks_ibug68"])]
    modes = [(f"identity_{i:02d}", m["identity_modes"][i]) for i in range(m["identity_modes"].shape[0])]
    modes += [(str(name), m["expressions"][i]) for i, name in enumerate(m["expression_names"])]
    out = bytearray(b"FRPRIOR1")
    out += struct.pack("<4I", n, tri.shape[0], len(lms), len(modes))
    out += pos.tobytes() + tri.tobytes()
    for v, name in lms:
        b = name.encode()
        out += struct.pack("<IH", v, len(b)) + b
    for name, d in modes:
        d = np.asarray(d, dtype=np.float64)
        assert d.shape == (n, 3)
        scale = float(np.abs(d).max()) / 32767.0 or 1.0
        q = np.clip(np.round(d / scale), -32767, 32767).astype("<i2")
        b = name.encode()
        out += struct.pack("<H", len(b)) + b + struct.pack("<f", scale) + q.tobytes()
    open(dst, "wb").write(bytes(out))
    print(f"{dst}: {n} vertices, {tri.shape[0]} triangles, {len(lms)} landmarks, {len(modes)} modes, {len(out)} bytes")


if __name__ == "__main__":
    main(*sys.argv[1:3])
