//! Background work of the scene (no window, no GPU): the refinement re-run after an edit gives
//! the CLI's result for the same landmarks, stale re-runs are dropped, the heatmap is the
//! distance to the scan, the autosave is written, offered and restored.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use fr_viewer::Scene;
use fr_viewer::camera::Camera;
use fr_viewer::scene::{AUTOSAVE_NAME, CORRECTED_NAME, RefineOutcome, Shading, as_saved};

/// The `fr` binary of this build (`cargo test --workspace` builds it beside the test binaries).
fn fr_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let fr = dir.join(format!("fr{}", std::env::consts::EXE_SUFFIX));
    assert!(fr.is_file(), "{} is missing: build it first (cargo build -p fr-cli; cargo test --workspace builds it)", fr.display());
    fr
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `fr register` on the bundled ICT case with its given landmarks, into `out`.
fn cli_register(out: &Path, tgt_landmarks: &Path, config: Option<&Path>) {
    let a = common::assets();
    let case = a.join("cases/ict_remesh_clean/case_001");
    let mut cmd = Command::new(fr_binary());
    cmd.args(["register", "--quiet", "--src", s(&a.join("ict_face/ict_face_neutral.obj")), "--src-landmarks"])
        .arg(case.join("source_landmarks.json"))
        .arg("--tgt")
        .arg(case.join("target.obj"))
        .arg("--tgt-landmarks")
        .arg(tgt_landmarks)
        .arg("--out")
        .arg(out);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let r = cmd.output().unwrap();
    assert!(r.status.success(), "fr register failed: {}", String::from_utf8_lossy(&r.stderr));
}

/// Moves landmark `i` a few pixels across the scan, as a drag does.
fn nudge(scene: &mut Scene, i: usize, dx: f32) {
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    let (x, y, _) = cam.project(scene.target_landmarks[i].point(), 800.0, 600.0).unwrap();
    let (o, d) = cam.ray(x + dx, y, 800.0, 600.0);
    let hit = scene.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY).expect("the ray hits the scan");
    scene.begin_edit();
    scene.move_landmark(i, &hit).unwrap();
}

#[test]
fn the_refinement_rerun_gives_the_cli_result_for_the_same_landmarks() {
    let case = common::assets().join("cases/ict_remesh_clean/case_001");
    let reg = common::fresh_dir("refine-reg");
    cli_register(&reg, &case.join("target_landmarks.json"), None);
    let mut scene = Scene::load(&reg).unwrap();
    let loaded = scene.fitted.positions.clone();
    nudge(&mut scene, 30, 12.0);
    let preview = scene.fitted.positions.clone();
    scene.start_refinement().unwrap();
    assert!(scene.refine_job.is_some());
    scene.wait_background();
    assert!(matches!(scene.refine_outcome, Some(RefineOutcome::Done { .. })), "{:?}", scene.refine_outcome);
    assert_ne!(scene.fitted.positions, preview, "the refinement result replaced the live preview");
    assert_ne!(scene.fitted.positions, loaded);
    // The CLI with the saved landmarks and the report's parameters (`--config`).
    let corrected = reg.join(CORRECTED_NAME);
    scene.save_edits(&corrected).unwrap();
    let params = reg.join("params.json");
    fr_core::io::write_json(&params, &scene.report["registration"]["params"]).unwrap();
    let cli = common::fresh_dir("refine-cli");
    cli_register(&cli, &corrected, Some(&params));
    let cli_fit = fr_core::io::read_mesh_default(cli.join("registered.obj")).unwrap();
    assert_eq!(cli_fit.positions.len(), scene.fitted.positions.len());
    let max = cli_fit.positions.iter().zip(&scene.fitted.positions).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
    assert_eq!(max, 0.0, "the viewer's re-run differs from the CLI's by up to {max}");
    // The saved fitted mesh is that result too.
    let saved = fr_core::io::read_mesh_default(reg.join("landmarks_corrected.obj")).unwrap();
    assert_eq!(saved.positions, scene.fitted.positions);
    // The report figures are the re-run's.
    let cli_report: serde_json::Value = fr_core::io::read_json(cli.join("report.json")).unwrap();
    assert_eq!(scene.figures.surface_error[1], cli_report["registration"]["surface_error"]["median"].as_f64().unwrap());
}

