//! Tracking an expression scan from the fitted neutral: a person's own blendshapes from an
//! expression session.
//!
//! Each expression scan of a session is *tracked from the neutral fit*, not registered from
//! scratch. With the fitted neutral Nᵢ (in the neutral scan's frame) the model of the expression
//! is `S(Nᵢ + Dᵢ)`, S = scan_from_neutral the rigid head motion and D the expression, a
//! displacement in the neutral's frame. Three fits follow one another, each starting where the
//! one before ended, each a Gauss–Newton fit of S and the coefficients of a linear basis of D:
//!
//! 1. **prior**: D = Σₖ cₖ Bₖ, the source's own blendshapes carried onto the fitted neutral (what
//!    faces do; the skin's slide along the surface comes with them). They are carried by the
//!    rotation and scale of the neutral registration's prior fit when it ran one
//!    ([`SessionNeutral::prior_pose`], [`crate::animation::ScaleMode::Prior`]: an expression
//!    does not stretch with the face's proportions), else by its Jacobian. Without a prior this
//!    stage is the smooth free field of stage 3.
//! 2. **gains**: each blendshape that stage 1 activated is reshaped by a smooth gain field,
//!    D = Σₖ Σₘ cₖ (1 + gₖₘ) φₖₘ Bₖ with φₖₘ a partition of unity over Mₖ farthest-point centres
//!    on the mode's own support Ωₖ, Mₖ = min(`gain_centres`, ⌈area(Ωₖ) / h²⌉), h =
//!    `gain_spacing` × the face's diagonal (a small support, an eyelid, gets few fields): this
//!    person's version of the expression (stronger here, weaker there); the weak modes of stage 1
//!    are dropped.
//! 3. **residual** (`residual_centres` > 0): a free smooth field Σₘ φₘ aₘ (aₘ ∈ ℝ³) for what no
//!    blendshape shows.
//!
//! Each Gauss–Newton step minimises, in the neutral's frame,
//!
//! ```text
//! Σᵢ (nᵢ·(xᵢ − qᵢ))²  +  w_t Σⱼ ‖xⱼ − tⱼ‖²  +  Σₖ μₖ cₖ²
//! ```
//!
//! over a farthest-point sample i (closest points qᵢ on the scan, gated by distance, normal and
//! the scan's border as the registration gates them) and, when both scans are textured, the
//! texture matches j: the scan textures belong to the skin, so a small feature of the neutral's
//! texture around vertex j (a colour rare in its neighbourhood) is found again near the model in
//! the expression scan; the centroid of that colour there, less the vertex's offset from the
//! centroid in the neutral, is tⱼ. That pins the slide along the surface that point-to-plane
//! distances cannot see (an eyelid closing over the eye). μₖ relaxes from stiff to
//! `regularization` times mode k's own diagonal entry of the normal equations (at least
//! `regularization_floor` times their mean), so it is dimensionless and holds a small mode (an
//! eyelid) no harder than a large one (the jaw) for what each moves; S is rigid (a session has
//! one scale).
//!
//! The result is checked: a scan is *rejected* (not the same person, or the tracking failed)
//! when the median distance of the fit to it or the fraction of the neutral's face that found it
//! says so. No file I/O here.

use std::time::Instant;

use glam::{DMat3, DVec3};
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::animation::{RetargetParams, RetargetReport, retarget};
use crate::basis::ShapeBasis;
use crate::bvh::Bvh;
use crate::correspondence::{Gates, Pair, SurfaceTarget, pair};
use crate::metrics::{ErrorStats, surface_error};
use crate::rigid::Similarity;
use crate::spatial::{PointTree, farthest_point_sample};
use crate::texture::{RgbaImage, SurfaceColour};
use crate::{Error, Mesh, Result};

/// One Gauss–Newton fit's parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StageParams {
    /// Vertices sampled (farthest-point) for the correspondences; a neutral with no more
    /// vertices than this uses all of them. Default 10000: an eyelid is about 1 % of a face's
    /// area, and with 1500 samples (some 16 on it) which of session_000's blinks were found
    /// depended on where the samples fell (the same session tracked from the true neutral placed
    /// eyes_closed 72 % off; with every vertex, 26 %).
    pub samples: usize,
    /// Gauss–Newton steps (each with new correspondences). Default 40.
    pub max_iterations: usize,
    /// Stop when the correspondence RMSE changes by less than this fraction (once relaxed).
    /// Default 1e-3.
    pub rmse_epsilon: f64,
    /// Dimensionless Tikhonov weight on the coefficients at the end: each coefficient is held by
    /// this times its own diagonal entry of the normal equations (what the mode moves at the
    /// paired samples), at least `regularization_floor` times their mean. Default 1e-3.
    pub regularization: f64,
    /// The least diagonal entry the regularization scales, as a fraction of their mean. Default
    /// 0.1. Scaled by the mean alone (as before), a small mode was held hardest: an eyelid's
    /// blink, which moves few samples, ended at about 60 % of its weight (session_000's
    /// eyes_closed from the same neutral: 22.4 % off, 18.8 % with this rule); with no floor a
    /// mode that moves almost nothing would be free.
    pub regularization_floor: f64,
    /// The first step's weight; it relaxes by `regularization_decay` per step: the fit starts
    /// stiff (few, large modes move), which keeps it out of local minima. Default 1.
    pub initial_regularization: f64,
    /// Factor per step. Default 0.5.
    pub regularization_decay: f64,
    /// Correspondence gate, relative to the scan's diagonal. Default 0.08 (an open jaw moves the
    /// chin by several percent of it).
    pub max_distance: f64,
    /// Pairs whose normals differ by more than this are rejected (radians). Default 35°.
    pub max_normal_angle: f64,
    /// Reject correspondences on triangles touching the scan's outer border (its crop: the
    /// model may extend beyond it). Default true.
    pub reject_border: bool,
    /// With `reject_border`, reject those at the scan's inner borders too (the eye and mouth
    /// openings, holes). Default false: a closing eyelid's evidence lies along the eye's
    /// opening (rejecting it there, the fitted lids of session_000's eyes_closed closed about
    /// half as far).
    pub inner_borders: bool,
    /// With `reject_border`, still accept border pairs of the model's own border vertices (the
    /// rim of an eye or the mouth pairing with the same rim of the scan). Default false.
    pub pair_rims: bool,
    /// Weight of a texture match (its three rows) against one point-to-plane row. Default 0
    /// (off): on the shared session session_000 the matches as implemented made the fits worse
    /// (median pooled error 9.6 % → 36 %), so they are not used unless asked for.
    pub texture_weight: f64,
}

impl Default for StageParams {
    fn default() -> Self {
        StageParams {
            samples: 10_000,
            max_iterations: 40,
            rmse_epsilon: 1e-3,
            regularization: 1e-3,
            regularization_floor: 0.1,
            initial_regularization: 1.0,
            regularization_decay: 0.5,
            max_distance: 0.08,
            max_normal_angle: 35f64.to_radians(),
            reject_border: true,
            inner_borders: false,
            pair_rims: false,
            texture_weight: 0.0,
        }
    }
}

