//! BVH benchmarks on a generated, closed, noise-displaced torus of 500 000 triangles:
//! build, 1M line casts from points near the surface along their normals (texture transfer),
//! and 1M closest points near the surface (registration, fitting error). Queries are in random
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
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
