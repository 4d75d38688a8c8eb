"""fr.expressions from Python: the same folder as `fr expressions` (bit for bit), arrays in and
out, every bad input a BadInputError naming the argument."""

import json
import threading
import time

import numpy as np
import pytest

import fr
from conftest import ASSETS, SRC, SRC_LM, run_fr, stable

SESSION = ASSETS / "sessions" / "session_000"
NEUTRAL = SESSION / "neutral" / "target.obj"
SCANS = {"jaw_open": SESSION / "jaw_open" / "target.obj", "eyes_closed": SESSION / "eyes_closed" / "target.obj"}


def no_arguments(v):
    """A report without what varies between runs and callers (wall times, threads, the command
    line), at every level."""
    v = stable(v)
    if isinstance(v, dict):
        return {k: no_arguments(x) for k, x in v.items() if k != "arguments"}
    if isinstance(v, list):
        return [no_arguments(x) for x in v]
    return v


def files_of(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "out"
    args = ["expressions", "--quiet", "--src", str(SRC), "--src-landmarks", str(SRC_LM), "--neutral", str(NEUTRAL)]
    for name, p in SCANS.items():
        args += ["--scan", f"{name}={p}"]
    run_fr(*args, "--out", str(out))
    return out


@pytest.fixture(scope="module")
def ex():
    return fr.expressions(SRC, SRC_LM, NEUTRAL, SCANS)


def test_expressions_is_bit_identical_to_the_cli(ex, cli, tmp_path):
    ex.save(tmp_path / "py")
    assert files_of(tmp_path / "py") == files_of(cli)
    for f in files_of(cli):
        if f != "report.json":
            assert (tmp_path / "py" / f).read_bytes() == (cli / f).read_bytes(), f
    saved = json.loads((tmp_path / "py" / "report.json").read_text())
    assert saved == ex.report
    assert no_arguments(saved) == no_arguments(json.loads((cli / "report.json").read_text()))
    assert ex.report["command"] == "expressions" and ex.report["arguments"][0] == "expressions"
    assert ex.report["tracked"] == 2 and ex.report["prior_source"]["used"] == "builtin"


def test_arrays_out_are_the_folders_figures(ex, cli):
    neutral = fr.Mesh.load(cli / "registered.obj").vertices
    assert ex.neutral.dtype == np.float64 and ex.neutral.shape == neutral.shape
    np.testing.assert_array_equal(ex.neutral, neutral)
    assert ex.names == ["jaw_open", "eyes_closed"]
    assert ex.deltas.shape == (2,) + neutral.shape and ex.deltas.dtype == np.float64
    assert set(ex.blendshapes()) == set(ex.names)
    diag = np.linalg.norm(neutral.max(0) - neutral.min(0))
    for k, name in enumerate(ex.names):
        fit = fr.Mesh.load(cli / name / "registered.obj").vertices
        np.testing.assert_array_equal(ex.fits[k], fit)
        # The fit in the scan's frame is the expression moved by the head motion: S(N + D).
        s = ex.report["scans"][k]["tracking"]["scan_from_neutral"]
        r, t = np.array(s["rotation"]), np.array(s["translation"])
        np.testing.assert_allclose(s["scale"] * (neutral + ex.deltas[k]) @ r.T + t, fit, rtol=0, atol=1e-9 * diag)
        assert np.abs(ex.deltas[k]).max() > 1e-3 * diag, f"{name}: no expression"
    np.testing.assert_array_equal(ex.faces, fr.Mesh.load(SRC).faces)


def test_array_inputs_track_the_same(ex):
    src, neutral = fr.Mesh.load(SRC), fr.Mesh.load(NEUTRAL)
    lms = {l["name"]: l["vertex"] for l in json.loads(SRC_LM.read_text())["landmarks"]}
    scans = [(n, fr.Mesh(m.vertices, m.faces, m.uv, m.uv_faces)) for n, m in ((n, fr.Mesh.load(p)) for n, p in SCANS.items())]
    arr = fr.expressions(fr.Mesh(src.vertices, src.faces, src.uv, src.uv_faces), lms, fr.Mesh(neutral.vertices, neutral.faces), scans)
    np.testing.assert_array_equal(arr.neutral, ex.neutral)
    np.testing.assert_array_equal(arr.deltas, ex.deltas)
    assert arr.report["scans"][0]["scan"] == "scans['jaw_open']"


def test_registered_reuses_a_neutral_fit(ex, cli, tmp_path):
    again = fr.expressions(SRC, SRC_LM, NEUTRAL, {"eyes_closed": SCANS["eyes_closed"]}, registered=cli)
    assert again.names == ["eyes_closed"]
    np.testing.assert_array_equal(again.deltas[0], ex.deltas[1])
    again.save(tmp_path / "reuse")
    assert files_of(tmp_path / "reuse") == ["blendshapes.glb", "eyes_closed/registered.obj", "registered.obj", "report.json"]
    assert (tmp_path / "reuse" / "registered.obj").read_bytes() == (cli / "registered.obj").read_bytes()
    # An fr.Registration is reused the same way.
    reg = fr.register(SRC, NEUTRAL, SRC_LM)
    from_reg = fr.expressions(SRC, SRC_LM, NEUTRAL, {"jaw_open": SCANS["jaw_open"]}, registered=reg)
    np.testing.assert_array_equal(from_reg.neutral, reg.vertices)
    assert from_reg.report["neutral_registration"]["command"] == "register"


def test_the_gil_is_released(tmp_path):
    ticks, done = [0], threading.Event()
    t = threading.Thread(target=lambda: (fr.expressions(SRC, SRC_LM, NEUTRAL, {"jaw_open": SCANS["jaw_open"]}), done.set()))
    t.start()
    while not done.is_set():
        ticks[0] += 1
        time.sleep(0.001)
    t.join()
    assert ticks[0] > 50, "the main thread did not run while fr.expressions worked"


def test_a_scan_of_another_person_is_left_out_with_a_warning():
    stranger = ASSETS / "cases" / "ict_remesh_clean" / "case_001" / "target.obj"
    with pytest.warns(RuntimeWarning, match="stranger: not tracked"):
        out = fr.expressions(SRC, SRC_LM, NEUTRAL, [("jaw_open", SCANS["jaw_open"]), ("stranger", stranger)])
    assert out.names == ["jaw_open"] and out.report["not_tracked"] == 1
    with pytest.raises(fr.FrError, match="no expression scan was tracked"):
        fr.expressions(SRC, SRC_LM, NEUTRAL, {"stranger": stranger})


F32 = fr.Mesh.load(SCANS["jaw_open"]).vertices.astype(np.float32)


@pytest.mark.parametrize(
    "change, arg, needle",
    [
        (dict(scans={"jaw_open": SESSION / "nope.obj"}), "scans", "not found"),
        (dict(scans=[("jaw_open", SCANS["jaw_open"]), ("jaw_open", SCANS["eyes_closed"])]), "scans", "given twice"),
        (dict(scans={"../up": SCANS["jaw_open"]}), "scans", "NAME"),
        (dict(scans={}), "scans", "no expression scan"),
        (dict(scans=["jaw_open"]), "scans", "pairs"),
        (dict(scans={"jaw_open": F32}), "scans['jaw_open']", "fr.Mesh"),
        (dict(params={"no_such_field": 1}), "params", "no_such_field"),
        (dict(params={"min_fitted_fraction": 2.0}), "params", "min_fitted_fraction"),
        (dict(registered=SESSION), "registered", "registered.obj"),
        (dict(neutral=42), "neutral", "fr.Mesh"),
        (dict(texture=True, texture_size=0), "texture_size", "must be"),
    ],
)
def test_bad_inputs_raise_bad_input_naming_the_argument(change, arg, needle):
    kwargs = {**dict(src=SRC, src_landmarks=SRC_LM, neutral=NEUTRAL, scans=SCANS), **change}
    with pytest.raises(fr.BadInputError) as e:
        fr.expressions(**kwargs)
    assert e.value.file == arg and e.value.kind == "invalid_input", (e.value.file, e.value.kind, str(e.value))
    assert str(e.value).startswith(arg + ":") and needle in str(e.value) and "\n" not in str(e.value)


def test_a_wrong_dtype_array_mesh_names_its_array():
    with pytest.raises(fr.BadInputError) as e:
        fr.expressions(SRC, SRC_LM, NEUTRAL, {"jaw_open": fr.Mesh(F32, fr.Mesh.load(SCANS["jaw_open"]).faces)})
    assert e.value.file == "vertices" and "dtype" in str(e.value)


def test_a_missing_neutral_file_names_it(tmp_path):
    with pytest.raises(fr.BadInputError) as e:
        fr.expressions(SRC, SRC_LM, tmp_path / "missing.obj", SCANS)
    assert e.value.kind == "io" and e.value.file.endswith("missing.obj")


def test_textured_session_is_bit_identical_to_the_cli(tmp_path):
    cli = tmp_path / "cli"
    run_fr("expressions", "--quiet", "--src", str(SRC), "--src-landmarks", str(SRC_LM), "--neutral", str(NEUTRAL),
           "--scan", f"jaw_open={SCANS['jaw_open']}", "--texture", "--texture-size", "128", "--out", str(cli))
    ex = fr.expressions(SRC, SRC_LM, NEUTRAL, {"jaw_open": SCANS["jaw_open"]}, texture=True, texture_size=128)
    ex.save(tmp_path / "py")
    assert files_of(tmp_path / "py") == files_of(cli)
    assert "texture.png" in files_of(cli) and "texture.png" in ex.report["outputs"]
    for f in files_of(cli):
        if f != "report.json":
            assert (tmp_path / "py" / f).read_bytes() == (cli / f).read_bytes(), f
    assert no_arguments(ex.report) == no_arguments(json.loads((cli / "report.json").read_text()))
