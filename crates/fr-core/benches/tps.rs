//! Thin-plate spline benchmarks: fit (dense LU of the (K+4)² system) for K = 20 / 100 / 1000
//! control points, and warp of V = 10k / 100k / 1M points for each K, in f64 (`Tps::warp`, what
//! registration uses; bit-identical to the scalar path) and f32 (`Tps::warp_f32`); plus the
//! real case: the ICT face warped by a spline through its 68 landmarks.
//!
//! Seeded synthetic data at face scale: control points in a 150 × 190 × 230 box, displacements
//! up to 5, query points in the same box. The largest cell (K = 1000, V = 1M) takes about 1 s
//! per call on 2 cores, so it runs 10 samples.
//!
//! Run briefly: `cargo bench -p fr-core --bench tps -- --warm-up-time 1 --measurement-time 3`;
//! one cell: `cargo bench -p fr-core --bench tps -- 'warp_f64/K1000_V1000000'`.

use std::hint::black_box;
use std::path::Path;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use fr_core::io;
use fr_core::tps::Tps;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const EXTENT: DVec3 = DVec3::new(150.0, 190.0, 230.0);

fn points(rng: &mut ChaCha8Rng, n: usize) -> Vec<DVec3> {
    (0..n).map(|_| DVec3::new(rng.random(), rng.random(), rng.random()) * EXTENT).collect()
}

fn pair(k: usize) -> (Vec<DVec3>, Vec<DVec3>) {
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + k as u64);
    let src = points(&mut rng, k);
    let dst = src.iter().map(|&p| p + (DVec3::new(rng.random(), rng.random(), rng.random()) - 0.5) * 10.0).collect();
    (src, dst)
}

fn bench(c: &mut Criterion) {
    let ks = [20usize, 100, 1000];
    let vs = [10_000usize, 100_000, 1_000_000];
    let all = points(&mut ChaCha8Rng::seed_from_u64(7), *vs.last().unwrap());
    eprintln!("tps: rayon threads {}", rayon::current_num_threads());

    let mut g = c.benchmark_group("tps_fit");
    g.sample_size(10);
    for &k in &ks {
        let (s, d) = pair(k);
        g.bench_with_input(BenchmarkId::from_parameter(format!("K{k}")), &k, |b, _| b.iter(|| Tps::fit(black_box(&s), black_box(&d), 0.0).unwrap()));
    }
    g.finish();

    for (name, f32) in [("warp_f64", false), ("warp_f32", true)] {
        let mut g = c.benchmark_group(name);
        g.sample_size(10);
        for &k in &ks {
            let (s, d) = pair(k);
            let tps = Tps::fit(&s, &d, 0.0).unwrap();
            for &v in &vs {
                let x = &all[..v];
                // Throughput in point·landmark pairs.
                g.throughput(Throughput::Elements((k * v) as u64));
                g.bench_with_input(BenchmarkId::from_parameter(format!("K{k}_V{v}")), &v, |b, _| {
                    b.iter(|| if f32 { tps.warp_f32(black_box(x)) } else { tps.warp(black_box(x)) })
                });
            }
        }
        g.finish();
    }

    // Real face: the ICT neutral face through its 68 landmarks moved smoothly.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/ict_face");
    let ict = io::read_mesh_default(dir.join("ict_face_neutral.obj")).unwrap();
    let lms = io::read_source_landmarks(dir.join("landmarks.json")).unwrap();
    let s: Vec<DVec3> = lms.iter().map(|l| ict.positions[l.vertex as usize]).collect();
    let d: Vec<DVec3> = s.iter().map(|&p| p + DVec3::new((p.y * 0.1).sin(), (p.x * 0.1).cos(), 0.3 * (p.z * 0.05).sin())).collect();
    let mut g = c.benchmark_group("tps_ict");
    g.sample_size(20);
    g.bench_function("fit_68", |b| b.iter(|| Tps::fit(black_box(&s), black_box(&d), 0.0).unwrap()));
    let tps = Tps::fit(&s, &d, 0.0).unwrap();
    g.throughput(Throughput::Elements(ict.positions.len() as u64));
    g.bench_function("warp_ict_9409", |b| b.iter(|| tps.warp(black_box(&ict.positions))));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
