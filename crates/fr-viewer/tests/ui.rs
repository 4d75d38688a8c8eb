//! UI logic through egui_kittest: the real eframe app, headless.

mod common;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use fr_viewer::ViewerApp;
use fr_viewer::scene::Layer;

fn harness(dir: Option<std::path::PathBuf>) -> Harness<'static, ViewerApp> {
    Harness::builder().with_size(egui::vec2(1100.0, 800.0)).build_eframe(move |cc| ViewerApp::new(cc, dir))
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
    use egui::{Key, Modifiers, vec2};
    let d = common::fresh_dir("ui-drag");
    common::write_small_registration(&d);
    let mut h = harness(Some(d));
    h.run();
    let rect = h.state().view_rect.expect("the view was laid out");
    let (before, fitted_before) = {
        let s = h.state().scene.as_ref().unwrap();
        (s.target_landmarks[0].point(), s.fitted.positions.clone())
    };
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
    h.run();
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
    h.run();
    assert_eq!(h.state().scene.as_ref().unwrap().target_landmarks[0].point(), before);
    h.key_press_modifiers(Modifiers::COMMAND | Modifiers::SHIFT, Key::Z);
    h.run();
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
