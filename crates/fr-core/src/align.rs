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
    /// Distinct coarse poses screened by a short fine ICP (`screen_iterations`). Default 16.
    pub screen: usize,
    /// ICP iterations of the screening. Default 15.
    pub screen_iterations: usize,
    /// Distinct screened poses kept for the fine stage (the best pose's upside-down twin is
    /// added). Default 3.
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
    /// Largest scale accepted, as a multiple of (target diagonal / source diagonal). Default 2
    /// (a scan cropped tighter than the face).
    pub max_scale: f64,
    /// Poses whose rotations differ by more than this (radians) are distinct. Default 20°.
    pub distinct_angle: f64,
    /// When the second-best distinct pose after the coarse stage scores at least this fraction
    /// of the best, the search is widened: the best `widen_candidates` are turned by
    /// `widen_angle` about 14 axes and searched again. Default 0.8.
    pub widen_ratio: f64,
    /// Contenders turned when widening. Default 3.
    pub widen_candidates: usize,
    /// Turn of the widened search (radians). Default 20°.
    pub widen_angle: f64,
    /// Distinct poses within this fraction of the best fine score are contenders: the face
    /// check decides between them, and when it cannot, a warning says so. Default 0.9.
    pub ambiguous_ratio: f64,
    /// A contender wins the face check when its landmark shape residual is this many times
    /// smaller than every other contender's. Default 1.5.
    pub check_factor: f64,
    /// Landmarks used by the face check (spread over the source's). Default 12.
    pub check_landmarks: usize,
    /// Region radii of the face check's landmark search (as in the landmark search). Default
    /// [0.17, 0.11].
    pub check_radii: Vec<f64>,
    /// Above this landmark shape residual of the chosen pose (see [`LandmarkCheck`]), and
    /// above `max_trimmed_residual` for its best three quarters, the alignment warns that the
    /// found landmarks are not face-shaped. Default 0.15.
    pub max_shape_residual: f64,
    /// The same for the trimmed residual ([`LandmarkCheck::trimmed_residual`]): both must be
    /// exceeded, so a right pose whose outer landmarks the scan does not show (a crop, a
    /// profile view, a coarse scan) is not called wrong. Default 0.07: right poses measured
    /// 0.010–0.043 trimmed (shared cases, the alignment tests' turned, scaled, cropped,
    /// decimated and ±45° scans), while four of them measured 0.21–0.28 untrimmed and were
    /// warned about; the wrong contenders that exceed 0.15 untrimmed measured 0.074–0.151.
    pub max_trimmed_residual: f64,
    /// Below this fine score (the share of the source face's sample within `inlier_distance`
    /// of the scan) the alignment warns that little of the face lands on the scan. Default
    /// 0.3: right poses scored 0.51–0.92 on the same scans; a featureless cap 0.24 and the
    /// wrong pose a 1.5k-vertex Lee head settles on 0.22.
    pub min_score: f64,
}

