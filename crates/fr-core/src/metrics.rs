//! Fitting error and its statistics.
//!
//! The method's error `E = (1/n) Σ ‖pᵢ − qᵢ‖` over the face-area vertices pᵢ, qᵢ the closest
//! point on the target *surface*. A vertex is face area when its closest target point is within
//! `gate` and does not lie on a triangle touching the target's border (so holes and cropped
//! edges do not count as error).

use glam::DVec3;
use serde::Serialize;

use crate::bvh::Bvh;

/// Summary statistics of a set of distances, absolute and relative to a reference length.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ErrorStats {
    /// Number of values.
    pub count: usize,
    /// Mean (target units).
    pub mean_abs: f64,
    /// Median (target units).
    pub median_abs: f64,
    /// 95th percentile (target units).
    pub p95_abs: f64,
    /// Maximum (target units).
    pub max_abs: f64,
    /// Mean relative to the reference length.
    pub mean: f64,
    /// Median relative to the reference length.
    pub median: f64,
    /// 95th percentile relative to the reference length.
    pub p95: f64,
    /// Maximum relative to the reference length.
    pub max: f64,
}

/// Statistics of `values` (absolute), with relative figures divided by `reference`.
/// Percentiles are nearest-rank on the sorted values.
pub fn stats(values: &[f64], reference: f64) -> ErrorStats {
    if values.is_empty() {
        return ErrorStats::default();
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let q = |f: f64| v[((f * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let (median, p95, max) = (q(0.5), q(0.95), v[v.len() - 1]);
    ErrorStats {
        count: v.len(),
        mean_abs: mean,
        median_abs: median,
        p95_abs: p95,
        max_abs: max,
        mean: mean / reference,
        median: median / reference,
        p95: p95 / reference,
        max: max / reference,
    }
}

/// Surface error of a fitted mesh.
#[derive(Debug, Clone)]
pub struct SurfaceError {
    /// Per vertex: is it face area?
    pub face_area: Vec<bool>,
    /// Per vertex: distance to the target surface (∞ when not within the gate).
    pub distances: Vec<f64>,
    /// Statistics over the face-area vertices, relative to the target diagonal.
    pub stats: ErrorStats,
}

/// Distance from each of `positions` to the target surface, and the statistics over face-area
/// vertices. `target_border` flags the target's border vertices; `gate` is relative to the target
/// diagonal `diag`.
pub fn surface_error(positions: &[DVec3], bvh: &Bvh, target_triangles: &[[u32; 3]], target_border: &[bool], gate: f64, diag: f64) -> SurfaceError {
    let hits = bvh.closest_points(positions, gate * diag);
    let mut face_area = vec![false; positions.len()];
    let mut distances = vec![f64::INFINITY; positions.len()];
    let mut vals = Vec::with_capacity(positions.len());
    for (i, h) in hits.iter().enumerate() {
        if let Some(h) = h {
            distances[i] = h.distance;
            let on_border = target_triangles[h.triangle as usize].iter().any(|&v| target_border[v as usize]);
            if !on_border {
                face_area[i] = true;
                vals.push(h.distance);
            }
        }
    }
    SurfaceError { face_area, distances, stats: stats(&vals, diag) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_statistics() {
        let s = stats(&[4.0, 1.0, 3.0, 2.0, 10.0], 10.0);
        assert_eq!(s.count, 5);
        assert_eq!(s.median_abs, 3.0);
        assert_eq!(s.mean_abs, 4.0);
        assert_eq!(s.max_abs, 10.0);
        assert_eq!(s.p95_abs, 10.0);
        assert!((s.median - 0.3).abs() < 1e-15);
        assert_eq!(stats(&[], 1.0).count, 0);
    }
}
