//! Fitting a linear shape basis of the source (identity modes, expression blendshapes) to the
//! target, before the landmark TPS, so the fitted face starts from the source model's own idea
//! of a face like the scan instead of sliding over it.
//!
//! With rest positions Pᵢ, basis deltas Bₖᵢ and a similarity S = target_from_source, the model
//! is mᵢ(c, S) = S(Pᵢ + Σₖ cₖ Bₖᵢ). Alternating closest-point correspondences qᵢ (normal nᵢ) on
//! the target — gated by distance, normal agreement and the target's border, as the refinement
//! gates them — with one Gauss–Newton step of
//!
//! ```text
//! min_{S, c}  Σᵢ (nᵢ·(mᵢ − qᵢ))²  +  w_p Σᵢ ‖mᵢ − qᵢ‖²  +  w_L Σₗ ‖mₗ − Lₗ‖²  +  μ ‖c‖²
//! ```
//!
//! over a farthest-point sample i of the source and the landmark matches l (point-to-plane
//! converges in a few steps where point-to-point crawls along the surface; the small
//! point-to-point weight w_p keeps the tangential directions determined). The step is solved
//! jointly for δc and a small similarity δS = (1 + σ) I + [ω]× , τ applied before S, in the
//! source frame about the samples' centroid; μ = `regularization` · tr(A_cᵀWA_c) / K, so the
//! regulariser is dimensionless and one default serves any basis and any unit.

use glam::DVec3;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;
use serde::Serialize;

use crate::correspondence::{Gates, Pair, SurfaceTarget, pair};
use crate::rigid::Similarity;
use crate::spatial::farthest_point_sample;
use crate::{Error, Mesh, Result};

/// A linear shape basis on the source's vertices: `deltas[mode][vertex]`, source units.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ShapeBasis {
    /// One name per mode.
    pub names: Vec<String>,
    /// Per-vertex displacement of each mode at coefficient 1.
    pub deltas: Vec<Vec<DVec3>>,
}

impl ShapeBasis {
    /// Appends another basis' modes.
    pub fn extend(&mut self, other: ShapeBasis) {
        self.names.extend(other.names);
        self.deltas.extend(other.deltas);
    }

    /// Number of modes.
    pub fn len(&self) -> usize {
        self.deltas.len()
    }

    /// No modes?
    pub fn is_empty(&self) -> bool {
        self.deltas.is_empty()
    }

    /// Checks the basis fits a source of `vertices` vertices: one finite delta per vertex per mode.
    pub fn validate(&self, vertices: usize, what: &str) -> Result<()> {
        if self.names.len() != self.deltas.len() {
            return Err(Error::input(what, format!("{} mode names for {} modes", self.names.len(), self.deltas.len())));
        }
        for (name, d) in self.names.iter().zip(&self.deltas) {
            if d.len() != vertices {
                return Err(Error::input(what, format!("mode {name:?} has {} vertices, the source has {vertices}", d.len())));
            }
            if let Some(i) = d.iter().position(|v| !v.is_finite()) {
                return Err(Error::input(what, format!("mode {name:?} has a non-finite delta at vertex {i}")));
            }
        }
        Ok(())
    }

    /// `rest + Σₖ cₖ Bₖ`.
    pub fn apply(&self, rest: &[DVec3], coefficients: &[f64]) -> Vec<DVec3> {
        rest.par_iter().enumerate().map(|(i, &p)| self.deltas.iter().zip(coefficients).fold(p, |acc, (d, &c)| acc + c * d[i])).collect()
    }
}

/// Names of a prior's identity modes start with this (`identity_00` …, as
/// `scripts/make_face_prior.py` writes them); every other mode is an expression blendshape
/// (held sparse by [`BasisParams::expression_sparsity`]).
pub const IDENTITY_MODE_PREFIX: &str = "identity_";

/// Whether a mode named `name` is an identity mode ([`IDENTITY_MODE_PREFIX`]).
pub fn is_identity_mode(name: &str) -> bool {
    name.starts_with(IDENTITY_MODE_PREFIX)
}

/// The coefficient below which the expression sparsity ([`BasisParams::expression_sparsity`])
/// turns from about λ|c| into a quadratic hold (λ c² / ε): a blendshape weight this small moves a
/// face by a fraction of a millimetre.
pub const SPARSITY_EPSILON: f64 = 0.05;