/// Tracking parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackParams {
    /// Stage 1: the prior blendshapes and the head motion.
    pub prior: StageParams,
    /// Stages 2 and 3: the local fits (they start less stiff, stage 1 has placed the face, and end
    /// stiffer: `regularization` 0.03). A partial object keeps these defaults for the fields it
    /// does not give (not [`StageParams`]' own).
    #[serde(deserialize_with = "local_stage")]
    pub local: StageParams,
    /// Centres of each active mode's gain field (stage 2), at most. Default 10; 0 turns the
    /// stage off.
    pub gain_centres: usize,
    /// The gain fields' finest spacing h, relative to the diagonal of the face (the fitted
    /// neutral's vertices on the neutral scan): a mode whose support has area A gets
    /// ⌈A / h²⌉ centres when that is fewer than `gain_centres`. Default 0.07 (about 2.5 cm on
    /// an adult face, a little less than an eye's width): a person's version of a blendshape is
    /// smooth at the scale of a facial feature. Finer, on a small support, the gains fit the
    /// few pairs there: an eyelid is about 1 % of the face's area (some 16 of 1500 samples), and
    /// with 10 gain fields on it session_000's eyes_closed was fitted 24.7 % off, with 2
    /// 22.4 %; the large supports (jaw, lips, cheeks, brows) keep their 10.
    pub gain_spacing: f64,
    /// Stage 2 reshapes the prior modes whose displacement (mean over the vertices) is at least
    /// this fraction of the largest mode's. Default 0.05.
    pub active_fraction: f64,
    /// Stage 2 reshapes only the modes whose largest displacement on the face (at their stage-1
    /// weight) is at least this many times stage 1's correspondence RMSE: a mode that moves the
    /// face by less than the scan's noise is not seen, and its gain fields, scaled to what it
    /// moves, would fit the noise. Default 5.
    pub min_active_displacement: f64,
    /// At most this many modes are reshaped (the strongest). Default 6.
    pub max_active_modes: usize,
    /// Centres of the free smooth residual of stage 3 (3 modes each); 0 turns it off. Without a
    /// prior stage 1 is this field with at least 24 centres. Default 0.
    pub residual_centres: usize,
    /// Texture matches: the search radius around the model, relative to the scan's diagonal.
    /// Default 0.03.
    pub texture_radius: f64,
    /// Texture matches: colours within this RGB distance (0–255) are the same. Default 40.
    pub texture_tolerance: f64,
    /// Texture matches: a vertex's colour is a feature when at most this fraction of its
    /// neighbourhood in the neutral has it. Default 0.3.
    pub texture_rarity: f64,
    /// Distance gate of the surface error and of the fitted fraction, relative to the scan's
    /// diagonal. Default 0.01.
    pub surface_gate: f64,
    /// A scan is rejected when the median distance of its fit to it exceeds this, relative to the
    /// scan's diagonal. Default 0.002.
    pub max_median_error: f64,
    /// A scan is rejected when less than this fraction of the neutral's face (the fitted
    /// neutral's vertices on the neutral scan) lies on it. Default 0.7.
    pub min_fitted_fraction: f64,
}

impl Default for TrackParams {
    fn default() -> Self {
        TrackParams {
            prior: StageParams::default(),
            local: StageParams { initial_regularization: 0.03, regularization: 0.03, ..Default::default() },
            gain_centres: 10,
            gain_spacing: 0.07,
            active_fraction: 0.05,
            min_active_displacement: 5.0,
            max_active_modes: 6,
            residual_centres: 0,
            texture_radius: 0.03,
            texture_tolerance: 40.0,
            texture_rarity: 0.3,
            surface_gate: 0.01,
            max_median_error: 0.002,
            min_fitted_fraction: 0.7,
        }
    }
}

/// The local stages' parameters from a partial JSON object: the fields it gives over
/// [`TrackParams::default`]'s `local` (unknown fields refused).
fn local_stage<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<StageParams, D::Error> {
    use serde::de::Error as _;
    let given = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
    let mut merged = match serde_json::to_value(TrackParams::default().local) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => return Err(D::Error::custom("local: cannot take the defaults")),
    };
    merged.extend(given);
    serde_json::from_value(serde_json::Value::Object(merged)).map_err(D::Error::custom)
}

