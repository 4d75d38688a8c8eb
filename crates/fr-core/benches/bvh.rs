//! BVH benchmarks on a generated, closed, noise-displaced torus of 500 000 triangles:
//! build, 1M line casts from points near the surface along their normals (texture transfer),
//! and 1M closest points near the surface (registration, fitting error). Queries are in random
//! order; the batch calls sort them into Morton order internally (included in the timings).
//!
//! Run briefly: `cargo bench -p fr-core --bench bvh -- --warm-up-time 1 --measurement-time 3`.

use std::f64::consts::TAU;
use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fr_core::Mesh;
use fr_core::bvh::Bvh;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const NU: usize = 1000; // around the ring
const NV: usize = 250; // around the tube: 2 × NU × NV = 500 000 triangles
const QUERIES: usize = 1_000_000;

/// A closed torus (R = 1, r = 0.35) with a seeded, periodic bumpy displacement of the tube.
fn torus(seed: u64) -> Mesh {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let waves: Vec<(f64, f64, f64, f64)> = (0..12)
        .map(|k| {
            let fu = rng.random_range(1..40) as f64; // integer frequencies keep the surface closed
            let fv = rng.random_range(1..20) as f64;
            (fu, fv, rng.random_range(0.0..TAU), 0.04 / (1.0 + k as f64 * 0.3))
        })
        .collect();
    let mut positions = Vec::with_capacity(NU * NV);
    for i in 0..NU {
        let u = TAU * i as f64 / NU as f64;
        for j in 0..NV {
            let v = TAU * j as f64 / NV as f64;
            let bump: f64 = waves.iter().map(|&(fu, fv, ph, a)| a * (fu * u + fv * v + ph).sin()).sum();
            let r = 0.35 * (1.0 + bump);
            let ring = 1.0 + r * v.cos();
            positions.push(DVec3::new(ring * u.cos(), ring * u.sin(), r * v.sin()));
        }
    }
    let id = |i: usize, j: usize| ((i % NU) * NV + (j % NV)) as u32;
    let mut triangles = Vec::with_capacity(2 * NU * NV);
    for i in 0..NU {
        for j in 0..NV {
            triangles.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            triangles.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh::new(positions, triangles)
}

/// Points near the surface (random triangle, random barycentrics, offset along the
/// interpolated normal by up to ±`offset`) and their unit normals.
fn near_surface(mesh: &Mesh, offset: f64, seed: u64) -> (Vec<DVec3>, Vec<DVec3>) {
    let normals = mesh.vertex_normals();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..QUERIES)
        .map(|_| {
            let f = rng.random_range(0..mesh.triangles.len());
            let (mut s, mut t): (f64, f64) = (rng.random(), rng.random());
            if s + t > 1.0 {
                (s, t) = (1.0 - s, 1.0 - t);
            }
            let [a, b, c] = mesh.corners(f);
            let [ia, ib, ic] = mesh.triangles[f].map(|k| k as usize);
            let n = ((1.0 - s - t) * normals[ia] + s * normals[ib] + t * normals[ic]).normalize();
            (a + s * (b - a) + t * (c - a) + rng.random_range(-offset..offset) * n, n)
        })
        .unzip()
}

fn bench(c: &mut Criterion) {
    let mesh = torus(7);
    let diag = mesh.bounds().diagonal();
    let bvh = Bvh::from_mesh(&mesh);
    eprintln!(
        "mesh: {} triangles, diagonal {diag:.3}; rayon threads: {}",
        mesh.triangles.len(),
        rayon::current_num_threads()
    );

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
    g.bench_function("closest_points_1M", |b| {
        b.iter(|| bvh.closest_points(black_box(&points), f64::INFINITY))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
