//! End-to-end tests of the `fr` binary: a real registration, the help texts, and bad input —
//! each bad input must give exit code 2, one line naming the file and the problem, no panic,
//! and no output folder.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs `fr register` and checks the bad-input contract; returns stderr.
fn expect_bad_input(src: &Path, src_lm: &Path, tgt: &Path, tgt_lm: Option<&Path>, out: &Path, must_mention: &[&str]) -> String {
    let mut args = vec!["register", "--src", s(src), "--src-landmarks", s(src_lm), "--tgt", s(tgt), "--out", s(out)];
    if let Some(t) = tgt_lm {
        args.extend(["--tgt-landmarks", s(t)]);
    }
    let o = fr(&args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "exit code for {must_mention:?}: stderr {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line expected: {err}");
    for m in must_mention {
        assert!(err.to_lowercase().contains(&m.to_lowercase()), "{err:?} should mention {m:?}");
    }
    assert!(!out.exists() || std::fs::read_dir(out).unwrap().next().is_none(), "nothing may be written to --out on failure");
    eprintln!("{}", err.trim_end());
    err
}

fn small_target() -> PathBuf {
    assets().join("cases/ict_remesh_clean/case_001/target.obj")
}

#[test]
fn register_writes_every_output_and_a_complete_report() {
    let d = scratch("ok");
    let out = d.join("out");
    let (src, lm) = ict();
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&small_target()), "--out", s(&out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["registered.obj", "registered.glb", "landmarks_target.json", "quality.json", "report.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let leftovers: Vec<_> = std::fs::read_dir(&out).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains("tmp")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let r = &report["registration"];
    assert_eq!(r["source_vertices"], 9409);
    assert!(r["surface_error"]["median"].as_f64().unwrap() < 0.0005);
    assert!(r["alignment"]["icp"]["iterations"].as_u64().unwrap() > 0);
    assert!(r["alignment"]["icp"]["stop_reason"].is_string());
    assert_eq!(r["landmarks"].as_array().unwrap().len(), 68);
    assert!(r["landmarks"][0]["confidence"].is_number() && r["landmarks"][0]["residual_abs"].is_number());
    let stages: Vec<&str> = r["timings"].as_array().unwrap().iter().map(|t| t["stage"].as_str().unwrap()).collect();
    for st in ["alignment", "landmarks", "tps", "refine"] {
        assert!(stages.contains(&st), "timing for {st} missing: {stages:?}");
    }
    assert!(report["total_seconds"].as_f64().unwrap() > 0.0);
    let lms: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("landmarks_target.json")).unwrap()).unwrap();
    let lms = lms["landmarks"].as_array().unwrap();
    assert_eq!(lms.len(), 68);
    assert_eq!(lms[36]["name"], "ibug_36");
    assert_eq!(lms[36]["position"].as_array().unwrap().len(), 3);

    // The outputs read back: same topology as the source, UVs kept.
    let fitted = fr_core::io::read_mesh(out.join("registered.obj"), &Default::default()).unwrap();
    let source = fr_core::io::read_mesh(&src, &Default::default()).unwrap();
    assert_eq!(fitted.triangles, source.triangles);
    assert_eq!(fitted.uv, source.uv);
    let glb = fr_core::io::read_mesh(out.join("registered.glb"), &Default::default()).unwrap();
    assert_eq!(glb.positions.len(), 9409);
    assert!(glb.positions.iter().zip(&fitted.positions).all(|(a, b)| a.distance(*b) < 1e-4 * (1.0 + b.length())));

    validate_gltf(&out.join("registered.glb"));

    // Seed mode runs and reports what it skipped.
    let out2 = d.join("seed");
    let o = fr(&["register", "--mode", "seed", "--quiet", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&small_target()), "--out", s(&out2)]);
    assert!(o.status.success());
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out2.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["registration"]["params"]["mode"], "seed");
    assert!(report["registration"]["skipped"].as_array().unwrap().iter().any(|s| s["stage"] == "refine"));
}

