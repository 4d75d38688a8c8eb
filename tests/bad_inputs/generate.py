#!/usr/bin/env python3
"""Writes the bad-input corpus (small crafted files) and manifest.json.

Run from anywhere: `python3 tests/bad_inputs/generate.py`. The files are committed; this script
documents how each was made. crates/fr-cli/tests/corpus.rs feeds each file to the `fr` command
and flag its manifest entry names and checks: exit 2, one line on stderr naming the file and
the problem (every `expect` fragment, case-insensitive), no panic, nothing left in the output.
"""
import json, os, struct, zlib

HERE = os.path.dirname(os.path.abspath(__file__))
cases = []


def put(rel, data, command, flag, expect, args=None, note=""):
    path = os.path.join(HERE, rel)
    if data is not None:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        mode = "wb" if isinstance(data, bytes) else "w"
        with open(path, mode) as f:
            f.write(data)
    e = {"file": rel, "command": command, "flag": flag, "expect": expect}
    if args:
        e["args"] = args
    if note:
        e["note"] = note
    cases.append(e)


TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
# ---------------------------------------------------------------- OBJ (register --tgt)
R = "register"
put("mesh/obj_truncated_vertex.obj", "v 0 0 0\nv 1 0 0\nv 0 1", R, "--tgt", ["line 3", "coordinates"])
put("mesh/obj_face_out_of_range.obj", TRI + "f 1 2 9\n", R, "--tgt", ["line 4", "out of range"])
put("mesh/obj_face_negative_out_of_range.obj", TRI + "f -1 -2 -9\n", R, "--tgt", ["line 4", "out of range"])
put("mesh/obj_face_index_zero.obj", TRI + "f 0 1 2\n", R, "--tgt", ["line 4", "index 0"])
put("mesh/obj_face_forward_reference.obj", "f 1 2 3\n" + TRI, R, "--tgt", ["line 1", "out of range"])
put("mesh/obj_face_cyclic.obj", TRI + "f 1 2 1 2\nf 3 3 3\n", R, "--tgt", ["degenerate"], note="faces that cycle over the same vertices: every triangle repeats a vertex")
put("mesh/obj_face_index_overflow.obj", TRI + "f 1 2 99999999999999999999999\n", R, "--tgt", ["line 4", "not an integer"])
put("mesh/obj_face_index_not_integer.obj", TRI + "f 1/x 2 3.5\n", R, "--tgt", ["line 4", "`x` is not an integer"])
put("mesh/obj_face_two_corners.obj", TRI + "f 1 2\n", R, "--tgt", ["line 4", "corners"])
put("mesh/obj_nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", R, "--tgt", ["non-finite"])
put("mesh/obj_inf.obj", "v 0 0 0\nv 1 -inf 0\nv 0 1 0\nf 1 2 3\n", R, "--tgt", ["non-finite"])
put("mesh/obj_exponent_overflow.obj", "v 0 0 0\nv 1e999 0 0\nv 0 1 0\nf 1 2 3\n", R, "--tgt", ["non-finite"])
put("mesh/obj_bad_number.obj", "v 0 0 0\nv 1 0,5 0\nv 0 1 0\nf 1 2 3\n", R, "--tgt", ["line 2", "0,5"])
put("mesh/obj_no_faces.obj", TRI, R, "--tgt", ["no triangles"])
put("mesh/obj_empty.obj", "", R, "--tgt", ["no vertices"])
put("mesh/obj_binary_garbage.obj", bytes(range(256)) * 4, R, "--tgt", ["obj_binary_garbage.obj"])
put("mesh/obj_all_vertices_coincide.obj", "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", R, "--tgt", ["coincide"])
put("mesh/obj_all_collinear.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n", R, "--tgt", ["degenerate"])
put("mesh/obj_utf16.obj", ("\ufeff" + TRI + "f 1 2 3\n").encode("utf-16-le"), R, "--tgt", ["no vertices"])
put("mesh/unknown_format.stl", "solid x\nendsolid x\n", R, "--tgt", ["unknown mesh format"])
put("mesh/no_extension", TRI + "f 1 2 3\n", R, "--tgt", ["no file extension"])
put("mesh/does_not_exist.obj", None, R, "--tgt", ["does_not_exist.obj", "no such file"])
put("mesh/a_directory.obj", None, R, "--tgt", ["directory"])
os.makedirs(os.path.join(HERE, "mesh/a_directory.obj"), exist_ok=True)
with open(os.path.join(HERE, "mesh/a_directory.obj/.keep"), "w") as f:
    f.write("a folder named like a mesh\n")

