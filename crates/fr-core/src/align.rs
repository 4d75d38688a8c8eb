//! Initial alignment: a similarity `target_from_source` that brings the source near the target.
//!
//! *From landmarks*: the Umeyama fit of ≥ 3 non-collinear landmark pairs, minimising
//! `Σ ‖s R pᵢ + t − qᵢ‖²`.
//!
//! *Automatic* (scans come in any unit, position and orientation): a global search over
//! hypotheses `(R, s, t)` — rotations spread evenly over SO(3) (a super-Fibonacci spiral on the
//! unit quaternions), scales around the ratio of the bounding-box diagonals, and translations that
//! put the source's most frontal point on the target's most extreme point along the rotated front
//! direction (faces: nose on nose) or the centroids together. Each hypothesis gets a short trimmed
//! similarity ICP on a coarse sample; the best are refined on a finer sample. Hypotheses are ranked
//! by the inlier fraction: source sample points within `inlier_distance` of the target (relative to
//! the scaled source's diagonal) with normals agreeing — a score that shrinking cannot game, since
//! the gate shrinks with the source.

use glam::{DMat3, DQuat, DVec3};
use rayon::prelude::*;
use serde::Serialize;

use crate::icp::{self, Cloud, IcpParams, IcpResult, IcpTarget};
use crate::rigid::{self, Similarity};
use crate::spatial::{PointTree, farthest_point_sample};
use crate::{Error, Mesh, Result};

/// Parameters of the automatic alignment.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignParams {
    /// Number of rotation hypotheses (spread over SO(3)). Default 96.
    pub rotations: usize,
    /// Scale hypotheses, as multiples of (target diagonal / source diagonal).
    /// Default [0.5, 0.85] (a face inside a head-and-shoulders scan is about half of it; the ICP
    /// estimates scale, so a coarse grid suffices).
    pub scales: Vec<f64>,
    /// Source points in the coarse stage. Default 150.
    pub coarse_points: usize,
    /// ICP iterations per hypothesis in the coarse stage. Default 6.
    pub coarse_iterations: usize,
    /// Hypotheses kept for the fine stage. Default 3.
    pub keep: usize,
    /// Source points in the fine stage. Default 500.
    pub fine_points: usize,
    /// ICP iterations in the fine stage (the scale converges slowly on partial scans).
    /// Default 150.
    pub fine_iterations: usize,
    /// Fraction of worst pairs trimmed in each ICP iteration. Default 0.25.
    pub trim_fraction: f64,
    /// Pairs with normals further apart than this are ignored (radians). Default 60°.
    pub max_normal_angle: f64,
    /// Inlier gate of the score, relative to the scaled source's bounding-box diagonal.
    /// Default 0.015.
    pub inlier_distance: f64,
    /// Correspondence gate of the fine stage, relative to the target diagonal. Default 0.1.
    pub fine_max_distance: f64,
    /// Fraction trimmed in the fine stage, which is symmetric and drops pairs ending on either
    /// side's border (so partial scans and scans larger than the face both fit). Default 0.1.
    pub fine_trim_fraction: f64,
}

impl Default for AlignParams {
    fn default() -> Self {
        AlignParams {
            rotations: 96,
            scales: vec![0.5, 0.85],
            coarse_points: 150,
            coarse_iterations: 6,
            keep: 3,
            fine_points: 500,
            fine_iterations: 150,
            trim_fraction: 0.25,
            max_normal_angle: 60f64.to_radians(),
            inlier_distance: 0.015,
            fine_max_distance: 0.1,
            fine_trim_fraction: 0.1,
        }
    }
}

/// The outcome of an alignment.
#[derive(Debug, Clone, Serialize)]
pub struct Alignment {
    /// The similarity found.
    pub target_from_source: Similarity,
    /// "landmarks" or "automatic".
    pub method: &'static str,
    /// Hypotheses tried (automatic only).
    pub hypotheses: usize,
    /// Inlier fraction of the chosen hypothesis on the fine sample (0–1).
    pub score: f64,
    /// Score of the runner-up that converged to a *different* pose (0 when none): a margin
    /// close to `score` means the alignment was ambiguous.
    pub runner_up_score: f64,
    /// The final ICP.
    pub icp: Option<IcpResult>,
    /// Wall time of the coarse and fine stages (automatic only), seconds.
    pub stage_seconds: [f64; 2],
}

/// Umeyama fit of landmark pairs; needs ≥ 3 pairs, not collinear.
pub fn from_landmarks(src: &[DVec3], dst: &[DVec3], what: &str) -> Result<Similarity> {
    if src.len() < 3 {
        return Err(Error::landmarks(what, format!("initial alignment needs at least 3 landmark pairs, got {}", src.len())));
    }
    for (pts, side) in [(src, "source"), (dst, "target")] {
        if !spans_a_plane(pts) {
            return Err(Error::landmarks(what, format!("the {side} landmarks are collinear or coincide: no unique alignment")));
        }
    }
    rigid::umeyama(src, dst, None)
}

