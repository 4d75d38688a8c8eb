//! Animation speed: retargeting the bundled 121-frame clip onto an ICT-size fitted face
//! (Jacobian scaling; per-frame displacement fields), and animating 121 frames from markers.

use criterion::{Criterion, criterion_group, criterion_main};
use fr_core::animation::{self, Animator, Method, RegionSet, RetargetParams, TrainParams};
use fr_core::io;
use glam::{DMat3, DVec3};
use std::hint::black_box;
use std::path::Path;

fn bench(c: &mut Criterion) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/ict_face");
    let rest = io::read_mesh(dir.join("ict_face_neutral.obj"), &io::Limits::default()).unwrap();
    let ms = io::read_glb_morph_targets(dir.join("ict_face_expressions.glb"), &io::Limits::default()).unwrap();
    let clip = animation::animation_displacements(&ms.deltas, ms.animation.as_ref().unwrap()).unwrap();
    // An ICT-size fitted face: the source rotated, scaled and bent a little.
    let r = DMat3::from_rotation_y(0.4) * 1.3;
    let fitted = rest.with_positions(rest.positions.iter().map(|&p| r * p + DVec3::new(0.01 * p.y * p.y, 0.0, 0.0)).collect());
    c.bench_function("retarget 121 frames (jacobian)", |b| {
        b.iter(|| animation::retarget(black_box(&rest), black_box(&fitted), black_box(&clip), &RetargetParams::default()).unwrap())
    });
    let regions = RegionSet::new(&rest, &io::read_regions(dir.join("regions.json")).unwrap(), "regions").unwrap();
    let markers = io::read_markers(dir.join("markers.json")).unwrap();
    let rig = animation::train(&rest, "ict", &regions, &markers, &ms.deltas, &[], &TrainParams::default()).unwrap();
    let anim = Animator::new(&rig, &rest, regions).unwrap();
    let md: Vec<Vec<DVec3>> = clip.iter().map(|f| markers.iter().map(|m| f[m.vertex as usize]).collect()).collect();
    c.bench_function("animate 121 frames (ridge)", |b| b.iter(|| anim.displacements(black_box(&md), Method::Ridge)));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
