//! BVH benchmarks on a generated, closed, noise-displaced torus of 500 000 triangles:
//! build, 1M line casts from points near the surface along their normals (texture transfer),
//! 1M one-way ray casts (first hit along the normal, the peers' RaycastingScene measure), and 1M
//! closest points near the surface (registration, fitting error); and on the bundled Lee
//! Perry-Smith scan: build, and closest points / line casts from the scan's own vertices offset
//! along their normals. Queries are in random
//! order; the batch calls sort them into Morton order internally (included in the timings).
//!
//! Run briefly: `cargo bench -p fr-core --bench bvh -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;

mod common;

use common::{QUERIES, near_surface, torus};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fr_core::bvh::Bvh;

fn bench(c: &mut Criterion) {
    let mesh = torus(7);
    let diag = mesh.bounds().diagonal();
    let bvh = Bvh::from_mesh(&mesh);
    eprintln!("mesh: {} triangles, diagonal {diag:.3}; rayon threads: {}", mesh.triangles.len(), rayon::current_num_threads());

    let mut g = c.benchmark_group("bvh");
    g.sample_size(10);

    g.throughput(Throughput::Elements(mesh.triangles.len() as u64));
    g.bench_function("build_500k", |b| b.iter(|| Bvh::from_mesh(black_box(&mesh))));

    // Texture transfer: lines along the normal from points within 1% of the diagonal.
    let (origins, dirs) = near_surface(&mesh, 0.01 * diag, 1);
    let max_t = 0.05 * diag;
    let hits = bvh.line_hits(&origins, &dirs, max_t);
    eprintln!("line_hits: {} of {QUERIES} hit", hits.iter().filter(|h| h.is_some()).count());
    g.throughput(Throughput::Elements(QUERIES as u64));
    g.bench_function("line_hits_1M", |b| b.iter(|| bvh.line_hits(black_box(&origins), black_box(&dirs), max_t)));

    // Registration: closest points from points within 1% of the diagonal, no distance limit.
    let (points, _) = near_surface(&mesh, 0.01 * diag, 2);
    g.bench_function("closest_points_1M", |b| b.iter(|| bvh.closest_points(black_box(&points), f64::INFINITY)));

    // First hit along the (unit) normal, t ≥ 0, no limit.
    g.bench_function("ray_hits_1M", |b| b.iter(|| bvh.ray_hits(black_box(&origins), black_box(&dirs), 0.0, f64::INFINITY)));
    g.finish();

    // Real scan.
    let lee =
        fr_core::io::read_mesh_default(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/lee_perry_smith/lee_perry_smith.obj")).unwrap();
    let d = lee.bounds().diagonal();
    let n = lee.vertex_normals();
    let q: Vec<_> = lee.positions.iter().zip(&n).enumerate().map(|(i, (&p, &nn))| p + nn * (0.01 * d * ((i % 7) as f64 / 3.0 - 1.0))).collect();
    let lbvh = Bvh::from_mesh(&lee);
    let mut g = c.benchmark_group("bvh_lee");
    g.sample_size(10);
    g.throughput(Throughput::Elements(lee.triangles.len() as u64));
    g.bench_function("build", |b| b.iter(|| Bvh::from_mesh(black_box(&lee))));
    g.throughput(Throughput::Elements(q.len() as u64));
    g.bench_function("closest_points", |b| b.iter(|| lbvh.closest_points(black_box(&q), f64::INFINITY)));
    g.bench_function("line_hits", |b| b.iter(|| lbvh.line_hits(black_box(&q), black_box(&n), 0.05 * d)));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