#[test]
fn a_rerun_overtaken_by_another_edit_is_dropped() {
    let d = common::fresh_dir("refine-stale");
    common::write_small_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    nudge(&mut scene, 0, 10.0);
    scene.start_refinement().unwrap();
    // Dragged again before the first re-run lands.
    nudge(&mut scene, 0, -10.0);
    let preview = scene.fitted.positions.clone();
    scene.wait_background();
    assert_eq!(scene.refine_outcome, Some(RefineOutcome::Discarded));
    assert_eq!(scene.fitted.positions, preview, "the stale result is not swapped in");
    // The re-run for the current landmarks is swapped in.
    scene.start_refinement().unwrap();
    scene.wait_background();
    assert!(matches!(scene.refine_outcome, Some(RefineOutcome::Done { .. })), "{:?}", scene.refine_outcome);
}

#[test]
fn the_heatmap_is_the_distance_to_the_scan_and_follows_edits() {
    let d = common::fresh_dir("heat");
    common::write_small_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    assert!(scene.heatmap.is_none());
    scene.view.shading = Shading::Heatmap;
    scene.wait_background();
    let h = scene.heatmap.clone().unwrap();
    // Brute force over every scan triangle.
    for (i, p) in scene.fitted.positions.iter().enumerate().step_by(37) {
        let best = scene
            .target
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|k| scene.target.positions[k as usize]);
                fr_core::bvh::closest_point_on_triangle(*p, a, b, c).0.distance(*p)
            })
            .fold(f64::INFINITY, f64::min);
        assert!((h.distances[i] - best).abs() < 1e-9, "vertex {i}: {} vs {best}", h.distances[i]);
    }
    assert!(h.p95_abs > 0.0 && h.median_abs <= h.p95_abs);
    // An edit makes it stale; the next poll recomputes it for the new geometry.
    nudge(&mut scene, 0, 15.0);
    assert!(scene.heatmap_stale());
    scene.wait_background();
    let h2 = scene.heatmap.clone().unwrap();
    assert_eq!(h2.geometry_version, scene.geometry_version);
    assert_ne!(h2.distances, h.distances);
}

#[test]
fn edits_are_autosaved_offered_on_reopening_and_restored() {
    let d = common::fresh_dir("autosave");
    common::write_small_registration(&d);
    let mut scene = Scene::load(&d).unwrap();
    assert!(scene.offered.is_none());
    assert!(!scene.autosave().unwrap(), "nothing to autosave before an edit");
    nudge(&mut scene, 2, 12.0);
    assert!(scene.autosave().unwrap());
    let autosave = d.join(AUTOSAVE_NAME);
    assert_eq!(fr_core::io::read_target_landmarks(&autosave).unwrap(), as_saved(&scene.target_landmarks));
    let edited = as_saved(&scene.target_landmarks);
    let edited_fit = scene.fitted.positions.clone();
    drop(scene);
    // Reopened: offered, restored as an undoable, unsaved edit with the same re-warp.
    let mut scene = Scene::load(&d).unwrap();
    let o = scene.offered.clone().expect("the autosave is offered");
    assert!(o.autosave && o.path == autosave);
    assert!(scene.restore_offered().unwrap());
    assert_eq!(scene.target_landmarks, edited);
    let diff = scene.fitted.positions.iter().zip(&edited_fit).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
    assert!(diff < 1e-9, "the restored re-warp differs by {diff}");
    assert!(scene.dirty && scene.can_undo());
    // Saving removes the autosave; reopening then offers the saved corrections.
    scene.save_edits(&d.join(CORRECTED_NAME)).unwrap();
    assert!(!autosave.exists());
    let mut scene = Scene::load(&d).unwrap();
    let o = scene.offered.clone().expect("the saved corrections are offered");
    assert!(!o.autosave);
    // Declining saved corrections keeps the file.
    scene.discard_offered();
    assert!(d.join(CORRECTED_NAME).is_file());
    // A declined autosave is deleted.
    nudge(&mut scene, 1, 8.0);
    scene.autosave().unwrap();
    let mut scene = Scene::load(&d).unwrap();
    assert!(scene.offered.as_ref().is_some_and(|o| o.autosave), "{:?} {:?}", scene.offered.as_ref().map(|o| (o.autosave, &o.path)), scene.warnings);
    scene.discard_offered();
    assert!(!autosave.exists());
}