# ---------------------------------------------------------------- PLY
def ply_header(fmt, nv, nf, vprops="property float x\nproperty float y\nproperty float z\n", flist="property list uchar int vertex_indices\n"):
    h = f"ply\nformat {fmt} 1.0\nelement vertex {nv}\n{vprops}"
    if nf is not None:
        h += f"element face {nf}\n{flist}"
    return h + "end_header\n"

A = "ascii"
put("mesh/ply_vertex_count_1e12.ply", ply_header(A, 10**12, 1) + "0 0 0\n", R, "--tgt", ["vertices", "limit"])
put("mesh/ply_face_count_4e9.ply", ply_header("binary_little_endian", 3, 4000000000) + "\0" * 36, R, "--tgt", ["faces", "limit"])
put("mesh/ply_truncated_ascii.ply", ply_header(A, 3, 1) + "0 0 0\n1 0 0\n", R, "--tgt", ["truncated"])
body = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 2)
put("mesh/ply_truncated_binary.ply", (ply_header("binary_little_endian", 3, 1).encode() + body[:-5]), R, "--tgt", ["truncated"])
put("mesh/ply_no_vertex_element.ply", "ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n", R, "--tgt", ["no `vertex` element"])
put("mesh/ply_missing_z.ply", ply_header(A, 3, 1, "property float x\nproperty float y\n") + "0 0\n1 0\n0 1\n3 0 1 2\n", R, "--tgt", ["no `z` property"])
put("mesh/ply_face_out_of_range.ply", ply_header(A, 3, 1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", R, "--tgt", ["vertex 7"])
put("mesh/ply_face_negative_index.ply", ply_header(A, 3, 1) + "0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n", R, "--tgt", ["vertex -1"])
put("mesh/ply_float_indices.ply", ply_header(A, 3, 1, flist="property list uchar float vertex_indices\n") + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", R, "--tgt", ["not integers"])
put("mesh/ply_bad_magic.ply", "plx\nformat ascii 1.0\nend_header\n", R, "--tgt", ["header", "magic number"])
put("mesh/ply_no_end_header.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", R, "--tgt", ["header"])
big_list = ply_header("binary_little_endian", 3, 1, flist="property list uint int vertex_indices\n").encode() + struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<I", 0xFFFFFFFF) + struct.pack("<3i", 0, 1, 2)
put("mesh/ply_list_count_4e9.ply", big_list, R, "--tgt", ["truncated"], note="a face list announcing 2^32-1 indices: no allocation sized by it")
nan_body = struct.pack("<9f", 0, 0, 0, float("nan"), 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 2)
put("mesh/ply_nan.ply", ply_header("binary_little_endian", 3, 1).encode() + nan_body, R, "--tgt", ["non-finite"])
put("mesh/ply_list_vertex_x.ply", ply_header(A, 3, 1, "property list uchar float x\nproperty float y\nproperty float z\n") + "1 0 0 0\n", R, "--tgt", ["is a list"])

# ---------------------------------------------------------------- GLB / glTF
def glb(json_obj=None, json_bytes=None, bin_bytes=b"", length=None, version=2, json_len=None):
    j = json_bytes if json_bytes is not None else json.dumps(json_obj).encode()
    j += b" " * ((4 - len(j) % 4) % 4)
    chunk = struct.pack("<I4s", len(j) if json_len is None else json_len, b"JSON") + j
    if bin_bytes:
        b = bin_bytes + b"\0" * ((4 - len(bin_bytes) % 4) % 4)
        chunk += struct.pack("<I4s", len(b), b"BIN\0") + b
    total = 12 + len(chunk)
    return struct.pack("<4sII", b"glTF", version, total if length is None else length) + chunk

tri_bin = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<3H", 0, 1, 2)
def tri_doc(count=3, idx_count=3, pos_accessor=0, idx_max=None):
    return {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos_accessor}, "indices": 1}]}],
        "buffers": [{"byteLength": len(tri_bin)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5123, "count": idx_count, "type": "SCALAR"},
        ],
    }

