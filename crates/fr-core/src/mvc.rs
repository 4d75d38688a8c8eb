//! Mean value coordinates (Floater 2003) of a region's interior vertices with respect to its
//! boundary loop.
//!
//! For a point x inside a polygon v₀ … v_{n−1}, with sᵢ = vᵢ − x, rᵢ = ‖sᵢ‖ and αᵢ the *signed*
//! angle between sᵢ and sᵢ₊₁,
//!
//! ```text
//! wᵢ = (tan(αᵢ₋₁/2) + tan(αᵢ/2)) / rᵢ,      λᵢ = wᵢ / Σⱼ wⱼ
//! ```
//!
//! λ sums to one and reproduces linear functions (linear precision); on a convex (or
//! star-shaped from x) polygon every λᵢ is positive, elsewhere some may be negative, which
//! [`MvcRegion`] counts and reports.
//!
//! A face region is curved, so each region is first projected onto its best-fit plane (PCA of
//! its boundary and interior vertices), and the coordinates are computed in that plane.
//! fr applies them to boundary *displacements* (not positions): an interior vertex moves by
//! `Σᵢ λᵢ dᵢ`, so the rest pose (all dᵢ = 0) is reproduced exactly, whatever the projection.

use glam::{DVec2, DVec3};
use nalgebra::Matrix3;
use rayon::prelude::*;
use serde::Serialize;

use crate::{Error, Result};

/// Mean value coordinates of `x` with respect to the closed polygon `poly` (signed angles, so
/// valid for any simple polygon, convex or not). A point on a vertex or an edge gets that vertex's
/// or that edge's linear coordinates. Errors on fewer than 3 vertices or non-finite input.
pub fn mean_value_coordinates(x: DVec2, poly: &[DVec2]) -> Result<Vec<f64>> {
    let n = poly.len();
    if n < 3 {
        return Err(Error::input("mvc", format!("a boundary loop needs at least 3 vertices, got {n}")));
    }
    if !x.is_finite() || poly.iter().any(|p| !p.is_finite()) {
        return Err(Error::input("mvc", "non-finite point or boundary vertex"));
    }
    let s: Vec<DVec2> = poly.iter().map(|&v| v - x).collect();
    let r: Vec<f64> = s.iter().map(|v| v.length()).collect();
    let scale = r.iter().cloned().fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let eps = 1e-12 * scale;
    let mut w = vec![0.0; n];
    // On a vertex or an edge: linear interpolation there.
    for i in 0..n {
        if r[i] <= eps {
            w[i] = 1.0;
            return Ok(w);
        }
    }
    let mut t = vec![0.0; n]; // tan(αᵢ/2)
    for i in 0..n {
        let j = (i + 1) % n;
        let a = s[i].perp_dot(s[j]); // 2 × signed area
        let d = s[i].dot(s[j]);
        let rr = r[i] * r[j];
        if a.abs() <= 1e-12 * rr && d < 0.0 {
            // x lies on edge (i, j).
            let len = r[i] + r[j];
            w[i] = r[j] / len;
            w[j] = r[i] / len;
            return Ok(w);
        }
        // tan(α/2) = sin α / (1 + cos α) = a / (rr + d); use the other form near α = ±π.
        t[i] = if rr + d > 1e-3 * rr { a / (rr + d) } else { (rr - d) / a };
    }
    let mut sum = 0.0;
    for i in 0..n {
        let prev = (i + n - 1) % n;
        w[i] = (t[prev] + t[i]) / r[i];
        sum += w[i];
    }
    if !(sum.abs() > 0.0) || !sum.is_finite() {
        return Err(Error::numerical("mvc", "mean value weights sum to zero (the point is not enclosed by the loop)"));
    }
    for v in &mut w {
        *v /= sum;
    }
    Ok(w)
}

