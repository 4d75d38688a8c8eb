//! Rigid and similarity fits by SVD (Kabsch; Umeyama with scale).
//!
//! Given pairs (pᵢ, qᵢ) and weights wᵢ, find s, R, t minimising
//!
//! ```text
//! e(s, R, t) = Σ wᵢ ‖s R pᵢ + t − qᵢ‖²,   R ∈ SO(3) (never a reflection), s > 0
//! ```
//!
//! With centred point sets p̄ᵢ, q̄ᵢ and covariance Σ = Σ wᵢ q̄ᵢ p̄ᵢᵀ = U D Vᵀ, the minimiser is
//! R = U diag(1, 1, sign det(U Vᵀ)) Vᵀ, s = tr(D S) / Σ wᵢ‖p̄ᵢ‖² (Umeyama 1991) or s = 1 (Kabsch),
//! t = q̄ − s R p̄.

use glam::{DMat3, DMat4, DVec3};
use nalgebra::Matrix3;

use crate::{Error, Result};

/// A similarity transform `x ↦ scale · rotation · x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Proper rotation (det = +1).
    pub rotation: DMat3,
    /// Translation, in the destination's units.
    pub translation: DVec3,
    /// Uniform scale (> 0); 1 for a rigid transform.
    pub scale: f64,
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity::IDENTITY
    }
}

impl Similarity {
    /// The identity transform.
    pub const IDENTITY: Similarity = Similarity { rotation: DMat3::IDENTITY, translation: DVec3::ZERO, scale: 1.0 };

    /// Applies the transform to a point.
    #[inline]
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Applies the transform to a direction (rotation only, no scale).
    #[inline]
    pub fn rotate(&self, v: DVec3) -> DVec3 {
        self.rotation * v
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn then_after(&self, other: &Similarity) -> Similarity {
        Similarity { rotation: self.rotation * other.rotation, translation: self.apply(other.translation), scale: self.scale * other.scale }
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Similarity {
        let rt = self.rotation.transpose();
        let s = 1.0 / self.scale;
        Similarity { rotation: rt, translation: -s * (rt * self.translation), scale: s }
    }

    /// As a 4×4 homogeneous matrix.
    pub fn to_mat4(&self) -> DMat4 {
        let m = self.rotation * self.scale;
        DMat4::from_cols(m.x_axis.extend(0.0), m.y_axis.extend(0.0), m.z_axis.extend(0.0), self.translation.extend(1.0))
    }

    /// Row-major 4×4 matrix, as written in reports.
    pub fn to_rows(&self) -> [[f64; 4]; 4] {
        self.to_mat4().transpose().to_cols_array_2d()
    }

    /// Rotation angle in radians.
    pub fn angle(&self) -> f64 {
        ((self.rotation.x_axis.x + self.rotation.y_axis.y + self.rotation.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0).acos()
    }
}

/// Rigid fit (scale fixed at 1) of `src` onto `dst`; `weights` are optional per-pair weights ≥ 0.
pub fn kabsch(src: &[DVec3], dst: &[DVec3], weights: Option<&[f64]>) -> Result<Similarity> {
    fit(src, dst, weights, false)
}

/// Similarity fit (rotation, translation and scale) of `src` onto `dst`.
pub fn umeyama(src: &[DVec3], dst: &[DVec3], weights: Option<&[f64]>) -> Result<Similarity> {
    fit(src, dst, weights, true)
}

fn fit(src: &[DVec3], dst: &[DVec3], weights: Option<&[f64]>, with_scale: bool) -> Result<Similarity> {
    if src.len() != dst.len() || weights.is_some_and(|w| w.len() != src.len()) {
        return Err(Error::input("rigid fit", "point and weight counts differ"));
    }
    if src.len() < 3 {
        return Err(Error::input("rigid fit", format!("needs at least 3 point pairs, got {}", src.len())));
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let (mut wsum, mut cp, mut cq) = (0.0, DVec3::ZERO, DVec3::ZERO);
    for i in 0..src.len() {
        wsum += w(i);
        cp += w(i) * src[i];
        cq += w(i) * dst[i];
    }
    if !(wsum > 0.0) || !cp.is_finite() || !cq.is_finite() {
        return Err(Error::input("rigid fit", "weights sum to zero or points are not finite"));
    }
    cp /= wsum;
    cq /= wsum;
    let mut cov = Matrix3::<f64>::zeros();
    let mut var_p = 0.0;
    for i in 0..src.len() {
        let (a, b) = (src[i] - cp, dst[i] - cq);
        var_p += w(i) * a.length_squared();
        cov += w(i) * nalgebra::Vector3::new(b.x, b.y, b.z) * nalgebra::RowVector3::new(a.x, a.y, a.z);
    }
    if !(var_p > 0.0) {
        return Err(Error::input("rigid fit", "source points all coincide"));
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(Error::numerical("rigid fit", "SVD did not converge"));
    };
    let d = if (u * vt).determinant() < 0.0 { -1.0 } else { 1.0 };
    let s_diag = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, d));
    let r = u * s_diag * vt;
    let scale = if with_scale {
        let sv = svd.singular_values;
        (sv[0] + sv[1] + d * sv[2]) / var_p
    } else {
        1.0
    };
    if !(scale > 0.0) || !scale.is_finite() {
        return Err(Error::numerical("rigid fit", "degenerate correspondences (non-positive scale)"));
    }
    let rotation =
        DMat3::from_cols(DVec3::new(r[(0, 0)], r[(1, 0)], r[(2, 0)]), DVec3::new(r[(0, 1)], r[(1, 1)], r[(2, 1)]), DVec3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]));
    Ok(Similarity { rotation, translation: cq - scale * (rotation * cp), scale })
}

