//! Thin-plate spline in 3-D with the biharmonic kernel φ(r) = r.
//!
//! Given control points pᵢ with displacements dᵢ = qᵢ − pᵢ (i = 1..K), solve
//!
//! ```text
//! ⎡ U − λI  1  P ⎤ ⎡ W ⎤   ⎡ D ⎤
//! ⎢ 1ᵀ      0  0 ⎥ ⎢ a ⎥ = ⎢ 0 ⎥ ,   U_ij = ‖pᵢ − pⱼ‖,  P = [p₁ … p_K]ᵀ (K × 3)
//! ⎣ Pᵀ      0  0 ⎦ ⎣ A ⎦   ⎣ 0 ⎦
//! ```
//!
//! by dense LU ([`crate::lu`], blocked, the (K+4)×(K+4) system, three right-hand sides at once),
//! then move any point by
//!
//! ```text
//! v' = v + Σᵢ Wᵢ ‖v − pᵢ‖ + a + Aᵀ v
//! ```
//!
//! With λ = 0 the spline interpolates: pᵢ ↦ qᵢ exactly. λ > 0 trades interpolation for
//! smoothness (regularised TPS): it minimises `Σ ‖f(pᵢ) − qᵢ‖² + λ·E(f)` with the bending
//! energy `E = −tr(WᵀUW) ≥ 0`. The kernel r is conditionally *negative* definite, hence the
//! minus sign on λ. Factor once with [`Tps::fit`], then [`Tps::warp`] many points.
//!
//! # Evaluation speed and precision
//!
//! [`Tps::warp`] (used by registration) evaluates in `f64` over blocks of [`LANES`] points held
//! as structure of arrays, the landmark loop outside and the lanes inside, so the compiler
//! issues full-width vector square roots (AVX-512 or AVX2, picked at run time, with a portable
//! fallback). Each lane performs exactly the operations of [`Tps::apply`] in the same order
//! (no fused multiply-adds), so the result is bit-identical to the scalar path on every
//! machine and thread count. `Tps::warp_f32` (cargo feature `bench-api`: benchmarks only) evaluates the kernel sum in `f32`, relative to
//! the centroid of the control points (about twice the vector width and a cheaper square
//! root); its deviation from the `f64` path stays below 1e-5 of the extent of the data in the
//! benchmarks (8.8e-4 mm on a 230 mm head at K = 1000, `bench/RESULTS.md`; the unit test bounds
//! it by 1e-4), fine for previews and benchmarks, not used by registration.

use glam::{DMat3, DVec3};
use nalgebra::Matrix3;
use rayon::prelude::*;

use crate::cpu::{Isa, isa};

#[cfg(any(test, feature = "bench-api"))]
mod f32_warp;
use crate::{Error, Result};

/// A fitted thin-plate spline warp.
#[derive(Debug, Clone)]
pub struct Tps {
    centers: Vec<DVec3>,
    weights: Vec<DVec3>,
    /// Constant part of the affine term.
    offset: DVec3,
    /// Linear part of the affine term: displacement += linear * v.
    linear: DMat3,
    /// Centers and weights as structure of arrays, for the vector loops.
    soa: Soa,
}

/// Points evaluated together by the vector loops of [`Tps::warp`] (two AVX-512 `f64` vectors).
pub const LANES: usize = 16;

/// Centers (`c*`) and weights (`w*`) by coordinate.
#[derive(Debug, Clone, Default)]
struct Soa {
    c: [Vec<f64>; 3],
    w: [Vec<f64>; 3],
}

impl Soa {
    fn new(centers: &[DVec3], weights: &[DVec3]) -> Soa {
        let by = |v: &[DVec3], k: usize| v.iter().map(|p| p[k]).collect::<Vec<f64>>();
        Soa { c: [by(centers, 0), by(centers, 1), by(centers, 2)], w: [by(weights, 0), by(weights, 1), by(weights, 2)] }
    }
}

