//! Point-to-point ICP with PCL's stopping criteria.
//!
//! Finds the similarity T (rigid unless `estimate_scale`) minimising
//!
//! ```text
//! e(T) = Σ_{i ∈ C(T)} ‖T pᵢ − q_{c(i)}‖²,   c(i) = argmin_j ‖T pᵢ − q_j‖
//! ```
//!
//! over the accepted correspondences C(T): those within the maximum correspondence distance,
//! with agreeing normals when normals are given, not on a border when `reject_border` is set, and
//! not among the worst `trim_fraction`. With `symmetric`, each target point is also paired with
//! its nearest transformed source point (gated the same way), so a partial scan (target ⊂ source)
//! and a scan larger than the face (source ⊂ target) both pull the scale the right way: pairs
//! ending on the other side's border are outside the overlap and are dropped.
//! Each iteration finds the nearest target point of every source point (k-d tree, in parallel),
//! then solves the SVD fit ([`crate::rigid`]). It stops at the first of: `max_iterations`; an
//! iteration that moves no source point by more than `transformation_epsilon`; a relative change
//! of the mean squared error below `fitness_epsilon`; fewer than 3 correspondences.

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::Aabb;
use crate::Result;
use crate::rigid::{self, Similarity};
use crate::spatial::{PointTree, morton_order};

/// ICP parameters. Lengths are relative to the target's bounding-box diagonal D.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpParams {
    /// Iteration cap. Default 50.
    pub max_iterations: usize,
    /// Stop when an iteration moves no source point by more than this (relative to D).
    /// Default 1e-6.
    pub transformation_epsilon: f64,
    /// Stop when the mean squared error changes by less than this fraction. Default 1e-6.
    pub fitness_epsilon: f64,
    /// Pairs farther apart than this are ignored (relative to D). Default `None`: no limit.
    pub max_correspondence_distance: Option<f64>,
    /// Fraction of the worst pairs dropped each iteration (0 = none, 0.1 = worst 10 %). Default 0.
    pub trim_fraction: f64,
    /// Pairs whose normals differ by more than this angle (radians) are ignored; needs normals
    /// on both sides. Default: no normal test.
    pub max_normal_angle: Option<f64>,
    /// Estimate a uniform scale too (Umeyama) instead of a rigid motion. Default false.
    pub estimate_scale: bool,
    /// Drop pairs whose nearest point is a border point of the other side (needs the border
    /// flags). Default false.
    pub reject_border: bool,
    /// Pair target points with their nearest source point too. Default false.
    pub symmetric: bool,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            max_iterations: 50,
            transformation_epsilon: 1e-6,
            fitness_epsilon: 1e-6,
            max_correspondence_distance: None,
            trim_fraction: 0.0,
            max_normal_angle: None,
            estimate_scale: false,
            reject_border: false,
            symmetric: false,
        }
    }
}

/// Why ICP stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The iteration cap was reached.
    MaxIterations,
    /// The last iteration moved the source less than `transformation_epsilon`.
    TransformationEpsilon,
    /// The mean squared error stopped changing (`fitness_epsilon`).
    FitnessEpsilon,
    /// Fewer than 3 correspondences were accepted.
    TooFewCorrespondences,
}

/// How an ICP run ended.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct IcpResult {
    /// The final transform.
    pub target_from_source: Similarity,
    /// Iterations performed.
    pub iterations: usize,
    /// Why it stopped.
    pub stop_reason: StopReason,
    /// Fraction of source points with an accepted (forward) correspondence under the final
    /// transform.
    pub fitness: f64,
    /// RMS distance of the accepted correspondences under the final transform (target units).
    pub rmse_abs: f64,
}

/// A point set with optional unit normals (same length).
#[derive(Debug, Clone, Copy)]
pub struct Cloud<'a> {
    /// Points.
    pub points: &'a [DVec3],
    /// Unit normals, one per point.
    pub normals: Option<&'a [DVec3]>,
    /// Border flags, one per point.
    pub border: Option<&'a [bool]>,
}

impl<'a> Cloud<'a> {
    /// Points only.
    pub fn new(points: &'a [DVec3]) -> Self {
        Cloud { points, normals: None, border: None }
    }
}

/// Target of an ICP: a k-d tree over its points, with optional unit normals per point.
#[derive(Clone, Copy)]
pub struct IcpTarget<'a> {
    /// k-d tree over the target points.
    pub tree: &'a PointTree,
    /// Unit normals, one per tree point.
    pub normals: Option<&'a [DVec3]>,
    /// Border flags, one per tree point.
    pub border: Option<&'a [bool]>,
}

impl<'a> IcpTarget<'a> {
    /// Points only.
    pub fn new(tree: &'a PointTree) -> Self {
        IcpTarget { tree, normals: None, border: None }
    }
}

/// A pair: transformed-source point, target point, squared distance, tie-break key.
type Pair = (DVec3, DVec3, f64, u64);

