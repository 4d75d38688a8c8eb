//! Playback of a retargeted animation GLB found in the registration folder.

mod common;

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use fr_core::io::{GlbOptions, MorphAnimation};
use fr_viewer::scene::Layer;
use fr_viewer::{Scene, ViewerApp};
use glam::DVec3;

/// Writes `anim.glb` beside the registration: the fitted mesh with two morph targets (lift
/// along z, shift along x) and a 2 s clip 0 → lift → shift.
fn write_animation(dir: &std::path::Path, vertices_from: &fr_core::Mesh) {
    let n = vertices_from.positions.len();
    let lift = vec![DVec3::new(0.0, 0.0, 0.25); n];
    let shift: Vec<DVec3> = (0..n).map(|i| DVec3::new(0.01 * (i % 7) as f64, 0.0, 0.0)).collect();
    let clip = MorphAnimation { name: "clip".into(), times: vec![0.0, 1.0, 2.0], weights: vec![vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]] };
    let o = GlbOptions { morph_targets: vec![("lift".into(), lift), ("shift".into(), shift)], animation: Some(clip), ..Default::default() };
    fr_core::io::write_glb(dir.join("anim.glb"), vertices_from, &o).unwrap();
}

#[test]
fn an_animation_glb_in_the_folder_plays_on_the_fitted_mesh() {
    let d = common::fresh_dir("anim");
    common::write_small_registration(&d);
    let fitted = fr_core::io::read_mesh_default(d.join("registered.obj")).unwrap();
    write_animation(&d, &fitted);
    let mut s = Scene::load(&d).unwrap();
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    let a = s.animation.as_ref().expect("the animation is found");
    assert_eq!((a.targets(), a.duration()), (2, 2.0));
    s.set_anim_time(Some(0.5));
    let shown = s.display_positions(Layer::Fitted);
    let err = shown.iter().zip(&s.fitted.positions).map(|(p, f)| p.distance(*f + DVec3::new(0.0, 0.0, 0.125))).fold(0.0, f64::max);
    assert!(err < 1e-6, "half the lift at t = 0.5 (error {err})");
    s.set_anim_time(Some(1.5));
    let i = 3;
    let want = s.fitted.positions[i] + DVec3::new(0.0, 0.0, 0.125) + DVec3::new(0.5 * 0.01 * 3.0, 0.0, 0.0);
    assert!(s.display_positions(Layer::Fitted)[i].distance(want) < 1e-6);
    s.set_anim_time(None);
    assert_eq!(s.display_positions(Layer::Fitted), &s.fitted.positions[..]);

    // The timeline in the window: play advances the time, the slider and rest pose stop it.
    let mut h = Harness::builder().with_size(egui::vec2(1100.0, 800.0)).build_eframe(move |cc| ViewerApp::new(cc, Some(d)));
    h.run();
    h.get_by_label_contains("Animation (2 morph targets");
    h.get_by_label("Play").click();
    h.run_steps(10);
    assert!(h.state().playing);
    let t = h.state().scene.as_ref().unwrap().anim_time.expect("playing");
    assert!(t > 0.0 && t <= 2.0, "{t}");
    h.get_by_label("Pause").click();
    h.run_steps(2);
    let paused = h.state().scene.as_ref().unwrap().anim_time;
    h.run_steps(5);
    assert_eq!(h.state().scene.as_ref().unwrap().anim_time, paused, "paused");
    h.get_by_label("Rest pose").click();
    h.run();
    assert!(h.state().scene.as_ref().unwrap().anim_time.is_none());
}

#[test]
fn an_animation_for_another_mesh_only_warns() {
    let d = common::fresh_dir("anim-other");
    common::write_small_registration(&d);
    let target = fr_core::io::read_mesh_default(d.join("target.obj")).unwrap();
    write_animation(&d, &target);
    let s = Scene::load(&d).unwrap();
    assert!(s.animation.is_none());
    assert!(s.warnings.iter().any(|w| w.contains("anim.glb") && w.contains("not this registration's animation")), "{:?}", s.warnings);
}
