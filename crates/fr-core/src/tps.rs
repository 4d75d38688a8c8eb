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
//! by dense LU (the (K+4)×(K+4) system, three right-hand sides at once), then move any point by
//!
//! ```text
//! v' = v + Σᵢ Wᵢ ‖v − pᵢ‖ + a + Aᵀ v
//! ```
//!
//! With λ = 0 the spline interpolates: pᵢ ↦ qᵢ exactly. λ > 0 trades interpolation for
//! smoothness (regularised TPS): it minimises `Σ ‖f(pᵢ) − qᵢ‖² + λ·E(f)` with the bending
//! energy `E = −tr(WᵀUW) ≥ 0`. The kernel r is conditionally *negative* definite, hence the
//! minus sign on λ. Factor once with [`Tps::fit`], then [`Tps::warp`] many points.

use glam::{DMat3, DVec3};
use nalgebra::{DMatrix, Matrix3};
use rayon::prelude::*;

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
}

impl Tps {
    /// Fits the spline taking `src[i]` to `dst[i]`. `regularization_abs` is λ in the units of the
    /// kernel (lengths): 0 interpolates. Needs at least 4 control points, not all coplanar, no
    /// two at the same place.
    pub fn fit(src: &[DVec3], dst: &[DVec3], regularization_abs: f64) -> Result<Tps> {
        let k = src.len();
        if dst.len() != k {
            return Err(Error::input("tps", format!("{} source points but {} targets", k, dst.len())));
        }
        if k < 4 {
            return Err(Error::landmarks("tps", format!("needs at least 4 control points, got {k}")));
        }
        if src.iter().chain(dst).any(|p| !p.is_finite()) || !(regularization_abs >= 0.0) {
            return Err(Error::input("tps", "non-finite control point or regularisation"));
        }
        check_control_points(src, "tps")?;
        let n = k + 4;
        let mut s = DMatrix::<f64>::zeros(n, n);
        for i in 0..k {
            for j in (i + 1)..k {
                let r = src[i].distance(src[j]);
                s[(i, j)] = r;
                s[(j, i)] = r;
            }
            s[(i, i)] = -regularization_abs;
            s[(i, k)] = 1.0;
            s[(k, i)] = 1.0;
            for c in 0..3 {
                s[(i, k + 1 + c)] = src[i][c];
                s[(k + 1 + c, i)] = src[i][c];
            }
        }
        let mut rhs = DMatrix::<f64>::zeros(n, 3);
        for i in 0..k {
            let d = dst[i] - src[i];
            for c in 0..3 {
                rhs[(i, c)] = d[c];
            }
        }
        let lu = s.lu();
        let sol = lu
            .solve(&rhs)
            .filter(|m| m.iter().all(|v| v.is_finite()))
            .ok_or_else(|| Error::numerical("tps", "the TPS system is singular (duplicate or coplanar control points)"))?;
        let row = |i: usize| DVec3::new(sol[(i, 0)], sol[(i, 1)], sol[(i, 2)]);
        let weights = (0..k).map(row).collect();
        let offset = row(k);
        // displacement_c += Σ_a A[a][c] v_a  →  linear matrix L with L * v; column a = row(k+1+a).
        let linear = DMat3::from_cols(row(k + 1), row(k + 2), row(k + 3));
        Ok(Tps { centers: src.to_vec(), weights, offset, linear })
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

    /// Warps every point, in parallel (order preserved).
    pub fn warp(&self, points: &[DVec3]) -> Vec<DVec3> {
        points.par_iter().with_min_len(64).map(|&v| self.apply(v)).collect()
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