/// True when the points are not all on one line.
pub fn spans_a_plane(pts: &[DVec3]) -> bool {
    if pts.len() < 3 {
        return false;
    }
    let c = pts.iter().copied().sum::<DVec3>() / pts.len() as f64;
    let scale2 = pts.iter().map(|p| p.distance_squared(c)).fold(0.0, f64::max);
    if !(scale2 > 0.0) {
        return false;
    }
    let a = pts.iter().copied().max_by(|p, q| p.distance_squared(c).total_cmp(&q.distance_squared(c))).unwrap_or(c) - c;
    let area2 = pts.iter().map(|p| a.cross(*p - c).length_squared()).fold(0.0, f64::max);
    area2 > 1e-12 * scale2 * scale2
}

/// `n` rotations spread evenly over SO(3) (super-Fibonacci spiral, Alexa 2022).
pub fn rotation_samples(n: usize) -> Vec<DMat3> {
    const PHI: f64 = std::f64::consts::SQRT_2;
    const PSI: f64 = 1.533_751_168_755_204_3;
    (0..n)
        .map(|i| {
            let s = i as f64 + 0.5;
            let r = (s / n as f64).sqrt();
            let big_r = (1.0 - s / n as f64).sqrt();
            let a = std::f64::consts::TAU * s / PHI;
            let b = std::f64::consts::TAU * s / PSI;
            DMat3::from_quat(DQuat::from_xyzw(r * a.sin(), r * a.cos(), big_r * b.sin(), big_r * b.cos()).normalize())
        })
        .collect()
}

/// Inlier fraction of `pts` (with `nrm`) under `t`.
fn score(t: &Similarity, pts: &[DVec3], nrm: &[DVec3], target: &AlignTarget, gate_abs: f64, cos_min: f64) -> f64 {
    let g2 = gate_abs * gate_abs;
    let inliers = pts
        .iter()
        .zip(nrm)
        .filter(|(p, n)| match target.tree.nearest(t.apply(**p)) {
            Some((j, d2)) => d2 <= g2 && t.rotate(**n).dot(target.normals[j as usize]) >= cos_min,
            None => false,
        })
        .count();
    inliers as f64 / pts.len().max(1) as f64
}

/// The target side of an alignment: its mesh, a k-d tree over its vertices, their unit normals
/// and border flags.
pub struct AlignTarget<'a> {
    /// The target mesh.
    pub mesh: &'a Mesh,
    /// k-d tree over its vertices.
    pub tree: &'a PointTree,
    /// Vertex normals.
    pub normals: &'a [DVec3],
    /// Border vertices.
    pub border: &'a [bool],
}

