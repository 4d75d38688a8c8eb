//! End-to-end tests of `fr train-markers`, `fr animate` and `fr retarget`: outputs, reports, the
//! Khronos validator on every GLB, and bad input (exit code 2, one line naming the problem, no
//! panic, nothing written).

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Output;

use fr_core::io;

/// The bundled ICT rest mesh, its expressions GLB, region set and marker set.
fn ict_anim() -> (PathBuf, PathBuf, PathBuf, PathBuf) {
    let d = assets().join("ict_face");
    (d.join("ict_face_neutral.obj"), d.join("ict_face_expressions.glb"), d.join("regions.json"), d.join("markers.json"))
}
use glam::DVec3;

fn ok(o: &Output) {
    assert!(o.status.success(), "fr failed: {}", String::from_utf8_lossy(&o.stderr));
}

/// Runs fr, expects exit code 2 with one line mentioning every word of `must`, nothing under `out`.
fn expect_bad(args: &[&str], must: &[&str], out: &Path) {
    let o = fr(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "exit code for {must:?}: {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line expected: {err}");
    for m in must {
        assert!(err.to_lowercase().contains(&m.to_lowercase()), "{err:?} should mention {m:?}");
    }
    assert!(!out.exists(), "{} must not be written on failure", out.display());
    eprintln!("{}", err.trim_end());
}

/// Marker trajectories of the bundled clip's frames `range`, as CSV.
fn clip_csv(path: &Path, frames: std::ops::Range<usize>) {
    let (rest, glb, _, markers) = ict_anim();
    let rest = io::read_mesh(rest, &io::Limits::default()).unwrap();
    let ms = io::read_glb_morph_targets(glb, &io::Limits::default()).unwrap();
    let clip = fr_core::animation::animation_displacements(&ms.deltas, ms.animation.as_ref().unwrap()).unwrap();
    let markers = io::read_markers(markers).unwrap();
    let traj = io::MarkerTrajectories {
        frames: frames.clone().map(|f| f as i64).collect(),
        markers: markers.iter().map(|m| m.name.clone()).collect(),
        positions: frames.map(|f| markers.iter().map(|m| rest.positions[m.vertex as usize] + clip[f][m.vertex as usize]).collect()).collect(),
    };
    io::write_marker_csv(path, &traj).unwrap();
}

#[test]
fn train_markers_then_animate() {
    let d = scratch("train");
    let (rest, glb, regions, markers) = ict_anim();
    let rig = d.join("rig.json");
    ok(&fr(&["train-markers", "--rest", s(&rest), "--frames", s(&glb), "--regions", s(&regions), "--markers", s(&markers), "--out", s(&rig)]));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("rig.report.json")).unwrap()).unwrap();
    let t = &report["training"];
    assert_eq!(t["train_frames"], 53);
    assert_eq!(t["test_frames"], 121);
    for k in ["seed_test", "ridge_test", "mvc_floor_test"] {
        assert!(t[k]["relative"].as_f64().unwrap() < 0.5, "{k}: {}", t[k]);
    }
    assert!(report["regions"].as_array().unwrap().len() >= 12);

    let csv = d.join("traj.csv");
    clip_csv(&csv, 0..121);
    let out = d.join("anim.glb");
    let objs = d.join("frames");
    ok(&fr(&["animate", "--rig", s(&rig), "--markers", s(&csv), "--out", s(&out), "--obj-frames", s(&objs)]));
    validate_gltf(&out);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("anim.report.json")).unwrap()).unwrap();
    assert_eq!(r["frames"], 121);
    assert!(r["animate_seconds"].as_f64().unwrap() < 5.0);
    let ms = io::read_glb_morph_targets(&out, &io::Limits::default()).unwrap();
    assert_eq!(ms.deltas.len(), 121);
    assert_eq!(ms.animation.unwrap().times.len(), 121);
    assert_eq!(std::fs::read_dir(&objs).unwrap().count(), 121);
    // Seed method too.
    let out2 = d.join("anim_seed.glb");
    ok(&fr(&["animate", "--rig", s(&rig), "--markers", s(&csv), "--out", s(&out2), "--method", "seed", "--quiet"]));
    validate_gltf(&out2);
}

