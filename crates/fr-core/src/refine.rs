//! Dense non-rigid refinement after the landmark TPS, so the fitted face lies on the scan's
//! surface between the landmarks too — without sliding along it and without copying its noise.
//!
//! A closest-point pull says two things: how far the fit is off the surface (along the
//! surface's normal, which the data determines) and where along the surface it should be
//! (tangential, which it does not: on a smooth patch every nearby point is about as close).
//! Taking the tangential part as data makes a fit drift; so both stages pull along the
//! target's normal only and leave the tangential placement to the landmarks, the prior and
//! the deformation's stiffness.
//!
//! TPS stages (coarse to fine): with the current fitted positions X, every control vertex c (a
//! farthest-point sample of the source) is paired with its closest target point q (gated by
//! distance, normal agreement and the target's border, [`crate::correspondence`]); its target
//! is the point-to-plane foot
//!
//! ```text
//! q̂_c = x_c + n_q n_qᵀ (q − x_c)  +  τ (I − n_q n_qᵀ)(q − x_c)       (τ = tangential_weight, default 0)
//! ```
//!
//! and a TPS from the *rest* source positions of landmarks ∪ accepted controls minimises
//! `Σ_c ‖f(p_c) − q̂_c‖² + Σ_l ‖f(p_l) − L_l‖² / ρ + λₖ · bending(f)`, with λ decreasing stage
//! by stage and the landmarks held ρ = `landmark_regularization` times stiffer; X = f(P).
//!
//! Surface passes: each vertex's offset along its own normal to the target, hᵢ⁰ = nᵢ·(qᵢ − xᵢ)
//! (same gates, the tighter projection gate; with `border_feet_only` the border gate refuses
//! only a closest point on the border itself, so a vertex above the inside of a triangle at a
//! hole or a crop still pairs), is smoothed over the mesh by solving
//!
//! ```text
//! min_h  Σᵢ wᵢ (hᵢ − hᵢ⁰)²  +  α Σ_(i,j) edges (hᵢ − hⱼ)²,     α = (r / ℓ)²
//! ```
//!
//! (wᵢ = 1 for a valid pair, 0 without one — those take a smooth fill from their neighbours —
//! and large at given landmarks, whose offset is 0; r = `surface_smoothing` × the source
//! diagonal, ℓ the mean edge length), by conjugate gradients; then xᵢ += hᵢ nᵢ. The offsets'
//! noise averages out over a radius of about r while the shape the TPS and the prior give is
//! kept; moves that would fold a triangle are undone. `snap` adds the former last pass that
//! puts every valid vertex exactly on the scan (it copies the scan's noise into the fit).

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use crate::correspondence::{Gates, Pair, SurfaceTarget, pair, pair_off_border};
use crate::spatial::farthest_point_sample;
use crate::tps::Tps;
use crate::{Mesh, Progress, Result};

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
    /// Correspondence gate relative to the target diagonal, for the surface passes.
    /// Default 0.01.
    pub projection_max_distance: f64,
    /// Pairs whose normals differ by more than this are rejected (radians). Default 60°.
    pub max_normal_angle: f64,
    /// Reject correspondences on triangles that touch the target's border. Default true.
    pub reject_border: bool,
    /// Surface passes after the TPS stages. Default 3.
    pub projection_passes: usize,
    /// Conjugate-gradient iterations of each surface pass's offset smoothing (0: offsets used
    /// as measured). Default 60.
    pub smoothing_iterations: usize,
    /// Smoothing radius r of the surface offsets, relative to the source's diagonal (a length
    /// of the face). Default 0.012.
    pub surface_smoothing: f64,
    /// Share τ of the tangential part of a closest-point pull that the TPS stages follow
    /// (0: along the target normal only; 1: the closest point itself). Default 0.
    pub tangential_weight: f64,
    /// λ of the landmarks in the TPS stages relative to the controls' (smaller holds them
    /// closer to their matches). Default 0.01.
    pub landmark_regularization: f64,
    /// After the surface passes, put every vertex with a valid pair exactly onto the scan (the
    /// fit then copies the scan's noise). Default false.
    pub snap: bool,
    /// With `reject_border`, the surface passes (and the snap) refuse only pairs whose closest
    /// point lies on the scan's border itself ([`crate::correspondence::pair_off_border`]):
    /// a vertex above the inside of a triangle at a hole or a crop is pulled onto it. The TPS
    /// stages keep refusing every triangle that touches the border. Default true.
    pub border_feet_only: bool,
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
            smoothing_iterations: 60,
            surface_smoothing: 0.012,
            tangential_weight: 0.0,
            landmark_regularization: 0.01,
            snap: false,
            border_feet_only: true,
        }
    }
}