/// Kernel sums of one block in `f64`: `acc[l] += Σᵢ wᵢ ‖p_l − cᵢ‖`, the same operations in the
/// same order as [`Tps::displacement`] (so bit-identical), vectorised across the lanes.
#[inline(always)]
fn block_f64(soa: &Soa, p: &[[f64; LANES]; 3], acc: &mut [[f64; LANES]; 3]) {
    let [cx, cy, cz] = &soa.c;
    let [wx, wy, wz] = &soa.w;
    let n = cx.len().min(cy.len()).min(cz.len()).min(wx.len()).min(wy.len()).min(wz.len());
    let [ax, ay, az] = acc;
    for i in 0..n {
        let (cx, cy, cz, wx, wy, wz) = (cx[i], cy[i], cz[i], wx[i], wy[i], wz[i]);
        for l in 0..LANES {
            let dx = p[0][l] - cx;
            let dy = p[1][l] - cy;
            let dz = p[2][l] - cz;
            let r = ((dx * dx) + (dy * dy) + (dz * dz)).sqrt();
            ax[l] += wx * r;
            ay[l] += wy * r;
            az[l] += wz * r;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::*;
    // SAFETY (both): callers check the features with `is_x86_feature_detected!` first.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn f64_avx512(soa: &Soa, p: &[[f64; LANES]; 3], acc: &mut [[f64; LANES]; 3]) {
        block_f64(soa, p, acc)
    }
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn f64_avx2(soa: &Soa, p: &[[f64; LANES]; 3], acc: &mut [[f64; LANES]; 3]) {
        block_f64(soa, p, acc)
    }
}

fn run_block_f64(isa: Isa, soa: &Soa, p: &[[f64; LANES]; 3], acc: &mut [[f64; LANES]; 3]) {
    match isa {
        // SAFETY: `isa()` detected the features.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { simd::f64_avx512(soa, p, acc) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { simd::f64_avx2(soa, p, acc) },
        _ => block_f64(soa, p, acc),
    }
}

impl Tps {
    /// Fits the spline taking `src[i]` to `dst[i]`. `regularization_abs` is λ in the units of the
    /// kernel (lengths): 0 interpolates. Needs at least 4 control points, not all coplanar, no
    /// two at the same place.
    pub fn fit(src: &[DVec3], dst: &[DVec3], regularization_abs: f64) -> Result<Tps> {
        Tps::fit_weighted(src, dst, &vec![regularization_abs; src.len()])
    }

    /// [`Tps::fit`] with a λ per control point (`regularization_abs[i]`, lengths): the data
    /// term is `Σᵢ ‖f(pᵢ) − qᵢ‖² / λᵢ`, so a point with a small λ is held close to its target
    /// (λ = 0 interpolates it) while the others are approximated.
    pub fn fit_weighted(src: &[DVec3], dst: &[DVec3], regularization_abs: &[f64]) -> Result<Tps> {
        let k = src.len();
        if regularization_abs.len() != k {
            return Err(Error::input("tps", format!("{} source points but {} regularisation weights", k, regularization_abs.len())));
        }
        if dst.len() != k {
            return Err(Error::input("tps", format!("{} source points but {} targets", k, dst.len())));
        }
        if k < 4 {
            return Err(Error::landmarks("tps", format!("needs at least 4 control points, got {k}")));
        }
        if src.iter().chain(dst).any(|p| !p.is_finite()) || !regularization_abs.iter().all(|&l| l >= 0.0 && l.is_finite()) {
            return Err(Error::input("tps", "non-finite control point or regularisation"));
        }
        check_control_points(src, "tps")?;
        let n = k + 4;
        // The symmetric system [K − λI  P; Pᵀ 0] (row-major), right-hand side the displacements.
        let mut s = vec![0.0f64; n * n];
        for i in 0..k {
            for j in (i + 1)..k {
                let r = src[i].distance(src[j]);
                s[i * n + j] = r;
                s[j * n + i] = r;
            }
            s[i * n + i] = -regularization_abs[i];
            s[i * n + k] = 1.0;
            s[k * n + i] = 1.0;
            for c in 0..3 {
                s[i * n + k + 1 + c] = src[i][c];
                s[(k + 1 + c) * n + i] = src[i][c];
            }
        }
        let mut sol = vec![0.0f64; n * 3];
        for i in 0..k {
            let d = dst[i] - src[i];
            sol[i * 3..i * 3 + 3].copy_from_slice(&d.to_array());
        }
        let singular = || Error::numerical("tps", "the TPS system is singular (duplicate or coplanar control points)");
        crate::lu::Lu::factor(s, n).ok_or_else(singular)?.solve_in_place(&mut sol, 3);
        if !sol.iter().all(|v| v.is_finite()) {
            return Err(singular());
        }
        let row = |i: usize| DVec3::new(sol[3 * i], sol[3 * i + 1], sol[3 * i + 2]);
        let weights = (0..k).map(row).collect();
        let offset = row(k);
        // displacement_c += Σ_a A[a][c] v_a  →  linear matrix L with L * v; column a = row(k+1+a).
        let linear = DMat3::from_cols(row(k + 1), row(k + 2), row(k + 3));
        let weights: Vec<DVec3> = weights;
        let soa = Soa::new(src, &weights);
        Ok(Tps { centers: src.to_vec(), weights, offset, linear, soa })
    }

    /// The control points.
    pub fn centers(&self) -> &[DVec3] {
        &self.centers
    }

    /// Displacement of point `v`.
    #[inline]
    pub fn displacement(&self, v: DVec3) -> DVec3 {
        let mut d = self.offset + self.linear * v;
        for (c, w) in self.centers.iter().zip(&self.weights) {
            d += *w * v.distance(*c);
        }
        d
    }

    /// Warped position of `v`.
    #[inline]
    pub fn apply(&self, v: DVec3) -> DVec3 {
        v + self.displacement(v)
    }

    /// Warps every point, in parallel (order preserved). Bit-identical to [`Tps::apply`] per
    /// point, vectorised over blocks of [`LANES`] points (see the module docs).
    pub fn warp(&self, points: &[DVec3]) -> Vec<DVec3> {
        let mut out = vec![DVec3::ZERO; points.len()];
        self.warp_into(points, &mut out);
        out
    }

    /// [`Tps::warp`] into `out` (same length as `points`; panics otherwise), no allocation.
    pub fn warp_into(&self, points: &[DVec3], out: &mut [DVec3]) {
        assert_eq!(points.len(), out.len(), "Tps::warp_into: points and out differ in length");
        let isa = isa();
        out.par_chunks_mut(LANES).zip(points.par_chunks(LANES)).with_min_len(4).for_each(|(o, v)| {
            let mut p = [[0.0f64; LANES]; 3];
            let mut acc = [[0.0f64; LANES]; 3];
            for (l, q) in v.iter().enumerate() {
                let d = self.offset + self.linear * *q;
                for k in 0..3 {
                    p[k][l] = q[k];
                    acc[k][l] = d[k];
                }
            }
            run_block_f64(isa, &self.soa, &p, &mut acc);
            for (l, (q, w)) in v.iter().zip(o.iter_mut()).enumerate() {
                *w = *q + DVec3::new(acc[0][l], acc[1][l], acc[2][l]);
            }
        });
    }

    /// Jacobian ∂v'/∂v of the warp at `v` (identity + Σ Wᵢ (v − pᵢ)ᵀ / ‖v − pᵢ‖ + Aᵀ).
    pub fn jacobian(&self, v: DVec3) -> DMat3 {
        let mut j = DMat3::IDENTITY + self.linear;
        for (c, w) in self.centers.iter().zip(&self.weights) {
            let e = v - *c;
            let r = e.length();
            if r > 0.0 {
                let g = e / r;
                j += DMat3::from_cols(*w * g.x, *w * g.y, *w * g.z);
            }
        }
        j
    }

    /// Jacobians at every point, in parallel.
    pub fn jacobians(&self, points: &[DVec3]) -> Vec<DMat3> {
        points.par_iter().with_min_len(64).map(|&v| self.jacobian(v)).collect()
    }

    /// Bending energy E = −Σᵢⱼ Wᵢ·Wⱼ ‖pᵢ − pⱼ‖ (≥ 0).
    pub fn bending(&self) -> f64 {
        let mut e = 0.0;
        for i in 0..self.centers.len() {
            for j in 0..self.centers.len() {
                e += self.weights[i].dot(self.weights[j]) * self.centers[i].distance(self.centers[j]);
            }
        }
        -e
    }
}

/// Control points must span 3-D (the affine part) and be distinct; `what` names them in errors.
pub fn check_control_points(src: &[DVec3], what: &str) -> Result<()> {
    let c = src.iter().copied().sum::<DVec3>() / src.len() as f64;
    let mut cov = Matrix3::<f64>::zeros();
    for p in src {
        let e = *p - c;
        cov += nalgebra::Vector3::new(e.x, e.y, e.z) * nalgebra::RowVector3::new(e.x, e.y, e.z);
    }
    let ev = cov.symmetric_eigenvalues();
    let (lo, hi) = (ev.min(), ev.max());
    if !(hi > 0.0) || lo <= 1e-12 * hi {
        return Err(Error::landmarks(what, "points are collinear or coplanar: the TPS's affine part is undetermined"));
    }
    let mut sorted: Vec<[u64; 3]> = src.iter().map(|p| p.to_array().map(f64::to_bits)).collect();
    sorted.sort_unstable();
    if sorted.windows(2).any(|w| w[0] == w[1]) {
        return Err(Error::landmarks(what, "two points coincide: the TPS system is singular"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_points(rng: &mut impl Rng, n: usize) -> Vec<DVec3> {
        (0..n).map(|_| DVec3::new(rng.random(), rng.random(), rng.random()) * 10.0).collect()
    }

    #[test]
    fn interpolates_its_control_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for k in [4, 5, 20, 68, 200] {
            let src = random_points(&mut rng, k);
            let dst: Vec<DVec3> = src.iter().map(|&p| p + DVec3::new(rng.random(), rng.random(), rng.random())).collect();
            let tps = Tps::fit(&src, &dst, 0.0).unwrap();
            for (p, q) in src.iter().zip(&dst) {
                assert!(tps.apply(*p).distance(*q) < 1e-9, "K={k}");
            }
        }
    }

    #[test]
    fn reproduces_affine_maps_exactly() {
        // An affine displacement field has zero bending: W = 0 and the map is reproduced everywhere.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let src = random_points(&mut rng, 30);
        let m = DMat3::from_cols(DVec3::new(1.1, 0.1, 0.0), DVec3::new(-0.2, 0.9, 0.05), DVec3::new(0.0, 0.3, 1.2));
        let t = DVec3::new(3.0, -1.0, 2.0);
        let dst: Vec<DVec3> = src.iter().map(|&p| m * p + t).collect();
        let tps = Tps::fit(&src, &dst, 0.5).unwrap();
        let v = DVec3::new(-4.0, 20.0, 7.0);
        assert!(tps.apply(v).distance(m * v + t) < 1e-9);
        assert!((tps.jacobian(v) - m).to_cols_array().iter().all(|e| e.abs() < 1e-9));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let src = random_points(&mut rng, 25);
        let dst: Vec<DVec3> = src.iter().map(|&p| p + DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let tps = Tps::fit(&src, &dst, 0.0).unwrap();
        let v = DVec3::new(4.2, 5.1, 3.3);
        let h = 1e-6;
        let j = tps.jacobian(v);
        for a in 0..3 {
            let mut e = DVec3::ZERO;
            e[a] = h;
            let fd = (tps.apply(v + e) - tps.apply(v - e)) / (2.0 * h);
            assert!((fd - j.col(a)).length() < 1e-6, "column {a}: {fd} vs {}", j.col(a));
        }
        // Batch warp equals single evaluation.
        let pts = random_points(&mut rng, 100);
        let w = tps.warp(&pts);
        assert!(pts.iter().zip(&w).all(|(p, q)| tps.apply(*p) == *q));
    }

    #[test]
    fn vector_paths_match_the_scalar_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Face-like scale (~200 mm), a 1000-landmark spline, a point count that is not a
        // multiple of the lane count.
        let src: Vec<DVec3> = random_points(&mut rng, 1000).iter().map(|p| *p * 20.0 - DVec3::splat(100.0)).collect();
        let dst: Vec<DVec3> = src.iter().map(|&p| p + DVec3::new(rng.random(), rng.random(), rng.random()) * 3.0).collect();
        let tps = Tps::fit(&src, &dst, 0.0).unwrap();
        let pts: Vec<DVec3> = (0..1237).map(|_| DVec3::new(rng.random(), rng.random(), rng.random()) * 240.0 - DVec3::splat(120.0)).collect();
        let w = tps.warp(&pts);
        assert!(pts.iter().zip(&w).all(|(p, q)| tps.apply(*p) == *q), "warp is not bit-identical to apply");
        // Every instruction-set variant gives the same bits.
        let mut p = [[0.0; LANES]; 3];
        for l in 0..LANES {
            for k in 0..3 {
                p[k][l] = pts[l][k];
            }
        }
        let (mut a, mut b) = ([[1.0; LANES]; 3], [[1.0; LANES]; 3]);
        block_f64(&tps.soa, &p, &mut a);
        run_block_f64(isa(), &tps.soa, &p, &mut b);
        assert_eq!(a, b);
        // f32 evaluation: small deviation relative to the extent (240 mm).
        let f = tps.warp_f32(&pts);
        let dev = w.iter().zip(&f).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
        assert!(dev < 240.0 * 1e-4, "f32 deviation {dev}");
        assert!(dev > 0.0, "f32 path suspiciously exact");
    }

    #[test]
    fn regularisation_trades_fit_for_smoothness() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let src = random_points(&mut rng, 80);
        let dst: Vec<DVec3> = src.iter().map(|&p| p + DVec3::new(rng.random(), rng.random(), rng.random())).collect();
        let (mut prev_e, mut prev_r) = (f64::INFINITY, -1.0);
        for lambda in [0.0, 0.1, 1.0, 10.0, 100.0] {
            let tps = Tps::fit(&src, &dst, lambda).unwrap();
            let e = tps.bending();
            let r: f64 = src.iter().zip(&dst).map(|(p, q)| tps.apply(*p).distance_squared(*q)).sum();
            assert!(e >= 0.0 && e < prev_e, "bending must fall as λ grows: {e} after {prev_e}");
            assert!(r > prev_r, "residual must grow as λ grows");
            (prev_e, prev_r) = (e, r);
        }
    }

    #[test]
    fn hand_computed_translation() {
        let src = [DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z];
        let dst: Vec<DVec3> = src.iter().map(|&p| p + DVec3::new(0.0, 0.0, 2.0)).collect();
        let tps = Tps::fit(&src, &dst, 0.0).unwrap();
        assert!(tps.apply(DVec3::splat(5.0)).distance(DVec3::new(5.0, 5.0, 7.0)) < 1e-12);
    }

    #[test]
    fn rejects_degenerate_control_points() {
        let flat = [DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::new(1.0, 1.0, 0.0), DVec3::new(2.0, 0.5, 0.0)];
        assert!(Tps::fit(&flat, &flat, 0.0).unwrap_err().to_string().contains("coplanar"));
        let dup = [DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z, DVec3::X];
        assert!(Tps::fit(&dup, &dup, 0.0).unwrap_err().to_string().contains("coincide"));
        assert!(Tps::fit(&dup[..3], &dup[..3], 0.0).is_err());
    }
}