#[test]
fn retarget_glb_and_obj_frames_with_texture() {
    let d = scratch("retarget");
    let (src, glb, _, _) = ict_anim();
    let case = assets().join("cases/ict_remesh_fullrot_expr/case_000");
    // A fitted model with a texture beside it (as `fr register` / `fr texture` would leave it).
    let source = io::read_mesh(&src, &io::Limits::default()).unwrap();
    let gt = source.with_positions(io::read_mesh(case.join("gt_registered.obj"), &io::Limits::default()).unwrap().positions);
    std::fs::copy(case.join("gt_source_texture.png"), d.join("fitted.png")).unwrap();
    let fitted = d.join("fitted.obj");
    io::write_obj(&fitted, &gt, Some(&io::ObjMaterial { name: "fitted".into(), texture_file: Some("fitted.png".into()) })).unwrap();
    for scale in ["jacobian", "none"] {
        let out = d.join(format!("ret_{scale}.glb"));
        ok(&fr(&["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&out), "--scale", scale]));
        validate_gltf(&out);
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join(format!("ret_{scale}.report.json"))).unwrap()).unwrap();
        assert_eq!(r["morph_targets"], 53);
        assert_eq!(r["animation_frames"], 121);
        assert_eq!(r["textured"], true);
        let ms = io::read_glb_morph_targets(&out, &io::Limits::default()).unwrap();
        assert_eq!(ms.names.len(), 53);
        assert_eq!(ms.names[0], "browDown_L");
    }
    // A folder of OBJ frames (source + some blendshapes), per-frame targets, OBJ frames out.
    let ms = io::read_glb_morph_targets(&glb, &io::Limits::default()).unwrap();
    let frames = d.join("src_frames");
    std::fs::create_dir_all(&frames).unwrap();
    for k in 0..3 {
        let p: Vec<DVec3> = source.positions.iter().zip(&ms.deltas[k * 10]).map(|(a, b)| *a + *b).collect();
        io::write_obj(frames.join(format!("f{k:03}.obj")), &source.with_positions(p), None).unwrap();
    }
    let out = d.join("ret_frames.glb");
    let objs = d.join("out_frames");
    ok(&fr(&["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&frames), "--out", s(&out), "--obj-frames", s(&objs)]));
    validate_gltf(&out);
    let back = io::read_mesh(objs.join("frame_0002.obj"), &io::Limits::default()).unwrap();
    assert_eq!(back.positions.len(), 9409);
    assert!(back.texture.is_some());
}

#[test]
fn retarget_scales_by_the_prior_fit_of_the_registrations_report() {
    let d = scratch("retarget_prior");
    let (src, glb, _, _) = ict_anim();
    let case = assets().join("cases/ict_remesh_fullrot_expr/case_000");
    let source = io::read_mesh(&src, &io::Limits::default()).unwrap();
    let reg = d.join("reg");
    std::fs::create_dir_all(&reg).unwrap();
    let fitted = reg.join("registered.obj");
    io::write_obj(&fitted, &source.with_positions(io::read_mesh(case.join("gt_registered.obj"), &io::Limits::default()).unwrap().positions), None).unwrap();
    // Without a report beside it: auto is the Jacobian, and says why; `prior` is refused.
    let out = d.join("auto.glb");
    ok(&fr(&["retarget", "--quiet", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&out)]));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("auto.report.json")).unwrap()).unwrap();
    assert_eq!(r["scaling"]["mode"], "jacobian");
    assert_eq!(r["scaling"]["requested"], "auto");
    assert!(r["scaling"]["note"].as_str().unwrap().contains("no registration report"));
    let refused = d.join("refused.glb");
    expect_bad(
        &["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&refused), "--scale", "prior"],
        &["registered.obj", "report.json"],
        &refused,
    );
    // A registration's report beside it (as `fr register --out reg` leaves it): the prior fit's
    // similarity maps every displacement, exactly.
    let report = |n: usize| {
        format!(
            r#"{{"registration": {{"source_vertices": {n}, "basis_fit": {{"target_from_source": {{"scale": 1.5, "rotation": [[0, -1, 0], [1, 0, 0], [0, 0, 1]], "translation": [0, 0, 0]}}}}}}}}"#
        )
    };
    std::fs::write(reg.join("report.json"), report(9409)).unwrap();
    let out = d.join("prior.glb");
    ok(&fr(&["retarget", "--quiet", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&out)]));
    validate_gltf(&out);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("prior.report.json")).unwrap()).unwrap();
    assert_eq!(r["scaling"]["mode"], "prior");
    assert_eq!(r["retarget"]["scale"], "prior");
    let src_ms = io::read_glb_morph_targets(&glb, &io::Limits::default()).unwrap();
    let ms = io::read_glb_morph_targets(&out, &io::Limits::default()).unwrap();
    for (a, b) in ms.deltas.iter().zip(&src_ms.deltas) {
        for (x, y) in a.iter().zip(b) {
            let want = 1.5 * DVec3::new(-y.y, y.x, y.z);
            assert!(x.distance(want) <= 1e-5 * (1.0 + want.length()), "{x} vs {want}"); // f32 in the GLB
        }
    }
    // The report beside FITTED is an input: an output named over it is refused, and it is kept.
    let kept = std::fs::read(reg.join("report.json")).unwrap();
    let o = fr(&["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&reg.join("report.json"))]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("would overwrite the input") && err.contains("report.json"), "{err}");
    assert_eq!(std::fs::read(reg.join("report.json")).unwrap(), kept, "the registration's report was changed");
    // A report of another source, named: refused, naming it; nothing written.
    let other = d.join("other_report.json");
    std::fs::write(&other, report(12)).unwrap();
    expect_bad(
        &["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&glb), "--out", s(&refused), "--registration", s(&other)],
        &["other_report.json", "12 vertices"],
        &refused,
    );
}

#[test]
fn bad_input_is_refused_with_exit_code_2() {
    let d = scratch("bad");
    let (src, glb, regions, markers) = ict_anim();
    let rig_out = d.join("rig.json");
    // Markers outside the mesh.
    let bad_markers = d.join("markers_bad.json");
    std::fs::write(&bad_markers, r#"{"markers": [{"name": "a", "vertex": 12}, {"name": "b", "vertex": 99999}]}"#).unwrap();
    expect_bad(
        &["train-markers", "--rest", s(&src), "--frames", s(&glb), "--regions", s(&regions), "--markers", s(&bad_markers), "--out", s(&rig_out)],
        &["outside the mesh", "99999"],
        &rig_out,
    );
    // A region that does not enclose its interior (an interior vertex far from its loop).
    let mut rf = io::read_regions(&regions).unwrap();
    let far = rf.regions[1].interior.as_ref().unwrap()[0];
    rf.regions[0].interior.as_mut().unwrap().push(far);
    rf.regions[1].interior.as_mut().unwrap().retain(|&v| v != far);
    let bad_regions = d.join("regions_bad.json");
    io::write_regions(&bad_regions, &rf).unwrap();
    expect_bad(
        &["train-markers", "--rest", s(&src), "--frames", s(&glb), "--regions", s(&bad_regions), "--markers", s(&markers), "--out", s(&rig_out)],
        &["not enclosed", "regions_bad.json"],
        &rig_out,
    );
    // A loop that is not closed along mesh edges.
    let mut rf = io::read_regions(&regions).unwrap();
    rf.regions[2].boundary.remove(5);
    io::write_regions(&bad_regions, &rf).unwrap();
    expect_bad(
        &["train-markers", "--rest", s(&src), "--frames", s(&glb), "--regions", s(&bad_regions), "--markers", s(&markers), "--out", s(&rig_out)],
        &["not closed"],
        &rig_out,
    );

    // Frames with a different vertex count.
    let frames = d.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::copy(&src, frames.join("f000.obj")).unwrap();
    std::fs::copy(assets().join("cases/ict_remesh_clean/case_001/target.obj"), frames.join("f001.obj")).unwrap();
    let out = d.join("ret.glb");
    let fitted = assets().join("cases/ict_remesh_fullrot_expr/case_000/gt_registered.obj");
    expect_bad(&["retarget", "--src", s(&src), "--registered", s(&fitted), "--anim", s(&frames), "--out", s(&out)], &["f001.obj", "vertices"], &out);
    expect_bad(
        &["train-markers", "--rest", s(&src), "--frames", s(&frames), "--regions", s(&regions), "--markers", s(&markers), "--out", s(&rig_out)],
        &["f001.obj", "vertices"],
        &rig_out,
    );
    // A fitted model that is not the source registered.
    expect_bad(&["retarget", "--src", s(&src), "--registered", s(&frames.join("f001.obj")), "--anim", s(&glb), "--out", s(&out)], &["same topology"], &out);

    // Marker CSVs: missing frames, NaN, a frame lacking a marker, an unknown marker.
    let rig = d.join("good_rig.json");
    ok(&fr(&["train-markers", "--quiet", "--rest", s(&src), "--frames", s(&glb), "--regions", s(&regions), "--markers", s(&markers), "--out", s(&rig)]));
    let csv = d.join("traj.csv");
    clip_csv(&csv, 0..4);
    let text = std::fs::read_to_string(&csv).unwrap();
    let names: Vec<String> = io::read_markers(&markers).unwrap().into_iter().map(|m| m.name).collect();
    let (m0, m1) = (names[0].as_str(), names[1].as_str());
    let anim_out = d.join("anim.glb");
    let variant = |name: &str, f: &dyn Fn(&str) -> String| -> PathBuf {
        let p = d.join(name);
        std::fs::write(&p, f(&text)).unwrap();
        p
    };
    let missing = variant("missing.csv", &|t| t.lines().filter(|l| !l.starts_with("2,")).collect::<Vec<_>>().join("\n"));
    expect_bad(&["animate", "--rig", s(&rig), "--markers", s(&missing), "--out", s(&anim_out)], &["missing frames", "missing.csv"], &anim_out);
    let nan = variant("nan.csv", &|t| {
        t.lines()
            .map(|l| {
                if l.starts_with(&format!("1,{m0},")) {
                    let f: Vec<&str> = l.split(',').collect();
                    format!("1,{m0},NaN,{},{}", f[3], f[4])
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
    let nan_text = std::fs::read_to_string(&nan).unwrap();
    assert!(nan_text.contains("NaN"));
    expect_bad(&["animate", "--rig", s(&rig), "--markers", s(&nan), "--out", s(&anim_out)], &["non-finite", "nan.csv"], &anim_out);
    let lacking = variant("lacking.csv", &|t| t.lines().filter(|l| !l.starts_with(&format!("1,{m1},"))).collect::<Vec<_>>().join("\n"));
    expect_bad(&["animate", "--rig", s(&rig), "--markers", s(&lacking), "--out", s(&anim_out)], &["lacks", m1], &anim_out);
    let unknown = variant("unknown.csv", &|t| t.replace(&format!(",{m1},"), &format!(",{m1}_x,")));
    expect_bad(&["animate", "--rig", s(&rig), "--markers", s(&unknown), "--out", s(&anim_out)], &[m1], &anim_out);
}