impl serde::Serialize for Similarity {
    /// Written as `{"scale", "rotation" (row-major 3×3), "translation", "matrix" (row-major 4×4)}`.
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let r = self.rotation.transpose().to_cols_array_2d();
        let mut st = s.serialize_struct("Similarity", 4)?;
        st.serialize_field("scale", &self.scale)?;
        st.serialize_field("rotation", &r)?;
        st.serialize_field("translation", &self.translation.to_array())?;
        st.serialize_field("matrix", &self.to_rows())?;
        st.end()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A uniformly random rotation (from a random unit quaternion).
    pub(crate) fn random_rotation(rng: &mut impl Rng) -> DMat3 {
        loop {
            let q = glam::DVec4::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let l = q.length();
            if l > 0.1 && l <= 1.0 {
                let q = q / l;
                return DMat3::from_quat(glam::DQuat::from_xyzw(q.x, q.y, q.z, q.w));
            }
        }
    }

    #[test]
    fn recovers_random_similarities() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let n = rng.random_range(3..60);
            let src: Vec<DVec3> = (0..n).map(|_| DVec3::new(rng.random(), rng.random(), rng.random()) * 10.0).collect();
            let truth = Similarity {
                rotation: random_rotation(&mut rng),
                translation: DVec3::new(rng.random(), rng.random(), rng.random()) * 100.0,
                scale: rng.random_range(0.01..100.0),
            };
            let dst: Vec<DVec3> = src.iter().map(|&p| truth.apply(p)).collect();
            let fit = umeyama(&src, &dst, None).unwrap();
            assert!((fit.scale / truth.scale - 1.0).abs() < 1e-9);
            assert!((fit.rotation - truth.rotation).abs().to_cols_array().iter().all(|&e| e < 1e-8));
            assert!(fit.rotation.determinant() > 0.0);
            for (&p, &q) in src.iter().zip(&dst) {
                assert!((fit.apply(p) - q).length() < 1e-7 * truth.scale.max(1.0) * 10.0);
            }
            let rigid_truth = Similarity { scale: 1.0, ..truth };
            let dst: Vec<DVec3> = src.iter().map(|&p| rigid_truth.apply(p)).collect();
            let fit = kabsch(&src, &dst, None).unwrap();
            assert_eq!(fit.scale, 1.0);
            assert!((fit.translation - truth.translation).length() < 1e-8);
        }
    }

    #[test]
    fn never_returns_a_reflection() {
        // A mirrored point set: the best proper rotation is returned, not the reflection.
        let src = [DVec3::X, DVec3::Y, DVec3::Z, DVec3::new(1.0, 1.0, 0.3)];
        let dst: Vec<DVec3> = src.iter().map(|p| DVec3::new(-p.x, p.y, p.z)).collect();
        let fit = kabsch(&src, &dst, None).unwrap();
        assert!((fit.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn hand_computed_quarter_turn() {
        let src = [DVec3::ZERO, DVec3::X, DVec3::Y];
        let dst = [DVec3::new(1.0, 0.0, 0.0), DVec3::new(1.0, 2.0, 0.0), DVec3::new(-1.0, 0.0, 0.0)];
        let fit = umeyama(&src, &dst, None).unwrap();
        assert!((fit.scale - 2.0).abs() < 1e-12);
        assert!((fit.apply(DVec3::X) - DVec3::new(1.0, 2.0, 0.0)).length() < 1e-12);
        assert!((fit.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let inv = fit.inverse();
        assert!((inv.apply(fit.apply(DVec3::new(0.3, -2.0, 5.0))) - DVec3::new(0.3, -2.0, 5.0)).length() < 1e-12);
    }

    #[test]
    fn rejects_degenerate_input() {
        assert!(kabsch(&[DVec3::ZERO; 2], &[DVec3::ZERO; 2], None).is_err());
        assert!(umeyama(&[DVec3::ONE; 4], &[DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z], None).is_err());
    }
}