put("mesh/glb_chunk_length_exceeds_file.glb", glb(tri_doc(), bin_bytes=tri_bin, json_len=100000), R, "--tgt", ["chunk 0", "remain"])
put("mesh/glb_truncated_header.glb", b"glTF\x02\x00\x00\x00", R, "--tgt", ["truncated glb"])
put("mesh/glb_header_only.glb", b"glTF\x02\x00\x00\x00\x0c\x00\x00\x00", R, "--tgt", ["too short"])
put("mesh/glb_version_1.glb", glb(tri_doc(), bin_bytes=tri_bin, version=1), R, "--tgt", ["version 1"])
put("mesh/glb_length_exceeds_file.glb", glb(tri_doc(), bin_bytes=tri_bin, length=1 << 30), R, "--tgt", ["declares", "truncated"])
put("mesh/glb_bad_magic.glb", b"glTX" + glb(tri_doc(), bin_bytes=tri_bin)[4:], R, "--tgt", ["magic"])
put("mesh/glb_json_not_json.glb", glb(json_bytes=b"{not json at all", bin_bytes=tri_bin), R, "--tgt", ["invalid gltf json"])
put("mesh/glb_accessor_index_out_of_range.glb", glb(tri_doc(pos_accessor=7), bin_bytes=tri_bin), R, "--tgt", ["accessor"])
put("mesh/glb_accessor_count_1e9.glb", glb(tri_doc(count=1000000000), bin_bytes=tri_bin), R, "--tgt", ["accessor"], note="an accessor announcing 10^9 vertices in a 36-byte view")
bad_idx = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<3H", 0, 1, 60000)
put("mesh/glb_accessor_count_4e7_tiny_view.glb", glb(tri_doc(count=40000000), bin_bytes=tri_bin), R, "--tgt", ["need", "buffer view has 36"], note="under the vertex limit, but the 36-byte view cannot hold it: refused before anything is allocated for it")
put("mesh/glb_indices_out_of_range.glb", glb(tri_doc(), bin_bytes=bad_idx), R, "--tgt", ["60000"])
put("mesh/glb_no_meshes.glb", glb({"asset": {"version": "2.0"}}), R, "--tgt", ["glb_no_meshes.glb"])
put("mesh/glb_buffer_shorter_than_declared.glb", glb(dict(tri_doc(), buffers=[{"byteLength": 4096}]), bin_bytes=tri_bin), R, "--tgt", ["buffer 0", "4096"])
gl = dict(tri_doc(), buffers=[{"byteLength": 42, "uri": "missing_buffer.bin"}])
put("mesh/gltf_missing_external_buffer.gltf", json.dumps(gl), R, "--tgt", ["buffer 0", "missing_buffer.bin", "no such file"])
put("mesh/gltf_truncated.gltf", json.dumps(tri_doc())[:80], R, "--tgt", ["invalid gltf json"])

# ---------------------------------------------------------------- source landmarks (register --src-landmarks)
def lms(entries):
    return json.dumps({"landmarks": [{"name": n, "vertex": v} for n, v in entries]})

SL = "--src-landmarks"
put("landmarks/src_empty.json", json.dumps({"landmarks": []}), R, SL, ["no landmarks"])
put("landmarks/src_zero_landmarks_key_missing.json", json.dumps({"points": []}), R, SL, ["not a source landmark file"])
put("landmarks/src_wrong_type.json", json.dumps({"landmarks": [{"name": "a", "vertex": "twelve"}]}), R, SL, ["landmarks[0]", "invalid type"])
put("landmarks/src_landmarks_not_array.json", json.dumps({"landmarks": {"a": 1}}), R, SL, ["expected an array"])
put("landmarks/src_top_level_array.json", json.dumps([1, 2, 3]), R, SL, ["not a source landmark file"])
put("landmarks/src_truncated.json", lms([("a", 1), ("b", 2)])[:25], R, SL, ["line 1"])
put("landmarks/src_duplicate_names.json", lms([("a", 1), ("b", 2), ("c", 3), ("a", 4)]), R, SL, ["duplicate landmark name"])
put("landmarks/src_duplicate_vertex.json", lms([("a", 10), ("b", 200), ("c", 3000), ("d", 200)]), R, SL, ["same vertex 200"])
put("landmarks/src_vertex_out_of_range.json", lms([("a", 1), ("b", 2), ("c", 3), ("d", 99999999)]), R, SL, ["99999999"])
put("landmarks/src_vertex_negative.json", lms([("a", 1), ("b", -2)]), R, SL, ["landmarks[1]"])
put("landmarks/src_too_few.json", lms([("a", 10), ("b", 2000), ("c", 5000)]), R, SL, ["at least 4"])
put("landmarks/src_empty_name.json", lms([("", 1), ("b", 2)]), R, SL, ["empty name"])
put("landmarks/src_ibug_index_mismatch.json", json.dumps({"ibug68_index": [0, 1], "vertex_indices": [1, 2, 3]}), R, SL, ["ibug68_index"])
# A small flat source grid: collinear and coplanar landmark sets on it.
grid = "".join(f"v {i} {j} 0\n" for j in range(5) for i in range(5))
grid += "".join(f"f {j*5+i+1} {j*5+i+2} {j*5+i+7}\nf {j*5+i+1} {j*5+i+7} {j*5+i+6}\n" for j in range(4) for i in range(4))
with open(os.path.join(HERE, "landmarks/grid_source.obj"), "w") as f:
    f.write(grid)