/// Shape-basis fit parameters.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BasisParams {
    /// Source vertices sampled (farthest-point) for the correspondences. Default 1500.
    pub samples: usize,
    /// Gauss–Newton steps (each with new correspondences). Default 80.
    pub max_iterations: usize,
    /// Stop when the correspondence RMSE changes by less than this fraction. Default 1e-3.
    pub rmse_epsilon: f64,
    /// Once relaxed, stop when the RMSE has not fallen below its best (since relaxing) by
    /// `rmse_epsilon` for this many iterations: the pairs cycle (on a real scan, samples at a
    /// lip or a nostril flip between sides), so the RMSE never settles and every further step only
    /// moves between equally good fits. 0: off. Default 5. On the Lee Perry-Smith scan the RMSE
    /// wandered within 2 % of its relaxed value from iteration 20 to the cap of 80 (0.8 s of a
    /// 2 s registration).
    pub stall_iterations: usize,
    /// Dimensionless Tikhonov weight μ / (tr(A_cᵀWA_c) / K) on the coefficients at the end.
    /// Default 1e-3.
    pub regularization: f64,
    /// The weight of the first step: the fit starts stiff (few, large-scale modes move) and
    /// relaxes by `regularization_decay` per step down to `regularization`, which keeps it out of
    /// local minima where fine modes fit the wrong place. Default 1.
    pub initial_regularization: f64,
    /// Factor per step. Default 0.7.
    pub regularization_decay: f64,
    /// Weight λ of a sparsity prior on the expression blendshapes (every mode not named
    /// `identity_*`, as the built-in prior names its modes): about λ Σⱼ |cⱼ|, relative like
    /// `regularization` to the mean diagonal of the normal equations, applied by iterative
    /// reweighting (λ / (|cⱼ| + [`SPARSITY_EPSILON`]) on the diagonal, from the coefficients of
    /// the step before). A face on a scan shows a few expressions, not all 53 a little; without
    /// it the blendshapes absorb part of the identity (on the shared cases about half of them
    /// came out negative even on scans with no expression, the identity coefficients at 0.75–0.90
    /// of the truth). Default 0.005: the correspondence median fell on all 9 shared cases
    /// (e.g. ict_scan_cropped 0.320 → 0.284 and 0.382 → 0.291 % D) and the ICT → Lee landmarks
    /// from 3.55 to 3.22 % IOD; 0.01 and 0.02 gave about 2.98 and 3.29 on Lee but cropped/001
    /// 0.324 and 0.305, 0.03 and 0.1 were worse on most cases. 0: off (a `--src-basis` whose identity
    /// modes are not named `identity_*` may want that).
    pub expression_sparsity: f64,
    /// Weight of each given landmark match, in samples. Default 2.
    pub landmark_weight: f64,
    /// Weight of a searched landmark relative to a given one, times its search confidence
    /// (searched ones are less accurate than the fit they guide). Default 0.
    pub searched_landmark_weight: f64,
    /// Start from the similarity fitted to the landmark matches (true) instead of the one the
    /// landmark search started from. Default true.
    pub init_from_landmarks: bool,
    /// Weight of the point-to-point term of the samples beside their point-to-plane one.
    /// Default 0 (on the bundled cases 0.01 gave the same fits at 4× the cost).
    pub point_weight: f64,
    /// Correspondence gate relative to the target diagonal. Default 0.05.
    pub max_distance: f64,
    /// Pairs whose normals differ by more than this are rejected (radians). Default 35°
    /// (tighter than the refinement's 60°: wrong pairs across a lip or a nostril make the fit
    /// cycle).
    pub max_normal_angle: f64,
    /// Reject correspondences on triangles touching the target's border. Default true.
    pub reject_border: bool,
}

impl Default for BasisParams {
    fn default() -> Self {
        BasisParams {
            samples: 1500,
            max_iterations: 80,
            rmse_epsilon: 1e-3,
            stall_iterations: 5,
            regularization: 1e-3,
            initial_regularization: 1.0,
            regularization_decay: 0.7,
            expression_sparsity: 0.005,
            landmark_weight: 2.0,
            searched_landmark_weight: 0.0,
            init_from_landmarks: true,
            point_weight: 0.0,
            max_distance: 0.05,
            max_normal_angle: 35f64.to_radians(),
            reject_border: true,
        }
    }
}