impl TrackParams {
    /// Checks the parameters; `what` names them in errors.
    pub fn check(&self, what: &str) -> Result<()> {
        let bad = |m: String| Err(Error::input(what, m));
        for (name, p) in [("prior", &self.prior), ("local", &self.local)] {
            let ok = p.samples >= 8
                && p.max_iterations >= 1
                && p.max_iterations <= 10_000
                && p.max_distance > 0.0
                && p.regularization >= 0.0
                && (0.0..=1.0).contains(&p.regularization_floor)
                && p.initial_regularization >= 0.0
                && (0.0..=1.0).contains(&p.regularization_decay)
                && p.texture_weight >= 0.0;
            if !ok {
                return bad(format!(
                    "{name}: samples ≥ 8, max_iterations 1..=10000, max_distance > 0, regularizations ≥ 0, regularization_floor and regularization_decay in [0, 1], texture_weight ≥ 0"
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.active_fraction) || !(0.0..=1.0).contains(&self.min_fitted_fraction) || !(0.0..=1.0).contains(&self.texture_rarity) {
            return bad("active_fraction, min_fitted_fraction and texture_rarity must be in [0, 1]".into());
        }
        let positive = [self.surface_gate, self.max_median_error, self.texture_radius, self.texture_tolerance, self.gain_spacing].iter().all(|&x| x > 0.0);
        if !positive {
            return bad("surface_gate, max_median_error, texture_radius, texture_tolerance and gain_spacing must be > 0".into());
        }
        if !(self.min_active_displacement >= 0.0) {
            return bad("min_active_displacement must be ≥ 0".into());
        }
        if self.gain_centres > 200 || self.residual_centres > 200 || self.max_active_modes > 64 {
            return bad("gain_centres and residual_centres must be ≤ 200, max_active_modes ≤ 64".into());
        }
        Ok(())
    }
}

/// A textured scan's surface as dense coloured points (a barycentric grid on every triangle),
/// for the texture matches.
pub struct ColourCloud {
    tree: PointTree,
    colours: Vec<[f64; 3]>,
}

impl ColourCloud {
    /// Samples `colour`'s mesh: `n`² points per triangle.
    pub fn new(colour: &SurfaceColour, n: usize) -> ColourCloud {
        let mesh = colour.mesh();
        let n = n.max(1);
        let grid: Vec<DVec3> = (0..n)
            .flat_map(|i| (0..n - i).flat_map(move |j| [(i as f64 + 1.0 / 3.0, j as f64 + 1.0 / 3.0), (i as f64 + 2.0 / 3.0, j as f64 + 2.0 / 3.0)]))
            .filter(|(a, b)| a + b < n as f64)
            .map(|(a, b)| DVec3::new(a / n as f64, b / n as f64, 1.0 - (a + b) / n as f64))
            .collect();
        let samples: Vec<(DVec3, [f64; 3])> = (0..mesh.triangles.len())
            .into_par_iter()
            .flat_map_iter(|t| {
                let [a, b, c] = mesh.corners(t);
                grid.iter().map(move |w| (w.x * a + w.y * b + w.z * c, colour.at(t as u32, *w))).collect::<Vec<_>>()
            })
            .collect();
        let points: Vec<DVec3> = samples.iter().map(|s| s.0).collect();
        ColourCloud { tree: PointTree::new(&points), colours: samples.into_iter().map(|s| s.1).collect() }
    }

    /// Within `radius_abs` of `p`: how many points there are, and the count and centroid of those
    /// within `tolerance` of `colour`.
    fn matching(&self, p: DVec3, radius_abs: f64, colour: [f64; 3], tolerance: f64) -> (usize, usize, DVec3) {
        let mut idx = self.tree.within(p, radius_abs);
        idx.sort_unstable();
        let t2 = tolerance * tolerance;
        let (mut k, mut sum) = (0, DVec3::ZERO);
        for &i in &idx {
            let c = self.colours[i as usize];
            if (0..3).map(|a| (c[a] - colour[a]).powi(2)).sum::<f64>() <= t2 {
                k += 1;
                sum += self.tree.points()[i as usize];
            }
        }
        (idx.len(), k, if k > 0 { sum / k as f64 } else { p })
    }
}

/// A texture feature of the neutral at a fitted vertex: its colour, how many neighbourhood points
/// of the neutral have it, and the vertex's offset from their centroid (neutral frame).
#[derive(Debug, Clone, Copy)]
pub struct Feature {
    /// The vertex.
    pub vertex: u32,
    colour: [f64; 3],
    count: usize,
    offset: DVec3,
}

/// The texture features of the fitted neutral: at its vertices `candidates`, those whose colour
/// (sampled from the neutral scan where they lie) is rare in their neighbourhood.
pub fn texture_features(
    neutral: &[DVec3],
    candidates: &[u32],
    scan: &SurfaceTarget,
    colour: &SurfaceColour,
    cloud: &ColourCloud,
    params: &TrackParams,
) -> Vec<Feature> {
    let diag = scan.mesh.bounds().diagonal();
    let r = params.texture_radius * diag;
    candidates
        .par_iter()
        .filter_map(|&v| {
            let h = scan.bvh.closest_point(neutral[v as usize], params.surface_gate * diag)?;
            let c = colour.at(h.triangle, h.barycentric);
            let (all, k, centroid) = cloud.matching(h.point, r, c, params.texture_tolerance);
            let rare = k >= 4 && (k as f64) <= params.texture_rarity * all as f64;
            rare.then_some(Feature { vertex: v, colour: c, count: k, offset: neutral[v as usize] - centroid })
        })
        .collect()
}

/// The texture side of a tracking run: the neutral's features and the expression scan's colours.
pub struct TextureCue<'a> {
    /// Features of the fitted neutral ([`texture_features`]).
    pub features: &'a [Feature],
    /// The expression scan's coloured points.
    pub cloud: &'a ColourCloud,
}

/// What the tracker starts from: the fitted neutral and what is known about it.
pub struct TrackSource<'a> {
    /// The fitted neutral (the source's topology), in the neutral scan's frame.
    pub neutral: &'a Mesh,
    /// The prior blendshapes on the fitted neutral's vertices, in its units (the source's own
    /// blendshapes carried over, e.g. by [`crate::animation::retarget`]), if any.
    pub prior: Option<&'a ShapeBasis>,
    /// Per vertex of the fitted neutral: does it lie on the neutral scan (its face area)?
    pub face: &'a [bool],
}

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StageStop {
    /// The RMSE stopped changing.
    Converged,
    /// `max_iterations` ran.
    MaxIterations,
}

/// One stage of a tracking run.
#[derive(Debug, Clone, Serialize)]
pub struct TrackStage {
    /// "prior", "gains" or "residual".
    pub stage: &'static str,
    /// Modes fitted.
    pub modes: usize,
    /// Gauss–Newton iterations.
    pub iterations: usize,
    /// Why it stopped.
    pub stop: StageStop,
    /// Accepted sample correspondences at the end.
    pub accepted: usize,
    /// Samples tried.
    pub samples: usize,
    /// Texture matches used in the last step (0 without textures).
    pub texture_matches: usize,
    /// Correspondence RMSE at the first and the last search (scan units).
    pub rmse_abs: [f64; 2],
    /// Seconds.
    pub seconds: f64,
}

/// One stage's result.
struct StageFit {
    coefficients: Vec<f64>,
    scan_from_neutral: Similarity,
    report: TrackStage,
}

/// A correspondence in the neutral's frame: vertex, target point, normal (zero for a texture
/// match: point-to-point) and weight.
type Row = (u32, DVec3, DVec3, f64);

/// Fits the rigid head motion and `basis`'s coefficients (rest positions `rest` on `neutral`'s
/// topology) to the scan, from `init`.
#[allow(clippy::too_many_arguments)]
fn fit_stage(
    stage: &'static str,
    neutral: &Mesh,
    rest: &[DVec3],
    basis: &ShapeBasis,
    init: Similarity,
    scan: &SurfaceTarget,
    texture: Option<&TextureCue>,
    params: &StageParams,
    track: &TrackParams,
) -> Result<StageFit> {
    let t0 = Instant::now();
    let k = basis.len();
    let diag = scan.mesh.bounds().diagonal();
    let samples = farthest_point_sample(rest, params.samples);
    let own_border = neutral.border_vertices();
    let cen = samples.iter().map(|&v| rest[v as usize]).sum::<DVec3>() / samples.len().max(1) as f64;
    let (mut c, mut s) = (vec![0.0; k], init);
    let mut report = TrackStage {
        stage,
        modes: k,
        iterations: 0,
        stop: StageStop::MaxIterations,
        accepted: 0,
        samples: samples.len(),
        texture_matches: 0,
        rmse_abs: [f64::NAN; 2],
        seconds: 0.0,
    };
    let mut prev = f64::INFINITY;
    for it in 0..params.max_iterations {
        let shape = basis.apply(rest, &c);
        let model: Vec<DVec3> = shape.iter().map(|&p| s.apply(p)).collect();
        let normals = neutral.vertex_normals_at(&model);
        let (mut rows, rmse) = plane_rows(&samples, &model, &normals, &own_border, &s, scan, params, diag);
        report.accepted = rows.len();
        if it == 0 {
            report.rmse_abs[0] = rmse;
        }
        report.rmse_abs[1] = rmse;
        report.iterations = it + 1;
        if rows.len() < k.max(8) {
            return Err(Error::numerical(format!("tracking ({stage})"), format!("only {} of {} samples found the scan", rows.len(), samples.len())));
        }
        let reg = (params.initial_regularization * params.regularization_decay.powi(it as i32)).max(params.regularization);
        if reg <= params.regularization && (prev - rmse).abs() <= params.rmse_epsilon * rmse {
            report.stop = StageStop::Converged;
            break;
        }
        prev = rmse;
        if let Some(t) = texture.filter(|_| params.texture_weight > 0.0) {
            let before = rows.len();
            rows.extend(texture_rows(t, &model, &s, track, params.texture_weight, diag));
            report.texture_matches = rows.len() - before;
        }
        let step = solve_step(&rows, &shape, basis, &c, cen, reg, params.regularization_floor)?;
        for j in 0..k {
            c[j] += step[j];
        }
        let omega = DVec3::new(step[k], step[k + 1], step[k + 2]);
        let tau = DVec3::new(step[k + 3], step[k + 4], step[k + 5]);
        let rot = if omega.length() > 0.0 { DMat3::from_axis_angle(omega.normalize(), omega.length()) } else { DMat3::IDENTITY };
        // δS(x) = cen + rot·(x − cen) + τ, applied before S.
        s = s.then_after(&Similarity { rotation: rot, scale: 1.0, translation: cen + tau - rot * cen });
    }
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(StageFit { coefficients: c, scan_from_neutral: s, report })
}

/// Point-to-plane correspondences of the samples (in the neutral's frame) and their RMSE. Pairs on
/// the scan's border are rejected (`reject_border`), with `pair_rims` except for the model's own
/// border vertices.
#[allow(clippy::too_many_arguments)]
fn plane_rows(
    samples: &[u32],
    model: &[DVec3],
    normals: &[DVec3],
    own_border: &[bool],
    s: &Similarity,
    scan: &SurfaceTarget,
    params: &StageParams,
    diag: f64,
) -> (Vec<Row>, f64) {
    let cos_min = params.max_normal_angle.cos();
    let gate = params.max_distance * diag;
    let pairs: Vec<Pair> = samples
        .par_iter()
        .map(|&v| {
            let gates = Gates { distance_abs: gate, cos_min, reject_border: params.reject_border && !(params.pair_rims && own_border[v as usize]) };
            pair(model[v as usize], normals[v as usize], scan, &gates)
        })
        .collect();
    let inv = s.inverse();
    let mut rows = Vec::with_capacity(samples.len());
    let mut sq = 0.0;
    for (&v, p) in samples.iter().zip(&pairs) {
        if let Pair::Accepted { point, distance, triangle } = *p {
            rows.push((v, inv.apply(point), inv.rotate(scan.face_normals[triangle as usize]), 1.0));
            sq += distance * distance;
        }
    }
    let rmse = if rows.is_empty() { f64::INFINITY } else { (sq / rows.len() as f64).sqrt() };
    (rows, rmse)
}

/// Texture matches of the features at the current model (in the neutral's frame): the centroid
/// of the feature's colour near the model, less its offset in the neutral, when about as much
/// of that colour is found there as in the neutral.
fn texture_rows(t: &TextureCue, model: &[DVec3], s: &Similarity, params: &TrackParams, weight: f64, diag: f64) -> Vec<Row> {
    let inv = s.inverse();
    let r = params.texture_radius * diag;
    let found: Vec<Option<Row>> = t
        .features
        .par_iter()
        .map(|f| {
            let (_, k, centroid) = t.cloud.matching(model[f.vertex as usize], r, f.colour, params.texture_tolerance);
            let ratio = k as f64 / f.count.max(1) as f64;
            ((0.5..=2.0).contains(&ratio)).then(|| (f.vertex, inv.apply(centroid) + f.offset, DVec3::ZERO, weight))
        })
        .collect();
    found.into_iter().flatten().collect()
}

/// One regularised Gauss–Newton step: unknowns [δc (k), ω (3), τ (3)]; the linearised model of
/// vertex v is x + B δc + ω × (x − cen) + τ.
fn solve_step(rows: &[Row], shape: &[DVec3], basis: &ShapeBasis, c: &[f64], cen: DVec3, reg: f64, floor: f64) -> Result<Vec<f64>> {
    let k = basis.len();
    let unknowns = k + 6;
    let push = |v: u32, x: DVec3, dir: DVec3, out: &mut Vec<f64>| {
        out.extend(basis.deltas.iter().map(|d| dir.dot(d[v as usize])));
        out.extend_from_slice(&(x - cen).cross(dir).to_array());
        out.extend_from_slice(&dir.to_array());
    };
    let (mut a, mut b) = (Vec::with_capacity(3 * rows.len() * unknowns), Vec::with_capacity(3 * rows.len()));
    for &(v, q, n, w) in rows {
        let x = shape[v as usize];
        let sw = w.sqrt();
        let dirs: &[DVec3] = if n == DVec3::ZERO { &[DVec3::X, DVec3::Y, DVec3::Z] } else { std::slice::from_ref(&n) };
        for &d in dirs {
            push(v, x, sw * d, &mut a);
            b.push(sw * d.dot(q - x));
        }
    }
    let a = DMatrix::from_row_slice(b.len(), unknowns, &a);
    let at = a.transpose();
    let mut n = &at * &a;
    let mut rhs = &at * DVector::from_vec(b);
    let least = floor * (0..k).map(|j| n[(j, j)]).sum::<f64>() / k.max(1) as f64;
    for j in 0..k {
        let mu = reg * n[(j, j)].max(least);
        n[(j, j)] += mu;
        rhs[j] -= mu * c[j];
    }
    let step =
        n.cholesky().ok_or_else(|| Error::numerical("tracking", "the normal equations are not positive definite (too few correspondences?)"))?.solve(&rhs);
    if step.iter().any(|x| !x.is_finite()) {
        return Err(Error::numerical("tracking", "non-finite step"));
    }
    Ok(step.iter().copied().collect())
}

/// A prior mode's coefficient.
#[derive(Debug, Clone, Serialize)]
pub struct ModeWeight {
    /// Mode name.
    pub name: String,
    /// Its coefficient after stage 1.
    pub weight: f64,
}

/// What tracking one scan measured.
#[derive(Debug, Clone, Serialize)]
pub struct TrackReport {
    /// Head motion scan_from_neutral (rigid: the expression model S(N + D) onto the scan).
    pub scan_from_neutral: Similarity,
    /// Its rotation angle, radians.
    pub head_rotation: f64,
    /// The same in degrees.
    pub head_rotation_deg: f64,
    /// How far the head's centre (the fitted neutral's face centroid) moved, scan units.
    pub head_translation_abs: [f64; 3],
    /// The stages run, in order.
    pub stages: Vec<TrackStage>,
    /// The prior modes stage 1 activated (≥ `active_fraction` of the strongest), strongest first.
    pub active_modes: Vec<ModeWeight>,
    /// Texture features of the neutral used (0 without textures).
    pub texture_features: usize,
    /// Distance of the tracked face (the neutral's face-area vertices) to the scan, relative to
    /// the scan's diagonal (`surface_gate`; border triangles excluded).
    pub surface_error: ErrorStats,
    /// Fraction of the neutral's face-area vertices that lie on the scan after tracking.
    pub fitted_fraction: f64,
    /// Mean length of the expression displacement, neutral-scan units.
    pub displacement_mean_abs: f64,
    /// Largest displacement.
    pub displacement_max_abs: f64,
    /// False when the scan is rejected (see `warnings`): not the same person, or not tracked.
    pub accepted: bool,
    /// Why it was rejected.
    pub warnings: Vec<String>,
    /// Seconds for the whole scan.
    pub seconds: f64,
}

/// A tracked expression scan.
#[derive(Debug, Clone)]
pub struct Tracked {
    /// The expression displacement of each fitted-neutral vertex, in the neutral scan's frame
    /// with the head motion removed (a blendshape of the fitted neutral).
    pub displacement: Vec<DVec3>,
    /// The expression fit in the scan's own frame: S(N + D).
    pub positions: Vec<DVec3>,
    /// What was measured.
    pub report: TrackReport,
}

/// Tracks one expression scan from the fitted neutral (see the module doc); `texture` when both
/// the neutral and this scan are textured.
pub fn track(source: &TrackSource, scan: &SurfaceTarget, texture: Option<&TextureCue>, params: &TrackParams) -> Result<Tracked> {
    let t0 = Instant::now();
    params.check("track parameters")?;
    let n = source.neutral.positions.len();
    if source.face.len() != n {
        return Err(Error::input("track", format!("face mask of {} vertices for a neutral of {n}", source.face.len())));
    }
    // The pairs' border gate: the scan's outer border, or every border (`inner_borders`).
    let outer = scan.mesh.outer_border_vertices();
    let outer_scan = SurfaceTarget { border: &outer, ..*scan };
    let mut stages = Vec::new();
    let mut rest = source.neutral.positions.clone();
    let mut s = Similarity::IDENTITY;
    let mut active_modes = Vec::new();
    // Each stage's coefficients and its correspondence RMSE at the end.
    let mut stage = |name, rest: &[DVec3], basis: &ShapeBasis, s: &mut Similarity, p: &StageParams| -> Result<(Vec<f64>, f64)> {
        let pairing = if p.inner_borders { scan } else { &outer_scan };
        let fit = fit_stage(name, source.neutral, rest, basis, *s, pairing, texture, p, params)?;
        *s = fit.scan_from_neutral;
        let rmse = fit.report.rmse_abs[1];
        stages.push(fit.report);
        Ok((fit.coefficients, rmse))
    };
    match source.prior {
        Some(prior) => {
            let (c, rmse) = stage("prior", &rest, prior, &mut s, &params.prior)?;
            let active = active(prior, &c, source.face, rmse, params);
            active_modes = active.iter().map(|&k| ModeWeight { name: prior.names[k].clone(), weight: c[k] }).collect();
            if params.gain_centres > 0 && !active.is_empty() {
                // The active modes at their weights are the rest of the gain fit (the weak modes
                // are dropped: they fit noise); its coefficients are changes of their gains.
                let mut kept = vec![0.0; prior.len()];
                active.iter().for_each(|&k| kept[k] = c[k]);
                rest = prior.apply(&rest, &kept);
                let gains = gain_basis(source.face, &source.neutral.triangles, prior, &c, &active, &rest, params);
                let (g, _) = stage("gains", &rest, &gains, &mut s, &params.local)?;
                rest = gains.apply(&rest, &g);
            } else {
                rest = prior.apply(&rest, &c);
            }
        }
        None => {
            let basis = residual_basis(&rest, source.face, params.residual_centres.max(24));
            let (c, _) = stage("residual", &rest, &basis, &mut s, &params.prior)?;
            rest = basis.apply(&rest, &c);
        }
    }
    if source.prior.is_some() && params.residual_centres > 0 {
        let basis = residual_basis(&rest, source.face, params.residual_centres);
        let (c, _) = stage("residual", &rest, &basis, &mut s, &params.local)?;
        rest = basis.apply(&rest, &c);
    }
    let displacement: Vec<DVec3> = rest.iter().zip(&source.neutral.positions).map(|(a, b)| *a - *b).collect();
    let positions: Vec<DVec3> = rest.iter().map(|&p| s.apply(p)).collect();
    let mut report = judge(source, scan, params, s, &displacement, &positions, stages, active_modes, t0);
    report.texture_features = texture.map_or(0, |t| t.features.len());
    Ok(Tracked { displacement, positions, report })
}

/// The prior modes that stage 1 activated: mean displacement ≥ `active_fraction` of the strongest
/// mode's (and > 0), largest displacement on the face (`face`) ≥ `min_active_displacement` times
/// the stage's correspondence RMSE `rmse_abs`, at most `max_active_modes`, strongest first (ties
/// by index).
fn active(prior: &ShapeBasis, c: &[f64], face: &[bool], rmse_abs: f64, params: &TrackParams) -> Vec<usize> {
    let strength: Vec<f64> = prior.deltas.iter().zip(c).map(|(d, &w)| w.abs() * d.iter().map(|v| v.length()).sum::<f64>() / d.len().max(1) as f64).collect();
    let reach = |k: usize| c[k].abs() * prior.deltas[k].iter().zip(face).filter(|(_, f)| **f).map(|(v, _)| v.length()).fold(0.0, f64::max);
    let top = strength.iter().cloned().fold(0.0, f64::max);
    let mut idx: Vec<usize> = (0..strength.len())
        .filter(|&k| strength[k] > 0.0 && strength[k] >= params.active_fraction * top && reach(k) >= params.min_active_displacement * rmse_abs)
        .collect();
    idx.sort_by(|&a, &b| strength[b].total_cmp(&strength[a]).then(a.cmp(&b)));
    idx.truncate(params.max_active_modes);
    idx
}

/// A smooth partition of unity: `m` farthest-point centres among the vertices `among` (all
/// vertices when `among` is empty), Gaussian weights of width the mean distance between
/// neighbouring centres, normalised per vertex (computed relative to the nearest centre, so far
/// vertices do not underflow). Returns `fields[centre][vertex]`.
pub fn partition_of_unity(positions: &[DVec3], among: &[usize], m: usize) -> Vec<Vec<f64>> {
    let pts: Vec<DVec3> = if among.is_empty() { positions.to_vec() } else { among.iter().map(|&i| positions[i]).collect() };
    let centres: Vec<DVec3> = farthest_point_sample(&pts, m.max(1)).into_iter().map(|i| pts[i as usize]).collect();
    let nearest = |a: usize| centres.iter().enumerate().filter(|(b, _)| *b != a).map(|(_, q)| centres[a].distance(*q)).fold(f64::INFINITY, f64::min);
    let spacing =
        if centres.len() > 1 { (0..centres.len()).map(nearest).sum::<f64>() / centres.len() as f64 } else { crate::Aabb::from_points(positions).diagonal() };
    let inv = 1.0 / (2.0 * spacing * spacing).max(f64::MIN_POSITIVE);
    let mut fields = vec![vec![0.0; positions.len()]; centres.len()];
    for (i, p) in positions.iter().enumerate() {
        let d2: Vec<f64> = centres.iter().map(|c| p.distance_squared(*c)).collect();
        let lo = d2.iter().cloned().fold(f64::INFINITY, f64::min);
        let w: Vec<f64> = d2.iter().map(|d| (-(d - lo) * inv).exp()).collect();
        let sum: f64 = w.iter().sum();
        for (f, wi) in fields.iter_mut().zip(&w) {
            f[i] = wi / sum;
        }
    }
    fields
}

/// The vertices where `delta` moves by at least 5 % of its largest displacement.
fn support(delta: &[DVec3], face: &[bool]) -> Vec<usize> {
    let top = delta.iter().map(|d| d.length()).fold(0.0, f64::max);
    (0..delta.len()).filter(|&i| face[i] && delta[i].length() >= 0.05 * top && top > 0.0).collect()
}

/// Stage 2's basis: each active prior mode at its stage-1 weight, times each field of a partition
/// of unity over that mode's own support (so each mode is reshaped at its own scale), with as many
/// centres as the support's area holds at `gain_spacing` (at most `gain_centres`).
fn gain_basis(face: &[bool], triangles: &[[u32; 3]], prior: &ShapeBasis, c: &[f64], active: &[usize], rest: &[DVec3], params: &TrackParams) -> ShapeBasis {
    let among: Vec<DVec3> = rest.iter().zip(face).filter(|(_, f)| **f).map(|(p, _)| *p).collect();
    let spacing = params.gain_spacing * crate::Aabb::from_points(&among).diagonal();
    let mut area = vec![0.0; rest.len()];
    for t in triangles {
        let [a, b, d] = t.map(|i| rest[i as usize]);
        let third = (b - a).cross(d - a).length() / 6.0;
        t.iter().for_each(|&i| area[i as usize] += third);
    }
    let mut out = ShapeBasis::default();
    for &k in active {
        let sup = support(&prior.deltas[k], face);
        let a: f64 = sup.iter().map(|&i| area[i]).sum();
        let centres = ((a / (spacing * spacing)).ceil() as usize).min(params.gain_centres).max(1);
        let fields = partition_of_unity(rest, &sup, centres);
        for (m, f) in fields.iter().enumerate() {
            out.names.push(format!("{}:gain{m}", prior.names[k]));
            out.deltas.push(prior.deltas[k].iter().zip(f).map(|(d, w)| c[k] * w * *d).collect());
        }
    }
    out
}

/// A free smooth displacement field: three modes (x, y, z) per field of a partition of unity
/// over the face, each of length 1 % of the face's diagonal at weight 1.
fn residual_basis(positions: &[DVec3], face: &[bool], centres: usize) -> ShapeBasis {
    let among: Vec<usize> = (0..positions.len()).filter(|&i| face[i]).collect();
    let fields = partition_of_unity(positions, &among, centres);
    let len = 0.01 * crate::Aabb::from_points(positions).diagonal();
    let mut out = ShapeBasis::default();
    for (m, f) in fields.iter().enumerate() {
        for (a, axis) in [DVec3::X, DVec3::Y, DVec3::Z].into_iter().enumerate() {
            out.names.push(format!("residual{m}:{}", ["x", "y", "z"][a]));
            out.deltas.push(f.iter().map(|w| len * w * axis).collect());
        }
    }
    out
}

/// The report of a tracked scan: head motion, surface error, fitted fraction, and whether it is
/// accepted.
#[allow(clippy::too_many_arguments)]
fn judge(
    source: &TrackSource,
    scan: &SurfaceTarget,
    params: &TrackParams,
    s: Similarity,
    displacement: &[DVec3],
    positions: &[DVec3],
    stages: Vec<TrackStage>,
    active_modes: Vec<ModeWeight>,
    t0: Instant,
) -> TrackReport {
    let diag = scan.mesh.bounds().diagonal();
    let face_pos: Vec<DVec3> = positions.iter().zip(source.face).filter(|(_, f)| **f).map(|(p, _)| *p).collect();
    let se = surface_error(&face_pos, scan.bvh, &scan.mesh.triangles, scan.border, params.surface_gate, diag);
    let on = se.face_area.iter().filter(|&&f| f).count();
    let fitted_fraction = if face_pos.is_empty() { 0.0 } else { on as f64 / face_pos.len() as f64 };
    let centre = source.neutral.positions.iter().zip(source.face).filter(|(_, f)| **f).map(|(p, _)| *p).sum::<DVec3>() / face_pos.len().max(1) as f64;
    let lens: Vec<f64> = displacement.iter().map(|d| d.length()).collect();
    let mut warnings = Vec::new();
    if se.stats.count == 0 || se.stats.median > params.max_median_error {
        warnings.push(format!(
            "the tracked face lies {:.3} % of the scan's diagonal from it (median; at most {:.3} % accepted): not the same person, or the tracking failed",
            100.0 * se.stats.median,
            100.0 * params.max_median_error
        ));
    }
    if fitted_fraction < params.min_fitted_fraction {
        warnings.push(format!(
            "only {:.1} % of the neutral's face lies on the scan after tracking (at least {:.0} % needed): not the same face, or the tracking failed",
            100.0 * fitted_fraction,
            100.0 * params.min_fitted_fraction
        ));
    }
    let angle = s.angle();
    TrackReport {
        scan_from_neutral: s,
        head_rotation: angle,
        head_rotation_deg: angle.to_degrees(),
        head_translation_abs: (s.apply(centre) - centre).to_array(),
        stages,
        active_modes,
        texture_features: 0,
        surface_error: se.stats,
        fitted_fraction,
        displacement_mean_abs: lens.iter().sum::<f64>() / lens.len().max(1) as f64,
        displacement_max_abs: lens.iter().cloned().fold(0.0, f64::max),
        accepted: warnings.is_empty(),
        warnings,
        seconds: t0.elapsed().as_secs_f64(),
    }
}

/// Points of the surface sampled per triangle for the texture matches (n² per triangle).
pub const COLOUR_GRID: usize = 3;

/// One expression scan of a session, as read (see [`track_session`]).
#[derive(Debug, Clone)]
pub struct SessionScan {
    /// Its name: the morph target's and the output folder's (see [`check_scan_name`]).
    pub name: String,
    /// How the report names the scan (its file, or the caller's name for it).
    pub label: String,
    /// The scan, as read (it is cleaned before tracking).
    pub mesh: Mesh,
    /// Its texture image, when it has one (used when the scan has texture coordinates).
    pub image: Option<RgbaImage>,
    /// Reading it, seconds (the cleaning's time is added).
    pub read_seconds: f64,
}

/// Checks a scan's name: 1–64 ASCII letters, digits, `_` or `-` (it names a folder). The error
/// says what a name must be.
pub fn check_scan_name(name: &str) -> std::result::Result<(), String> {
    let ok = !name.is_empty() && name.len() <= 64 && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if ok { Ok(()) } else { Err("NAME must be 1-64 letters, digits, '_' or '-'".into()) }
}

/// A session's scans, cleaned: names checked and unique (`what` names the scans in errors), each
/// cleaned as a registration cleans its target, with its texture image kept only when the
/// cleaned scan has texture coordinates.
pub fn clean_scans(scans: &[SessionScan], what: &str) -> Result<Vec<SessionScan>> {
    let mut seen = std::collections::BTreeSet::new();
    let mut out = Vec::with_capacity(scans.len());
    for s in scans {
        check_scan_name(&s.name).map_err(|m| Error::input(format!("{what} {:?}", s.name), m))?;
        if !seen.insert(s.name.as_str()) {
            return Err(Error::input(what, format!("the name {:?} is given twice", s.name)));
        }
        let t = Instant::now();
        let mesh = crate::clean::clean(&s.mesh, &Default::default(), &s.label)?.mesh;
        let image = s.image.clone().filter(|_| mesh.uv.is_some());
        out.push(SessionScan { name: s.name.clone(), label: s.label.clone(), mesh, image, read_seconds: s.read_seconds + t.elapsed().as_secs_f64() });
    }
    Ok(out)
}

/// One scan's section of a session's report.
#[derive(Debug, Clone, Serialize)]
pub struct ScanSection {
    /// The scan's name.
    pub name: String,
    /// The scan (its file).
    pub scan: String,
    /// "tracked", "rejected" (see tracking.warnings) or "failed" (see error).
    pub status: &'static str,
    /// Why tracking failed.
    pub error: Option<String>,
    /// Reading and cleaning the scan, seconds.
    pub read_seconds: f64,
    /// What tracking measured.
    pub tracking: Option<TrackReport>,
    /// Output folder of this scan's fit (NAME/registered.obj), null when not written.
    pub output: Option<String>,
}

/// A session's scans tracked from the fitted neutral.
#[derive(Debug, Clone)]
pub struct SessionTracking {
    /// Per scan, in the given order.
    pub scans: Vec<ScanSection>,
    /// The accepted scans, in the given order: (name, tracked fit).
    pub targets: Vec<(String, Tracked)>,
    /// How the prior was carried onto the fitted neutral (`None` without a prior).
    pub prior_transfer: Option<RetargetReport>,
    /// The neutral scan's cleaning and texture features, the prior's transfer and the tracking
    /// of every scan, seconds.
    pub seconds: f64,
}

impl SessionTracking {
    /// One line per scan not tracked: why it was left out.
    pub fn warnings(&self) -> Vec<String> {
        let mut warnings = Vec::new();
        for s in &self.scans {
            let why = match (&s.error, &s.tracking) {
                (Some(e), _) => e.clone(),
                (None, Some(t)) if !t.accepted => t.warnings.join("; "),
                _ => continue,
            };
            warnings.push(format!("--scan {}: not tracked, left out of blendshapes.glb: {why}", s.name));
        }
        warnings
    }
}

/// The neutral of a session, as the tracker starts from it.
pub struct SessionNeutral<'a> {
    /// The source face (the prior's blendshapes are on its vertices).
    pub source: &'a Mesh,
    /// The source registered onto the neutral scan, in its frame.
    pub fitted: &'a Mesh,
    /// The neutral scan, as read (cleaned by [`track_session`]).
    pub scan: &'a Mesh,
    /// How errors name the neutral scan.
    pub scan_name: &'a str,
    /// Its texture image, when it has one.
    pub image: Option<&'a RgbaImage>,
    /// The neutral registration's prior fit (source → neutral scan), when it ran one: the
    /// expression prior is carried onto the fitted neutral by its rotation and scale
    /// ([`crate::animation::ScaleMode::Prior`]), else by the registration's Jacobian.
    pub prior_pose: Option<crate::rigid::Similarity>,
}