G = {"--src": "{bad}/landmarks/grid_source.obj"}
put("landmarks/src_collinear.json", lms([("a", 0), ("b", 1), ("c", 2), ("d", 3), ("e", 4)]), R, SL, ["collinear"], args=G)
put("landmarks/src_coplanar.json", lms([("a", 0), ("b", 4), ("c", 20), ("d", 24), ("e", 12)]), R, SL, ["coplanar"], args=G)

# ---------------------------------------------------------------- target landmarks (register --tgt-landmarks)
def tl(entries):
    return json.dumps({"landmarks": [{"name": n, "position": p} for n, p in entries]})

TL = "--tgt-landmarks"
put("landmarks/tgt_empty.json", json.dumps({"landmarks": []}), R, TL, ["no landmarks"])
put("landmarks/tgt_names_do_not_match.json", tl([("nose", [0, 0, 0]), ("chin", [0, 1, 0]), ("brow", [1, 0, 0])]), R, TL, ["match source landmarks"])
put("landmarks/tgt_position_two_values.json", tl([("ibug_30", [0, 0])]), R, TL, ["landmarks[0]"])
put("landmarks/tgt_position_overflow.json", '{"landmarks": [{"name": "ibug_30", "position": [0, 1e999, 0]}]}', R, TL, ["line 1"])
put("landmarks/tgt_nan_token.json", '{"landmarks": [{"name": "ibug_30", "position": [0, NaN, 0]}]}', R, TL, ["line 1"])
put("landmarks/tgt_points_wrong_type.json", json.dumps({"points": "here"}), R, TL, ["points", "expected an array"])
pts = [[0.01 * i, 0.0, 0.0] for i in range(68)]
put("landmarks/tgt_collinear.json", json.dumps({"points": pts}), R, TL, ["collinear"])
same = [[0.1, 0.2, 0.3]] * 68
put("landmarks/tgt_all_same_point.json", json.dumps({"points": same}), R, TL, ["tgt_all_same_point.json"])

# Made at test time as sparse files of `sparse_len` zero bytes (nothing on disk), so the size
# limits are tested without committing big files.
def sparse(rel, n, command, flag, expect):
    cases.append({"file": rel, "command": command, "flag": flag, "expect": expect, "sparse_len": n, "note": "sparse file made at test time"})
sparse("landmarks/src_100_MB.json", 100 << 20, R, SL, ["bytes is 104857600", "limit of 67108864"])
sparse("mesh/obj_3_GiB.obj", 3 << 30, R, "--tgt", ["bytes is 3221225472", "limit of 2147483648"])
sparse("mesh/ply_3_GiB.ply", 3 << 30, R, "--tgt", ["bytes is 3221225472", "limit"])

# ---------------------------------------------------------------- config (register --config)
put("config/unknown_field.json", json.dumps({"mode": "seed", "iterations": 5}), R, "--config", ["unknown field"])
put("config/wrong_type.json", json.dumps({"refine": {"control_points": "many"}}), R, "--config", ["invalid type"])
put("config/negative_control_points.json", json.dumps({"refine": {"control_points": -5}}), R, "--config", ["invalid value"])

put("config/huge_control_points.json", json.dumps({"refine": {"control_points": 100000000000}}), R, "--config", ["refine.control_points", "limit"], note="used to hang: a farthest-point sample of 10^11 points")
put("config/huge_rotations.json", json.dumps({"align": {"rotations": 100000000000}}), R, "--config", ["align.rotations", "limit"], note="used to abort: allocation of 7.2 TB")
put("config/landmark_passes_1e9.json", json.dumps({"landmark_passes": 1000000000}), R, "--config", ["landmark_passes", "limit of 100"], note="used to run for ever")
put("config/trim_fraction_2.json", json.dumps({"alignment_icp": {"trim_fraction": 2}}), R, "--config", ["alignment_icp.trim_fraction", "fraction"])
put("config/negative_gate.json", json.dumps({"face_gate": -1}), R, "--config", ["face_gate", "≥ 0"])
put("config/clean_fraction_2.json", json.dumps({"clean": {"min_piece_area_fraction": 2}}), R, "--config", ["clean.min_piece_area_fraction", "fraction"], note="used to drop every piece of the scan")
put("config/angle_10_rad.json", json.dumps({"refine": {"max_normal_angle": 10}}), R, "--config", ["refine.max_normal_angle", "π"])
put("config/no_scales.json", json.dumps({"align": {"scales": []}}), R, "--config", ["no_scales.json", "one scale"])