/// How a basis fit ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BasisStop {
    /// The RMSE stopped changing.
    Converged,
    /// Relaxed, the RMSE made no new best for `stall_iterations` iterations.
    Stalled,
    /// `max_iterations` ran.
    MaxIterations,
}

/// The result of a basis fit.
#[derive(Debug, Clone, Serialize)]
pub struct BasisFit {
    /// Mode names, as given.
    pub names: Vec<String>,
    /// One coefficient per mode.
    pub coefficients: Vec<f64>,
    /// The similarity fitted with them.
    pub target_from_source: Similarity,
    /// Iterations run.
    pub iterations: usize,
    /// Why it stopped.
    pub stop: BasisStop,
    /// Accepted sample correspondences in the last iteration.
    pub accepted: usize,
    /// Samples tried.
    pub samples: usize,
    /// Correspondence RMSE (target units) at the first and at the last correspondence search.
    pub rmse_abs: [f64; 2],
}

/// Fits `basis` (on `source`'s vertices) and a similarity to the target, starting from `init`;
/// `landmarks` are `(source vertex, target position, weight)` matches kept in every iteration,
/// each weighing `weight × landmark_weight` samples.
pub fn fit_basis(
    source: &Mesh,
    basis: &ShapeBasis,
    landmarks: &[(u32, DVec3, f64)],
    init: Similarity,
    target: &SurfaceTarget,
    params: &BasisParams,
) -> Result<BasisFit> {
    basis.validate(source.positions.len(), "shape basis")?;
    let k = basis.len();
    let diag = target.mesh.bounds().diagonal();
    let gates = Gates { distance_abs: params.max_distance * diag, cos_min: params.max_normal_angle.cos(), reject_border: params.reject_border };
    let samples = farthest_point_sample(&source.positions, params.samples);
    let n_s = samples.len();

    let cen = samples.iter().map(|&v| source.positions[v as usize]).sum::<DVec3>() / n_s.max(1) as f64;
    let mut c = vec![0.0; k];
    let expression: Vec<bool> = basis.names.iter().map(|n| !is_identity_mode(n)).collect();
    let mut s = init;
    let mut rmse = [f64::NAN; 2];
    let mut stop = BasisStop::MaxIterations;
    let mut iterations = 0;
    let mut accepted = 0;
    let mut stopping = Stopping::new(params);
    for it in 0..params.max_iterations.max(1) {
        let shape = basis.apply(&source.positions, &c);
        let model: Vec<DVec3> = shape.iter().map(|&p| s.apply(p)).collect();
        let normals = source.vertex_normals_at(&model);
        let pairs: Vec<Pair> = samples.par_iter().map(|&v| pair(model[v as usize], normals[v as usize], target, &gates)).collect();
        let inv = s.inverse();
        // (vertex, target point in the source frame, its normal in the source frame or zero for
        // a landmark, point-to-point weight)
        let mut used: Vec<(u32, DVec3, DVec3, f64)> = Vec::with_capacity(n_s + landmarks.len());
        let mut sq = 0.0;
        for (&v, p) in samples.iter().zip(&pairs) {
            if let Pair::Accepted { point, distance, triangle } = *p {
                used.push((v, inv.apply(point), inv.rotate(target.face_normals[triangle as usize]), params.point_weight));
                sq += distance * distance;
            }
        }
        accepted = used.len();
        let r = if accepted > 0 { (sq / accepted as f64).sqrt() } else { f64::INFINITY };
        if it == 0 {
            rmse[0] = r;
        }
        rmse[1] = r;
        iterations = it + 1;
        if accepted < k.max(8) {
            return Err(Error::numerical("shape basis fit", format!("only {accepted} of {n_s} samples found the target surface")));
        }
        let relaxed = params.initial_regularization * params.regularization_decay.powi(it as i32) <= params.regularization;
        if let Some(why) = stopping.next(r, relaxed) {
            stop = why;
            break;
        }
        used.extend(landmarks.iter().map(|&(v, q, w)| (v, inv.apply(q), DVec3::ZERO, w * params.landmark_weight)));

        let (mut n, mut rhs) = normal_equations(basis, &shape, &used, cen);
        let trace_c: f64 = (0..k).map(|j| n[(j, j)]).sum();
        let reg = (params.initial_regularization * params.regularization_decay.powi(it as i32)).max(params.regularization);
        let mean_diag = trace_c / k.max(1) as f64;
        for j in 0..k {
            let sparse = if expression[j] { params.expression_sparsity * mean_diag / (c[j].abs() + SPARSITY_EPSILON) } else { 0.0 };
            let mu = reg * mean_diag + sparse;
            n[(j, j)] += mu;
            rhs[j] -= mu * c[j];
        }
        let Some(chol) = n.cholesky() else {
            return Err(Error::numerical("shape basis fit", "the normal equations are not positive definite (too few correspondences?)"));
        };
        let step = chol.solve(&rhs);
        if step.iter().any(|x| !x.is_finite()) {
            return Err(Error::numerical("shape basis fit", "non-finite step"));
        }
        for j in 0..k {
            c[j] += step[j];
        }
        s = s.then_after(&similarity_step(&step, k, cen));
    }
    Ok(BasisFit { names: basis.names.clone(), coefficients: c, target_from_source: s, iterations, stop, accepted, samples: n_s, rmse_abs: rmse })
}