/// Tracks every scan of a session from the fitted neutral `neutral`, with the expression prior
/// `prior` on the *source's* vertices (carried onto the fitted neutral by [`retarget`]); the
/// scans already cleaned ([`clean_scans`]). A scan that fails or is rejected is reported, not an
/// error.
pub fn track_session(neutral: &SessionNeutral, prior: Option<&ShapeBasis>, scans: &[SessionScan], params: &TrackParams) -> Result<SessionTracking> {
    let t0 = Instant::now();
    params.check("track parameters")?;
    let (source, fitted) = (neutral.source, neutral.fitted);
    let neutral_scan = crate::clean::clean(neutral.scan, &Default::default(), neutral.scan_name)?.mesh;
    let face = face_mask(fitted, &neutral_scan);
    let use_texture = params.prior.texture_weight > 0.0 || params.local.texture_weight > 0.0;
    let neutral_image = neutral.image.filter(|_| use_texture && neutral_scan.uv.is_some());
    let features = neutral_image.and_then(|image| neutral_features(fitted, &face, &neutral_scan, image, params));
    let (carried, prior_transfer) = match prior {
        Some(b) => {
            let carry = match neutral.prior_pose {
                Some(pose) => RetargetParams { scale: crate::animation::ScaleMode::Prior, prior_pose: Some(pose), ..Default::default() },
                None => RetargetParams::default(),
            };
            let (deltas, rep) = retarget(source, fitted, &b.deltas, &carry)?;
            (Some(ShapeBasis { names: b.names.clone(), deltas }), Some(rep))
        }
        None => (None, None),
    };
    let ts = TrackSource { neutral: fitted, prior: carried.as_ref(), face: &face };
    let mut sections = Vec::with_capacity(scans.len());
    let mut targets = Vec::new();
    for scan in scans {
        let features = features.as_deref().filter(|_| scan.image.is_some());
        let (section, result) = track_one(scan, features, &ts, params);
        if let Some(t) = result {
            targets.push((scan.name.clone(), t));
        }
        sections.push(section);
    }
    Ok(SessionTracking { scans: sections, targets, prior_transfer, seconds: t0.elapsed().as_secs_f64() })
}