# ---------------------------------------------------------------- PNG (texture --fallback-texture, and a scan's map_Kd)
def png(w, h, idat=None, crc_ok=True, color=6):
    sig = b"\x89PNG\r\n\x1a\n"
    def chunk(t, d, ok=True):
        c = zlib.crc32(t + d) & 0xFFFFFFFF
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", c if ok else c ^ 1)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0)
    data = idat if idat is not None else zlib.compress(b"\0" * 64)
    return sig + chunk(b"IHDR", ihdr, crc_ok) + chunk(b"IDAT", data) + chunk(b"IEND", b"")

T = "texture"
FB = "--fallback-texture"
put("texture/bomb_100000x100000.png", png(100000, 100000), T, FB, ["limit"], note="decompression bomb: the header claims 10^10 pixels")
put("texture/bomb_30000x30000.png", png(30000, 30000, idat=zlib.compress(b"\0" * (1 << 20), 9)), T, FB, ["pixels", "limit"], note="under the per-side limit, over the pixel limit")
put("texture/png_truncated.png", png(4, 4)[:30], T, FB, ["png_truncated.png"])
put("texture/png_not_png.png", "this is not an image\n", T, FB, ["not a png"])
put("texture/png_bad_crc.png", png(4, 4, crc_ok=False), T, FB, ["png_bad_crc.png"])
put("texture/png_zero_size.png", png(0, 0), T, FB, ["png_zero_size.png"])
# A scan whose material points at the bomb: refused when the scan's texture is loaded.
with open(os.path.join(HERE, "texture/scan_bomb.mtl"), "w") as f:
    f.write("newmtl m\nmap_Kd bomb_100000x100000.png\n")
scan = "mtllib scan_bomb.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nusemtl m\nf 1/1 2/2 4/4\nf 1/1 4/4 3/3\n"
put("texture/scan_bomb.obj", scan, T, "--tgt", ["bomb_100000x100000.png", "limit"])
put("texture/registered_nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n", T, "--registered", ["non-finite"])

# ---------------------------------------------------------------- animation
TM = "train-markers"
def regions(rs):
    return json.dumps({"regions": rs})
put("anim/regions_not_a_loop.json", regions([{"name": "r", "boundary": [0, 5000, 9000]}]), TM, "--regions", ["regions_not_a_loop.json", "r"])
put("anim/regions_empty.json", regions([]), TM, "--regions", ["no regions"])
put("anim/regions_duplicate_names.json", regions([{"name": "r", "boundary": [1, 2, 3]}, {"name": "r", "boundary": [4, 5, 6]}]), TM, "--regions", ["two regions"])
put("anim/regions_out_of_range.json", regions([{"name": "r", "boundary": [1, 2, 4000000]}]), TM, "--regions", ["4000000"])
put("anim/regions_wrong_type.json", regions([{"name": "r", "boundary": "all"}]), TM, "--regions", ["regions[0]"])
put("anim/regions_short_loop.json", regions([{"name": "r", "boundary": [1, 2]}]), TM, "--regions", ["at least 3"])
put("anim/regions_unknown_field.json", regions([{"name": "r", "boundary": [1, 2, 3], "colour": 1}]), TM, "--regions", ["unknown field"])
put("anim/markers_duplicate_name.json", json.dumps({"markers": [{"name": "m", "vertex": 1}, {"name": "m", "vertex": 2}]}), TM, "--markers", ["\"m\""])
put("anim/markers_out_of_range.json", json.dumps({"markers": [{"name": "m", "vertex": 99999999}]}), TM, "--markers", ["99999999"])
put("anim/markers_empty.json", json.dumps({"markers": []}), TM, "--markers", ["markers_empty.json"])
put("anim/frames_not_glb.glb", "not a glb", TM, "--frames", ["truncated glb"])
many = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{}] * 2000}]}],
        "accessors": [{"componentType": 5126, "count": 60000, "type": "VEC3"}]}
