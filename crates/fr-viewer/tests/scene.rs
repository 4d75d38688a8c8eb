//! Loading a registration folder and editing landmarks, without a window or GPU.

mod common;

use fr_viewer::Scene;
use fr_viewer::camera::Camera;
use fr_viewer::scene::Layer;

#[test]
fn loads_the_small_registration() {
    let d = common::fresh_dir("load-small");
    common::write_small_registration(&d);
    let s = Scene::load(&d).unwrap();
    assert_eq!(s.source.positions.len(), 33 * 33);
    assert_eq!(s.fitted.positions.len(), 33 * 33);
    assert_eq!(s.target.positions.len(), 49 * 49);
    assert_eq!(s.target_landmarks.len(), 8);
    assert_eq!(s.figures.landmarks.len(), 8);
    assert_eq!(s.figures.mode, "seed");
    assert!((s.figures.surface_error[0] - 0.001).abs() < 1e-12);
    assert!(!s.dirty && !s.can_undo());
}

fn load_err(d: &std::path::Path) -> String {
    match Scene::load(d) {
        Ok(_) => panic!("{} loaded but should not", d.display()),
        Err(e) => e,
    }
}

#[test]
fn a_folder_that_is_not_a_registration_is_an_error() {
    let d = common::fresh_dir("not-a-registration");
    let e = load_err(&d);
    assert!(e.contains("not a registration folder") && e.contains("report.json"), "{e}");
    let e = load_err(&d.join("missing"));
    assert!(e.contains("is not a folder"), "{e}");
    std::fs::write(d.join("report.json"), b"{\"tool\": \"fr\", ").unwrap();
    let e = load_err(&d);
    assert!(e.contains("report.json"), "{e}");
    std::fs::write(d.join("report.json"), b"{\"tool\": \"fr\"}").unwrap();
    let e = load_err(&d);
    assert!(e.contains("registration.inputs.source"), "{e}");
}

#[test]
fn a_corrupt_mesh_is_an_error_naming_it() {
    let d = common::fresh_dir("corrupt-mesh");
    common::write_small_registration(&d);
    std::fs::write(d.join("registered.obj"), b"v 0 0 0\nv 1 0 0\nf 1 2 7\n").unwrap();
    let e = load_err(&d);
    assert!(e.contains("registered.obj"), "{e}");
    std::fs::write(d.join("target.obj"), b"v 0 0 nan\n\x00\xff garbage").unwrap();
    let e = load_err(&d);
    assert!(e.contains("target.obj"), "{e}");
}