/// What one refinement stage did.
#[derive(Debug, Clone, Serialize)]
pub struct RefineStage {
    /// "tps", "surface" or "snap".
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
    /// Surface and snap passes: vertices kept at their previous position because moving them
    /// would have folded a triangle.
    pub kept_against_folds: usize,
    /// Surface passes: RMS of the measured normal offsets and of the smoothed ones applied
    /// (target units); what the smoothing took out is mostly the scan's noise.
    pub offset_rms_abs: Option<[f64; 2]>,
}

/// Result of the refinement.
#[derive(Debug, Clone)]
pub struct Refined {
    /// Fitted positions (target frame), one per source vertex.
    pub positions: Vec<DVec3>,
    /// The last TPS stage (rest source → target frame), for Jacobians.
    pub tps: Option<Tps>,
    /// Positions after the TPS stages, before the surface passes.
    pub tps_positions: Vec<DVec3>,
    /// Each vertex's pair in the last surface pass (its provenance: on scan data, or not and why).
    pub last_pairs: Vec<Pair>,
    /// Stage reports.
    pub stages: Vec<RefineStage>,
}

/// A landmark the refinement keeps: the source vertex, its target position, and whether the
/// user gave it (held on its position in the surface passes) or it was searched.
#[derive(Debug, Clone, Copy)]
pub struct Anchor {
    /// Source vertex.
    pub vertex: u32,
    /// Target position.
    pub target: DVec3,
    /// Given by the user.
    pub given: bool,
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
        offset_rms_abs: None,
    };
    let mut sq = 0.0;
    for p in pairs {
        match p {
            Pair::Accepted { distance, .. } => {
                s.accepted += 1;
                sq += distance * distance;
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
/// by more than 60°: surface offsets are small, so such a turn is a fold, not a fit),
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
/// `anchors` are the landmarks, kept in every stage.
///
/// `progress`, when given, sees `("refine", done, total)` as each of its `total` stages (the TPS
/// stages, the surface passes, the snap) ends.
pub fn refine(
    source: &Mesh,
    fitted: &[DVec3],
    anchors: &[Anchor],
    target: &SurfaceTarget,
    params: &RefineParams,
    progress: Option<Progress>,
) -> Result<Refined> {
    let surface_pair: Pairing = if params.border_feet_only { pair_off_border } else { pair };
    let diag = target.mesh.bounds().diagonal();
    let cos_min = params.max_normal_angle.cos();
    let tps_gates = Gates { distance_abs: params.max_distance * diag, cos_min, reject_border: params.reject_border };
    let total = (params.regularization.len() + params.projection_passes + usize::from(params.snap)) as u64;
    let tick = |done: usize| {
        if let Some(p) = progress {
            p("refine", done as u64, total);
        }
    };
    let mut stages = Vec::new();
    let (tps_positions, last_tps) = tps_stages(source, fitted, anchors, target, &tps_gates, params, &mut stages)?;
    tick(stages.len());
    let mut x = tps_positions.clone();
    let gates = Gates { distance_abs: params.projection_max_distance * diag, ..tps_gates };
    let smoother = OffsetSmoother::new(source, &x, anchors, params.surface_smoothing * source.bounds().diagonal());
    let mut last_pairs = Vec::new();
    for _ in 0..params.projection_passes {
        let (pairs, stage) = surface_pass(source, &mut x, (target, surface_pair), &gates, &smoother, params.smoothing_iterations);
        stages.push(stage);
        last_pairs = pairs;
        tick(stages.len());
    }
    if params.snap {
        let normals = source.vertex_normals_at(&x);
        let pairs: Vec<Pair> = x.par_iter().zip(&normals).map(|(&p, &n)| surface_pair(p, n, target, &gates)).collect();
        let mut stage = tally("snap", None, &pairs);
        let before = x.clone();
        for (xi, p) in x.iter_mut().zip(&pairs) {
            if let Pair::Accepted { point, .. } = p {
                *xi = *point;
            }
        }
        stage.kept_against_folds = undo_folds(source, &before, &mut x);
        stages.push(stage);
        last_pairs = pairs;
        tick(stages.len());
    }
    if last_pairs.is_empty() {
        let normals = source.vertex_normals_at(&x);
        last_pairs = x.par_iter().zip(&normals).map(|(&p, &n)| surface_pair(p, n, target, &gates)).collect();
    }
    Ok(Refined { positions: x, tps: last_tps, tps_positions, last_pairs, stages })
}

/// The regularised-TPS stages with point-to-plane targets (module docs).
fn tps_stages(
    source: &Mesh,
    fitted: &[DVec3],
    anchors: &[Anchor],
    target: &SurfaceTarget,
    gates: &Gates,
    params: &RefineParams,
    stages: &mut Vec<RefineStage>,
) -> Result<(Vec<DVec3>, Option<Tps>)> {
    let src_diag = source.bounds().diagonal();
    let is_anchor: std::collections::HashSet<u32> = anchors.iter().map(|a| a.vertex).collect();
    let controls: Vec<u32> = farthest_point_sample(&source.positions, params.control_points).into_iter().filter(|c| !is_anchor.contains(c)).collect();
    let mut x = fitted.to_vec();
    let mut last = None;
    for &lambda in &params.regularization {
        let normals = source.vertex_normals_at(&x);
        let pairs: Vec<Pair> = controls.par_iter().map(|&c| pair(x[c as usize], normals[c as usize], target, gates)).collect();
        stages.push(tally("tps", Some(lambda), &pairs));
        let (mut src, mut dst, mut lam) = (Vec::new(), Vec::new(), Vec::new());
        for a in anchors {
            src.push(source.positions[a.vertex as usize]);
            dst.push(a.target);
            lam.push(lambda * params.landmark_regularization * src_diag);
        }
        for (&c, p) in controls.iter().zip(&pairs) {
            if let Pair::Accepted { point, triangle, .. } = *p {
                let xc = x[c as usize];
                let n = target.face_normals[triangle as usize];
                let d = point - xc;
                let along = n * n.dot(d);
                src.push(source.positions[c as usize]);
                dst.push(xc + along + params.tangential_weight * (d - along));
                lam.push(lambda * src_diag);
            }
        }
        let tps = Tps::fit_weighted(&src, &dst, &lam)?;
        x = tps.warp(&source.positions);
        last = Some(tps);
    }
    Ok((x, last))
}

/// One surface pass: measured normal offsets, smoothed, applied, folds undone.
fn surface_pass(
    source: &Mesh,
    x: &mut [DVec3],
    (target, surface_pair): (&SurfaceTarget, Pairing),
    gates: &Gates,
    smoother: &OffsetSmoother,
    iterations: usize,
) -> (Vec<Pair>, RefineStage) {
    let normals = source.vertex_normals_at(x);
    let pairs: Vec<Pair> = x.par_iter().zip(&normals).map(|(&p, &n)| surface_pair(p, n, target, gates)).collect();
    let mut stage = tally("surface", None, &pairs);
    let measured: Vec<Option<f64>> = pairs
        .iter()
        .zip(x.iter())
        .zip(&normals)
        .map(|((p, &xi), &n)| if let Pair::Accepted { point, .. } = p { Some(n.dot(*point - xi)) } else { None })
        .collect();
    let h = smoother.smooth(&measured, iterations);
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), a| (s + a * a, n + 1));
        if n > 0 { (s / n as f64).sqrt() } else { 0.0 }
    };
    stage.offset_rms_abs = Some([rms(&mut measured.iter().flatten().copied()), rms(&mut h.iter().copied())]);
    let before = x.to_vec();
    for ((xi, hi), n) in x.iter_mut().zip(&h).zip(&normals) {
        *xi += *hi * *n;
    }
    stage.kept_against_folds = undo_folds(source, &before, x);
    (pairs, stage)
}