put("anim/glb_2000_empty_morph_targets.glb", glb(many), "retarget", "--anim", ["morph target values", "limit"], note="2000 targets × 60000 data-less vertices from 12 KB: refused before 2.9 GB of deltas are allocated")
# Tiny rest mesh (the flat grid) and OBJ frame folders for retarget.
RT = "retarget"
RA = {"--src": "{bad}/landmarks/grid_source.obj", "--registered": "{bad}/landmarks/grid_source.obj"}
os.makedirs(os.path.join(HERE, "anim/frames_vertex_count/"), exist_ok=True)
with open(os.path.join(HERE, "anim/frames_vertex_count/frame_000.obj"), "w") as f:
    f.write(grid)
short = "".join(f"v {i} {j} 0.1\n" for j in range(4) for i in range(5)) + "f 1 2 7\n"
with open(os.path.join(HERE, "anim/frames_vertex_count/frame_001.obj"), "w") as f:
    f.write(short)
put("anim/frames_vertex_count", None, RT, "--anim", ["frame_001.obj", "20"], args=RA, note="frame 1 has 20 vertices, the rest mesh 25")
os.makedirs(os.path.join(HERE, "anim/frames_empty_dir"), exist_ok=True)
with open(os.path.join(HERE, "anim/frames_empty_dir/README.txt"), "w") as f:
    f.write("a frame folder without OBJ frames\n")
put("anim/frames_empty_dir", None, RT, "--anim", ["frames_empty_dir"], args=RA)
put("anim/registered_other_count.obj", short, RT, "--registered", ["registered_other_count.obj"], args={"--src": RA["--src"], "--anim": "{bad}/anim/frames_vertex_count"})
# animate: marker trajectories against a rig trained in the test ({rig}).
AN = "animate"
put("anim/traj_missing_frame.csv", "frame,marker,x,y,z\n0,brow_r,0,0,0\n2,brow_r,0,0,0\n", AN, "--markers", ["traj_missing_frame.csv", "frame"])
put("anim/traj_nan.csv", "frame,marker,x,y,z\n0,brow_r,0,nan,0\n", AN, "--markers", ["traj_nan.csv"])
put("anim/traj_wrong_columns.csv", "frame,marker,x,y,z\n0,brow_r,0,0\n", AN, "--markers", ["traj_wrong_columns.csv", "line 2"])
put("anim/traj_not_a_number.csv", "frame,marker,x,y,z\nzero,brow_r,0,0,0\n", AN, "--markers", ["traj_not_a_number.csv", "line 2"])
put("anim/traj_unknown_marker.csv", "frame,marker,x,y,z\n0,no_such_marker,0,0,0\n", AN, "--markers", ["of the rig has no trajectory"])
put("anim/traj_empty.csv", "", AN, "--markers", ["traj_empty.csv"])
# Derived at test time from the rig the test trains (10 MB, not committed): `rig_patch` is merged
# into it (objects recursively, anything else replaced) and written under the test's scratch folder.
def derived(rel, patch, expect, note=""):
    cases.append({"file": rel, "command": AN, "flag": "--rig", "expect": expect, "rig_patch": patch, "note": note or "derived from the trained rig at test time"})
derived("anim/rig_vertex_count.json", {"vertex_count": 5}, ["5 vertices", "9409"])
derived("anim/rig_matrix_dims.json", {"seed_map": {"rows": 3}}, ["a 3×", "matrix"])
derived("anim/rig_boundary_mismatch.json", {"boundary": [1, 2, 3]}, ["boundary"])
derived("anim/rig_marker_out_of_range.json", {"markers": [{"name": "brow_r", "vertex": 99999}]}, ["99999"])
derived("anim/rig_nan_matrix.json", {"ridge_map": {"data": [None]}}, ["rig_nan_matrix.json"])
put("anim/rig_wrong_type.json", json.dumps({"markers": 5}), AN, "--rig", ["rig_wrong_type.json"])
put("anim/rig_truncated.json", '{"rest": "x.obj", "mark', AN, "--rig", ["rig_truncated.json", "line 1"])

with open(os.path.join(HERE, "manifest.json"), "w") as f:
    json.dump({"note": "Bad inputs for `fr`: each is fed to `command` as `flag` (other arguments good, `args` overriding them; {bad} is this folder). Expected: exit 2, one stderr line naming the file and containing every `expect` fragment (case-insensitive), no panic, nothing written. Made by generate.py.", "cases": cases}, f, indent=1)
print(len(cases), "cases")