/// The basis fit's stopping rule over its correspondence RMSEs, one per iteration: once relaxed,
/// `Converged` when the RMSE changed by at most `rmse_epsilon` (relative) since the iteration
/// before, `Stalled` when it made no new best (by `rmse_epsilon`, since relaxing) for
/// `stall_iterations` iterations.
struct Stopping {
    epsilon: f64,
    stall_iterations: usize,
    prev: f64,
    best: f64,
    since_best: usize,
}

impl Stopping {
    fn new(params: &BasisParams) -> Stopping {
        Stopping { epsilon: params.rmse_epsilon, stall_iterations: params.stall_iterations, prev: f64::INFINITY, best: f64::INFINITY, since_best: 0 }
    }

    /// Takes this iteration's RMSE `r`; `Some` when the fit stops here.
    fn next(&mut self, r: f64, relaxed: bool) -> Option<BasisStop> {
        let prev = std::mem::replace(&mut self.prev, r);
        if !relaxed {
            return None;
        }
        if (prev - r).abs() <= self.epsilon * r {
            return Some(BasisStop::Converged);
        }
        if r < self.best * (1.0 - self.epsilon) {
            (self.best, self.since_best) = (r, 0);
            return None;
        }
        self.since_best += 1;
        (self.stall_iterations > 0 && self.since_best >= self.stall_iterations).then_some(BasisStop::Stalled)
    }
}

/// The Gauss-Newton normal equations `(AᵀA, Aᵀb)` of one basis-fit step. Rows: n·(…) for
/// samples (`used`: vertex, target point and normal in the source frame (zero normal for a
/// landmark), point-to-point weight), then 3 point-to-point rows per weighted pair. Unknowns
/// [δc (k), ω (3), τ (3), σ]; the linearised model of vertex v is
/// x + B δc + ω × (x − cen) + τ + σ (x − cen), x = `shape[v]`.
fn normal_equations(basis: &ShapeBasis, shape: &[DVec3], used: &[(u32, DVec3, DVec3, f64)], cen: DVec3) -> (DMatrix<f64>, DVector<f64>) {
    let unknowns = basis.len() + 7;
    let row = |v: u32, x: DVec3, dir: DVec3, out: &mut Vec<f64>| {
        for d in &basis.deltas {
            out.push(dir.dot(d[v as usize]));
        }
        let xc = x - cen;
        out.extend_from_slice(&xc.cross(dir).to_array()); // dir·(ω × xc) = ω·(xc × dir)
        out.extend_from_slice(&dir.to_array());
        out.push(dir.dot(xc));
    };
    let mut a: Vec<f64> = Vec::with_capacity(4 * used.len() * unknowns);
    let mut b: Vec<f64> = Vec::with_capacity(4 * used.len());
    for &(v, q, n, w) in used {
        let x = shape[v as usize];
        if n != DVec3::ZERO {
            row(v, x, n, &mut a);
            b.push(n.dot(q - x));
        }
        if w <= 0.0 {
            continue;
        }
        let sw = w.sqrt();
        for axis in [DVec3::X, DVec3::Y, DVec3::Z] {
            row(v, x, sw * axis, &mut a);
            b.push(sw * axis.dot(q - x));
        }
    }
    let rows = b.len();
    let a = DMatrix::from_row_slice(rows, unknowns, &a);
    let b = DVector::from_vec(b);
    // Aᵀ as a matrix of its own, so the product goes through the blocked GEMM.
    let at = a.transpose();
    (&at * &a, &at * &b)
}