/// The fitted neutral's vertices on the neutral scan (within 1 % of its diagonal, off its border).
fn face_mask(fitted: &Mesh, scan: &Mesh) -> Vec<bool> {
    let bvh = Bvh::from_mesh(scan);
    let border = scan.border_vertices();
    surface_error(&fitted.positions, &bvh, &scan.triangles, &border, 0.01, scan.bounds().diagonal()).face_area
}

/// The neutral's texture features ([`texture_features`]) at its face vertices, when the neutral
/// scan has texture coordinates.
fn neutral_features(fitted: &Mesh, face: &[bool], scan: &Mesh, image: &RgbaImage, params: &TrackParams) -> Option<Vec<Feature>> {
    let colour = SurfaceColour::new(scan, image)?;
    let cloud = ColourCloud::new(&colour, COLOUR_GRID);
    let bvh = Bvh::from_mesh(scan);
    let normals = scan.face_normals();
    let border = scan.border_vertices();
    let target = SurfaceTarget { mesh: scan, bvh: &bvh, face_normals: &normals, border: &border };
    let candidates: Vec<u32> = (0..fitted.positions.len() as u32).filter(|&v| face[v as usize]).collect();
    Some(texture_features(&fitted.positions, &candidates, &target, &colour, &cloud, params))
}