impl Default for AlignParams {
    fn default() -> Self {
        AlignParams {
            rotations: 96,
            scales: vec![0.5, 0.85],
            coarse_points: 150,
            coarse_iterations: 6,
            screen: 16,
            screen_iterations: 15,
            keep: 3,
            fine_points: 500,
            fine_iterations: 150,
            trim_fraction: 0.25,
            max_normal_angle: 60f64.to_radians(),
            inlier_distance: 0.015,
            fine_max_distance: 0.1,
            fine_trim_fraction: 0.1,
            max_scale: 2.0,
            distinct_angle: 20f64.to_radians(),
            widen_ratio: 0.8,
            widen_candidates: 3,
            widen_angle: 20f64.to_radians(),
            ambiguous_ratio: 0.9,
            check_factor: 1.5,
            check_landmarks: 12,
            check_radii: vec![0.17, 0.11],
            max_shape_residual: 0.15,
            max_trimmed_residual: 0.07,
            min_score: 0.3,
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
    /// Wall time of the coarse and fine stages (automatic only; the widened search counts in
    /// the fine stage), seconds.
    pub stage_seconds: [f64; 2],
    /// Wall time of the face checks (automatic only), seconds.
    pub check_seconds: f64,
    /// Whether the search was widened because the best coarse poses scored close.
    pub widened: bool,
    /// The distinct poses that reached the fine stage, best score first, with their checks
    /// (automatic only).
    pub candidates: Vec<Candidate>,
    /// Why the chosen pose won.
    pub decision: String,
    /// What the alignment could not decide (copied into the registration report's `warnings`).
    pub warnings: Vec<String>,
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

/// The source side of the automatic search: samples, normals and the frame the hypotheses use.
struct SourceSamples {
    coarse: Vec<DVec3>,
    coarse_n: Vec<DVec3>,
    fine: Vec<DVec3>,
    fine_n: Vec<DVec3>,
    fine_b: Vec<bool>,
    /// Area-weighted mean normal (the face's front direction).
    front: DVec3,
    front_point: DVec3,
    centroid: DVec3,
    diag: f64,
}

impl SourceSamples {
    fn new(source: &Mesh, params: &AlignParams) -> SourceSamples {
        let normals = source.vertex_normals();
        let border = source.border_vertices();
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
        let c = farthest_point_sample(&source.positions, params.coarse_points);
        let f = farthest_point_sample(&source.positions, params.fine_points);
        let at = |idx: &[u32], v: &[DVec3]| idx.iter().map(|&i| v[i as usize]).collect::<Vec<_>>();
        SourceSamples {
            coarse: at(&c, &source.positions),
            coarse_n: at(&c, &normals),
            fine: at(&f, &source.positions),
            fine_n: at(&f, &normals),
            fine_b: f.iter().map(|&i| border[i as usize]).collect(),
            front,
            front_point: *source.positions.iter().max_by(|a, b| a.dot(front).total_cmp(&b.dot(front))).unwrap_or(&DVec3::ZERO),
            centroid: source.positions.iter().copied().sum::<DVec3>() / source.positions.len().max(1) as f64,
            diag: source.bounds().diagonal(),
        }
    }
}

/// One distinct pose that reached the fine stage, and what was checked about it.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    /// The pose after the fine ICP.
    pub target_from_source: Similarity,
    /// Share of the fine source sample that lands on the scan (within the inlier gate, normals
    /// agreeing), 0–1: the ranking score.
    pub score: f64,
    /// Where the pose came from: "global" (the SO(3) grid), "widened" (a turn of a close
    /// contender, tried because the best scores were close) or "upside_down" (the best pose
    /// turned 180° about the source's front direction: the face-specific flip check).
    pub origin: &'static str,
    /// The face check: a few landmarks searched from this pose (`None` without source landmarks).
    pub landmarks: Option<LandmarkCheck>,
    /// The fine ICP.
    pub icp: IcpResult,
}

/// How a few source landmarks, searched from a candidate pose (the regional ICP), agree with the
/// source's own landmark configuration. Both figures are relative to the configuration's RMS
/// radius (of the source landmarks used, scaled by the pose).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LandmarkCheck {
    /// Landmarks searched (spread over the configuration).
    pub count: usize,
    /// RMS residual of the best similarity from the source configuration to the found one: a
    /// face-shaped answer is small (identity and expression only), a wrong pose distorts it.
    pub shape_residual: f64,
    /// The same over the best three quarters of the landmarks (fitted again to them): a wrong
    /// pose distorts most of the configuration, a right one whose outer landmarks the scan does
    /// not show only those.
    pub trimmed_residual: f64,
    /// Median distance the search moved the landmarks from where the pose put them.
    pub moved: f64,
}

/// Fully automatic alignment of `source` onto the target (any unit, position, orientation).
pub fn automatic(source: &Mesh, target: &AlignTarget, params: &AlignParams) -> Result<Alignment> {
    automatic_checked(source, &[], target, params)
}

/// [`automatic`], with the source's landmark vertices for the face check of the best candidates
/// (empty: no landmark check).
pub fn automatic_checked(source: &Mesh, landmarks: &[u32], target: &AlignTarget, params: &AlignParams) -> Result<Alignment> {
    if params.rotations == 0 || params.scales.is_empty() || params.keep == 0 {
        return Err(Error::input("alignment parameters", "need at least one rotation, one scale and one kept hypothesis"));
    }
    let src = SourceSamples::new(source, params);
    let s0 = target.mesh.bounds().diagonal() / src.diag;
    let search = Search { src: &src, target, params, s0 };
    let t0 = std::time::Instant::now();
    let hyps = search.hypotheses();
    let coarse = search.coarse(&hyps, "global");
    let t_coarse = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    // Screening: a short fine ICP of the best distinct coarse poses (the coarse ranking is
    // unreliable on partial scans; the fine ICP's basin is wide).
    let mut pool = search.screen(&search.distinct(&coarse, params.screen));
    let close = |pool: &[Hypothesis]| {
        let d = search.distinct(pool, 2);
        d.len() > 1 && d[1].0 >= params.widen_ratio * d[0].0
    };
    let widened = close(&pool);
    if widened {
        let turned: Vec<Similarity> = search.distinct(&pool, params.widen_candidates).iter().flat_map(|c| search.turns(&c.1)).collect();
        let turned = search.coarse(&turned, "widened");
        pool.extend(search.screen(&search.distinct(&turned, params.screen)));
        pool.sort_by(|a, b| b.0.total_cmp(&a.0));
    }
    let mut finalists = search.distinct(&pool, params.keep);
    if let Some(&(_, best, _)) = finalists.first() {
        finalists.push((0.0, search.upside_down(&best), "upside_down"));
    }
    let mut candidates: Vec<Candidate> = Vec::new();
    for c in search.fine(&finalists, params.fine_iterations) {
        if candidates.iter().all(|k| search.different(&k.target_from_source, &c.target_from_source)) {
            candidates.push(c);
        }
    }
    let t_fine = t1.elapsed().as_secs_f64();
    if candidates.is_empty() {
        return Err(Error::numerical("alignment", "no alignment hypothesis converged: is the target a face?"));
    }
    let t2 = std::time::Instant::now();
    // The face check: the best pose and every contender within `ambiguous_ratio` of it.
    let contender = params.ambiguous_ratio * candidates[0].score;
    for c in candidates.iter_mut().filter(|c| c.score >= contender) {
        c.landmarks = landmark_check(source, landmarks, &c.target_from_source, target, params);
    }
    let t_check = t2.elapsed().as_secs_f64();
    let (winner, decision, warnings) = decide(&mut candidates, &search, params);
    let best = candidates[winner].clone();
    let runner_up_score = candidates
        .iter()
        .enumerate()
        .filter(|(i, c)| *i != winner && search.different(&c.target_from_source, &best.target_from_source))
        .map(|(_, c)| c.score)
        .fold(0.0, f64::max);
    Ok(Alignment {
        target_from_source: best.target_from_source,
        method: "automatic",
        hypotheses: hyps.len() + if widened { params.widen_candidates * TURN_AXES.len() } else { 0 },
        score: best.score,
        runner_up_score,
        icp: Some(best.icp),
        stage_seconds: [t_coarse, t_fine],
        check_seconds: t_check,
        widened,
        candidates,
        decision,
        warnings,
    })
}

/// Axes (source frame, unnormalised) the widened search turns a contender about.
const TURN_AXES: [[f64; 3]; 14] = [
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
    [1.0, 1.0, 1.0],
    [1.0, 1.0, -1.0],
    [1.0, -1.0, 1.0],
    [1.0, -1.0, -1.0],
    [-1.0, 1.0, 1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, -1.0, -1.0],
];

/// A pose with its score and where it came from.
type Hypothesis = (f64, Similarity, &'static str);

/// The automatic search's shared state.
struct Search<'a> {
    src: &'a SourceSamples,
    target: &'a AlignTarget<'a>,
    params: &'a AlignParams,
    /// Target diagonal / source diagonal.
    s0: f64,
}

impl Search<'_> {
    /// The global grid: every rotation × scale, nose on the target's extreme point along the
    /// rotated front direction, and centroids together.
    fn hypotheses(&self) -> Vec<Similarity> {
        let mesh = self.target.mesh;
        // Support points and the centroid from an even stride over the target (≤ 20 000 points).
        let stride = mesh.positions.len().div_ceil(20_000).max(1);
        let tgt_sample: Vec<DVec3> = mesh.positions.iter().step_by(stride).copied().collect();
        let tgt_centroid = tgt_sample.iter().copied().sum::<DVec3>() / tgt_sample.len().max(1) as f64;
        let mut hyps = Vec::new();
        for r in rotation_samples(self.params.rotations) {
            let f = r * self.src.front;
            let sup = *tgt_sample.iter().max_by(|a, b| a.dot(f).total_cmp(&b.dot(f))).unwrap_or(&tgt_centroid);
            for &k in &self.params.scales {
                let s = k * self.s0;
                hyps.push(Similarity { rotation: r, scale: s, translation: sup - s * (r * self.src.front_point) });
                hyps.push(Similarity { rotation: r, scale: s, translation: tgt_centroid - s * (r * self.src.centroid) });
            }
        }
        hyps
    }