#[test]
fn a_landmark_file_for_another_mesh_is_an_error() {
    let d = common::fresh_dir("other-landmarks");
    common::write_small_registration(&d);
    // Target landmarks of another scan: far from this target's surface.
    let mut tl = fr_core::io::read_target_landmarks(d.join("landmarks_target.json")).unwrap();
    for l in &mut tl {
        l.position[0] += 40.0;
    }
    fr_core::io::write_target_landmarks(d.join("landmarks_target.json"), &tl).unwrap();
    let e = load_err(&d);
    assert!(e.contains("landmarks_target.json") && e.contains("another mesh"), "{e}");
    // One landmark off the scan (given in a removed region) only warns.
    common::write_small_registration(&d);
    let mut tl = fr_core::io::read_target_landmarks(d.join("landmarks_target.json")).unwrap();
    tl[2].position[2] += 3.0;
    fr_core::io::write_target_landmarks(d.join("landmarks_target.json"), &tl).unwrap();
    let s = Scene::load(&d).unwrap();
    assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
    assert!(s.warnings[0].contains("lm_2"), "{:?}", s.warnings);
    // Source landmarks of a bigger mesh: vertex ids out of range.
    common::write_small_registration(&d);
    std::fs::write(d.join("source_landmarks.json"), br#"{"landmarks": [{"name": "lm_0", "vertex": 50000}]}"#).unwrap();
    let e = load_err(&d);
    assert!(e.contains("source_landmarks.json") && e.contains("50000"), "{e}");
    // Other names.
    common::write_small_registration(&d);
    std::fs::write(d.join("landmarks_target.json"), br#"{"landmarks": [{"name": "nose", "position": [5, -2, 1.7]}]}"#).unwrap();
    let e = load_err(&d);
    assert!(e.contains("no landmark `lm_0`"), "{e}");
}

#[test]
fn dragging_a_landmark_rewarps_the_fitted_mesh_and_undo_restores_it() {
    let d = common::fresh_dir("drag");
    common::write_small_registration(&d);
    let mut s = Scene::load(&d).unwrap();
    let before = s.fitted.positions.clone();
    let lm0 = s.target_landmarks[0].point();
    // Pick on the target through the camera, a little to the side of landmark 0.
    let mut cam = Camera::default();
    cam.frame(&s.visible_bounds());
    let (x, y, _) = cam.project(lm0, 320.0, 240.0).unwrap();
    let (o, dir) = cam.ray(x + 15.0, y, 320.0, 240.0);
    let hit = s.target_bvh.ray_hit(o, dir, 0.0, f64::INFINITY).expect("the ray hits the target");
    s.begin_edit();
    let t = std::time::Instant::now();
    s.move_landmark(0, &hit).unwrap();
    let ms = t.elapsed().as_secs_f64() * 1e3;
    eprintln!("TPS re-solve + re-warp of {} vertices, {} landmarks: {ms:.2} ms", s.source.positions.len(), s.source_landmarks.len());
    let moved = s.target_landmarks[0].point();
    assert!(moved.distance(lm0) > 1e-3);
    let lv = s.source_landmarks[0].vertex as usize;
    assert!(s.fitted.positions[lv].distance(moved) < 1e-6, "the fitted landmark vertex follows the landmark");
    assert!(s.dirty && s.can_undo());
    // Save: same JSON as the CLI.
    let out = d.join("landmarks_corrected.json");
    s.save_landmarks(&out).unwrap();
    let back = fr_core::io::read_target_landmarks(&out).unwrap();
    assert_eq!(back[0].position, moved.to_array());
    assert!(!s.dirty);
    // Undo / redo.
    assert!(s.undo());
    assert_eq!(s.target_landmarks[0].point(), lm0);
    let diff = s.fitted.positions.iter().zip(&before).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
    assert!(diff < 1e-9, "undo restores the fitted mesh ({diff})");
    assert!(s.redo());
    assert_eq!(s.target_landmarks[0].point(), moved);
    assert!(!s.redo());
    assert!(s.view.layer(Layer::Fitted).visible);
}

#[test]
fn loads_a_pipeline_registration_of_the_bundled_case() {
    use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams};
    let case = common::assets().join("cases/ict_remesh_clean/case_001");
    let src = common::assets().join("ict_face/ict_face_neutral.obj");
    let source = fr_core::io::read_mesh_default(&src).unwrap();
    let target = fr_core::io::read_mesh_default(case.join("target.obj")).unwrap();
    let sl = fr_core::io::read_source_landmarks(case.join("source_landmarks.json")).unwrap();
    // Only the landmarks that lie on the scan (the others are in removed regions).
    let all = fr_core::io::read_target_landmarks(case.join("target_landmarks.json")).unwrap();
    let raw: serde_json::Value = fr_core::io::read_json(case.join("target_landmarks.json")).unwrap();
    let tl: Vec<_> =
        all.into_iter().zip(raw["landmarks"].as_array().unwrap()).filter(|(_, r)| r["on_target_surface"].as_bool() != Some(false)).map(|(l, _)| l).collect();
    let names = InputNames {
        source: src.display().to_string(),
        source_landmarks: case.join("source_landmarks.json").display().to_string(),
        target: case.join("target.obj").display().to_string(),
        target_landmarks: Some(case.join("target_landmarks.json").display().to_string()),
    };
    let input = RegisterInput { source: &source, source_landmarks: &sl, target: &target, target_landmarks: Some(&tl), names };
    let reg = pipeline::register(&input, &RegisterParams { mode: Mode::Seed, ..Default::default() }, None).unwrap();
    let d = common::fresh_dir("pipeline-case");
    fr_core::io::write_obj(d.join("registered.obj"), &reg.fitted, None).unwrap();
    fr_core::io::write_target_landmarks(d.join("landmarks_target.json"), &reg.target_landmarks).unwrap();
    fr_core::io::write_json(d.join("report.json"), &serde_json::json!({"tool": "fr", "command": "register", "registration": reg.report})).unwrap();
    let s = Scene::load(&d).unwrap();
    assert_eq!(s.fitted.positions.len(), 9409);
    assert_eq!(s.target_landmarks.len(), sl.len());
    assert_eq!(s.figures.landmarks.len(), sl.len());
    assert!(s.figures.surface_error[0].is_finite());
    // Drag-update cost on the ICT face (9.4k vertices, 68 landmarks): pick + TPS re-solve +
    // re-warp. Printed (the issue's bar, ≤ 5 ms per update and ≤ 1 ms per pick, is for release
    // builds); asserted only against gross regressions.
    let mut s = s;
    let mut cam = Camera::default();
    cam.frame(&s.visible_bounds());
    let lm = s.target_landmarks[30].point();
    let (x, y, _) = cam.project(lm, 800.0, 600.0).unwrap();
    s.begin_edit();
    let (mut picks, mut updates) = (Vec::new(), Vec::new());
    for k in 0..20 {
        let (o, d) = cam.ray(x + k as f32 * 0.5, y, 800.0, 600.0);
        let t = std::time::Instant::now();
        let hit = s.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY);
        picks.push(t.elapsed().as_secs_f64() * 1e3);
        let Some(hit) = hit else { continue };
        let t = std::time::Instant::now();
        s.move_landmark(30, &hit).unwrap();
        updates.push(t.elapsed().as_secs_f64() * 1e3);
    }
    picks.sort_by(f64::total_cmp);
    updates.sort_by(f64::total_cmp);
    assert!(!updates.is_empty(), "the rays hit the scan");
    let (pick, update) = (picks[picks.len() / 2], updates[updates.len() / 2]);
    eprintln!(
        "ICT ({} vertices, {} landmarks): pick {pick:.3} ms, TPS re-solve + re-warp {update:.2} ms (medians)",
        s.source.positions.len(),
        s.source_landmarks.len()
    );
    assert!(update < 200.0 && pick < 50.0);
}