/// The similarity update of a step's rigid and scale unknowns (ω, τ, σ after the `k` basis
/// coefficients): δS(x) = cen + scale·rot·(x − cen) + τ.
fn similarity_step(step: &DVector<f64>, k: usize, cen: DVec3) -> Similarity {
    let omega = DVec3::new(step[k], step[k + 1], step[k + 2]);
    let tau = DVec3::new(step[k + 3], step[k + 4], step[k + 5]);
    let sigma = step[k + 6];
    let rot = if omega.length() > 0.0 { glam::DMat3::from_axis_angle(omega.normalize(), omega.length()) } else { glam::DMat3::IDENTITY };
    let scale = (1.0 + sigma).max(0.5);
    Similarity { rotation: rot, scale, translation: cen + tau - scale * (rot * cen) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::Bvh;
    use glam::DMat3;

    /// The stopping rule on hand-made RMSE sequences: it waits for relaxing, converges on a
    /// settled RMSE, keeps going while each step sets a new best, and stops a cycling one after
    /// `stall_iterations` iterations without one (never, with 0).
    #[test]
    fn stops_when_the_rmse_settles_or_cycles() {
        let run = |seq: &[f64], relaxed_from: usize, stall: usize| {
            let params = BasisParams { rmse_epsilon: 1e-3, stall_iterations: stall, ..Default::default() };
            let mut s = Stopping::new(&params);
            seq.iter().enumerate().find_map(|(i, &r)| s.next(r, i >= relaxed_from).map(|why| (i, why)))
        };
        // Settled, but not yet relaxed: no stop until iteration 3.
        assert_eq!(run(&[1.0, 1.0, 1.0, 1.0], 3, 5), Some((3, BasisStop::Converged)));
        // Falling by 10 % per step: never stops.
        let falling: Vec<f64> = (0..30).map(|i| 0.9f64.powi(i)).collect();
        assert_eq!(run(&falling, 0, 5), None);
        // Cycling between two values 2 % apart: the best, 0.98, is set at iteration 1; iterations
        // 2 to 6 make none.
        let cycling: Vec<f64> = (0..30).map(|i| if i % 2 == 0 { 1.0 } else { 0.98 }).collect();
        assert_eq!(run(&cycling, 0, 5), Some((6, BasisStop::Stalled)));
        assert_eq!(run(&cycling, 0, 0), None);
    }

    /// A sphere with three smooth modes: a stretch along x, a bump at the north pole, a twist.
    fn setup() -> (Mesh, ShapeBasis) {
        let (p, t) = crate::testing::icosphere(4);
        let mesh = Mesh::new(p, t);
        let north = DVec3::Z;
        let deltas = vec![
            mesh.positions.iter().map(|p| DVec3::new(0.2 * p.x, 0.0, 0.0)).collect(),
            mesh.positions.iter().map(|p| 0.3 * (-(p.distance_squared(north)) / 0.3).exp() * *p).collect(),
            mesh.positions.iter().map(|p| 0.2 * DVec3::new(-p.y * p.z, p.x * p.z, 0.0)).collect(),
        ];
        (mesh, ShapeBasis { names: vec!["stretch".into(), "bump".into(), "twist".into()], deltas })
    }

    #[test]
    fn recovers_the_coefficients_and_the_similarity_of_an_exact_target() {
        let (source, basis) = setup();
        let truth = [0.7, -0.5, 0.4];
        let s_true =
            Similarity { rotation: DMat3::from_axis_angle(DVec3::new(1.0, 2.0, 3.0).normalize(), 0.15), scale: 1.7, translation: DVec3::new(0.3, -0.2, 0.5) };
        let target_mesh = source.with_positions(basis.apply(&source.positions, &truth).into_iter().map(|p| s_true.apply(p)).collect());
        let bvh = Bvh::from_mesh(&target_mesh);
        let face_normals = target_mesh.face_normals();
        let border = target_mesh.border_vertices();
        let rt = SurfaceTarget { mesh: &target_mesh, bvh: &bvh, face_normals: &face_normals, border: &border };
        // Start a little off: 0.05 rad, 3 % scale, a shift.
        let init = Similarity {
            rotation: DMat3::from_axis_angle(DVec3::new(-2.0, 1.0, 0.5).normalize(), 0.05) * s_true.rotation,
            scale: 1.03 * s_true.scale,
            translation: s_true.translation + DVec3::new(0.02, -0.03, 0.01),
        };
        // No priors: the exact answer is the least-squares one.
        let params =
            BasisParams { samples: 600, max_iterations: 200, rmse_epsilon: 1e-6, regularization: 1e-9, expression_sparsity: 0.0, ..Default::default() };
        let fit = fit_basis(&source, &basis, &[], init, &rt, &params).unwrap();
        // The pairs are closest points on the faceted target, so the fit reaches the answer only
        // in the limit; 2e-3 is 1 % of the smallest mode's displacement at coefficient 1.
        for (c, t) in fit.coefficients.iter().zip(truth) {
            assert!((c - t).abs() < 2e-3, "coefficients {:?} vs {truth:?} ({:?} after {} steps)", fit.coefficients, fit.stop, fit.iterations);
        }
        let fitted = basis.apply(&source.positions, &fit.coefficients);
        let worst = fitted.iter().zip(&target_mesh.positions).map(|(p, q)| fit.target_from_source.apply(*p).distance(*q)).fold(0.0, f64::max);
        assert!(worst < 2e-3 * target_mesh.bounds().diagonal(), "worst vertex {worst}");
        assert!(fit.rmse_abs[1] < fit.rmse_abs[0]);
    }

    /// An expression blendshape that moves the face exactly as an identity mode does (the two
    /// explain the scan equally well): with the plain ridge the two share the weight equally;
    /// with the sparsity prior on expressions the identity mode takes it and the fit still
    /// reaches the scan. What the expression keeps is where the ridge's pull on the identity
    /// mode (1e-3 · a) meets the sparsity's near zero (λ / ε = 0.1 per unit of b): b ≈ 1 % of a,
    /// so below 2 %.
    #[test]
    fn an_expression_that_duplicates_an_identity_mode_takes_none_of_its_weight() {
        let (source, setup_basis) = setup();
        let bump = setup_basis.deltas[1].clone();
        let basis = ShapeBasis { names: vec!["identity_00".into(), "cheekPuff".into()], deltas: vec![bump.clone(), bump] };
        let target_mesh = source.with_positions(basis.apply(&source.positions, &[0.8, 0.0]));
        let bvh = Bvh::from_mesh(&target_mesh);
        let (face_normals, border) = (target_mesh.face_normals(), target_mesh.border_vertices());
        let rt = SurfaceTarget { mesh: &target_mesh, bvh: &bvh, face_normals: &face_normals, border: &border };
        let fit = |sparsity: f64| {
            let params = BasisParams { samples: 600, max_iterations: 200, rmse_epsilon: 1e-7, expression_sparsity: sparsity, ..Default::default() };
            fit_basis(&source, &basis, &[], Similarity::IDENTITY, &rt, &params).unwrap()
        };
        let (ridge, sparse) = (fit(0.0), fit(BasisParams::default().expression_sparsity));
        let [a, b] = [ridge.coefficients[0], ridge.coefficients[1]];
        assert!((a - b).abs() < 0.01 * (a + b) && (a + b - 0.8).abs() < 0.02, "ridge: {a}, {b} (equal shares of 0.8 expected)");
        let [a, b] = [sparse.coefficients[0], sparse.coefficients[1]];
        assert!(b.abs() < 0.02 * a && (a + b - 0.8).abs() < 0.02, "sparse: identity {a}, expression {b}");
        assert!(sparse.rmse_abs[1] < 1e-3 * target_mesh.bounds().diagonal(), "{:?}", sparse.rmse_abs);
    }

    #[test]
    fn bad_bases_are_errors() {
        let (source, mut basis) = setup();
        assert!(basis.validate(source.positions.len(), "b").is_ok());
        basis.deltas[1][7].x = f64::NAN;
        let e = basis.validate(source.positions.len(), "b").unwrap_err().to_string();
        assert!(e.contains("non-finite") && e.contains("bump"), "{e}");
        let (_, basis) = setup();
        let e = basis.validate(source.positions.len() + 1, "b").unwrap_err().to_string();
        assert!(e.contains("vertices"), "{e}");
    }
}