/// Accepted pairs under transform `t`, the worst `trim_fraction` by distance (ties by a stable
/// key) dropped.
/// `order`: the source indices in the order the searches run, which is also the order of the
/// forward pairs (the kept set never depends on it; the fit's sums follow it, so it must stay
/// fixed for a run to be deterministic).
fn correspondences(source: Cloud, target: IcpTarget, t: &Similarity, params: &IcpParams, max_d2: f64, order: &[u32]) -> Vec<Pair> {
    let cos_min = params.max_normal_angle.map(f64::cos);
    let normals_ok = |sn: Option<DVec3>, tn: Option<DVec3>| match (cos_min, sn, tn) {
        (Some(c), Some(a), Some(b)) => a.dot(b) >= c,
        _ => true,
    };
    // One pass in the search order (Morton order of the source: consecutive searches share
    // cached tree nodes); the pairs come out in that order.
    let mut pairs: Vec<Pair> = order
        .par_iter()
        .with_min_len(256)
        .filter_map(|&i| {
            let i = i as usize;
            let x = t.apply(source.points[i]);
            let (j, d2) = target.tree.nearest(x)?;
            let j = j as usize;
            let ok = d2 <= max_d2
                && normals_ok(source.normals.map(|n| t.rotate(n[i])), target.normals.map(|n| n[j]))
                && !(params.reject_border && target.border.is_some_and(|b| b[j]));
            ok.then(|| (x, target.tree.points()[j], d2, i as u64))
        })
        .collect();
    if params.symmetric {
        let xs: Vec<DVec3> = source.points.par_iter().with_min_len(1024).map(|&p| t.apply(p)).collect();
        let src_tree = PointTree::new(&xs);
        let tp = target.tree.points();
        // Target points near the transformed source only (its box grown by the gate).
        let b = src_tree.bounds();
        let grow = if max_d2.is_finite() { max_d2.sqrt() } else { b.diagonal() };
        let (lo, hi) = (b.min - DVec3::splat(grow), b.max + DVec3::splat(grow));
        // At most about twice as many reverse pairs as forward ones: an even stride over the target.
        let step = (tp.len() / (2 * xs.len()).max(1)).max(1);
        let reverse: Vec<Pair> = (0..tp.len())
            .into_par_iter()
            .step_by(step)
            .with_min_len(256)
            .filter_map(|j| {
                let q = tp[j];
                if q.cmplt(lo).any() || q.cmpgt(hi).any() {
                    return None;
                }
                let (i, d2) = src_tree.nearest(q)?;
                let i = i as usize;
                let ok = d2 <= max_d2
                    && normals_ok(source.normals.map(|n| t.rotate(n[i])), target.normals.map(|n| n[j]))
                    && !(params.reject_border && source.border.is_some_and(|b| b[i]));
                ok.then(|| (xs[i], q, d2, (1u64 << 40) + j as u64))
            })
            .collect();
        pairs.extend(reverse);
    }
    if params.trim_fraction > 0.0 && pairs.len() > 3 {
        // The `keep` best by (distance, key) — a unique set; their order is the selection's.
        let keep = (((1.0 - params.trim_fraction.clamp(0.0, 1.0)) * pairs.len() as f64).ceil() as usize).max(3);
        if keep < pairs.len() {
            pairs.select_nth_unstable_by(keep, |a, b| a.2.total_cmp(&b.2).then(a.3.cmp(&b.3)));
            pairs.truncate(keep);
        }
    }
    pairs
}