/// A pairing function: [`pair`] or [`pair_off_border`].
type Pairing = fn(DVec3, DVec3, &SurfaceTarget, &Gates) -> Pair;

/// The screened-Laplacian smoothing of per-vertex offsets (module docs), on the source's edges.
struct OffsetSmoother {
    neighbors: Vec<Vec<u32>>,
    alpha: f64,
    /// Given landmarks: offset held at 0 with this weight.
    pinned: Vec<bool>,
}

/// Weight of a given landmark's zero offset, against 1 for a measured one.
const PIN_WEIGHT: f64 = 1e4;

impl OffsetSmoother {
    fn new(source: &Mesh, x: &[DVec3], anchors: &[Anchor], radius_abs: f64) -> OffsetSmoother {
        let neighbors = source.vertex_neighbors();
        let (mut sum, mut n) = (0.0, 0usize);
        for (i, nb) in neighbors.iter().enumerate() {
            for &j in nb.iter().filter(|&&j| j as usize > i) {
                sum += x[i].distance(x[j as usize]);
                n += 1;
            }
        }
        let edge = if n > 0 { sum / n as f64 } else { 1.0 };
        let alpha = if edge > 0.0 { (radius_abs / edge).powi(2) } else { 0.0 };
        let mut pinned = vec![false; x.len()];
        for a in anchors.iter().filter(|a| a.given) {
            pinned[a.vertex as usize] = true;
        }
        OffsetSmoother { neighbors, alpha, pinned }
    }

