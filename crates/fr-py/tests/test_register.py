"""fr.register / fr.texture / fr.retarget from Python: bit-identical to the CLI, arrays in and
out, every bad input a BadInputError naming the argument."""

import json
import subprocess
import sys

import numpy as np
import pytest

import fr
from conftest import ASSETS, SRC, SRC_LM, TGT, run_fr, stable

FILES = ["registered.obj", "registered.glb", "landmarks_target.json", "quality.json"]


@pytest.fixture(scope="module")
def reg():
    return fr.register(SRC, TGT, SRC_LM)


def test_register_is_bit_identical_to_the_cli(reg, tmp_path):
    cli = tmp_path / "cli"
    run_fr("register", "--quiet", "--src", str(SRC), "--tgt", str(TGT), "--src-landmarks", str(SRC_LM), "--out", str(cli))
    reg.save(tmp_path / "py")
    assert sorted(p.name for p in (tmp_path / "py").iterdir()) == sorted(p.name for p in cli.iterdir())
    for f in FILES:
        assert (tmp_path / "py" / f).read_bytes() == (cli / f).read_bytes(), f
    saved = json.loads((tmp_path / "py" / "report.json").read_text())
    assert saved == reg.report
    cli_report = json.loads((cli / "report.json").read_text())
    assert stable({**saved, "arguments": None}) == stable({**cli_report, "arguments": None})
    # The fitted vertices are the OBJ's (to its printed precision) and the report's figures.
    v = fr.Mesh.load(cli / "registered.obj").vertices
    assert reg.vertices.dtype == np.float64 and reg.vertices.shape == v.shape
    np.testing.assert_array_equal(reg.vertices, v)
    assert reg.report["surface_error"] == reg.report["registration"]["surface_error"]
    assert 0 < reg.report["surface_error"]["mean"] < 0.01
    assert set(reg.landmarks) == {l["name"] for l in json.loads(SRC_LM.read_text())["landmarks"]}
    # quality.json: as saved, one provenance and confidence per source vertex, the report's summary.
    assert reg.quality == json.loads((tmp_path / "py" / "quality.json").read_text())
    assert len(reg.quality["vertices"]["provenance"]) == len(reg.vertices) == len(reg.quality["vertices"]["confidence"])
    assert reg.quality["summary"] == reg.report["summary"]


def test_the_readme_one_liner_works():
    code = f"import fr; print(fr.register({str(SRC)!r}, {str(TGT)!r}, {str(SRC_LM)!r}).report['surface_error']['mean'])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True).stdout
    assert 0 < float(out) < 0.01


def test_arrays_and_dict_landmarks_give_the_same_fit(reg):
    src, tgt = fr.Mesh.load(SRC), fr.Mesh.load(TGT)
    lms = {l["name"]: l["vertex"] for l in json.loads(SRC_LM.read_text())["landmarks"]}
    arr = fr.register(fr.Mesh(src.vertices, src.faces, src.uv, src.uv_faces), fr.Mesh(tgt.vertices, tgt.faces), lms)
    np.testing.assert_array_equal(arr.vertices, reg.vertices)
    assert arr.report["inputs"]["src"] == "src"


def test_texture_is_bit_identical_to_the_cli(tmp_path):
    cli = tmp_path / "cli"
    run_fr("register", "--quiet", "--src", str(SRC), "--tgt", str(TGT), "--src-landmarks", str(SRC_LM), "--texture", "--texture-size", "128", "--out", str(cli))
    r = fr.register(SRC, TGT, SRC_LM, texture=True, texture_size=128)
    r.save(tmp_path / "py")
    for f in FILES + ["registered.mtl", "texture.png", "texture_coverage.png"]:
        assert (tmp_path / "py" / f).read_bytes() == (cli / f).read_bytes(), f
    assert r.texture.shape == (128, 128, 4) and r.texture.dtype == np.uint8
    t = fr.texture(cli, TGT, size=128)
    np.testing.assert_array_equal(t.texture, r.texture)
    assert t.report["status"] == "textured" and 0 < t.report["texel_hit_rate"] <= 1


def test_retarget_without_scaling_carries_the_displacements_over(reg):
    glb = ASSETS / "ict_face" / "ict_face_expressions.glb"
    out = fr.retarget(SRC, reg, glb, scale="none")
    assert out.deltas.shape[1:] == reg.vertices.shape and len(out.names) == out.deltas.shape[0] > 0
    d = np.random.default_rng(0).normal(size=(2,) + reg.vertices.shape) * 1e-3
    again = fr.retarget(SRC, reg, d, scale="none")
    np.testing.assert_allclose(again.deltas, d, rtol=0, atol=1e-12)