    fn icp_target(&self) -> IcpTarget<'_> {
        IcpTarget { tree: self.target.tree, normals: Some(self.target.normals), border: Some(self.target.border) }
    }

    fn coarse_icp(&self) -> IcpParams {
        IcpParams {
            max_iterations: self.params.coarse_iterations,
            trim_fraction: self.params.trim_fraction,
            max_normal_angle: Some(self.params.max_normal_angle),
            estimate_scale: true,
            reject_border: true,
            ..Default::default()
        }
    }

    fn scale_ok(&self, t: &Similarity) -> bool {
        let lo = self.params.scales.iter().copied().fold(f64::INFINITY, f64::min);
        t.scale > 0.25 * self.s0 * lo && t.scale < self.params.max_scale * self.s0
    }

    /// Inlier fraction of the fine sample under `t`.
    fn fine_score(&self, t: &Similarity) -> f64 {
        let gate = self.params.inlier_distance * self.src.diag * t.scale;
        score(t, &self.src.fine, &self.src.fine_n, self.target, gate, self.params.max_normal_angle.cos())
    }

    /// The coarse ICP of every hypothesis, scored on the fine sample; best first (ties by
    /// hypothesis order: the sort is stable, so the result is deterministic).
    fn coarse(&self, hyps: &[Similarity], origin: &'static str) -> Vec<Hypothesis> {
        let p = self.coarse_icp();
        let cloud = Cloud { points: &self.src.coarse, normals: Some(&self.src.coarse_n), border: None };
        let mut out: Vec<Hypothesis> = hyps
            .par_iter()
            .map(|h| match icp::icp(cloud, self.icp_target(), *h, &p) {
                Ok(r) if self.scale_ok(&r.target_from_source) => (self.fine_score(&r.target_from_source), r.target_from_source, origin),
                _ => (0.0, *h, origin),
            })
            .collect();
        out.sort_by(|a, b| b.0.total_cmp(&a.0));
        out
    }

    /// Whether two poses differ (rotation by more than `distinct_angle`, or the source centroid
    /// mapped more than 5 % of the scaled source diagonal apart).
    fn different(&self, a: &Similarity, b: &Similarity) -> bool {
        let turn = Similarity { rotation: a.rotation.transpose() * b.rotation, ..Similarity::IDENTITY }.angle();
        turn > self.params.distinct_angle || a.apply(self.src.centroid).distance(b.apply(self.src.centroid)) > 0.05 * self.src.diag * b.scale
    }

    /// The first `k` mutually distinct entries of a best-first pool.
    fn distinct(&self, pool: &[Hypothesis], k: usize) -> Vec<Hypothesis> {
        let mut out: Vec<Hypothesis> = Vec::new();
        for c in pool.iter().filter(|c| c.0 > 0.0) {
            if out.len() >= k {
                break;
            }
            if out.iter().all(|o| self.different(&o.1, &c.1)) {
                out.push(*c);
            }
        }
        out
    }

    /// `t` turned by `widen_angle` about each of [`TURN_AXES`] (source frame, about the source
    /// centroid, which stays where `t` puts it).
    fn turns(&self, t: &Similarity) -> Vec<Similarity> {
        TURN_AXES.iter().map(|a| self.turned(t, DMat3::from_axis_angle(DVec3::from_array(*a).normalize(), self.params.widen_angle))).collect()
    }

    fn turned(&self, t: &Similarity, r: DMat3) -> Similarity {
        let rotation = t.rotation * r;
        Similarity { rotation, scale: t.scale, translation: t.apply(self.src.centroid) - t.scale * (rotation * self.src.centroid) }
    }

    /// `t` turned 180° about the source's front direction: the face upside down.
    fn upside_down(&self, t: &Similarity) -> Similarity {
        self.turned(t, DMat3::from_axis_angle(self.src.front, std::f64::consts::PI))
    }

    /// [`Self::fine`] with `screen_iterations`, as hypotheses.
    fn screen(&self, poses: &[Hypothesis]) -> Vec<Hypothesis> {
        self.fine(poses, self.params.screen_iterations).into_iter().map(|c| (c.score, c.target_from_source, c.origin)).collect()
    }

    /// The fine ICP (`iterations`) of every pose, scored; best first.
    fn fine(&self, finalists: &[Hypothesis], iterations: usize) -> Vec<Candidate> {
        let p = IcpParams {
            max_iterations: iterations,
            max_correspondence_distance: Some(self.params.fine_max_distance),
            trim_fraction: self.params.fine_trim_fraction,
            symmetric: true,
            reject_border: true,
            ..self.coarse_icp()
        };
        let cloud = Cloud { points: &self.src.fine, normals: Some(&self.src.fine_n), border: Some(&self.src.fine_b) };
        let mut out: Vec<Candidate> = finalists
            .par_iter()
            .filter_map(|(_, t, origin)| {
                let icp = icp::icp(cloud, self.icp_target(), *t, &p).ok()?;
                let tf = icp.target_from_source;
                self.scale_ok(&tf).then(|| Candidate { target_from_source: tf, score: self.fine_score(&tf), origin, landmarks: None, icp })
            })
            .collect();
        out.sort_by(|a, b| b.score.total_cmp(&a.score));
        out
    }
}