/// Runs ICP of `source` against `target` from `init`.
pub fn icp(source: Cloud, target: IcpTarget, init: Similarity, params: &IcpParams) -> Result<IcpResult> {
    let d = target.tree.bounds().diagonal();
    let max_d2 = params.max_correspondence_distance.map_or(f64::INFINITY, |m| (m * d) * (m * d));
    let eps_move = params.transformation_epsilon * d;
    let mut t = init;
    let mut prev_mse = f64::INFINITY;
    let mut stop = StopReason::MaxIterations;
    let mut iterations = 0;
    let mut xs = Vec::new();
    let mut qs = Vec::new();
    // Searches run in Morton order of the source (kept for all iterations: the motion is small),
    // so consecutive searches share cached tree nodes; results are by index, unchanged.
    let order = morton_order(source.points.len(), |i| source.points[i], Aabb::from_points(source.points));
    while iterations < params.max_iterations {
        let pairs = correspondences(source, target, &t, params, max_d2, &order);
        if pairs.len() < 3 {
            stop = StopReason::TooFewCorrespondences;
            break;
        }
        let mse = pairs.iter().map(|p| p.2).sum::<f64>() / pairs.len() as f64;
        xs.clear();
        qs.clear();
        for p in &pairs {
            xs.push(p.0);
            qs.push(p.1);
        }
        let fit = if params.estimate_scale { rigid::umeyama(&xs, &qs, None) } else { rigid::kabsch(&xs, &qs, None) };
        let Ok(delta) = fit else {
            stop = StopReason::TooFewCorrespondences;
            break;
        };
        iterations += 1;
        // Largest movement of any (transformed) source point under the increment.
        let moved = xs.iter().map(|&x| (delta.apply(x) - x).length()).fold(0.0, f64::max);
        t = delta.then_after(&t);
        if moved <= eps_move {
            stop = StopReason::TransformationEpsilon;
            break;
        }
        if prev_mse.is_finite() && (prev_mse - mse).abs() <= params.fitness_epsilon * prev_mse {
            stop = StopReason::FitnessEpsilon;
            break;
        }
        prev_mse = mse;
    }
    let pairs = correspondences(source, target, &t, params, max_d2, &order);
    let n = source.points.len().max(1) as f64;
    let forward = pairs.iter().filter(|p| p.3 < (1u64 << 40)).count();
    let rmse_abs = if pairs.is_empty() { f64::INFINITY } else { (pairs.iter().map(|p| p.2).sum::<f64>() / pairs.len() as f64).sqrt() };
    Ok(IcpResult { target_from_source: t, iterations, stop_reason: stop, fitness: forward as f64 / n, rmse_abs })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A bumpy, asymmetric closed surface (so the alignment is unique and every point has a match).
    fn surface(n: usize) -> Vec<DVec3> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n * n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / (n * n) as f64;
                let r = (1.0 - z * z).sqrt();
                let phi = golden * i as f64;
                let d = DVec3::new(r * phi.cos(), r * phi.sin(), z);
                d * (1.0 + 0.2 * (3.0 * d.x).sin() * (2.0 * d.y + 0.5).cos() + 0.15 * d.x * d.z) * DVec3::new(1.0, 0.8, 0.6)
            })
            .collect()
    }

    #[test]
    fn converges_on_a_known_rigid_transform() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let target = surface(60);
        let tree = PointTree::new(&target);
        for _ in 0..10 {
            // Small random motion of the target back onto the source: source = T⁻¹ target.
            let axis = DVec3::new(rng.random(), rng.random(), rng.random()).normalize();
            let truth = Similarity {
                rotation: DMat3::from_axis_angle(axis, rng.random_range(-0.05..0.05)),
                translation: DVec3::new(rng.random(), rng.random(), rng.random()) * 0.02,
                scale: 1.0,
            };
            let source: Vec<DVec3> = target.iter().map(|&q| truth.inverse().apply(q)).collect();
            let r = icp(
                Cloud::new(&source),
                IcpTarget::new(&tree),
                Similarity::IDENTITY,
                &IcpParams { max_iterations: 500, transformation_epsilon: 1e-10, fitness_epsilon: 0.0, ..Default::default() },
            )
            .unwrap();
            assert!(r.rmse_abs < 1e-6, "rmse {} after {} its ({:?})", r.rmse_abs, r.iterations, r.stop_reason);
            assert!((r.target_from_source.translation - truth.translation).length() < 1e-5);
            assert_eq!(r.fitness, 1.0);
            assert_ne!(r.stop_reason, StopReason::TooFewCorrespondences);
        }
    }

    #[test]
    fn recovers_scale_and_respects_max_distance() {
        let target = surface(50);
        let tree = PointTree::new(&target);
        let truth = Similarity { rotation: DMat3::from_rotation_z(0.05), translation: DVec3::new(0.01, -0.02, 0.0), scale: 1.08 };
        let source: Vec<DVec3> = target.iter().map(|&q| truth.inverse().apply(q)).collect();
        let p = IcpParams { estimate_scale: true, max_iterations: 300, ..Default::default() };
        let r = icp(Cloud::new(&source), IcpTarget::new(&tree), Similarity::IDENTITY, &p).unwrap();
        assert!((r.target_from_source.scale - 1.08).abs() < 1e-4, "{:?}", r);
        // A far-away source gets no correspondences within a tiny gate: reported, not an error.
        let far: Vec<DVec3> = source.iter().map(|&p| p + DVec3::splat(10.0)).collect();
        let p = IcpParams { max_correspondence_distance: Some(0.01), ..Default::default() };
        let r = icp(Cloud::new(&far), IcpTarget::new(&tree), Similarity::IDENTITY, &p).unwrap();
        assert_eq!(r.stop_reason, StopReason::TooFewCorrespondences);
        assert_eq!(r.fitness, 0.0);
    }

    #[test]
    fn trimming_ignores_outliers() {
        let target = surface(50);
        let tree = PointTree::new(&target);
        let truth = Similarity { rotation: DMat3::from_rotation_x(0.03), translation: DVec3::new(0.02, 0.01, -0.01), scale: 1.0 };
        let mut source: Vec<DVec3> = target.iter().map(|&q| truth.inverse().apply(q)).collect();
        for p in source.iter_mut().step_by(20) {
            *p += DVec3::new(0.0, 0.0, 0.5); // 5 % gross outliers
        }
        let p = IcpParams { trim_fraction: 0.1, max_iterations: 100, ..Default::default() };
        let r = icp(Cloud::new(&source), IcpTarget::new(&tree), Similarity::IDENTITY, &p).unwrap();
        assert!((r.target_from_source.translation - truth.translation).length() < 1e-6, "{:?}", r);
    }
}