    /// The smoothed offsets of `measured` (None: no measurement), by preconditioned conjugate
    /// gradients on (W + αL) h = W h⁰. Sums run in vertex order, so the result does not depend
    /// on the thread count.
    fn smooth(&self, measured: &[Option<f64>], iterations: usize) -> Vec<f64> {
        let (w, h0): (Vec<f64>, Vec<f64>) =
            measured.iter().zip(&self.pinned).map(|(m, &pin)| if pin { (PIN_WEIGHT, 0.0) } else { m.map_or((0.0, 0.0), |v| (1.0, v)) }).unzip();
        if iterations == 0 || self.alpha == 0.0 {
            return h0;
        }
        // A tiny screening keeps a component without measurements well posed (its offsets → 0).
        let eps = 1e-6 * self.alpha;
        let apply = |v: &[f64]| -> Vec<f64> {
            (0..v.len())
                .into_par_iter()
                .map(|i| {
                    let nb = &self.neighbors[i];
                    let lap: f64 = nb.iter().map(|&j| v[i] - v[j as usize]).sum();
                    (w[i] + eps) * v[i] + self.alpha * lap
                })
                .collect()
        };
        let diag: Vec<f64> = (0..w.len()).map(|i| w[i] + eps + self.alpha * self.neighbors[i].len() as f64).collect();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let b: Vec<f64> = w.iter().zip(&h0).map(|(w, h)| w * h).collect();
        // Start from the measurements (the fill starts at 0).
        let mut h = h0.clone();
        let ah = apply(&h);
        let mut r: Vec<f64> = b.iter().zip(&ah).map(|(b, a)| b - a).collect();
        let mut z: Vec<f64> = r.iter().zip(&diag).map(|(r, d)| r / d).collect();
        let mut p = z.clone();
        let mut rz = dot(&r, &z);
        let tol = 1e-12 * dot(&b, &b).max(f64::MIN_POSITIVE);
        for _ in 0..iterations {
            if dot(&r, &r) <= tol {
                break;
            }
            let ap = apply(&p);
            let pap = dot(&p, &ap);
            if !(pap > 0.0) {
                break;
            }
            let a = rz / pap;
            for i in 0..h.len() {
                h[i] += a * p[i];
                r[i] -= a * ap[i];
            }
            z = r.iter().zip(&diag).map(|(r, d)| r / d).collect();
            let rz_new = dot(&r, &z);
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..p.len() {
                p[i] = z[i] + beta * p[i];
            }
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize) -> Mesh {
        let mut p = Vec::new();
        let mut t = Vec::new();
        for j in 0..n {
            for i in 0..n {
                p.push(DVec3::new(i as f64, j as f64, 0.0));
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = (j * n + i) as u32;
                t.push([a, a + 1, a + n as u32 + 1]);
                t.push([a, a + n as u32 + 1, a + n as u32]);
            }
        }
        Mesh::new(p, t)
    }

    #[test]
    fn smoothing_keeps_a_constant_offset_and_fills_gaps_with_it() {
        let m = grid(12);
        let s = OffsetSmoother::new(&m, &m.positions, &[], 3.0);
        let measured: Vec<Option<f64>> = (0..m.positions.len()).map(|i| (i % 7 != 0).then_some(0.25)).collect();
        let h = s.smooth(&measured, 200);
        // The screening ε = 1e-6 α (which keeps a component without measurements well posed)
        // pulls the field towards 0 by about ε α / w ≈ 1e-4 of it on this grid.
        for v in h {
            assert!((v - 0.25).abs() < 0.25e-4, "{v}");
        }
    }

    #[test]
    fn smoothing_takes_out_noise_and_holds_pinned_landmarks() {
        let m = grid(30);
        let anchors = [Anchor { vertex: 465, target: DVec3::ZERO, given: true }];
        let s = OffsetSmoother::new(&m, &m.positions, &anchors, 3.0);
        // Alternating ±1 noise on a 0.5 offset: the smoothed field is near 0.5 away from the pin.
        let measured: Vec<Option<f64>> = (0..m.positions.len()).map(|i| Some(0.5 + if (i + i / 30) % 2 == 0 { 1.0 } else { -1.0 })).collect();
        let h = s.smooth(&measured, 300);
        assert!(h[465].abs() < 0.01, "pinned landmark offset {}", h[465]);
        let far: Vec<f64> = (0..m.positions.len()).filter(|&i| m.positions[i].distance(m.positions[465]) > 10.0).map(|i| h[i]).collect();
        let worst = far.iter().map(|v| (v - 0.5).abs()).fold(0.0, f64::max);
        assert!(worst < 0.15, "noise ±1 left ±{worst} after smoothing");
    }

    #[test]
    fn a_flat_fit_above_a_flat_target_moves_straight_down_without_sliding() {
        use crate::bvh::Bvh;
        let source = grid(15);
        let mut tgt = grid(40);
        for p in &mut tgt.positions {
            *p = DVec3::new(p.x * 0.4 - 0.8, p.y * 0.4 - 0.8, 0.0);
        }
        let bvh = Bvh::from_mesh(&tgt);
        let face_normals = tgt.face_normals();
        let border = vec![false; tgt.positions.len()];
        let target = SurfaceTarget { mesh: &tgt, bvh: &bvh, face_normals: &face_normals, border: &border };
        let fitted: Vec<DVec3> = source.positions.iter().map(|p| *p + DVec3::new(0.0, 0.0, 0.1)).collect();
        // Surface passes only (a flat grid has no TPS: its affine part is undetermined).
        let params = RefineParams { regularization: Vec::new(), reject_border: false, max_distance: 0.1, projection_max_distance: 0.1, ..Default::default() };
        // The same with either border test (no border here: they agree).
        for border_feet_only in [false, true] {
            let params = RefineParams { border_feet_only, ..params.clone() };
            let r = refine(&source, &fitted, &[], &target, &params, None).unwrap();
            for (p, q) in r.positions.iter().zip(&source.positions) {
                assert!(p.z.abs() < 1e-6, "left {} above the target", p.z);
                assert!((p.truncate() - q.truncate()).length() < 1e-6, "slid by {}", (p.truncate() - q.truncate()).length());
            }
        }
    }
}
