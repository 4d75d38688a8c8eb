//! Dense non-rigid refinement after the landmark TPS, so the fitted face lies on the scan between
//! the landmarks too.
//!
//! Stage k (regularised TPS on many automatic correspondences): with the current fitted positions
//! X, every control vertex c (a farthest-point sample of the source) is paired with its closest
//! point on the target surface, gated by distance, by normal agreement and by the target's
//! border (so holes and cropped edges do not drag the face). A TPS from the *rest* source
//! positions of landmarks ∪ accepted controls to their targets minimises
//!
//! ```text
//! Σᵢ ‖f(pᵢ) − qᵢ‖² + λₖ · bending(f)
//! ```
//!
//! with λ decreasing stage by stage (coarse to fine), and X = f(P).
//!
//! Projection passes: each vertex's offset to its closest target point (same gates) is smoothed
//! over the mesh (vertices without a valid offset take their neighbours' mean), then added; the
//! last pass snaps the valid vertices onto the surface exactly.

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::bvh::Bvh;
use crate::spatial::farthest_point_sample;
use crate::tps::Tps;
use crate::{Mesh, Result};

/// Refinement parameters.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineParams {
    /// λ of each regularised-TPS stage, relative to the source's bounding-box diagonal (the
    /// kernel φ(r) = r has units of length). Default [0.3, 0.1, 0.03].
    pub regularization: Vec<f64>,
    /// Control vertices (farthest-point sample of the source). Default 500.
    pub control_points: usize,
    /// Correspondence gate relative to the target diagonal, for the TPS stages. Default 0.05.
    pub max_distance: f64,
    /// Correspondence gate relative to the target diagonal, for the projection passes.
    /// Default 0.01.
    pub projection_max_distance: f64,
    /// Pairs whose normals differ by more than this are rejected (radians). Default 60°.
    pub max_normal_angle: f64,
    /// Reject correspondences on triangles that touch the target's border. Default true.
    pub reject_border: bool,
    /// Projection passes after the TPS stages (the last one snaps). Default 3.
    pub projection_passes: usize,
    /// Smoothing iterations of the offsets in each projection pass but the last. Default 4.
    pub smoothing_iterations: usize,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            regularization: vec![0.3, 0.1, 0.03],
            control_points: 500,
            max_distance: 0.05,
            projection_max_distance: 0.01,
            max_normal_angle: 60f64.to_radians(),
            reject_border: true,
            projection_passes: 3,
            smoothing_iterations: 4,
        }
    }
}

/// What one refinement stage did.
#[derive(Debug, Clone, Serialize)]
pub struct RefineStage {
    /// "tps" or "projection".
    pub kind: &'static str,
    /// λ (relative), for TPS stages.
    pub regularization: Option<f64>,
    /// Correspondences tried.
    pub candidates: usize,
    /// Accepted.
    pub accepted: usize,
    /// Rejected: no target point within the gate.
    pub rejected_distance: usize,
    /// Rejected: normals disagree.
    pub rejected_normal: usize,
    /// Rejected: on the target's border.
    pub rejected_border: usize,
    /// RMS distance of the accepted pairs before the stage (target units).
    pub rmse_abs: f64,
    /// Projection passes: vertices kept at their previous position because moving them would
    /// have flipped a triangle.
    pub kept_against_folds: usize,
}

/// Result of the refinement.
#[derive(Debug, Clone)]
pub struct Refined {
    /// Fitted positions (target frame), one per source vertex.
    pub positions: Vec<DVec3>,
    /// The last TPS stage (rest source → target frame), for Jacobians.
    pub tps: Option<Tps>,
    /// Positions after the TPS stages, before the projection passes.
    pub tps_positions: Vec<DVec3>,
    /// Stage reports.
    pub stages: Vec<RefineStage>,
}

/// The target side of the refinement.
pub struct RefineTarget<'a> {
    /// The target mesh.
    pub mesh: &'a Mesh,
    /// BVH over its triangles.
    pub bvh: &'a Bvh,
    /// Its unit face normals.
    pub face_normals: &'a [DVec3],
    /// Its border vertices.
    pub border: &'a [bool],
}

pub(crate) enum Pair {
    /// Closest point, distance, triangle.
    Ok(DVec3, f64, u32),
    Far,
    Normal,
    Border,
}

pub(crate) fn pair(x: DVec3, n: DVec3, target: &RefineTarget, gate_abs: f64, cos_min: f64, reject_border: bool) -> Pair {
    let Some(h) = target.bvh.closest_point(x, gate_abs) else { return Pair::Far };
    if n.dot(target.face_normals[h.triangle as usize]) < cos_min {
        return Pair::Normal;
    }
    if reject_border && target.mesh.triangles[h.triangle as usize].iter().any(|&v| target.border[v as usize]) {
        return Pair::Border;
    }
    Pair::Ok(h.point, h.distance, h.triangle)
}

fn tally(kind: &'static str, regularization: Option<f64>, pairs: &[Pair]) -> RefineStage {
    let mut s = RefineStage {
        kind,
        regularization,
        candidates: pairs.len(),
        accepted: 0,
        rejected_distance: 0,
        rejected_normal: 0,
        rejected_border: 0,
        rmse_abs: 0.0,
        kept_against_folds: 0,
    };
    let mut sq = 0.0;
    for p in pairs {
        match p {
            Pair::Ok(_, d, _) => {
                s.accepted += 1;
                sq += d * d;
            }
            Pair::Far => s.rejected_distance += 1,
            Pair::Normal => s.rejected_normal += 1,
            Pair::Border => s.rejected_border += 1,
        }
    }
    s.rmse_abs = if s.accepted > 0 { (sq / s.accepted as f64).sqrt() } else { 0.0 };
    s
}