#[test]
fn a_corrupt_quality_file_is_a_warning_naming_it_and_the_registration_still_opens() {
    let d = common::fresh_dir("corrupt-quality");
    common::write_coincident_registration(&d);
    assert!(Scene::load(&d).unwrap().quality.is_some(), "the good file is read");
    let q = d.join("quality.json");
    let good: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&q).unwrap()).unwrap();
    let with = |key: &str, k: usize, v: serde_json::Value| {
        let mut j = good.clone();
        j["vertices"][key][k] = v;
        j.to_string()
    };
    let bad_cases = [
        ("{\"vertices\": ".to_string(), "quality.json"),
        (r#"{"vertices": {"provenance": ["fitted"], "confidence": [0.5]}}"#.to_string(), "for a fitted mesh of"),
        (with("provenance", 3, "guessed".into()), "provenance 3 is \"guessed\""),
        (with("confidence", 5, 1.5.into()), "confidence 5 is 1.5, not a number in [0, 1]"),
    ];
    for (text, needle) in bad_cases {
        std::fs::write(&q, text).unwrap();
        let s = Scene::load(&d).unwrap();
        assert!(s.quality.is_none());
        let w = s.warnings.iter().find(|w| w.contains("confidence and provenance not shown")).unwrap_or_else(|| panic!("{:?}", s.warnings));
        assert!(w.contains(&q.display().to_string()) && w.contains(needle), "{w}");
    }
    // A folder from before quality.json: no warning, no quality.
    std::fs::remove_file(&q).unwrap();
    let s = Scene::load(&d).unwrap();
    assert!(s.quality.is_none() && s.warnings.iter().all(|w| !w.contains("quality")), "{:?}", s.warnings);
}
