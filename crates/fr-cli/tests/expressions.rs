//! End-to-end tests of `fr expressions` on the bundled subset of the shared session session_000
//! (neutral, jaw_open, eyes_closed; see assets/README.md): every output, the eyes closing and the
//! jaw opening in blendshapes.glb, the head motion against session.json's truth, a scan of
//! another person left out, `--registered` reuse, and each bad input (exit 2, one line naming
//! the argument, nothing written).

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use glam::{DMat3, DVec3};

fn session(p: &str) -> PathBuf {
    assets().join("sessions/session_000").join(p)
}

/// A scan of another person (another identity, pose and scale): a bundled registration case.
fn stranger() -> PathBuf {
    assets().join("cases/ict_remesh_clean/case_001/target.obj")
}

/// One full run shared by the tests: the neutral registered, jaw_open, eyes_closed and the
/// stranger tracked. Returns the output folder and stderr.
fn shared_run() -> &'static (PathBuf, String) {
    static RUN: OnceLock<(PathBuf, String)> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = scratch("expressions").join("out");
        let (src, lm) = ict();
        let jaw = format!("jaw_open={}", s(&session("jaw_open/target.obj")));
        let eyes = format!("eyes_closed={}", s(&session("eyes_closed/target.obj")));
        let other = format!("stranger={}", s(&stranger()));
        let o = fr(&[
            "expressions",
            "--src",
            s(&src),
            "--src-landmarks",
            s(&lm),
            "--neutral",
            s(&session("neutral/target.obj")),
            "--scan",
            &jaw,
            "--scan",
            &eyes,
            "--scan",
            &other,
            "--out",
            s(&out),
        ]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "fr expressions failed: {err}");
        (out, err)
    })
}

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

fn landmark(name: &str) -> usize {
    let (_, lm) = ict();
    fr_core::io::read_source_landmarks(lm).unwrap().into_iter().find(|l| l.name == name).unwrap().vertex as usize
}

/// The fitted neutral and the GLB's morph targets by name.
fn morphs(out: &Path) -> (Vec<DVec3>, Vec<(String, Vec<DVec3>)>) {
    let base = fr_core::io::read_mesh(out.join("registered.obj"), &Default::default()).unwrap().positions;
    let set = fr_core::io::read_glb_morph_targets_default(out.join("blendshapes.glb")).unwrap();
    (base, set.names.into_iter().zip(set.deltas).collect())
}