/// Mean value coordinates of a point with respect to a *spatial* (non-planar) loop, with the
/// 3-D angles between consecutive spokes (Floater's surface form): always positive, summing to
/// one, linear precision only when loop and point are coplanar. Used where a region's planar
/// projection folds (the point projects outside the projected loop).
pub fn mean_value_coordinates_3d(x: DVec3, poly: &[DVec3]) -> Result<Vec<f64>> {
    let n = poly.len();
    if n < 3 {
        return Err(Error::input("mvc", format!("a boundary loop needs at least 3 vertices, got {n}")));
    }
    let s: Vec<DVec3> = poly.iter().map(|&v| v - x).collect();
    let r: Vec<f64> = s.iter().map(|v| v.length()).collect();
    let mut w = vec![0.0; n];
    if let Some(i) = r.iter().position(|&ri| ri <= 1e-12 * r.iter().cloned().fold(0.0, f64::max)) {
        w[i] = 1.0;
        return Ok(w);
    }
    let t: Vec<f64> = (0..n)
        .map(|i| {
            let j = (i + 1) % n;
            let c = s[i].cross(s[j]).length();
            let d = s[i].dot(s[j]);
            let rr = r[i] * r[j];
            if rr + d > 1e-3 * rr { c / (rr + d) } else { (rr - d) / c.max(f64::MIN_POSITIVE) }
        })
        .collect();
    let mut sum = 0.0;
    for i in 0..n {
        w[i] = (t[(i + n - 1) % n] + t[i]) / r[i];
        sum += w[i];
    }
    if !(sum > 0.0) || !sum.is_finite() {
        return Err(Error::numerical("mvc", "spatial mean value weights are degenerate"));
    }
    for v in &mut w {
        *v /= sum;
    }
    Ok(w)
}

/// Winding number of the closed polygon `poly` around `x` (0 outside, ±1 inside a simple polygon).
pub fn winding_number(x: DVec2, poly: &[DVec2]) -> i32 {
    let n = poly.len();
    let mut total = 0.0;
    for i in 0..n {
        let a = poly[i] - x;
        let b = poly[(i + 1) % n] - x;
        total += a.perp_dot(b).atan2(a.dot(b));
    }
    (total / std::f64::consts::TAU).round() as i32
}

/// What the coordinates of one region look like.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct MvcReport {
    /// Boundary loop length.
    pub boundary_vertices: usize,
    /// Interior vertices.
    pub interior_vertices: usize,
    /// Interior vertices with at least one negative weight (the projected loop is not
    /// star-shaped from them).
    pub negative_weight_vertices: usize,
    /// The smallest weight of any interior vertex (negative when some are).
    pub min_weight: f64,
    /// Interior vertices whose projection onto the region's plane falls outside the projected
    /// loop (winding number 0): the region is too curved for one plane there.
    pub outside_projection: usize,
}

/// Mean value coordinates of a region's interior vertices with respect to its boundary loop,
/// computed in the region's best-fit plane.
#[derive(Debug, Clone)]
pub struct MvcRegion {
    /// Boundary loop (ordered vertex ids).
    pub boundary: Vec<u32>,
    /// Interior vertex ids.
    pub interior: Vec<u32>,
    /// `weights[k * boundary.len() + j]`: weight of boundary vertex j for interior vertex k.
    pub weights: Vec<f64>,
    /// Negative weights and projection problems.
    pub report: MvcReport,
}

impl MvcRegion {
    /// Computes the coordinates of `interior` w.r.t. `boundary` on `positions` (the rest pose).
    /// `what` names the region in errors.
    pub fn new(positions: &[DVec3], boundary: &[u32], interior: &[u32], what: &str) -> Result<MvcRegion> {
        MvcRegion::with_normal(positions, boundary, interior, None, what)
    }

    /// As [`MvcRegion::new`], projecting along `normal` (e.g. the region's mean surface normal)
    /// instead of the best-fit plane's normal; a zero or non-finite normal falls back to the
    /// best-fit plane.
    pub fn with_normal(positions: &[DVec3], boundary: &[u32], interior: &[u32], normal: Option<DVec3>, what: &str) -> Result<MvcRegion> {
        let n = positions.len();
        if let Some(&v) = boundary.iter().chain(interior).find(|&&v| v as usize >= n) {
            return Err(Error::InvalidRegions { what: what.into(), message: format!("vertex {v} is out of range ({n} vertices)") });
        }
        if boundary.len() < 3 {
            return Err(Error::InvalidRegions { what: what.into(), message: format!("the boundary loop has {} vertices, at least 3 needed", boundary.len()) });
        }
        let pts: Vec<DVec3> = boundary.iter().chain(interior).map(|&v| positions[v as usize]).collect();
        let (center, mut e1, mut e2) = best_fit_plane(&pts);
        if let Some(n) = normal.filter(|n| n.is_finite() && n.length() > 0.0).map(DVec3::normalize) {
            // In-plane axes orthogonal to the given normal.
            e1 = (e1 - n * e1.dot(n)).try_normalize().unwrap_or_else(|| n.any_orthonormal_vector());
            e2 = n.cross(e1);
        }
        let project = |p: DVec3| DVec2::new((p - center).dot(e1), (p - center).dot(e2));
        let poly: Vec<DVec2> = boundary.iter().map(|&v| project(positions[v as usize])).collect();
        let rows: Vec<Result<(Vec<f64>, bool)>> = interior
            .par_iter()
            .with_min_len(16)
            .map(|&v| {
                let x = project(positions[v as usize]);
                let outside = winding_number(x, &poly) == 0;
                let w = if outside {
                    let lp: Vec<DVec3> = boundary.iter().map(|&b| positions[b as usize]).collect();
                    mean_value_coordinates_3d(positions[v as usize], &lp)
                } else {
                    mean_value_coordinates(x, &poly)
                };
                let w = w.map_err(|e| Error::InvalidRegions { what: what.into(), message: format!("interior vertex {v}: {e}") })?;
                Ok((w, outside))
            })
            .collect();
        let mut weights = Vec::with_capacity(interior.len() * boundary.len());
        let mut report = MvcReport { boundary_vertices: boundary.len(), interior_vertices: interior.len(), min_weight: f64::INFINITY, ..Default::default() };
        for row in rows {
            let (w, outside) = row?;
            let m = w.iter().cloned().fold(f64::INFINITY, f64::min);
            report.min_weight = report.min_weight.min(m);
            if m < 0.0 {
                report.negative_weight_vertices += 1;
            }
            if outside {
                report.outside_projection += 1;
            }
            weights.extend_from_slice(&w);
        }
        if interior.is_empty() {
            report.min_weight = 0.0;
        }
        Ok(MvcRegion { boundary: boundary.to_vec(), interior: interior.to_vec(), weights, report })
    }