#[test]
fn same_inputs_give_identical_outputs_on_any_thread_count() {
    let d = scratch("det");
    let (src, lm) = ict();
    for (o, threads) in [("a", "1"), ("b", "2")] {
        let r = Command::new(env!("CARGO_BIN_EXE_fr"))
            .env("RAYON_NUM_THREADS", threads)
            .args(["register", "--quiet", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&small_target()), "--out", s(&d.join(o))])
            .output()
            .unwrap();
        assert!(r.status.success());
    }
    for f in ["registered.obj", "registered.glb", "landmarks_target.json", "quality.json"] {
        assert_eq!(std::fs::read(d.join("a").join(f)).unwrap(), std::fs::read(d.join("b").join(f)).unwrap(), "{f} differs between runs");
    }
}

#[test]
fn help_explains_every_option() {
    let o = fr(&["--help"]);
    assert!(o.status.success());
    let h = String::from_utf8_lossy(&o.stdout);
    assert!(h.contains("register") && h.contains("demo"));
    let o = fr(&["register", "--help"]);
    let h = String::from_utf8_lossy(&o.stdout);
    for opt in ["--src", "--tgt", "--src-landmarks", "--tgt-landmarks", "--mode", "--out", "--config", "--quiet"] {
        assert!(h.contains(opt), "register --help lacks {opt}");
    }
    let o = fr(&["register", "--src", "x.obj"]);
    assert_eq!(o.status.code(), Some(2), "missing required arguments is a usage error");
}