/// The face check of one pose (see [`LandmarkCheck`]); `None` with fewer than 4 landmarks.
fn landmark_check(source: &Mesh, landmarks: &[u32], t: &Similarity, target: &AlignTarget, params: &AlignParams) -> Option<LandmarkCheck> {
    let pts: Vec<DVec3> = landmarks.iter().map(|&v| source.positions[v as usize]).collect();
    let pick: Vec<usize> = farthest_point_sample(&pts, params.check_landmarks).into_iter().map(|i| i as usize).collect();
    if pick.len() < 4 {
        return None;
    }
    let aligned: Vec<DVec3> = source.positions.iter().map(|&p| t.apply(p)).collect();
    let normals = source.vertex_normals_at(&aligned);
    let face = crate::Aabb::from_points(&aligned).diagonal();
    let src_tree = PointTree::new(&aligned);
    let icp_target = IcpTarget { tree: target.tree, normals: Some(target.normals), border: Some(target.border) };
    let search = crate::landmarks::LandmarkSearchParams { radii: params.check_radii.clone(), ..Default::default() };
    let from: Vec<DVec3> = pick.iter().map(|&i| t.apply(pts[i])).collect();
    let found: Vec<DVec3> = from
        .par_iter()
        .map(|&p| crate::landmarks::regional_fit(p, &aligned, &normals, &src_tree, face, icp_target, &search).map(|(r, _)| r.apply(p)).unwrap_or(p))
        .collect();
    let c = from.iter().copied().sum::<DVec3>() / from.len() as f64;
    let radius = (from.iter().map(|p| p.distance_squared(c)).sum::<f64>() / from.len() as f64).sqrt().max(f64::MIN_POSITIVE);
    let fit = rigid::umeyama(&from, &found, None).ok()?;
    let sq = |fit: &Similarity, i: usize| fit.apply(from[i]).distance_squared(found[i]);
    let rms_over = |fit: &Similarity, idx: &[usize]| (idx.iter().map(|&i| sq(fit, i)).sum::<f64>() / idx.len() as f64).sqrt();
    let mut order: Vec<usize> = (0..from.len()).collect();
    let rms = rms_over(&fit, &order);
    // The best three quarters by residual, refitted.
    let residual: Vec<f64> = order.iter().map(|&i| sq(&fit, i)).collect();
    order.sort_by(|&a, &b| residual[a].total_cmp(&residual[b]));
    order.truncate((3 * order.len()).div_ceil(4));
    let (kept_from, kept_found): (Vec<DVec3>, Vec<DVec3>) = order.iter().map(|&i| (from[i], found[i])).unzip();
    let trimmed = rigid::umeyama(&kept_from, &kept_found, None).map_or(rms, |f| rms_over(&f, &order));
    let mut moved: Vec<f64> = from.iter().zip(&found).map(|(a, b)| a.distance(*b)).collect();
    moved.sort_by(f64::total_cmp);
    Some(LandmarkCheck { count: from.len(), shape_residual: rms / radius, trimmed_residual: trimmed / radius, moved: moved[moved.len() / 2] / radius })
}