/// Tracks one scan: its report section, and the tracked result when accepted.
fn track_one(scan: &SessionScan, features: Option<&[Feature]>, ts: &TrackSource, params: &TrackParams) -> (ScanSection, Option<Tracked>) {
    let mesh = &scan.mesh;
    let bvh = Bvh::from_mesh(mesh);
    let normals = mesh.face_normals();
    let border = mesh.border_vertices();
    let target = SurfaceTarget { mesh, bvh: &bvh, face_normals: &normals, border: &border };
    let mut section = ScanSection {
        name: scan.name.clone(),
        scan: scan.label.clone(),
        status: "failed",
        error: None,
        read_seconds: scan.read_seconds,
        tracking: None,
        output: None,
    };
    let colour = scan.image.as_ref().and_then(|i| SurfaceColour::new(mesh, i));
    let cloud = features.and(colour.as_ref()).map(|c| ColourCloud::new(c, COLOUR_GRID));
    let cue = features.zip(cloud.as_ref()).map(|(features, cloud)| TextureCue { features, cloud });
    match track(ts, &target, cue.as_ref(), params) {
        Ok(t) => {
            section.status = if t.report.accepted { "tracked" } else { "rejected" };
            section.tracking = Some(t.report.clone());
            (section, t.report.accepted.then_some(t))
        }
        Err(e) => {
            section.error = Some(e.to_string());
            (section, None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::Bvh;

    /// An ellipsoid with three different axes (so a rotation shows) and a two-mode "expression"
    /// basis: a bump at the north pole, a dent at the east.
    fn setup() -> (Mesh, ShapeBasis) {
        let (p, t) = crate::testing::icosphere(4);
        let mesh = Mesh::new(p.iter().map(|p| DVec3::new(p.x, 0.75 * p.y, 0.55 * p.z)).collect(), t);
        let bump = |c: DVec3, a: f64| mesh.positions.iter().map(|p| a * (-(p.distance_squared(c)) / 0.2).exp() * *p).collect::<Vec<_>>();
        (mesh.clone(), ShapeBasis { names: vec!["bump".into(), "dent".into()], deltas: vec![bump(DVec3::Z, 0.25), bump(DVec3::X, -0.2)] })
    }

    fn target_of(mesh: &Mesh, positions: Vec<DVec3>) -> (Mesh, Bvh, Vec<DVec3>, Vec<bool>) {
        let m = mesh.with_positions(positions);
        let bvh = Bvh::from_mesh(&m);
        let n = m.face_normals();
        let b = m.border_vertices();
        (m, bvh, n, b)
    }

    #[test]
    fn recovers_the_head_motion_and_the_expression() {
        let (neutral, prior) = setup();
        let truth = [0.8, 0.0];
        let motion = Similarity {
            rotation: DMat3::from_axis_angle(DVec3::new(1.0, -2.0, 0.5).normalize(), 4f64.to_radians()),
            scale: 1.0,
            translation: DVec3::new(0.05, -0.02, 0.03),
        };
        let expr = prior.apply(&neutral.positions, &truth);
        let (m, bvh, n, b) = target_of(&neutral, expr.iter().map(|&p| motion.apply(p)).collect());
        let scan = SurfaceTarget { mesh: &m, bvh: &bvh, face_normals: &n, border: &b };
        let face = vec![true; neutral.positions.len()];
        let source = TrackSource { neutral: &neutral, prior: Some(&prior), face: &face };
        let t = track(&source, &scan, None, &TrackParams::default()).unwrap();
        let r = &t.report;
        let rot_err = Similarity { rotation: r.scan_from_neutral.rotation.transpose() * motion.rotation, ..Similarity::IDENTITY }.angle().to_degrees();
        assert!(rot_err < 0.05, "rotation {rot_err}° off ({:?})", r.stages);
        assert!((r.head_rotation_deg - 4.0).abs() < 0.05);
        let err: f64 = t.displacement.iter().zip(&expr).zip(&neutral.positions).map(|((d, e), p)| (*d - (*e - *p)).length()).sum();
        let size: f64 = expr.iter().zip(&neutral.positions).map(|(e, p)| (*e - *p).length()).sum();
        assert!(err < 0.05 * size, "pooled displacement error {}", err / size);
        assert!(r.accepted && r.warnings.is_empty(), "{:?}", r.warnings);
        assert_eq!(r.active_modes[0].name, "bump");
        assert!(r.stages.iter().all(|s| s.iterations > 0));
        // The fit in the scan's frame lies on the scan.
        assert!(r.surface_error.median < 1e-3, "{:?}", r.surface_error);
    }

    #[test]
    fn a_small_mode_is_held_no_harder_than_a_large_one() {
        // A wide bump and a narrow one (an eyelid beside a jaw): each regularized by what it
        // moves, the narrow one comes out at its weight; held by the mean of the normal
        // equations' diagonal (a floor of 1), it is shrunk.
        let (neutral, wide) = setup();
        let narrow: Vec<DVec3> = neutral.positions.iter().map(|p| 0.3 * (-(p.distance_squared(-DVec3::X)) / 0.004).exp() * *p).collect();
        let prior = ShapeBasis { names: vec!["wide".into(), "narrow".into()], deltas: vec![wide.deltas[0].clone(), narrow] };
        let expr = prior.apply(&neutral.positions, &[0.8, 0.8]);
        let (m, bvh, n, b) = target_of(&neutral, expr);
        let scan = SurfaceTarget { mesh: &m, bvh: &bvh, face_normals: &n, border: &b };
        let face = vec![true; neutral.positions.len()];
        let source = TrackSource { neutral: &neutral, prior: Some(&prior), face: &face };
        let weight = |floor: f64| {
            let mut params = TrackParams { gain_centres: 0, ..TrackParams::default() };
            params.prior.regularization = 0.02;
            params.prior.regularization_floor = floor;
            let t = track(&source, &scan, None, &params).unwrap();
            t.report.active_modes.iter().find(|m| m.name == "narrow").map_or(0.0, |m| m.weight)
        };
        let (own, mean) = (weight(0.1), weight(1.0));
        assert!((own - 0.8).abs() < 0.03 * 0.8, "the narrow mode's weight {own} (truth 0.8)");
        assert!(mean < own - 0.03 * 0.8, "held by the mean it is {mean}, by its own {own}");
    }

    #[test]
    fn another_shape_is_rejected() {
        let (neutral, prior) = setup();
        // Not this face: stretched by 25 % along one axis.
        let (m, bvh, n, b) = target_of(&neutral, neutral.positions.iter().map(|p| DVec3::new(1.25 * p.x, p.y, p.z)).collect());
        let scan = SurfaceTarget { mesh: &m, bvh: &bvh, face_normals: &n, border: &b };
        let face = vec![true; neutral.positions.len()];
        let source = TrackSource { neutral: &neutral, prior: Some(&prior), face: &face };
        let t = track(&source, &scan, None, &TrackParams::default()).unwrap();
        assert!(!t.report.accepted, "{:?}", t.report.surface_error);
        assert!(!t.report.warnings.is_empty());
    }

    #[test]
    fn partitions_of_unity_sum_to_one_and_are_local() {
        let (neutral, _) = setup();
        let all: Vec<usize> = (0..neutral.positions.len()).collect();
        let f = partition_of_unity(&neutral.positions, &all, 12);
        assert_eq!(f.len(), 12);
        for i in 0..neutral.positions.len() {
            let s: f64 = f.iter().map(|g| g[i]).sum();
            assert!((s - 1.0).abs() < 1e-12);
        }
        // Each field is local: somewhere it is well above the uniform weight.
        let peaks: Vec<f64> = f.iter().map(|g| g.iter().cloned().fold(0.0, f64::max)).collect();
        assert!(peaks.iter().all(|&p| p > 2.0 / 12.0), "a field is nowhere twice the uniform weight 1/12: peaks {peaks:?}");
    }

    #[test]
    fn a_small_support_gets_few_gain_fields() {
        let (neutral, mut prior) = setup();
        // A third mode on a small patch (an eyelid's share of the face): a few percent of the area.
        let c = neutral.positions.iter().copied().fold(DVec3::NEG_INFINITY, DVec3::max) * DVec3::Y;
        prior.names.push("small".into());
        prior.deltas.push(neutral.positions.iter().map(|p| 0.1 * (-(p.distance_squared(c)) / 0.005).exp() * DVec3::Y).collect());
        let face = vec![true; neutral.positions.len()];
        let fields = |params: &TrackParams, name: &str| {
            let b = gain_basis(&face, &neutral.triangles, &prior, &[1.0, 1.0, 1.0], &[0, 2], &neutral.positions, params);
            b.names.iter().filter(|n| n.starts_with(&format!("{name}:"))).count()
        };
        let d = TrackParams::default();
        assert_eq!(fields(&d, "bump"), d.gain_centres, "a large support keeps every gain field");
        let small = fields(&d, "small");
        assert!((1..=3).contains(&small), "{small} gain fields on a small support");
        let fine = TrackParams { gain_spacing: 1e-3, ..Default::default() };
        assert_eq!(fields(&fine, "small"), d.gain_centres, "with a fine spacing the cap decides");
    }

    #[test]
    fn a_mode_that_moves_the_face_less_than_the_noise_is_not_reshaped() {
        // Four vertices, the last off the face. Mode 0 moves vertex 0 by 1 (weight 1: reach 1),
        // mode 1 vertex 1 by 1 (weight 0.1: reach 0.1), mode 2 only the off-face vertex (reach 0
        // on the face). Strengths (weight × mean displacement) 0.25, 0.025, 0.125: all ≥ 5 % of the top.
        let unit = |i: usize| (0..4).map(|v| if v == i { DVec3::X } else { DVec3::ZERO }).collect::<Vec<_>>();
        let prior = ShapeBasis { names: vec!["a".into(), "b".into(), "c".into()], deltas: vec![unit(0), unit(1), unit(3)] };
        let (c, face) = ([1.0, 0.1, 0.5], [true, true, true, false]);
        let with = |gate: f64, rmse: f64| active(&prior, &c, &face, rmse, &TrackParams { min_active_displacement: gate, ..Default::default() });
        assert_eq!(with(0.0, 0.01), [0, 2, 1], "no gate: the strength rule alone, strongest first");
        // Gate 5: reach ≥ 5 × RMSE. RMSE 0.01 → 0.05 (mode 1's 0.1 passes); 0.03 → 0.15 (it does not).
        assert_eq!(with(5.0, 0.01), [0, 1]);
        assert_eq!(with(5.0, 0.03), [0]);
        assert_eq!(with(5.0, 0.3), Vec::<usize>::new(), "mode 0's reach 1 < 1.5");
    }

    #[test]
    fn a_partial_local_stage_keeps_the_local_defaults() {
        let p: TrackParams = serde_json::from_str(r#"{"local": {"samples": 900}, "prior": {"samples": 700}}"#).unwrap();
        let d = TrackParams::default();
        assert_eq!((p.local.samples, p.prior.samples), (900, 700));
        assert_eq!(p.local.regularization, d.local.regularization);
        assert_eq!(p.local.initial_regularization, d.local.initial_regularization);
        assert_ne!(d.local.regularization, StageParams::default().regularization, "the local defaults differ from a stage's own");
        assert_eq!(p.prior.regularization, d.prior.regularization);
        let e = serde_json::from_str::<TrackParams>(r#"{"local": {"no_such_field": 1}}"#).unwrap_err().to_string();
        assert!(e.contains("no_such_field"), "{e}");
    }

    #[test]
    fn bad_parameters_are_refused() {
        let mut p = TrackParams::default();
        assert!(p.check("t").is_ok());
        p.prior.samples = 2;
        assert!(p.check("t").unwrap_err().to_string().contains("samples"));
        let p = TrackParams { min_fitted_fraction: 1.5, ..Default::default() };
        assert!(p.check("t").is_err());
    }

    #[test]
    fn scan_names_are_checked_and_unique() {
        let (neutral, _) = setup();
        let scan = |name: &str| SessionScan { name: name.into(), label: format!("{name}.obj"), mesh: neutral.clone(), image: None, read_seconds: 0.0 };
        assert!(check_scan_name("jaw_open-2").is_ok());
        for bad in ["", "../up", "a b", "é", &"x".repeat(65)] {
            assert!(check_scan_name(bad).is_err(), "{bad:?}");
        }
        let ok = clean_scans(&[scan("a"), scan("b")], "scans").unwrap();
        assert_eq!(ok.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(), ["a", "b"]);
        let e = clean_scans(&[scan("a"), scan("a")], "scans").unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("given twice"), "{e}");
        let e = clean_scans(&[scan("a/b")], "scans").unwrap_err();
        assert!(e.is_bad_input() && e.to_string().contains("NAME"), "{e}");
    }
}
