//! Error heatmap: per-vertex distance of the fitted mesh to the target surface,
//!
//! ```text
//! d_i = min_{y ∈ target} ‖x_i − y‖          (closest point on the target's triangles, fr-core BVH)
//! ```
//!
//! and the colour map it is shown with: `t = clamp(d / range_abs, 0, 1)` through a blue → cyan →
//! green → yellow → red ramp (linear RGB). Vertices farther than `range_abs` saturate red.

use fr_core::bvh::Bvh;
use glam::DVec3;

/// Distances of the fitted vertices to the target surface (target units): `d_i` above; NaN
/// where the BVH is empty.
pub fn distances(positions: &[DVec3], target: &Bvh) -> Vec<f64> {
    target.closest_points(positions, f64::INFINITY).into_iter().map(|h| h.map_or(f64::NAN, |h| h.distance)).collect()
}

/// Stops of the ramp (linear RGB), evenly spaced in `t`.
const RAMP: [[f32; 3]; 5] = [[0.02, 0.05, 0.55], [0.0, 0.55, 0.75], [0.05, 0.65, 0.1], [0.95, 0.8, 0.0], [0.85, 0.03, 0.02]];

/// Colour of `t ∈ [0, 1]` (clamped; NaN is grey), linear RGB.
pub fn colormap(t: f32) -> [f32; 3] {
    if t.is_nan() {
        return [0.3, 0.3, 0.3];
    }
    let x = t.clamp(0.0, 1.0) * (RAMP.len() - 1) as f32;
    let i = (x.floor() as usize).min(RAMP.len() - 2);
    let f = x - i as f32;
    let (a, b) = (RAMP[i], RAMP[i + 1]);
    [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])]
}

/// Per-vertex colours (RGBA, linear) of `distances` for a range `range_abs` (target units).
pub fn colors(distances: &[f64], range_abs: f64) -> Vec<[f32; 4]> {
    distances
        .iter()
        .map(|&d| {
            let c = colormap((d / range_abs) as f32);
            [c[0], c[1], c[2], 1.0]
        })
        .collect()
}

/// The `q`-quantile (0…1) of the finite values, NaN when there are none.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable_by(f64::total_cmp);
    v[((q.clamp(0.0, 1.0) * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

/// A computed heatmap.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    /// The fitted mesh's geometry version it was computed for.
    pub geometry_version: u64,
    /// Per fitted vertex, target units.
    pub distances: Vec<f64>,
    /// Median of the distances, target units.
    pub median_abs: f64,
    /// 95th percentile, target units.
    pub p95_abs: f64,
}

impl Heatmap {
    /// Computes it (blocking; the app runs this on a worker thread).
    pub fn compute(positions: &[DVec3], target: &Bvh, geometry_version: u64) -> Heatmap {
        let distances = distances(positions, target);
        Heatmap { geometry_version, median_abs: quantile(&distances, 0.5), p95_abs: quantile(&distances, 0.95), distances }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_and_clamps() {
        let near = |a: [f32; 3], b: [f32; 3]| (0..3).all(|c| (a[c] - b[c]).abs() < 1e-6);
        assert!(near(colormap(0.0), RAMP[0]) && near(colormap(-1.0), RAMP[0]));
        assert!(near(colormap(1.0), RAMP[4]) && near(colormap(7.0), RAMP[4]));
        assert!(near(colormap(0.125), std::array::from_fn(|c| 0.5 * (RAMP[0][c] + RAMP[1][c]))));
        assert!(near(colormap(0.5), RAMP[2]));
        assert_eq!(colormap(f32::NAN), [0.3, 0.3, 0.3]);
    }

    #[test]
    fn distances_to_a_plane() {
        let tri = fr_core::Mesh::new(vec![DVec3::new(-10.0, -10.0, 0.0), DVec3::new(10.0, -10.0, 0.0), DVec3::new(0.0, 10.0, 0.0)], vec![[0, 1, 2]]);
        let bvh = Bvh::from_mesh(&tri);
        let h = Heatmap::compute(&[DVec3::new(0.0, 0.0, 0.5), DVec3::new(1.0, 0.0, -2.0), DVec3::new(0.0, 1.0, 0.0)], &bvh, 3);
        assert!((h.distances[0] - 0.5).abs() < 1e-12 && (h.distances[1] - 2.0).abs() < 1e-12 && h.distances[2].abs() < 1e-12);
        assert_eq!(h.median_abs, 0.5);
        assert_eq!(h.p95_abs, 2.0);
    }
}