/// Picks the winner among the scored candidates (best score first): the best score, unless a
/// contender within `ambiguous_ratio` of it passes the face check clearly better. Returns the
/// winner's index, why it won, and warnings when the choice stays uncertain.
fn decide(candidates: &mut [Candidate], search: &Search, params: &AlignParams) -> (usize, String, Vec<String>) {
    let best = &candidates[0];
    let mut warnings = Vec::new();
    let contenders: Vec<usize> = (1..candidates.len())
        .filter(|&i| {
            candidates[i].score >= params.ambiguous_ratio * best.score && search.different(&candidates[i].target_from_source, &best.target_from_source)
        })
        .collect();
    let residual = |c: &Candidate| c.landmarks.map_or(f64::INFINITY, |l| l.shape_residual);
    let mut winner = 0;
    let mut decision = match contenders.first() {
        None => {
            let next = candidates.iter().skip(1).find(|c| search.different(&c.target_from_source, &best.target_from_source)).map_or(0.0, |c| c.score);
            format!("best score {:.3} clearly ahead of the next distinct pose ({next:.3})", best.score)
        }
        Some(_) => String::new(),
    };
    if !contenders.is_empty() {
        let by_face =
            std::iter::once(0).chain(contenders.iter().copied()).min_by(|&a, &b| residual(&candidates[a]).total_cmp(&residual(&candidates[b]))).unwrap_or(0);
        let others =
            std::iter::once(0).chain(contenders.iter().copied()).filter(|&i| i != by_face).map(|i| residual(&candidates[i])).fold(f64::INFINITY, f64::min);
        let r = residual(&candidates[by_face]);
        if r.is_finite() && r * params.check_factor <= others {
            winner = by_face;
            decision = format!(
                "{} poses scored within {:.0} % of the best ({:.3}); the face check decided: landmark shape residual {r:.3} vs {others:.3}",
                contenders.len() + 1,
                100.0 * (1.0 - params.ambiguous_ratio),
                best.score
            );
        } else {
            decision = format!(
                "{} poses scored within {:.0} % of the best ({:.3}); the face check did not separate them: kept the best score",
                contenders.len() + 1,
                100.0 * (1.0 - params.ambiguous_ratio),
                best.score
            );
            warnings.push(format!(
                "alignment: ambiguous: {} distinct poses fit the scan about equally well (scores {}) and the landmark check did not separate them; the pose may be wrong — give --tgt-landmarks",
                contenders.len() + 1,
                std::iter::once(best.score).chain(contenders.iter().map(|&i| candidates[i].score)).map(|s| format!("{s:.3}")).collect::<Vec<_>>().join(", ")
            ));
        }
    }
    if let Some(l) = candidates[winner].landmarks.filter(|l| l.shape_residual > params.max_shape_residual && l.trimmed_residual > params.max_trimmed_residual) {
        warnings.push(format!(
            "alignment: the landmarks searched from the chosen pose do not have the source's configuration (shape residual {:.3} > {:.3}, {:.3} > {:.3} for its best three quarters): the pose may be wrong — give --tgt-landmarks",
            l.shape_residual, params.max_shape_residual, l.trimmed_residual, params.max_trimmed_residual
        ));
    }
    if candidates[winner].score < params.min_score {
        warnings.push(format!(
            "alignment: only {:.0} % of the source face lands on the scan (below {:.0} %): the scan may not be a face, or the pose may be wrong — give --tgt-landmarks",
            100.0 * candidates[winner].score,
            100.0 * params.min_score
        ));
    }
    (winner, decision, warnings)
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