/// Moves back to `before` the vertices of every triangle that `after` folded (its normal turned
/// by more than 60°: projection offsets are small, so such a turn is a fold, not a fit),
/// repeating until none is left (or 8 rounds).
/// Returns how many vertices were moved back.
fn undo_folds(mesh: &Mesh, before: &[DVec3], after: &mut [DVec3]) -> usize {
    let normal = |p: &[DVec3], t: &[u32; 3]| {
        let [a, b, c] = t.map(|i| p[i as usize]);
        (b - a).cross(c - a).normalize_or_zero()
    };
    let mut reverted = vec![false; after.len()];
    for _ in 0..8 {
        let flipped: Vec<usize> =
            (0..mesh.triangles.len()).into_par_iter().filter(|&f| normal(after, &mesh.triangles[f]).dot(normal(before, &mesh.triangles[f])) < 0.5).collect();
        if flipped.is_empty() {
            break;
        }
        for f in flipped {
            for &v in &mesh.triangles[f] {
                after[v as usize] = before[v as usize];
                reverted[v as usize] = true;
            }
        }
    }
    reverted.iter().filter(|&&r| r).count()
}

/// Refines `fitted` (the landmark-TPS result, one position per `source` vertex) onto the target.
/// `landmarks` are `(source vertex, target position)` pairs kept in every TPS stage.
pub fn refine(source: &Mesh, fitted: &[DVec3], landmarks: &[(u32, DVec3)], target: &RefineTarget, params: &RefineParams) -> Result<Refined> {
    let diag = target.mesh.bounds().diagonal();
    let src_diag = source.bounds().diagonal();
    let cos_min = params.max_normal_angle.cos();
    let mut x = fitted.to_vec();
    let mut stages = Vec::new();
    let mut last_tps = None;

    let is_landmark: std::collections::HashSet<u32> = landmarks.iter().map(|l| l.0).collect();
    let controls: Vec<u32> = farthest_point_sample(&source.positions, params.control_points).into_iter().filter(|c| !is_landmark.contains(c)).collect();
    for &lambda in &params.regularization {
        let normals = source.vertex_normals_at(&x);
        let pairs: Vec<Pair> =
            controls.par_iter().map(|&c| pair(x[c as usize], normals[c as usize], target, params.max_distance * diag, cos_min, params.reject_border)).collect();
        stages.push(tally("tps", Some(lambda), &pairs));
        let mut src = Vec::with_capacity(landmarks.len() + controls.len());
        let mut dst = Vec::with_capacity(src.capacity());
        for &(v, q) in landmarks {
            src.push(source.positions[v as usize]);
            dst.push(q);
        }
        for (&c, p) in controls.iter().zip(&pairs) {
            if let Pair::Ok(q, ..) = p {
                src.push(source.positions[c as usize]);
                dst.push(*q);
            }
        }
        let tps = Tps::fit(&src, &dst, lambda * src_diag)?;
        x = tps.warp(&source.positions);
        last_tps = Some(tps);
    }

    let tps_positions = x.clone();
    let neighbors = source.vertex_neighbors();
    for pass in 0..params.projection_passes {
        let last = pass + 1 == params.projection_passes;
        let normals = source.vertex_normals_at(&x);
        let pairs: Vec<Pair> =
            x.par_iter().zip(&normals).map(|(&p, &n)| pair(p, n, target, params.projection_max_distance * diag, cos_min, params.reject_border)).collect();
        stages.push(tally("projection", None, &pairs));
        let mut valid: Vec<bool> = pairs.iter().map(|p| matches!(p, Pair::Ok(..))).collect();
        let mut off: Vec<DVec3> = pairs.iter().zip(&x).map(|(p, &xi)| if let Pair::Ok(q, ..) = p { *q - xi } else { DVec3::ZERO }).collect();
        if !last {
            for _ in 0..params.smoothing_iterations {
                let (next, next_valid): (Vec<DVec3>, Vec<bool>) = (0..x.len())
                    .into_par_iter()
                    .map(|i| {
                        let nb = &neighbors[i];
                        let (mut sum, mut cnt) = (DVec3::ZERO, 0usize);
                        for &j in nb {
                            if valid[j as usize] {
                                sum += off[j as usize];
                                cnt += 1;
                            }
                        }
                        match (valid[i], cnt) {
                            (true, 0) => (off[i], true),
                            (true, _) => (0.5 * off[i] + 0.5 * sum / cnt as f64, true),
                            (false, 0) => (DVec3::ZERO, false),
                            (false, _) => (sum / cnt as f64, true),
                        }
                    })
                    .unzip();
                off = next;
                valid = next_valid;
            }
        }
        let before = x.clone();
        for ((xi, o), v) in x.iter_mut().zip(&off).zip(&valid) {
            if *v {
                *xi += *o;
            }
        }
        let kept = undo_folds(source, &before, &mut x);
        if let Some(s) = stages.last_mut() {
            s.kept_against_folds = kept;
        }
    }
    Ok(Refined { positions: x, tps: last_tps, tps_positions, stages })
}