#[test]
fn writes_every_output_and_leaves_out_the_scan_of_another_person() {
    let (out, err) = shared_run();
    for f in ["registered.obj", "blendshapes.glb", "report.json", "jaw_open/registered.obj", "eyes_closed/registered.obj"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(!out.join("stranger").exists(), "the stranger's fit must not be written");
    assert!(err.contains("--scan stranger") && err.contains("not tracked"), "stderr must say the stranger was not tracked: {err}");
    validate_gltf(&out.join("blendshapes.glb"));

    // The GLB's base mesh is the fitted neutral, one target per tracked scan, named after it.
    let glb = fr_core::io::read_mesh(out.join("blendshapes.glb"), &Default::default()).unwrap();
    let (base, targets) = morphs(out);
    assert_eq!(glb.positions.len(), base.len());
    assert!(glb.positions.iter().zip(&base).all(|(a, b)| a.distance(*b) < 1e-4 * (1.0 + b.length())));
    let names: Vec<&str> = targets.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["jaw_open", "eyes_closed"]);

    let r = report(out);
    assert_eq!(r["command"], "expressions");
    assert_eq!(r["tracked"], 2);
    assert_eq!(r["not_tracked"], 1);
    // The default prior: the built-in face prior's 53 expression blendshapes (on the ICT neutral,
    // its template, taken as they are).
    assert_eq!(r["prior_source"]["used"], "builtin", "{}", r["prior_source"]);
    assert_eq!(r["prior"], r["prior_source"]["builtin"]["prior"]);
    assert_eq!(r["prior_modes"], 53);
    // Carried onto the fitted neutral by the neutral's prior-fit similarity (not its Jacobian).
    let pose = &r["neutral_registration"]["registration"]["basis_fit"]["target_from_source"];
    assert_eq!(r["prior_transfer"]["scale"], "prior", "{}", r["prior_transfer"]);
    assert_eq!(r["prior_transfer"]["jacobian_scale_mean"], pose["scale"]);
    assert_eq!(r["prior_source"]["builtin"]["transfer"]["identity"], true);
    assert!(r["neutral_registration"]["registration"]["surface_error"]["median"].is_number());
    // The neutral is fitted with the built-in prior's identity modes only (a neutral has no
    // expression).
    let nr = &r["neutral_registration"];
    assert_eq!(nr["prior"]["used"], "builtin", "{}", nr["prior"]);
    let modes: Vec<&str> = nr["registration"]["basis_fit"]["names"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    assert_eq!(modes.len(), 40);
    assert!(modes.iter().all(|n| n.starts_with("identity_")), "{modes:?}");
    let scans = r["scans"].as_array().unwrap();
    assert_eq!(scans.len(), 3);
    for sc in &scans[..2] {
        assert_eq!(sc["status"], "tracked", "{sc}");
        let t = &sc["tracking"];
        assert!(t["accepted"].as_bool().unwrap());
        assert!(t["surface_error"]["median"].as_f64().unwrap() < 0.001, "{}", t["surface_error"]);
        assert!(t["fitted_fraction"].as_f64().unwrap() > 0.9);
        let stages: Vec<&str> = t["stages"].as_array().unwrap().iter().map(|s| s["stage"].as_str().unwrap()).collect();
        assert_eq!(stages, ["prior", "gains"]);
        assert!(t["stages"][0]["iterations"].as_u64().unwrap() > 0 && t["stages"][0]["stop"].is_string());
    }
    assert_ne!(scans[2]["status"], "tracked", "{}", scans[2]);
    assert!(scans[2]["output"].is_null());
}

#[test]
fn the_head_motion_is_recovered_within_a_third_of_a_degree() {
    let (out, _) = shared_run();
    let truth: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(session("session.json")).unwrap()).unwrap();
    let rot = |v: &serde_json::Value| {
        let r: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
        DMat3::from_cols_array_2d(&[[r[0][0], r[1][0], r[2][0]], [r[0][1], r[1][1], r[2][1]], [r[0][2], r[1][2], r[2][2]]])
    };
    let r0 = rot(&truth["frames"]["neutral"]["R"]);
    for sc in report(out)["scans"].as_array().unwrap().iter().take(2) {
        let name = sc["name"].as_str().unwrap();
        let true_rel = rot(&truth["frames"][name]["R"]) * r0.transpose();
        let est = rot(&sc["tracking"]["scan_from_neutral"]["rotation"]);
        let e = est.transpose() * true_rel;
        let err = ((e.x_axis.x + e.y_axis.y + e.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0).acos().to_degrees();
        let angle = sc["tracking"]["head_rotation_deg"].as_f64().unwrap();
        eprintln!("{name}: head rotation {angle:.3}°, {err:.3}° from the truth");
        assert!(err < 0.3, "{name}: head rotation {err}° from the truth");
        assert!(angle > 0.5, "{name}: the session's head moved, the fit says {angle}°");
    }
}

#[test]
fn the_eyes_close_and_the_jaw_opens() {
    let (out, _) = shared_run();
    let (base, targets) = morphs(out);
    let target = |n: &str| &targets.iter().find(|(m, _)| m == n).unwrap().1;
    let gap = |d: &[DVec3], a: &str, b: &str| {
        let (i, j) = (landmark(a), landmark(b));
        (base[i] + d[i]).distance(base[j] + d[j])
    };
    let zero = vec![DVec3::ZERO; base.len()];
    // Upper against lower eyelid (iBUG 37/41, 38/40, 43/47, 44/46), inner lips (62/66).
    let lids = [("ibug_37", "ibug_41"), ("ibug_38", "ibug_40"), ("ibug_43", "ibug_47"), ("ibug_44", "ibug_46")];
    let lid_gap = |d: &[DVec3]| lids.iter().map(|(a, b)| gap(d, a, b)).sum::<f64>() / 4.0;
    let (open, closed) = (lid_gap(&zero), lid_gap(target("eyes_closed")));
    let (lips0, lips_jaw) = (gap(&zero, "ibug_62", "ibug_66"), gap(target("jaw_open"), "ibug_62", "ibug_66"));
    let eye_width = gap(&zero, "ibug_36", "ibug_39");
    eprintln!("eyelid gap {open:.3} → {closed:.3}; inner-lip gap {lips0:.3} → {lips_jaw:.3} (eye width {eye_width:.3})");
    // Measured 23 % of the open gap (the lids' evidence along the eye openings is used).
    assert!(closed < 0.35 * open, "the eyes do not close: eyelid gap {open} → {closed}");
    assert!(lips_jaw - lips0 > 0.3 * eye_width, "the jaw does not open: inner-lip gap {lips0} → {lips_jaw}");
    // Each expression stays where it belongs: closing the eyes leaves the mouth, opening the jaw the eyes.
    assert!((gap(target("eyes_closed"), "ibug_62", "ibug_66") - lips0).abs() < 0.1 * (lips_jaw - lips0));
    assert!((lid_gap(target("jaw_open")) - open).abs() < 0.2 * (open - closed));
}

#[test]
fn registered_reuses_a_neutral_fit_and_tracks_the_same() {
    let (first, _) = shared_run();
    let out = scratch("expressions-reuse").join("out");
    let (src, lm) = ict();
    let jaw = format!("jaw_open={}", s(&session("jaw_open/target.obj")));
    let o = fr(&[
        "expressions",
        "--quiet",
        "--src",
        s(&src),
        "--src-landmarks",
        s(&lm),
        "--neutral",
        s(&session("neutral/target.obj")),
        "--registered",
        s(first),
        "--scan",
        &jaw,
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(out.join("registered.obj")).unwrap(), std::fs::read(first.join("registered.obj")).unwrap());
    assert_eq!(std::fs::read(out.join("jaw_open/registered.obj")).unwrap(), std::fs::read(first.join("jaw_open/registered.obj")).unwrap());
    let (_, a) = morphs(first);
    let (_, b) = morphs(&out);
    assert_eq!(b.len(), 1);
    assert_eq!(a[0], b[0], "the same scan tracked from the same neutral fit gives the same blendshape");
}

#[test]
fn src_basis_replaces_the_builtin_prior() {
    let (first, _) = shared_run();
    let out = scratch("expressions-src-basis").join("out");
    let (src, lm) = ict();
    let glb = assets().join("ict_face/ict_face_expressions.glb");
    let jaw = format!("jaw_open={}", s(&session("jaw_open/target.obj")));
    let o = fr(&[
        "expressions",
        "--quiet",
        "--src",
        s(&src),
        "--src-landmarks",
        s(&lm),
        "--neutral",
        s(&session("neutral/target.obj")),
        "--registered",
        s(first),
        "--scan",
        &jaw,
        "--src-basis",
        s(&glb),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_eq!(r["prior_source"]["used"], "src_basis");
    assert_eq!(r["prior"].as_str().unwrap(), s(&glb));
    assert_eq!(r["prior_modes"], 53);
    // The built-in prior stores the same blendshapes in 16 bits: the fit barely changes.
    let (_, a) = morphs(first);
    let (_, b) = morphs(&out);
    let (da, db) = (&a.iter().find(|(n, _)| n == "jaw_open").unwrap().1, &b[0].1);
    let diff: f64 = da.iter().zip(db).map(|(x, y)| x.distance(*y)).sum();
    let size: f64 = db.iter().map(|d| d.length()).sum();
    assert!(diff < 0.01 * size, "jaw_open changes by {:.3} % of its size between the GLB's blendshapes and the built-in prior's", 100.0 * diff / size);
}

/// Runs `fr expressions` with `extra` after the source flags and checks the bad-input contract.
fn expect_bad_input(extra: &[&str], out: &Path, must_mention: &[&str]) {
    let (src, lm) = ict();
    let mut args = vec!["expressions", "--src", s(&src), "--src-landmarks", s(&lm)];
    args.extend(extra);
    args.extend(["--out", s(out)]);
    let o = fr(&args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "exit code for {must_mention:?}: stderr {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line expected: {err}");
    for m in must_mention {
        assert!(err.contains(m), "{err:?} should mention {m:?}");
    }
    assert!(!out.exists() || std::fs::read_dir(out).unwrap().next().is_none(), "nothing may be written to --out on failure");
}

#[test]
fn bad_scan_pairs_and_missing_files_are_refused_naming_the_argument() {
    let d = scratch("expressions-bad");
    let out = d.join("out");
    let neutral = session("neutral/target.obj");
    let jaw = session("jaw_open/target.obj");
    let n = s(&neutral);
    let pair = |name: &str, p: &Path| format!("{name}={}", s(p));
    let ok = pair("jaw_open", &jaw);
    let nope = d.join("nope.obj");
    // Malformed, empty, unsafe and duplicate names; a missing scan file.
    expect_bad_input(&["--neutral", n, "--scan", s(&jaw)], &out, &["--scan", "NAME=SCAN"]);
    expect_bad_input(&["--neutral", n, "--scan", &pair("", &jaw)], &out, &["--scan", "NAME"]);
    expect_bad_input(&["--neutral", n, "--scan", &pair("../up", &jaw)], &out, &["--scan ../up", "NAME"]);
    expect_bad_input(&["--neutral", n, "--scan", "jaw_open="], &out, &["--scan jaw_open=", "no scan file"]);
    expect_bad_input(&["--neutral", n, "--scan", &ok, "--scan", &ok], &out, &["--scan", "given twice"]);
    expect_bad_input(&["--neutral", n, "--scan", &pair("jaw_open", &nope)], &out, &["--scan jaw_open=", "nope.obj", "not found"]);
    // Missing --neutral, --src-basis, --config files; a --registered folder without a fit.
    expect_bad_input(&["--neutral", s(&nope), "--scan", &ok], &out, &["--neutral", "nope.obj"]);
    expect_bad_input(&["--neutral", n, "--scan", &ok, "--src-basis", s(&d.join("basis.glb"))], &out, &["--src-basis", "basis.glb"]);
    expect_bad_input(&["--neutral", n, "--scan", &ok, "--registered", s(&d)], &out, &["--registered", "registered.obj"]);
    // A scan that is no mesh at all.
    let junk = d.join("junk.obj");
    std::fs::write(&junk, "v 1 2\nf 1 2 x\n").unwrap();
    expect_bad_input(&["--neutral", n, "--scan", &pair("junk", &junk)], &out, &["junk.obj"]);
    // An --out that is a file.
    let file = d.join("file.txt");
    std::fs::write(&file, "x").unwrap();
    let (src, lm) = ict();
    let o = fr(&["expressions", "--src", s(&src), "--src-landmarks", s(&lm), "--neutral", n, "--scan", &ok, "--out", s(&file)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));
    // No --scan at all is a usage error.
    let o = fr(&["expressions", "--src", s(&src), "--src-landmarks", s(&lm), "--neutral", n, "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!out.exists());
}