fn write(d: &Path, name: &str, text: &str) -> PathBuf {
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn missing_and_unreadable_files() {
    let d = scratch("missing");
    let (src, lm) = ict();
    let out = d.join("out");
    let nope = d.join("nope.obj");
    expect_bad_input(&nope, &lm, &small_target(), None, &out, &["nope.obj"]);
    expect_bad_input(&src, &d.join("nope.json"), &small_target(), None, &out, &["nope.json"]);
    // A folder where a file is expected.
    let dir_as_file = d.join("folder.obj");
    std::fs::create_dir_all(&dir_as_file).unwrap();
    expect_bad_input(&src, &lm, &dir_as_file, None, &out, &["folder.obj"]);
    expect_bad_input(&src, &lm, &write(&d, "scan.stl", "solid x"), None, &out, &["scan.stl"]);
}

#[test]
fn malformed_meshes() {
    let d = scratch("malformed");
    let (src, lm) = ict();
    let out = d.join("out");
    let cases: Vec<(PathBuf, Vec<&str>)> = vec![
        (write(&d, "garbage.obj", "v 1 2 3\nv 4 5\nv 7 8 9\nf 1 2 3\n"), vec!["garbage.obj"]),
        (write(&d, "badface.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n"), vec!["badface.obj"]),
        (write(&d, "nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n"), vec!["nan.obj"]),
        (write(&d, "inf.obj", "v 0 0 0\nv 1 inf 0\nv 0 1 0\nf 1 2 3\n"), vec!["inf.obj"]),
        (write(&d, "empty.obj", ""), vec!["empty.obj"]),
        (write(&d, "novertex.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"), vec!["novertex.obj"]),
        (write(&d, "bad.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n0\n1\n"), vec!["bad.ply"]),
        (
            write(
                &d,
                "huge.ply",
                "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
            ),
            vec!["huge.ply"],
        ),
        (write(&d, "bad.glb", "glTF\u{2}\0\0\0\u{c}\0\0\0"), vec!["bad.glb"]),
        (write(&d, "bad.gltf", "{\"asset\": {\"version\": \"2.0\"}, \"meshes\": [{\"primitives\": [{\"attributes\": {\"POSITION\": 7}}]}]}"), vec!["bad.gltf"]),
    ];
    for (tgt, mention) in &cases {
        expect_bad_input(&src, &lm, tgt, None, &out, mention);
    }
    // The same files as the source are refused the same way.
    expect_bad_input(&cases[2].0, &lm, &small_target(), None, &out, &["nan.obj"]);
}

#[test]
fn malformed_and_degenerate_landmarks() {
    let d = scratch("landmarks");
    let (src, lm) = ict();
    let out = d.join("out");
    let tgt = small_target();
    let lm_file = |name: &str, entries: &[(&str, u32)]| {
        let body: Vec<String> = entries.iter().map(|(n, v)| format!("{{\"name\": \"{n}\", \"vertex\": {v}}}")).collect();
        write(&d, name, &format!("{{\"landmarks\": [{}]}}", body.join(", ")))
    };
    expect_bad_input(&src, &write(&d, "broken.json", "{\"landmarks\": [{\"name\": \"a\", "), &tgt, None, &out, &["broken.json"]);
    expect_bad_input(&src, &write(&d, "wrongtype.json", "{\"landmarks\": [{\"name\": \"a\", \"vertex\": \"x\"}]}"), &tgt, None, &out, &["wrongtype.json"]);
    expect_bad_input(&src, &lm_file("zero.json", &[]), &tgt, None, &out, &["zero.json"]);
    expect_bad_input(&src, &lm_file("range.json", &[("a", 1), ("b", 2), ("c", 3), ("d", 999_999)]), &tgt, None, &out, &["range.json", "999999"]);
    expect_bad_input(&src, &lm_file("three.json", &[("a", 1225), ("b", 4527), ("c", 966)]), &tgt, None, &out, &["three.json", "4"]);
    expect_bad_input(&src, &lm_file("dupvert.json", &[("a", 1225), ("b", 4527), ("c", 966), ("d", 1225)]), &tgt, None, &out, &["dupvert.json", "same vertex"]);
    expect_bad_input(&src, &lm_file("dupname.json", &[("a", 1225), ("b", 4527), ("c", 966), ("a", 3661)]), &tgt, None, &out, &["dupname.json", "duplicate"]);

    // Coplanar landmarks on a flat source.
    let mut obj = String::new();
    for j in 0..6 {
        for i in 0..6 {
            obj += &format!("v {i} {j} {}\n", if i == 3 && j == 3 { 1.0 } else { 0.0 });
        }
    }
    for j in 0..5 {
        for i in 0..5 {
            let v = 1 + i + 6 * j;
            obj += &format!("f {} {} {}\nf {} {} {}\n", v, v + 1, v + 7, v, v + 7, v + 6);
        }
    }
    let flat = write(&d, "flat.obj", &obj);
    expect_bad_input(
        &flat,
        &lm_file("coplanar.json", &[("a", 0), ("b", 5), ("c", 30), ("d", 35), ("e", 14)]),
        &tgt,
        None,
        &out,
        &["coplanar.json", "coplanar"],
    );

    // Target landmarks: too few matching names, NaN, duplicate names.
    let tl = |name: &str, body: &str| write(&d, name, &format!("{{\"landmarks\": [{body}]}}"));
    expect_bad_input(
        &src,
        &lm,
        &tgt,
        Some(&tl("tfew.json", "{\"name\": \"ibug_30\", \"position\": [0, 0, 0]}, {\"name\": \"nobody\", \"position\": [1, 0, 0]}")),
        &out,
        &["tfew.json"],
    );
    expect_bad_input(
        &src,
        &lm,
        &tgt,
        Some(&tl("tdup.json", "{\"name\": \"ibug_30\", \"position\": [0, 0, 0]}, {\"name\": \"ibug_30\", \"position\": [1, 0, 0]}")),
        &out,
        &["tdup.json"],
    );
    expect_bad_input(
        &src,
        &lm,
        &tgt,
        Some(&tl(
            "tcollinear.json",
            "{\"name\": \"ibug_30\", \"position\": [0, 0, 0]}, {\"name\": \"ibug_31\", \"position\": [1, 0, 0]}, {\"name\": \"ibug_32\", \"position\": [2, 0, 0]}",
        )),
        &out,
        &["tcollinear.json", "collinear"],
    );
}

#[test]
fn outputs_never_overwrite_inputs() {
    let d = scratch("overwrite");
    let (src, lm) = ict();
    let copy = d.join("registered.obj");
    std::fs::copy(&src, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    let o = fr(&["register", "--src", s(&copy), "--src-landmarks", s(&lm), "--tgt", s(&small_target()), "--out", s(&d)]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("overwrite"), "{err}");
    assert_eq!(std::fs::read(&copy).unwrap(), before);
}

#[test]
fn a_binary_ply_scan_registers_like_the_same_obj() {
    let d = scratch("ply");
    let (src, lm) = ict();
    let mesh = fr_core::io::read_mesh(small_target(), &Default::default()).unwrap();
    let mut ply = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        mesh.triangles.len()
    )
    .into_bytes();
    for p in &mesh.positions {
        for c in p.to_array() {
            ply.extend_from_slice(&c.to_le_bytes());
        }
    }
    for t in &mesh.triangles {
        ply.push(3);
        for i in t {
            ply.extend_from_slice(&(*i as i32).to_le_bytes());
        }
    }
    let ply_path = d.join("scan.ply");
    std::fs::write(&ply_path, ply).unwrap();
    for (tgt, out) in [(ply_path.as_path(), "from_ply"), (small_target().as_path(), "from_obj")] {
        let o = fr(&["register", "--quiet", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(tgt), "--out", s(&d.join(out))]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // Same geometry in both files (doubles), so the same fit.
    let a = std::fs::read(d.join("from_ply/registered.obj")).unwrap();
    let b = std::fs::read(d.join("from_obj/registered.obj")).unwrap();
    assert_eq!(a, b, "a PLY scan must register exactly like the same OBJ scan");
}

#[test]
fn a_shape_basis_is_fitted_and_reported_and_a_wrong_one_refused() {
    let d = scratch("basis");
    let (src, lm) = ict();
    let (identity, expressions) = (assets().join("ict_face/ict_face_identity.glb"), assets().join("ict_face/ict_face_expressions.glb"));
    let out = d.join("out");
    let o = fr(&[
        "register",
        "--src",
        s(&src),
        "--src-landmarks",
        s(&lm),
        "--tgt",
        s(&small_target()),
        "--src-basis",
        s(&identity),
        "--src-basis",
        s(&expressions),
        "--out",
        s(&out),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let fit = &report["registration"]["basis_fit"];
    assert_eq!(fit["coefficients"].as_array().unwrap().len(), 40 + 53, "{fit}");
    assert_eq!(fit["names"][0], "identity_00");
    assert!(fit["iterations"].as_u64().unwrap() >= 1 && fit["stop"].is_string());
    let rmse = fit["rmse_abs"].as_array().unwrap();
    assert!(rmse[1].as_f64().unwrap() < rmse[0].as_f64().unwrap(), "the fit must reduce the pair RMSE: {rmse:?}");
    assert_eq!(report["inputs"]["src_basis"].as_array().unwrap().len(), 2);

    // A basis for another mesh (the Lee scan has no morph targets; a case target has other
    // vertices): exit 2, one line naming the file, nothing written.
    let lee = assets().join("lee_perry_smith/lee_perry_smith.obj");
    let bad_out = d.join("bad");
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&small_target()), "--src-basis", s(&lee), "--out", s(&bad_out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("lee_perry_smith.obj"), "{err}");
    assert!(!bad_out.exists() || std::fs::read_dir(&bad_out).unwrap().next().is_none());
}

/// The README's first set-up command is `cargo run --release -p fr-cli -- demo`: should a second
/// binary join the package (fr-kernel was one; it is in `bench/fr-kernel` now), that only works
/// while `default-run` names `fr`.
#[test]
fn cargo_run_of_the_package_runs_fr() {
    let manifest = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let bins = manifest.matches("[[bin]]").count();
    assert!(bins <= 1 || manifest.lines().any(|l| l.trim() == r#"default-run = "fr""#), "{bins} binaries and no `default-run = \"fr\"`");
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../README.md")).unwrap();
    assert!(readme.contains("cargo run --release -p fr-cli -- demo"), "the README's set-up command changed: update this test");
}
