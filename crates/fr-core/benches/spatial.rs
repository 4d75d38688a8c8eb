//! k-d tree, ICP and regional landmark search benchmarks.
//!
//! Synthetic (seeded): the 500 000-triangle bumpy torus of `common` (250 000 vertices) as the
//! target cloud, 50 000 points near its surface, moved by a small rigid motion, as the source:
//! the peers' ICP size (`../shared/peers`, 50k → 250k points, 30 fixed iterations).
//! Real: the bundled Lee Perry-Smith scan and the ICT face (the regional landmark search of the
//! registration pipeline from fr's automatic alignment).
//!
//! Run briefly: `cargo bench -p fr-core --bench spatial -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;
use std::path::Path;

mod common;

use common::{near_surface, torus};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fr_core::bvh::Bvh;
use fr_core::icp::{self, Cloud, IcpParams, IcpTarget};
use fr_core::io;
use fr_core::landmarks;
use fr_core::pipeline::RegisterParams;
use fr_core::rigid::Similarity;
use fr_core::spatial::PointTree;
use fr_core::{align, mesh::Mesh};
use glam::{DMat3, DVec3};

/// ICP parameters of the peers' benchmark: exactly `iters` iterations, gate `max_dist_abs`.
fn fixed_icp(iters: usize, max_dist_abs: f64, diag: f64) -> IcpParams {
    IcpParams {
        max_iterations: iters,
        transformation_epsilon: -1.0,
        fitness_epsilon: -1.0,
        max_correspondence_distance: Some(max_dist_abs / diag),
        ..Default::default()
    }
}

fn synthetic(c: &mut Criterion) {
    let mesh = torus(7);
    let diag = mesh.bounds().diagonal();
    let target = &mesh.positions;
    let motion =
        Similarity { rotation: DMat3::from_axis_angle(DVec3::new(1.0, 2.0, 3.0).normalize(), 0.05), translation: DVec3::splat(0.01 * diag), scale: 1.0 };
    let (near, _) = near_surface(&mesh, 0.002 * diag, 3);
    let source: Vec<DVec3> = near[..50_000].iter().map(|&p| motion.apply(p)).collect();
    eprintln!("kd-tree/ICP: {} target points, {} source points; rayon threads {}", target.len(), source.len(), rayon::current_num_threads());

    let mut g = c.benchmark_group("kdtree");
    g.sample_size(10);
    g.throughput(Throughput::Elements(target.len() as u64));
    g.bench_function("build_250k", |b| b.iter(|| PointTree::new(black_box(target))));
    let tree = PointTree::new(target);
    g.throughput(Throughput::Elements(source.len() as u64));
    g.bench_function("nearest_50k_random_order", |b| b.iter(|| tree.nearest_batch(black_box(&source))));
    g.finish();

    let mut g = c.benchmark_group("icp");
    g.sample_size(10);
    // Throughput in iterations: criterion's "elem/s" is ICP iterations per second.
    g.throughput(Throughput::Elements(30));
    let params = fixed_icp(30, 0.02 * diag, diag);
    g.bench_function("30_iterations_50k_to_250k", |b| {
        b.iter(|| icp::icp(Cloud::new(black_box(&source)), IcpTarget::new(&tree), Similarity::IDENTITY, &params).unwrap())
    });
    g.throughput(Throughput::Elements(30));
    g.bench_function("30_iterations_50k_to_250k_with_tree_build", |b| {
        b.iter(|| {
            let tree = PointTree::new(black_box(target));
            icp::icp(Cloud::new(&source), IcpTarget::new(&tree), Similarity::IDENTITY, &params).unwrap()
        })
    });
    g.finish();
}

fn real_faces(c: &mut Criterion) {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets");
    let src: Mesh = io::read_mesh_default(assets.join("ict_face/ict_face_neutral.obj")).unwrap();
    let lms = io::read_source_landmarks(assets.join("ict_face/landmarks.json")).unwrap();
    let lee: Mesh = io::read_mesh_default(assets.join("lee_perry_smith/lee_perry_smith.obj")).unwrap();
    let params = RegisterParams::default();
    let tree = PointTree::new(&lee.positions);
    let normals = lee.vertex_normals();
    let border = lee.border_vertices();
    let bvh = Bvh::from_mesh(&lee);
    let target = align::AlignTarget { mesh: &lee, tree: &tree, normals: &normals, border: &border };
    let alignment = align::automatic(&src, &target, &params.align).unwrap();
    let aligned: Vec<DVec3> = src.positions.iter().map(|&p| alignment.target_from_source.apply(p)).collect();

    let mut g = c.benchmark_group("faces");
    g.sample_size(10);
    g.throughput(Throughput::Elements(lee.positions.len() as u64));
    g.bench_function("kdtree_build_lee", |b| b.iter(|| PointTree::new(black_box(&lee.positions))));
    g.throughput(Throughput::Elements(aligned.len() as u64));
    g.bench_function("kdtree_nearest_ict_on_lee", |b| b.iter(|| tree.nearest_batch(black_box(&aligned))));
    let icp_params = fixed_icp(30, 0.02 * lee.bounds().diagonal(), lee.bounds().diagonal());
    g.throughput(Throughput::Elements(30));
    g.bench_function("icp_30_iterations_ict_on_lee", |b| {
        b.iter(|| icp::icp(Cloud::new(black_box(&src.positions)), IcpTarget::new(&tree), alignment.target_from_source, &icp_params).unwrap())
    });
    g.throughput(Throughput::Elements(lms.len() as u64));
    g.bench_function("regional_landmark_search_ict_on_lee", |b| {
        b.iter(|| {
            landmarks::search(
                &src,
                black_box(&aligned),
                &lms,
                &landmarks::SearchTarget { tree: &tree, normals: &normals, border: &border, bvh: &bvh },
                &params.landmark_search,
            )
            .unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, synthetic, real_faces);
criterion_main!(benches);