/// Fully automatic alignment of `source` onto the target (any unit, position, orientation).
pub fn automatic(source: &Mesh, target: &AlignTarget, params: &AlignParams) -> Result<Alignment> {
    let target_mesh = target.mesh;
    if params.rotations == 0 || params.scales.is_empty() || params.keep == 0 {
        return Err(Error::input("alignment parameters", "need at least one rotation, one scale and one kept hypothesis"));
    }
    let src_normals = source.vertex_normals();
    let src_border = source.border_vertices();
    let src_diag = source.bounds().diagonal();
    let tgt_diag = target_mesh.bounds().diagonal();
    // Front direction of the source: the area-weighted mean normal of an open face mesh.
    let front = source
        .face_normals()
        .iter()
        .enumerate()
        .map(|(f, n)| {
            let [a, b, c] = source.corners(f);
            *n * (b - a).cross(c - a).length()
        })
        .sum::<DVec3>()
        .normalize_or(DVec3::Z);
    let pick = |k: usize| -> (Vec<DVec3>, Vec<DVec3>, Vec<bool>) {
        let idx = farthest_point_sample(&source.positions, k);
        (
            idx.iter().map(|&i| source.positions[i as usize]).collect(),
            idx.iter().map(|&i| src_normals[i as usize]).collect(),
            idx.iter().map(|&i| src_border[i as usize]).collect(),
        )
    };
    let (coarse, coarse_n, _) = pick(params.coarse_points);
    let (fine, fine_n, fine_b) = pick(params.fine_points);
    // Support points and the centroid from an even stride over the target (≤ 20 000 points).
    let stride = target_mesh.positions.len().div_ceil(20_000).max(1);
    let tgt_sample: Vec<DVec3> = target_mesh.positions.iter().step_by(stride).copied().collect();
    let src_front_point = *source.positions.iter().max_by(|a, b| a.dot(front).total_cmp(&b.dot(front))).unwrap_or(&DVec3::ZERO);
    let src_centroid = source.positions.iter().copied().sum::<DVec3>() / source.positions.len().max(1) as f64;
    let tgt_centroid = tgt_sample.iter().copied().sum::<DVec3>() / tgt_sample.len().max(1) as f64;
    let s0 = tgt_diag / src_diag;

    let mut hyps: Vec<Similarity> = Vec::new();
    for r in rotation_samples(params.rotations) {
        let f = r * front;
        let sup = *tgt_sample.iter().max_by(|a, b| a.dot(f).total_cmp(&b.dot(f))).unwrap_or(&tgt_centroid);
        for &k in &params.scales {
            let s = k * s0;
            hyps.push(Similarity { rotation: r, scale: s, translation: sup - s * (r * src_front_point) });
            hyps.push(Similarity { rotation: r, scale: s, translation: tgt_centroid - s * (r * src_centroid) });
        }
    }
    let icp_target = IcpTarget { tree: target.tree, normals: Some(target.normals), border: Some(target.border) };
    let cos_min = params.max_normal_angle.cos();
    let coarse_icp = IcpParams {
        max_iterations: params.coarse_iterations,
        trim_fraction: params.trim_fraction,
        max_normal_angle: Some(params.max_normal_angle),
        estimate_scale: true,
        ..Default::default()
    };
    let scale_ok = |t: &Similarity| t.scale > 0.25 * s0 * params.scales.iter().copied().fold(f64::INFINITY, f64::min) && t.scale < 1.5 * s0;
    let t0 = std::time::Instant::now();
    let mut coarse_results: Vec<(f64, Similarity)> = hyps
        .par_iter()
        .map(|h| {
            let r = icp::icp(Cloud { points: &coarse, normals: Some(&coarse_n), border: None }, icp_target, *h, &coarse_icp);
            match r {
                Ok(r) if scale_ok(&r.target_from_source) => {
                    let t = r.target_from_source;
                    (score(&t, &coarse, &coarse_n, target, params.inlier_distance * src_diag * t.scale, cos_min), t)
                }
                _ => (0.0, *h),
            }
        })
        .collect();
    // Best first; ties by hypothesis order (stable sort) so the result is deterministic.
    coarse_results.sort_by(|a, b| b.0.total_cmp(&a.0));
    let t_coarse = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let fine_icp = IcpParams {
        max_iterations: params.fine_iterations,
        max_correspondence_distance: Some(params.fine_max_distance),
        trim_fraction: params.fine_trim_fraction,
        symmetric: true,
        reject_border: true,
        ..coarse_icp
    };
    let mut fine_results: Vec<(f64, IcpResult)> = coarse_results
        .iter()
        .take(params.keep)
        .collect::<Vec<_>>()
        .par_iter()
        .filter_map(|(_, t)| {
            let r = icp::icp(Cloud { points: &fine, normals: Some(&fine_n), border: Some(&fine_b) }, icp_target, *t, &fine_icp).ok()?;
            let tf = r.target_from_source;
            scale_ok(&tf).then(|| (score(&tf, &fine, &fine_n, target, params.inlier_distance * src_diag * tf.scale, cos_min), r))
        })
        .collect();
    fine_results.sort_by(|a, b| b.0.total_cmp(&a.0));
    let stage_seconds = [t_coarse, t1.elapsed().as_secs_f64()];
    let Some((best_score, best)) = fine_results.first().cloned() else {
        return Err(Error::numerical("alignment", "no alignment hypothesis converged: is the target a face?"));
    };
    let bt = best.target_from_source;
    let different = |t: &Similarity| {
        let c_best = bt.apply(src_centroid);
        t.apply(src_centroid).distance(c_best) > 0.05 * src_diag * bt.scale
            || (t.rotation.transpose() * bt.rotation).to_cols_array().iter().zip(DMat3::IDENTITY.to_cols_array()).any(|(a, b)| (a - b).abs() > 0.1)
    };
    let runner_up_score = fine_results.iter().skip(1).find(|(_, r)| different(&r.target_from_source)).map_or(0.0, |r| r.0);
    Ok(Alignment { target_from_source: bt, method: "automatic", hypotheses: hyps.len(), score: best_score, runner_up_score, icp: Some(best), stage_seconds })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_samples_cover_so3() {
        let rs = rotation_samples(192);
        assert!(rs.iter().all(|r| (r.determinant() - 1.0).abs() < 1e-9));
        // Every one of a few probe rotations is within 35° of some sample.
        for probe in rotation_samples(37) {
            let best = rs.iter().map(|r| Similarity { rotation: r.transpose() * probe, ..Similarity::IDENTITY }.angle()).fold(f64::INFINITY, f64::min);
            assert!(best < 35f64.to_radians(), "{}", best.to_degrees());
        }
    }

    #[test]
    fn collinear_landmarks_are_refused() {
        let line = [DVec3::ZERO, DVec3::X, DVec3::X * 2.0, DVec3::X * 3.0];
        let e = from_landmarks(&line, &line, "lm.json").unwrap_err().to_string();
        assert!(e.contains("lm.json") && e.contains("collinear"), "{e}");
        let tri = [DVec3::ZERO, DVec3::X, DVec3::Y];
        let t = from_landmarks(&tri, &tri.map(|p| p * 3.0 + DVec3::Z), "x").unwrap();
        assert!((t.scale - 3.0).abs() < 1e-12);
    }
}