def test_retarget_scales_by_the_registrations_prior_fit_as_the_cli_does(reg, tmp_path):
    glb = ASSETS / "ict_face" / "ict_face_expressions.glb"
    out = fr.retarget(SRC, reg, glb)
    assert out.report["scaling"]["mode"] == "prior" and out.report["scaling"]["requested"] == "auto"
    pose = reg.report["registration"]["basis_fit"]["target_from_source"]
    src_deltas = fr.retarget(SRC, fr.Mesh.load(SRC), glb, scale="none").deltas
    want = pose["scale"] * src_deltas @ np.array(pose["rotation"]).T
    np.testing.assert_allclose(out.deltas, want, rtol=0, atol=1e-9)
    # The same from the saved folder, by the CLI and by a path: the report beside the OBJ.
    reg.save(tmp_path / "reg")
    run_fr("retarget", "--quiet", "--src", str(SRC), "--registered", str(tmp_path / "reg" / "registered.obj"), "--anim", str(glb), "--out", str(tmp_path / "cli.glb"))
    cli = json.loads((tmp_path / "cli.report.json").read_text())
    assert cli["scaling"]["mode"] == "prior"
    by_path = fr.retarget(SRC, tmp_path / "reg" / "registered.obj", glb)
    np.testing.assert_allclose(by_path.deltas, out.deltas, rtol=0, atol=1e-12)
    # What it read (the report beside the OBJ among them) is never written over.
    kept = (tmp_path / "reg" / "report.json").read_bytes()
    for name in ["report.json", "registered.obj"]:
        with pytest.raises(fr.BadInputError, match="would overwrite the input"):
            by_path.save(tmp_path / "reg" / name)
    assert (tmp_path / "reg" / "report.json").read_bytes() == kept
    by_path.save(tmp_path / "saved.glb")
    assert (tmp_path / "saved.glb").stat().st_size > 0
    # Without a report (an array mesh): the Jacobian, and why.
    arr = fr.retarget(SRC, reg.mesh, glb)
    assert arr.report["scaling"]["mode"] == "jacobian" and "no registration report" in arr.report["scaling"]["note"]
    with pytest.raises(fr.BadInputError, match="prior"):
        fr.retarget(SRC, reg.mesh, glb, scale="prior")


TRI = np.array([[0, 1, 2]], dtype=np.int64)
V3 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])


@pytest.mark.parametrize(
    "kwargs, arg, needle",
    [
        (dict(vertices=V3.astype(np.float32), faces=TRI), "vertices", "dtype"),
        (dict(vertices=V3[:, :2].copy(), faces=TRI), "vertices", "shape"),
        (dict(vertices=np.where(V3 == 1, np.nan, V3), faces=TRI), "vertices", "NaN"),
        (dict(vertices=V3, faces=np.array([[0, 1, 3]])), "faces", "out of range"),
        (dict(vertices=V3, faces=np.array([[0, -1, 2]])), "faces", "out of range"),
        (dict(vertices=np.asfortranarray(np.vstack([V3, V3])), faces=TRI), "vertices", "contiguous"),
        (dict(vertices=np.vstack([V3, V3])[::2], faces=TRI), "vertices", "contiguous"),
        (dict(vertices=V3, faces=TRI.astype(np.float64)), "faces", "dtype"),
        (dict(vertices=V3.tolist(), faces=TRI), "vertices", "numpy array"),
        (dict(vertices=V3, faces=TRI, uv=np.zeros((3, 2)), uv_faces=np.array([[0, 1, 5]])), "uv_faces", "out of range"),
        (dict(vertices=V3, faces=TRI, texture=np.zeros((4, 4, 3), dtype=np.float64)), "texture", "dtype"),
    ],
)
def test_bad_arrays_raise_bad_input_naming_the_argument(kwargs, arg, needle):
    with pytest.raises(fr.BadInputError) as e:
        fr.Mesh(**kwargs)
    assert e.value.file == arg and e.value.kind == "invalid_input"
    assert str(e.value).startswith(arg + ":") and needle in str(e.value) and "\n" not in str(e.value)


def test_file_errors_carry_the_clis_json_error(tmp_path):
    bad = tmp_path / "corrupt.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(fr.BadInputError) as e:
        fr.register(SRC, bad, SRC_LM)
    r = run_fr("--json", "register", "--src", str(SRC), "--tgt", str(bad), "--src-landmarks", str(SRC_LM), "--out", str(tmp_path / "o"), check=False)
    cli = json.loads(r.stderr)["error"]
    assert r.returncode == 2
    assert (e.value.kind, e.value.file, str(e.value)) == (cli["kind"], cli["file"], cli["message"])
    with pytest.raises(fr.BadInputError) as e:
        fr.register(SRC, tmp_path / "missing.obj", SRC_LM)
    assert e.value.kind == "io" and e.value.file.endswith("missing.obj")


def test_bad_arguments_raise_bad_input():
    with pytest.raises(fr.BadInputError, match="mode"):
        fr.register(SRC, TGT, SRC_LM, mode="fast")
    with pytest.raises(fr.BadInputError, match="params"):
        fr.register(SRC, TGT, SRC_LM, params={"no_such_field": 1})
    with pytest.raises(fr.BadInputError, match="src_landmarks"):
        fr.register(SRC, TGT, {"nose": 10**9})
    with pytest.raises(fr.BadInputError, match="src"):
        fr.register(42, TGT, SRC_LM)