    /// Weights of interior vertex `k` (one per boundary vertex, summing to 1).
    pub fn row(&self, k: usize) -> &[f64] {
        let b = self.boundary.len();
        &self.weights[k * b..(k + 1) * b]
    }

    /// Sets every interior vertex's displacement to the MVC blend of the boundary displacements
    /// read from `displacements` (indexed by vertex id; boundary entries are read, interior
    /// entries written).
    pub fn apply(&self, displacements: &mut [DVec3]) {
        let bd: Vec<DVec3> = self.boundary.iter().map(|&v| displacements[v as usize]).collect();
        let out: Vec<DVec3> = (0..self.interior.len())
            .into_par_iter()
            .with_min_len(64)
            .map(|k| self.row(k).iter().zip(&bd).fold(DVec3::ZERO, |acc, (w, d)| acc + *w * *d))
            .collect();
        for (&v, d) in self.interior.iter().zip(out) {
            displacements[v as usize] = d;
        }
    }
}

/// Centroid and two orthonormal in-plane axes of the least-squares plane through `pts`.
pub fn best_fit_plane(pts: &[DVec3]) -> (DVec3, DVec3, DVec3) {
    let c = pts.iter().copied().sum::<DVec3>() / pts.len().max(1) as f64;
    let mut cov = Matrix3::<f64>::zeros();
    for p in pts {
        let e = *p - c;
        let v = nalgebra::Vector3::new(e.x, e.y, e.z);
        cov += v * v.transpose();
    }
    let eig = cov.symmetric_eigen();
    // Sort eigenvectors by eigenvalue, largest first.
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let col = |i: usize| {
        let v = eig.eigenvectors.column(i);
        DVec3::new(v[0], v[1], v[2])
    };
    let e1 = col(idx[0]).normalize_or(DVec3::X);
    let n = col(idx[2]);
    let e2 = n.cross(e1).normalize_or(DVec3::Y);
    (c, e1, e2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A star-shaped (from its centre), generally non-convex polygon.
    fn star_polygon(radii: &[f64]) -> Vec<DVec2> {
        let n = radii.len();
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                DVec2::new(a.cos(), a.sin()) * radii[i]
            })
            .collect()
    }

    proptest! {
        #[test]
        fn weights_sum_to_one_and_reproduce_linear_functions(
            radii in proptest::collection::vec(0.5f64..2.0, 3..24),
            fx in -0.3f64..0.3, fy in -0.3f64..0.3,
            a in -5.0f64..5.0, b in -5.0f64..5.0, c in -5.0f64..5.0,
        ) {
            let poly = star_polygon(&radii);
            let x = DVec2::new(fx, fy) * radii.iter().cloned().fold(f64::INFINITY, f64::min);
            let w = mean_value_coordinates(x, &poly).unwrap();
            let sum: f64 = w.iter().sum();
            prop_assert!((sum - 1.0).abs() < 1e-9, "sum {sum}");
            // Linear precision: Σ λᵢ vᵢ = x and Σ λᵢ f(vᵢ) = f(x) for affine f.
            let p = poly.iter().zip(&w).fold(DVec2::ZERO, |acc, (v, l)| acc + *l * *v);
            prop_assert!(p.distance(x) < 1e-9, "{p} vs {x}");
            let f = |v: DVec2| a * v.x + b * v.y + c;
            let fi: f64 = poly.iter().zip(&w).map(|(v, l)| l * f(*v)).sum();
            prop_assert!((fi - f(x)).abs() < 1e-9);
        }

        #[test]
        fn planar_region_reproduces_linear_displacements_and_the_rest_pose(
            radii in proptest::collection::vec(0.5f64..2.0, 5..20),
            tilt in 0.0f64..1.2,
            m in proptest::collection::vec(-1.0f64..1.0, 12),
        ) {
            // A planar region in 3-D (tilted plane), boundary a star polygon, interior a grid.
            let poly = star_polygon(&radii);
            // Keep the interior grid inside the polygon: within the distance from the centre to
            // the nearest edge.
            let rmin = (0..poly.len())
                .map(|i| {
                    let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
                    let t = (-a).dot(b - a) / (b - a).length_squared();
                    (a + (b - a) * t.clamp(0.0, 1.0)).length()
                })
                .fold(f64::INFINITY, f64::min)
                / (0.6 * 2f64.sqrt() * 1.05);
            let (e1, e2) = (DVec3::X, DVec3::new(0.0, tilt.cos(), tilt.sin()));
            let mut positions: Vec<DVec3> = poly.iter().map(|p| 5.0 * DVec3::ONE + p.x * e1 + p.y * e2).collect();
            let boundary: Vec<u32> = (0..positions.len() as u32).collect();
            let mut interior = Vec::new();
            for i in -3i32..=3 {
                for j in -3i32..=3 {
                    let q = DVec2::new(i as f64, j as f64) * 0.2 * rmin;
                    interior.push(positions.len() as u32);
                    positions.push(5.0 * DVec3::ONE + q.x * e1 + q.y * e2);
                }
            }
            let r = MvcRegion::new(&positions, &boundary, &interior, "test").unwrap();
            prop_assert_eq!(r.report.outside_projection, 0);
            for k in 0..interior.len() {
                prop_assert!((r.row(k).iter().sum::<f64>() - 1.0).abs() < 1e-9);
            }
            // Rest pose: zero boundary displacement → zero interior displacement, exactly.
            let mut d = vec![DVec3::splat(7.0); positions.len()];
            for &b in &boundary { d[b as usize] = DVec3::ZERO; }
            r.apply(&mut d);
            prop_assert!(interior.iter().all(|&v| d[v as usize].length() < 1e-9));
            // A linear (affine) displacement field is reproduced at every interior vertex.
            let lin = glam::DMat3::from_cols_array(&[m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]]);
            let t = DVec3::new(m[9], m[10], m[11]);
            let field = |p: DVec3| lin * p + t;
            let mut d = vec![DVec3::ZERO; positions.len()];
            for &b in &boundary { d[b as usize] = field(positions[b as usize]); }
            r.apply(&mut d);
            for &v in &interior {
                prop_assert!(d[v as usize].distance(field(positions[v as usize])) < 1e-9);
            }
        }
    }

    #[test]
    fn non_convex_polygon_reports_negative_weights() {
        // An L-shaped polygon (CCW); a point deep in one arm sees the reflex corner from behind.
        let poly = [DVec2::new(0.0, 0.0), DVec2::new(4.0, 0.0), DVec2::new(4.0, 1.0), DVec2::new(1.0, 1.0), DVec2::new(1.0, 4.0), DVec2::new(0.0, 4.0)];
        let x = DVec2::new(0.5, 3.5);
        let w = mean_value_coordinates(x, &poly).unwrap();
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let p = poly.iter().zip(&w).fold(DVec2::ZERO, |acc, (v, l)| acc + *l * *v);
        assert!(p.distance(x) < 1e-12);
        assert!(w.iter().any(|&l| l < 0.0), "{w:?}");
        assert_eq!(winding_number(x, &poly), 1);
        assert_eq!(winding_number(DVec2::new(3.0, 3.0), &poly), 0);
        // On an edge and on a vertex: linear coordinates.
        let w = mean_value_coordinates(DVec2::new(2.0, 0.0), &poly).unwrap();
        assert!((w[0] - 0.5).abs() < 1e-12 && (w[1] - 0.5).abs() < 1e-12);
        let w = mean_value_coordinates(DVec2::new(4.0, 1.0), &poly).unwrap();
        assert_eq!(w[2], 1.0);
        assert!(mean_value_coordinates(x, &poly[..2]).is_err());
    }
}
