//! Test data shared by the benches: a seeded 500 000-triangle bumpy torus and query points near
//! its surface.

use std::f64::consts::TAU;

use fr_core::Mesh;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Torus resolution: 2 × NU × NV = 500 000 triangles.
pub const NU: usize = 1000;
/// See [`NU`].
pub const NV: usize = 250;
/// Queries per batch.
pub const QUERIES: usize = 1_000_000;

/// A closed torus (R = 1, r = 0.35) with a seeded, periodic bumpy displacement of the tube.
pub fn torus(seed: u64) -> Mesh {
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
pub fn near_surface(mesh: &Mesh, offset: f64, seed: u64) -> (Vec<DVec3>, Vec<DVec3>) {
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
