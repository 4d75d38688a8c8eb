//! Interactive costs on the bundled ICT → Lee Perry-Smith registration (9 409 source vertices,
//! 68 landmarks; Lee's scan as the target):
//!
//! - `drag_update`: one landmark-drag update, [`Scene::move_landmark`] = TPS re-solve (68
//!   control points) + re-warp of the 9.4k vertices (issue bar: ≤ 5 ms);
//! - `pick`: the ray pick a drag does each frame, camera ray → closest hit on the scan's BVH
//!   (issue bar: ≤ 1 ms).
//!
//! The registration is made once in the set-up (fr-core's pipeline, seed mode, Lee's 14
//! approximate landmarks given, the rest searched) and opened as the viewer opens it.
//! `cargo bench -p fr-viewer --bench drag`.

use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_group, criterion_main};
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams};
use fr_viewer::Scene;
use fr_viewer::camera::Camera;

fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets")
}

/// Registers ICT onto Lee and opens the result.
fn ict_lee_scene() -> Scene {
    let a = assets();
    let (src, sl, tgt, tl) = (
        a.join("ict_face/ict_face_neutral.obj"),
        a.join("ict_face/landmarks.json"),
        a.join("lee_perry_smith/lee_perry_smith.obj"),
        a.join("lee_perry_smith/landmarks_approx.json"),
    );
    let source = fr_core::io::read_mesh_default(&src).unwrap();
    let target = fr_core::io::read_mesh_default(&tgt).unwrap();
    let source_landmarks = fr_core::io::read_source_landmarks(&sl).unwrap();
    let target_landmarks = fr_core::io::read_target_landmarks(&tl).unwrap();
    let names = InputNames {
        source: src.display().to_string(),
        source_landmarks: sl.display().to_string(),
        target: tgt.display().to_string(),
        target_landmarks: Some(tl.display().to_string()),
    };
    let input = RegisterInput { source: &source, source_landmarks: &source_landmarks, target: &target, target_landmarks: Some(&target_landmarks), names };
    let reg = pipeline::register(&input, &RegisterParams { mode: Mode::Seed, ..Default::default() }, None).unwrap();
    let d = std::env::temp_dir().join(format!("fr-viewer-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    fr_core::io::write_obj(d.join("registered.obj"), &reg.fitted, None).unwrap();
    fr_core::io::write_target_landmarks(d.join("landmarks_target.json"), &reg.target_landmarks).unwrap();
    fr_core::io::write_json(d.join("report.json"), &serde_json::json!({"tool": "fr", "command": "register", "registration": reg.report})).unwrap();
    let scene = Scene::load(&d).unwrap();
    let _ = std::fs::remove_dir_all(&d);
    scene
}

fn bench(c: &mut Criterion) {
    let mut scene = ict_lee_scene();
    assert_eq!((scene.fitted.positions.len(), scene.source_landmarks.len()), (9409, 68));
    let (w, h) = (1280.0, 800.0);
    let mut cam = Camera::default();
    cam.frame(&scene.visible_bounds());
    // Two surface points near the nose tip landmark (ibug_30), a drag between them.
    let i = scene.source_landmarks.iter().position(|l| l.name == "ibug_30").unwrap_or(30);
    let (x, y, _) = cam.project(scene.target_landmarks[i].point(), w, h).unwrap();
    let hits: Vec<_> = [-3.0, 3.0]
        .iter()
        .map(|dx| {
            let (o, d) = cam.ray(x + dx, y, w, h);
            scene.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY).expect("the ray hits the scan")
        })
        .collect();
    scene.begin_edit();
    let mut k = 0;
    c.bench_function("drag_update/ict_9409v_68lm", |b| {
        b.iter(|| {
            k += 1;
            scene.move_landmark(i, &hits[k % 2]).unwrap();
        })
    });
    let mut k = 0.0f32;
    c.bench_function("pick/ray_on_lee_scan", |b| {
        b.iter(|| {
            k = (k + 1.0) % 7.0;
            let (o, d) = cam.ray(x + k - 3.0, y, w, h);
            std::hint::black_box(scene.target_bvh.ray_hit(o, d, 0.0, f64::INFINITY))
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(60).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
