//! UI logic through egui_kittest: the real eframe app, headless.

mod common;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use fr_viewer::ViewerApp;
use fr_viewer::scene::{AUTOSAVE_NAME, Layer, RefineOutcome, Shading};

fn harness(dir: Option<std::path::PathBuf>) -> Harness<'static, ViewerApp> {
    Harness::builder().with_size(egui::vec2(1100.0, 800.0)).build_eframe(move |cc| ViewerApp::new(cc, dir))
}

/// Steps until the background work (refinement re-run, heatmap) is done, then settles.
fn settle(h: &mut Harness<'static, ViewerApp>) {
    for _ in 0..5000 {
        h.step();
        let busy = h.state().scene.as_ref().is_some_and(|s| s.refine_job.is_some() || (s.view.shading == Shading::Heatmap && s.heatmap_stale()));
        if !busy {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    h.run();
}

/// Drags landmark 0 by 20 points to the right in the view.
fn drag_landmark_0(h: &mut Harness<'static, ViewerApp>) {
    use egui::vec2;
    let rect = h.state().view_rect.expect("the view was laid out");
    let before = h.state().scene.as_ref().unwrap().target_landmarks[0].point();
    let (x, y, _) = h.state().camera.project(before, rect.width(), rect.height()).unwrap();
    let p = rect.min + vec2(x, y);
    h.hover_at(p);
    h.step();
    h.drag_at(p);
    h.step();
    for k in 1..=10 {
        h.hover_at(p + vec2(2.0 * k as f32, 0.0));
        h.step();
    }
    h.drop_at(p + vec2(20.0, 0.0));
}

/// A dropped file, as the window integration gives it.
#[derive(Debug)]
struct Dropped(std::path::PathBuf);

impl egui::DroppedFile for Dropped {
    fn path(&self) -> &std::path::Path {
        &self.0
    }
    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

#[test]
fn toggles_change_the_view_state() {
    let d = common::fresh_dir("ui-toggles");
    common::write_small_registration(&d);
    let mut h = harness(Some(d));
    h.run();
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    assert!(!h.state().scene.as_ref().unwrap().view.wireframe);
    h.get_by_label("Wireframe overlay").click();
    h.run();
    assert!(h.state().scene.as_ref().unwrap().view.wireframe);
    assert!(h.state().scene.as_ref().unwrap().view.layer(Layer::Fitted).visible);
    h.get_by_label("Fitted").click();
    h.run();
    assert!(!h.state().scene.as_ref().unwrap().view.layer(Layer::Fitted).visible);
    h.get_by_label("Landmark markers").click();
    h.run();
    assert!(!h.state().scene.as_ref().unwrap().view.landmarks);
    // Side view button turns the camera.
    h.get_by_label("Side").click();
    h.run();
    assert!((h.state().camera.yaw - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    // Report figures are shown.
    h.get_by_label("lm_3");
}

#[test]
fn a_bad_folder_shows_an_error_and_the_session_stays_usable() {
    let bad = common::fresh_dir("ui-bad");
    let mut h = harness(Some(bad.clone()));
    h.run();
    let e = h.state().error.clone().unwrap_or_default();
    assert!(e.contains("not a registration folder"), "{e}");
    assert!(h.state().scene.is_none());
    // Open a good one from the panel afterwards.
    let good = common::fresh_dir("ui-good");
    common::write_small_registration(&good);
    h.state_mut().open_text = good.display().to_string();
    h.get_by_label("Open").click();
    h.run();
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    assert!(h.state().scene.is_some());
    // A bad one now keeps the good scene open.
    h.state_mut().open_text = bad.display().to_string();
    h.get_by_label("Open").click();
    h.run();
    assert!(h.state().error.is_some());
    assert!(h.state().scene.is_some());
}

#[test]
fn dragging_a_landmark_in_the_view_moves_it_and_ctrl_z_undoes_it() {
    use egui::{Key, Modifiers};
    let d = common::fresh_dir("ui-drag");
    common::write_small_registration(&d);
    let mut h = harness(Some(d));
    h.run();
    let (before, fitted_before) = {
        let s = h.state().scene.as_ref().unwrap();
        (s.target_landmarks[0].point(), s.fitted.positions.clone())
    };
    drag_landmark_0(&mut h);
    settle(&mut h);
    {
        let s = h.state().scene.as_ref().unwrap();
        let after = s.target_landmarks[0].point();
        assert!(after.distance(before) > 1e-3, "the landmark moved: {before} → {after}");
        assert_eq!(s.selected, Some(0));
        assert!(s.dirty && s.can_undo());
        assert!(s.fitted.positions.iter().zip(&fitted_before).any(|(a, b)| a.distance(*b) > 1e-6), "the fitted mesh re-warped");
    }
    // Ctrl+Z undoes, Ctrl+Shift+Z redoes.
    h.key_press_modifiers(Modifiers::COMMAND, Key::Z);
    settle(&mut h);
    assert_eq!(h.state().scene.as_ref().unwrap().target_landmarks[0].point(), before);
    h.key_press_modifiers(Modifiers::COMMAND | Modifiers::SHIFT, Key::Z);
    settle(&mut h);
    assert!(h.state().scene.as_ref().unwrap().target_landmarks[0].point().distance(before) > 1e-3);
}

#[test]
fn the_app_shows_the_offscreen_render_in_its_view() {
    if let Err(e) = fr_viewer::render::Gpu::headless() {
        assert!(std::env::var_os("FR_REQUIRE_GPU_TESTS").is_none(), "FR_REQUIRE_GPU_TESTS is set but there is no adapter: {e}");
        eprintln!("SKIPPED: {e}; install mesa-vulkan-drivers (lavapipe) or set FR_REQUIRE_GPU_TESTS=1 to make this a failure");
        return;
    }
    let d = common::fresh_dir("ui-render");
    common::write_small_registration(&d);
    let mut h = Harness::builder().with_size(egui::vec2(900.0, 600.0)).wgpu().build_eframe(move |cc| ViewerApp::new(cc, Some(d)));
    h.run();
    let img = h.render().expect("kittest renders");
    let rect = h.state().view_rect.expect("the view was laid out");
    let ppp = img.width() as f32 / 900.0;
    // Count pixels of the view that differ from its corner (the background).
    let (x0, y0, x1, y1) = ((rect.min.x * ppp) as u32, (rect.min.y * ppp) as u32, (rect.max.x * ppp) as u32 - 1, (rect.max.y * ppp) as u32 - 1);
    let bg = img.get_pixel(x1 - 2, y1 - 2).0;
    let drawn = (y0..y1).flat_map(|y| (x0..x1).map(move |x| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0 != bg).count();
    let total = ((x1 - x0) * (y1 - y0)) as usize;
    assert!(drawn > total / 20, "only {drawn} of {total} view pixels show the scene");
}

#[test]
fn a_released_drag_autosaves_and_swaps_in_the_refinement_rerun() {
    let d = common::fresh_dir("ui-rerun");
    common::write_small_registration(&d);
    let mut h = harness(Some(d.clone()));
    h.run();
    drag_landmark_0(&mut h);
    h.step();
    {
        let s = h.state().scene.as_ref().unwrap();
        assert!(s.refine_job.is_some(), "the release started the re-run in the background");
        assert!(d.join(AUTOSAVE_NAME).is_file(), "the release autosaved");
    }
    h.get_by_label_contains("Refining");
    settle(&mut h);
    let s = h.state().scene.as_ref().unwrap();
    assert!(matches!(s.refine_outcome, Some(RefineOutcome::Done { .. })), "{:?}", s.refine_outcome);
    h.get_by_label_contains("Refinement re-run done");
    // Reopening offers the autosave; Restore brings the edit back.
    let moved = s.target_landmarks[0].clone();
    let mut h = harness(Some(d));
    h.run();
    h.get_by_label_contains("Unsaved corrections from an earlier session");
    h.get_by_label("Restore").click();
    settle(&mut h);
    let s = h.state().scene.as_ref().unwrap();
    assert_eq!(s.target_landmarks[0].position, fr_viewer::scene::as_saved(&[moved])[0].position);
    assert!(s.dirty && s.offered.is_none());
}

#[test]
fn shading_modes_and_the_heatmap_figures() {
    let d = common::fresh_dir("ui-shading");
    common::write_small_textured_registration(&d);
    let mut h = harness(Some(d));
    h.run();
    assert_eq!(h.state().scene.as_ref().unwrap().view.shading, Shading::Textured);
    h.get_by_label("Error heatmap").click();
    settle(&mut h);
    let s = h.state().scene.as_ref().unwrap();
    assert_eq!(s.view.shading, Shading::Heatmap);
    assert!(s.heatmap.is_some() && s.view.heat_range_rel.is_some());
    h.get_by_label_contains("Distance to the scan: median");
    h.get_by_label("Smooth").click();
    h.run();
    assert_eq!(h.state().scene.as_ref().unwrap().view.shading, Shading::Smooth);
}

#[test]
fn a_dropped_folder_or_file_opens_its_registration() {
    let d = common::fresh_dir("ui-drop");
    common::write_small_registration(&d);
    let mut h = harness(None);
    h.run();
    assert!(h.state().scene.is_none());
    // A folder that is not a registration: an error, nothing opened.
    let bad = common::fresh_dir("ui-drop-bad");
    h.input_mut().dropped_files.push(std::sync::Arc::new(Dropped(bad)));
    h.run();
    assert!(h.state().error.as_deref().is_some_and(|e| e.contains("not a registration folder")), "{:?}", h.state().error);
    // A file of a registration opens its folder.
    h.input_mut().dropped_files.push(std::sync::Arc::new(Dropped(d.join("report.json"))));
    h.run();
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    assert_eq!(h.state().scene.as_ref().unwrap().files.dir, d);
}

#[test]
fn closing_with_unsaved_changes_asks_first() {
    let d = common::fresh_dir("ui-close");
    common::write_small_registration(&d);
    let mut h = harness(Some(d.clone()));
    h.run();
    // Nothing edited: a close request goes through without a prompt.
    h.input_mut().viewports.get_mut(&egui::ViewportId::ROOT).unwrap().events.push(egui::ViewportEvent::Close);
    h.run();
    assert!(!h.state().confirm_close);
    drag_landmark_0(&mut h);
    settle(&mut h);
    assert!(h.state().scene.as_ref().unwrap().dirty);
    h.input_mut().viewports.get_mut(&egui::ViewportId::ROOT).unwrap().events.push(egui::ViewportEvent::Close);
    h.run();
    assert!(h.state().confirm_close, "the prompt is shown");
    h.get_by_label_contains("unsaved changes");
    h.get_by_label("Cancel").click();
    h.run();
    assert!(!h.state().confirm_close);
    h.input_mut().viewports.get_mut(&egui::ViewportId::ROOT).unwrap().events.push(egui::ViewportEvent::Close);
    h.run();
    h.get_by_label("Save and close").click();
    h.run();
    assert!(!h.state().scene.as_ref().unwrap().dirty);
    assert!(d.join("landmarks_corrected.json").is_file() && !d.join(AUTOSAVE_NAME).exists());
}

#[test]
fn the_file_picker_opens_a_registration_and_fills_a_new_registration_field() {
    use fr_viewer::app::Pick;
    let d = common::fresh_dir("ui-picker");
    common::write_coincident_registration(&d);
    // egui_file labels folders and files with emoji (📁, 🗋) that egui 0.37's default fonts do
    // not have: the app draws them as boxes (egui's default), the harness would panic. Its path
    // fields have no accessible names (egui_file's widgets): the accessibility check is off here.
    let mut h = Harness::builder()
        .with_size(egui::vec2(1100.0, 800.0))
        .allow_missing_glyphs()
        .with_accessibility_check(false)
        .build_eframe(move |cc| ViewerApp::new(cc, None));
    h.run();
    // "Browse…" beside the folder field opens the in-window picker there; "Choose" opens it.
    h.state_mut().open_text = d.display().to_string();
    h.get_all_by_label("Browse…").next().expect("a Browse… button").click();
    h.run();
    assert_eq!(h.state().picker.as_ref().map(|p| p.0), Some(Pick::OpenFolder));
    h.get_by_label("Choose").click();
    h.run();
    assert!(h.state().picker.is_none());
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    assert_eq!(h.state().scene.as_ref().map(|s| s.files.dir.clone()), Some(d.clone()));
    // A file for the new registration: pick source.obj in the folder.
    h.state_mut().open_picker(Pick::Source, &d);
    h.run();
    h.get_by_label("🗋 source.obj").click();
    h.run();
    h.get_by_label("Choose").click();
    h.run();
    assert!(h.state().picker.is_none());
    assert_eq!(std::path::PathBuf::from(&h.state().new_reg.source), d.join("source.obj"));
}

#[test]
fn the_confidence_shading_shows_its_figures_and_the_hovered_vertex() {
    let d = common::fresh_dir("ui-confidence");
    common::write_coincident_registration(&d);
    let mut h = harness(Some(d));
    h.run();
    assert!(h.state().scene.as_ref().unwrap().quality.is_some());
    // The headline from quality.json is in the side panel.
    h.get_by_label_contains("Surface error before the final projection");
    h.get_by_label("Confidence").click();
    h.run();
    assert_eq!(h.state().scene.as_ref().unwrap().view.shading, Shading::Confidence);
    h.get_by_label_contains("mean confidence");
    // Hovering the fitted face reads out the vertex under the pointer.
    let rect = h.state().view_rect.expect("the view was laid out");
    let p = h.state().scene.as_ref().unwrap().fitted.positions[16 * 33 + 16];
    let (x, y, _) = h.state().camera.project(p, rect.width(), rect.height()).unwrap();
    h.hover_at(rect.min + egui::vec2(x, y));
    h.run();
    let v = h.state().hovered_vertex.expect("a vertex under the pointer");
    let s = h.state().scene.as_ref().unwrap();
    assert!(s.fitted.positions[v].distance(p) < 0.1, "hovered vertex {v}");
    h.get_by_label("Provenance").click();
    h.run();
    assert_eq!(h.state().scene.as_ref().unwrap().view.shading, Shading::Provenance);
}
