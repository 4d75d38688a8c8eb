//! The registration pipeline: initial alignment → landmark correspondence → landmark TPS →
//! dense refinement → fitting error.
//!
//! `Mode::Seed` is the founding document's pipeline exactly (landmarks + TPS only);
//! `Mode::Refined` (default) adds the dense refinement.

use std::collections::HashMap;
use std::time::Instant;

use glam::DVec3;
use serde::Serialize;

use crate::align::{self, AlignParams, Alignment};
use crate::basis::{self, BasisFit, BasisParams, ShapeBasis};
use crate::bvh::{Bvh, ClosestPoint};
use crate::clean::{self, CleanParams, CleanReport};
use crate::correspondence::{SurfaceTarget, foot_on_border};
use crate::icp::{self, Cloud, IcpParams, IcpTarget};
use crate::landmarks::{self, LandmarkMatch, LandmarkSearchParams, SearchTarget, SourceLandmark, TargetLandmark};
use crate::metrics::{self, ErrorStats};
use crate::quality::{self, Quality, QualityInput};
use crate::refine::{self, Anchor, RefineParams, RefineStage};
use crate::spatial::PointTree;
use crate::texture::TextureTarget;
use crate::tps::Tps;
use crate::{Error, Mesh, Progress, Result};

/// Which pipeline to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// The document's pipeline: landmark correspondence + TPS only.
    Seed,
    /// Seed + dense non-rigid refinement onto the scan.
    #[default]
    Refined,
}

/// Every parameter of a registration, with documented defaults.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegisterParams {
    /// Seed or refined. Default refined.
    pub mode: Mode,
    /// Cleaning of the target before anything else (duplicate vertices, degenerate triangles,
    /// noise pieces, orientation). Default: on, see [`CleanParams`].
    pub clean: CleanParams,
    /// Automatic alignment (used when no target landmarks are given).
    pub align: AlignParams,
    /// Similarity ICP polishing a landmark-based alignment (lengths relative to the target
    /// diagonal). Default: 50 iterations, symmetric, pairs on either border dropped, 10 %
    /// trimming, gate 0.1, normals within 60°, with scale.
    pub alignment_icp: IcpParams,
    /// Regional-ICP landmark search.
    pub landmark_search: LandmarkSearchParams,
    /// λ of the landmark TPS relative to the source diagonal. Default 0 (interpolating, as the
    /// document does).
    pub tps_regularization: f64,
    /// Fit of the source's shape basis (refined mode, when a basis is given): see [`basis`].
    pub basis: BasisParams,
    /// After the basis fit, search the landmarks again from the fitted shape (true), or take
    /// them where the fitted model puts their vertices, on the surface (false). Default false.
    pub basis_landmark_search: bool,
    /// Dense refinement (refined mode).
    pub refine: RefineParams,
    /// Face-area gate of the fitting error, relative to the target diagonal. Default 0.02.
    pub face_gate: f64,
    /// Target vertices above which the alignment and landmark-search ICPs pair with an even
    /// spatial subset of this many (dense scans). Default 60 000.
    pub max_search_points: usize,
    /// Landmark → TPS → refinement passes in refined mode; each pass after the first restarts
    /// the landmark search from the similarity fitted to the previous pass's result (helps when
    /// the initial alignment is poor; on the bundled cases it is a wash). Default 1.
    pub landmark_passes: usize,
    /// After the basis fit (without `basis_landmark_search`), a searched landmark whose fitted
    /// model vertex the scan does not show — farther from it than the surface passes' gate
    /// (`refine.projection_max_distance`), or with its closest point on the scan's border (a
    /// crop, a hole) — is anchored at the model's vertex rather than at that closest point
    /// (which would drag the face onto the crop's edge). Default false: on the shared cases it
    /// cuts the correspondence error (median 0.198 → 0.144 % D on ict_remesh_noisy/001, 0.322 →
    /// 0.259 and 0.383 → 0.325 on the cropped ones, their p90 from 0.99 / 1.81 to 0.56 / 0.53),
    /// but the errors it removes were the ones the quality's confidence ranked, and what is left
    /// it ranks less well (`../shared/eval/quality.py`: Spearman 0.608 → 0.491, least/most
    /// confident 4.83 → 2.75×, below the 0.5 and 3× the quality issue fixes); on by default
    /// once the confidence ranks what is left.
    pub off_scan_landmarks_at_model: bool,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            mode: Mode::Refined,
            clean: CleanParams::default(),
            align: AlignParams::default(),
            alignment_icp: IcpParams {
                max_iterations: 50,
                trim_fraction: 0.1,
                max_correspondence_distance: Some(0.1),
                max_normal_angle: Some(60f64.to_radians()),
                estimate_scale: true,
                symmetric: true,
                reject_border: true,
                ..Default::default()
            },
            landmark_search: LandmarkSearchParams::default(),
            tps_regularization: 0.0,
            basis: BasisParams::default(),
            basis_landmark_search: false,
            refine: RefineParams::default(),
            face_gate: 0.02,
            landmark_passes: 1,
            max_search_points: 60_000,
            off_scan_landmarks_at_model: false,
        }
    }
}

/// Largest count or iteration number a parameter may have ([`RegisterParams::check`]).
pub const MAX_COUNT_PARAM: u64 = 1_000_000;

/// Most landmark passes ([`RegisterParams::check`]).
pub const MAX_LANDMARK_PASSES: u64 = 100;

impl RegisterParams {
    /// Checks parameters that come from a file before any work is done, so a typo cannot make
    /// a run allocate for a huge count or never end: every number ≥ 0, every `*fraction` ≤ 1
    /// (`trim_fraction` < 1), every `*angle` ≤ π, every count and iteration number ≤
    /// [`MAX_COUNT_PARAM`], `landmark_passes` ≤ [`MAX_LANDMARK_PASSES`]. `what` names the
    /// parameters in errors (e.g. the config file).
    pub fn check(&self, what: &str) -> Result<()> {
        fn walk(v: &serde_json::Value, path: &str, what: &str) -> Result<()> {
            let bad = |m: String| Err(Error::input(what, format!("parameter `{path}` {m}")));
            let key = path.rsplit(['.', '[']).next().unwrap_or(path);
            match v {
                serde_json::Value::Object(m) => m.iter().try_for_each(|(k, x)| walk(x, &if path.is_empty() { k.clone() } else { format!("{path}.{k}") }, what)),
                serde_json::Value::Array(a) => a.iter().enumerate().try_for_each(|(i, x)| walk(x, &format!("{path}[{i}]"), what)),
                serde_json::Value::Number(n) => {
                    if let Some(u) = n.as_u64() {
                        let limit = if key == "landmark_passes" { MAX_LANDMARK_PASSES } else { MAX_COUNT_PARAM };
                        if u > limit {
                            return bad(format!("is {u}, above the limit of {limit}"));
                        }
                    }
                    let x = n.as_f64().unwrap_or(f64::NAN);
                    if !(x.is_finite() && x >= 0.0) {
                        return bad(format!("is {n}: must be finite and ≥ 0"));
                    }
                    if key.ends_with("fraction") && (x > 1.0 || (key == "trim_fraction" && x >= 1.0)) {
                        return bad(format!("is {n}: a fraction must be ≤ 1 (a trim fraction < 1)"));
                    }
                    if key.ends_with("angle") && x > std::f64::consts::PI {
                        return bad(format!("is {n}: an angle in radians must be ≤ π"));
                    }
                    Ok(())
                }
                _ => Ok(()),
            }
        }
        let v = serde_json::to_value(self).map_err(|e| Error::input(what, format!("cannot inspect the parameters: {e}")))?;
        walk(&v, "", what)?;
        if self.align.rotations == 0 || self.align.scales.is_empty() || self.align.keep == 0 {
            return Err(Error::input(what, "the alignment needs at least one rotation, one scale and one kept hypothesis"));
        }
        Ok(())
    }
}

/// Names of the inputs, for error messages and the report.
#[derive(Debug, Clone, Default, Serialize)]
pub struct InputNames {
    /// Source mesh.
    pub source: String,
    /// Source landmark file.
    pub source_landmarks: String,
    /// Target mesh.
    pub target: String,
    /// Target landmark file, if any.
    pub target_landmarks: Option<String>,
}

/// What a registration needs.
pub struct RegisterInput<'a> {
    /// The clean source face.
    pub source: &'a Mesh,
    /// Its landmarks (vertex ids).
    pub source_landmarks: &'a [SourceLandmark],
    /// The scan.
    pub target: &'a Mesh,
    /// Known target landmark positions (matched to the source's by name), if any.
    pub target_landmarks: Option<&'a [TargetLandmark]>,
    /// Names for messages.
    pub names: InputNames,
}

/// Wall time of one stage.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// Stage name.
    pub stage: String,
    /// Seconds.
    pub seconds: f64,
}

/// Something the run did not do, and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    /// Stage name.
    pub stage: String,
    /// Why.
    pub reason: String,
}

/// Summary of the landmark stage.
#[derive(Debug, Clone, Serialize)]
pub struct LandmarkSummary {
    /// Landmarks given by the user (by name).
    pub given: usize,
    /// Landmarks found by the regional search.
    pub searched: usize,
    /// Statistics of the search residuals (distance to the surface), relative to the target diagonal.
    pub residual: ErrorStats,
    /// Mean confidence of the searched landmarks.
    pub mean_confidence: f64,
}

/// One landmark → TPS → refinement pass that was followed by another.
#[derive(Debug, Clone, Serialize)]
pub struct PassReport {
    /// The similarity its landmark search started from.
    pub target_from_source: crate::rigid::Similarity,
    /// Surface error after its landmark TPS.
    pub seed_surface_error: ErrorStats,
    /// Surface error after its refinement.
    pub surface_error: ErrorStats,
}

/// Everything a registration measured.
#[derive(Debug, Clone, Serialize)]
pub struct RegisterReport {
    /// fr-core version.
    pub version: &'static str,
    /// Inputs.
    pub inputs: InputNames,
    /// Parameters used.
    pub params: RegisterParams,
    /// Source vertex / triangle counts.
    pub source_vertices: usize,
    /// Source triangles.
    pub source_triangles: usize,
    /// Target vertices.
    pub target_vertices: usize,
    /// Target triangles.
    pub target_triangles: usize,
    /// What cleaning the target did (the counts above are the input's; the registration used
    /// the cleaned mesh).
    pub cleaning: CleanReport,
    /// Target bounding-box diagonal D (target units): the unit of relative figures.
    pub target_diagonal: f64,
    /// Initial alignment.
    pub alignment: Alignment,
    /// Passes before the last (refined mode): the similarity each started from and its errors.
    pub earlier_passes: Vec<PassReport>,
    /// The similarity the last pass's landmark search started from.
    pub final_target_from_source: crate::rigid::Similarity,
    /// Landmark stage summary (last pass).
    pub landmark_summary: LandmarkSummary,
    /// Every landmark's match, residual and confidence.
    pub landmarks: Vec<LandmarkMatch>,
    /// The shape-basis fit of the last pass (`None` without a basis or in seed mode).
    pub basis_fit: Option<BasisFit>,
    /// Surface error after the landmark TPS (the seed result), relative to D.
    pub seed_surface_error: ErrorStats,
    /// Refinement stages (empty in seed mode).
    pub refine_stages: Vec<RefineStage>,
    /// Surface error after the refinement's TPS stages, before its projection passes (which
    /// put the face-area vertices on the scan), relative to D; `None` in seed mode.
    pub refine_tps_surface_error: Option<ErrorStats>,
    /// Surface error of the output, relative to D (the document's E is `surface_error.mean_abs`).
    pub surface_error: ErrorStats,
    /// Face-area vertices of the output.
    pub face_area_vertices: usize,
    /// Stage wall times.
    pub timings: Vec<Timing>,
    /// What was skipped and why.
    pub skipped: Vec<Skipped>,
    /// What the run could not decide or vouch for (e.g. an ambiguous automatic alignment, a
    /// large filled share, a weak landmark: the alignment's then [`crate::quality`]'s), one
    /// sentence each; the CLI prints them on stderr. The same list as the quality summary's.
    pub warnings: Vec<String>,
}

/// The result of a registration.
pub struct Registration {
    /// The fitted source: source topology and UVs, target frame.
    pub fitted: Mesh,
    /// Seed (landmark TPS) positions, for comparison.
    pub seed_positions: Vec<DVec3>,
    /// One target landmark per source landmark, same names and order: given positions as given,
    /// searched ones where their vertex ended on the target surface.
    pub target_landmarks: Vec<TargetLandmark>,
    /// The landmark TPS (rest source → target).
    pub landmark_tps: Tps,
    /// Per fitted vertex: face area?
    pub face_area: Vec<bool>,
    /// Positions before the final projection: after the refinement's TPS stages, before its
    /// surface passes (the seed positions in seed mode).
    pub pre_projection: Vec<DVec3>,
    /// How good the fit is: per-vertex provenance and confidence, the filled and rejected
    /// regions, the headline (`quality.json`; its warnings are `report.warnings`).
    pub quality: Quality,
    /// Everything measured.
    pub report: RegisterReport,
}

/// The scan prepared once for a registration: cleaned, with the indices every stage borrows
/// (alignment, ICP, landmark search, basis fit, refinement, the fitting error, and the texture
/// transfer when cleaning changed nothing).
pub struct PreparedTarget {
    /// The cleaned scan: what the registration fits.
    pub mesh: Mesh,
    /// What cleaning did.
    pub cleaning: CleanReport,
    /// Its bounding-box diagonal D.
    pub diagonal: f64,
    /// BVH over its triangles.
    pub bvh: Bvh,
    /// Unit face normals.
    pub face_normals: Vec<DVec3>,
    /// Border vertices.
    pub border: Vec<bool>,
    /// The vertices the alignment's and the landmark search's ICPs pair with: on a dense scan a
    /// spatially even subset serves them as well and keeps their cost independent of the scan's
    /// density (surface queries always use the full mesh through the BVH).
    pub search: SearchCloud,
    /// Wall times of the preparation's stages (`clean`, `spatial_index`).
    pub timings: Vec<Timing>,
}

/// The vertices of [`PreparedTarget::search`].
pub struct SearchCloud {
    /// Their positions.
    pub points: Vec<DVec3>,
    /// Their unit normals.
    pub normals: Vec<DVec3>,
    /// Whether each is on the border.
    pub border: Vec<bool>,
    /// k-d tree over `points`.
    pub tree: PointTree,
    /// The subset's vertex ids, when it is one (`None`: every vertex).
    pub subset: Option<Vec<u32>>,
}

impl PreparedTarget {
    /// Cleans `target` (named `what`) with `params.clean` and builds its indices; `progress` sees
    /// the stages `clean` and `spatial_index`.
    pub fn new(target: &Mesh, what: &str, params: &RegisterParams, progress: Option<Progress>) -> Result<PreparedTarget> {
        let mut clock = Clock { timings: Vec::new(), t: Instant::now(), progress };
        clock.start("clean");
        let cleaned = clean::clean(target, &params.clean, what)?;
        clock.stop("clean");
        let mesh = cleaned.mesh;
        clock.start("spatial_index");
        let vertex_normals = mesh.vertex_normals();
        let bvh = Bvh::from_mesh(&mesh);
        let face_normals = mesh.face_normals();
        let border = mesh.border_vertices();
        let subset = (mesh.positions.len() > params.max_search_points).then(|| crate::spatial::voxel_subsample(&mesh.positions, params.max_search_points));
        let pick = |v: &[DVec3]| -> Vec<DVec3> { subset.as_ref().map_or_else(|| v.to_vec(), |s| s.iter().map(|&i| v[i as usize]).collect()) };
        let points = pick(&mesh.positions);
        let normals = pick(&vertex_normals);
        let search_border: Vec<bool> = subset.as_ref().map_or_else(|| border.clone(), |s| s.iter().map(|&i| border[i as usize]).collect());
        let tree = PointTree::new(&points);
        clock.stop("spatial_index");
        Ok(PreparedTarget {
            diagonal: mesh.bounds().diagonal(),
            mesh,
            cleaning: cleaned.report,
            bvh,
            face_normals,
            border,
            search: SearchCloud { points, normals, border: search_border, tree, subset },
            timings: clock.timings,
        })
    }

    /// The texture transfer's target on `scan`, the mesh this target was prepared from (named
    /// `what`): it borrows this BVH when cleaning left the scan as it was, else indexes the scan
    /// as read (the transfer samples the scan's own UVs).
    pub fn transfer_target<'a>(&'a self, scan: &'a Mesh, what: &str) -> Result<TextureTarget<'a>> {
        if self.mesh.positions == scan.positions && self.mesh.triangles == scan.triangles {
            TextureTarget::with_bvh(scan, what, &self.bvh)
        } else {
            TextureTarget::new(scan, what)
        }
    }

    /// The surface the basis fit and the refinement pair with.
    pub fn surface(&self) -> SurfaceTarget<'_> {
        SurfaceTarget { mesh: &self.mesh, bvh: &self.bvh, face_normals: &self.face_normals, border: &self.border }
    }

    /// The scan as the landmark search sees it.
    pub fn search_target(&self) -> SearchTarget<'_> {
        SearchTarget { tree: &self.search.tree, normals: &self.search.normals, border: &self.search.border, bvh: &self.bvh }
    }

    /// What the search subset leaves out, for the report (`None`: every vertex is searched).
    fn search_note(&self, params: &RegisterParams) -> Option<Skipped> {
        let s = self.search.subset.as_ref()?;
        Some(Skipped {
            stage: "search_points".into(),
            reason: format!(
                "the alignment and landmark ICPs used {} of the scan's {} vertices (an even spatial subset; max_search_points {})",
                s.len(),
                self.mesh.positions.len(),
                params.max_search_points
            ),
        })
    }

    /// The scan as the ICPs see it.
    fn icp_target(&self) -> IcpTarget<'_> {
        IcpTarget { tree: &self.search.tree, normals: Some(&self.search.normals), border: Some(&self.search.border) }
    }

    /// The fitting error of `positions` on this scan.
    fn surface_error(&self, positions: &[DVec3], face_gate: f64) -> metrics::SurfaceError {
        metrics::surface_error(positions, &self.bvh, &self.mesh.triangles, &self.border, face_gate, self.diagonal)
    }
}

struct Clock<'a> {
    timings: Vec<Timing>,
    t: Instant,
    progress: Option<Progress<'a>>,
}

impl Clock<'_> {
    fn start(&mut self, stage: &str) {
        if let Some(p) = self.progress {
            p(stage, 0, 1);
        }
        self.t = Instant::now();
    }
    fn stop(&mut self, stage: &str) {
        self.timings.push(Timing { stage: stage.to_string(), seconds: self.t.elapsed().as_secs_f64() });
        if let Some(p) = self.progress {
            p(stage, 1, 1);
        }
    }
}

/// Registers the source onto the target.
pub fn register(input: &RegisterInput, params: &RegisterParams, progress: Option<Progress>) -> Result<Registration> {
    register_with_basis(input, None, params, progress)
}

/// [`register`], with a linear shape basis of the source (identity modes, expression
/// blendshapes) fitted to the target before the landmark TPS in refined mode: the TPS and the
/// refinement then start from the source's rest shape plus the fitted basis combination.
pub fn register_with_basis(input: &RegisterInput, basis: Option<&ShapeBasis>, params: &RegisterParams, progress: Option<Progress>) -> Result<Registration> {
    check_inputs(input, basis, params)?;
    let target = PreparedTarget::new(input.target, &input.names.target, params, progress)?;
    register_prepared(input, &target, basis, params, progress)
}

/// Checks a registration's inputs before any work is done: the meshes, the landmarks (at least
/// 4 source landmarks for the TPS, not degenerate; given target landmarks matching at least 3 by
/// name, finite), the basis and the parameters. Errors name the input.
pub fn check_inputs(input: &RegisterInput, basis: Option<&ShapeBasis>, params: &RegisterParams) -> Result<()> {
    let names = &input.names;
    if let Some(b) = basis {
        b.validate(input.source.positions.len(), "shape basis")?;
    }
    input.source.validate(&names.source)?;
    input.target.validate(&names.target)?;
    landmarks::validate_source(input.source_landmarks, input.source, &names.source_landmarks)?;
    if input.source_landmarks.len() < 4 {
        return Err(Error::landmarks(&names.source_landmarks, format!("the TPS needs at least 4 landmarks, got {}", input.source_landmarks.len())));
    }
    crate::tps::check_control_points(
        &input.source_landmarks.iter().map(|l| input.source.positions[l.vertex as usize]).collect::<Vec<_>>(),
        &names.source_landmarks,
    )?;
    if let Some(t) = input.target_landmarks {
        let what = names.target_landmarks.clone().unwrap_or_else(|| "target landmarks".into());
        let by_name: HashMap<&str, &TargetLandmark> = t.iter().map(|l| (l.name.as_str(), l)).collect();
        let matched = input.source_landmarks.iter().filter(|l| by_name.contains_key(l.name.as_str())).count();
        if matched < 3 {
            return Err(Error::landmarks(&what, format!("only {matched} of its names match source landmarks; at least 3 are needed")));
        }
        if let Some(l) = t.iter().find(|l| !l.point().is_finite()) {
            return Err(Error::landmarks(&what, format!("landmark {:?} has a non-finite position", l.name)));
        }
    }
    params.check("registration parameters")
}

/// The given target landmarks by name (empty when none were given).
fn given_landmarks<'a>(input: &RegisterInput<'a>) -> HashMap<&'a str, &'a TargetLandmark> {
    input.target_landmarks.map(|t| t.iter().map(|l| (l.name.as_str(), l)).collect()).unwrap_or_default()
}

/// [`register_with_basis`] on a target already prepared from `input.target` with the same
/// parameters ([`PreparedTarget::new`]), after [`check_inputs`].
pub fn register_prepared(
    input: &RegisterInput,
    target: &PreparedTarget,
    basis: Option<&ShapeBasis>,
    params: &RegisterParams,
    progress: Option<Progress>,
) -> Result<Registration> {
    let given = given_landmarks(input);
    let mut clock = Clock { timings: target.timings.clone(), t: Instant::now(), progress };
    let mut skipped: Vec<Skipped> = target.search_note(params).into_iter().collect();
    clock.start("alignment");
    let alignment = initial_alignment(input, &given, target, params)?;
    clock.stop("alignment");

    // Landmarks → TPS (→ refinement). In refined mode the landmark search runs again from the
    // similarity that best maps the source onto the first pass's fitted face (a far better
    // start than the initial alignment, whose scale is biased on partial scans).
    let passes = if params.mode == Mode::Refined { params.landmark_passes.max(1) } else { 1 };
    let mut target_from_source = alignment.target_from_source;
    let mut pass_reports = Vec::new();
    let mut last = None;
    let basis = basis.filter(|b| !b.is_empty());
    if basis.is_some() && params.mode == Mode::Seed {
        skipped.push(Skipped { stage: "basis_fit".into(), reason: "mode seed: landmarks + TPS only".into() });
    }
    let ctx = PassContext { input, given: &given, target, basis, params };
    for pass in 0..passes {
        let r = ctx.run(target_from_source, pass == 0, &mut clock, &mut skipped)?;
        if pass + 1 < passes {
            let err = target.surface_error(&r.positions, params.face_gate);
            let (s, d): (Vec<DVec3>, Vec<DVec3>) =
                (0..r.positions.len()).filter(|&i| err.face_area[i]).map(|i| (input.source.positions[i], r.positions[i])).unzip();
            if let Ok(t) = crate::rigid::umeyama(&s, &d, None) {
                pass_reports.push(PassReport { target_from_source, seed_surface_error: r.seed_error.stats, surface_error: err.stats });
                target_from_source = t;
            }
        }
        last = Some(r);
    }
    let Some(mut last) = last else {
        return Err(Error::numerical("pipeline", "no pass ran"));
    };
    place_output_landmarks(&mut last.matches, &last.positions, &target.bvh);
    let landmark_summary = summarize_landmarks(&last.matches, target.diagonal);

    clock.start("metrics");
    let err = target.surface_error(&last.positions, params.face_gate);
    clock.stop("metrics");
    let quality = assess_quality(input, &last, target, params, &alignment.warnings, &mut clock);

    let source = input.source;
    let report = RegisterReport {
        version: crate::VERSION,
        inputs: input.names.clone(),
        params: params.clone(),
        source_vertices: source.positions.len(),
        source_triangles: source.triangles.len(),
        target_vertices: input.target.positions.len(),
        target_triangles: input.target.triangles.len(),
        cleaning: target.cleaning.clone(),
        target_diagonal: target.diagonal,
        warnings: quality.summary.warnings.clone(),
        alignment,
        earlier_passes: pass_reports,
        final_target_from_source: target_from_source,
        landmark_summary,
        landmarks: last.matches.clone(),
        basis_fit: last.basis_fit,
        seed_surface_error: last.seed_error.stats,
        refine_stages: last.refine_stages,
        refine_tps_surface_error: last.refine_tps_error,
        surface_error: err.stats,
        face_area_vertices: err.stats.count,
        timings: clock.timings,
        skipped,
    };
    Ok(Registration {
        fitted: source.with_positions(last.positions),
        seed_positions: last.seed_positions,
        target_landmarks: last.matches.into_iter().map(|m| m.fitted.unwrap_or(m.target)).collect(),
        landmark_tps: last.landmark_tps,
        face_area: err.face_area,
        pre_projection: last.pre_projection,
        quality,
        report,
    })
}

/// The fit's quality ([`crate::quality`]) from the last pass, the registration's own
/// `warnings` first.
fn assess_quality(
    input: &RegisterInput,
    last: &PassResult,
    target: &PreparedTarget,
    params: &RegisterParams,
    warnings: &[String],
    clock: &mut Clock,
) -> Quality {
    clock.start("quality");
    let at = QualityInput {
        source: input.source,
        fitted: &last.positions,
        pre_projection: &last.pre_projection,
        target: &target.surface(),
        landmarks: &last.matches,
    };
    let quality = quality::assess(&at, &params.refine, params.face_gate, warnings);
    clock.stop("quality");
    quality
}

/// The initial alignment: automatic (checked), or from the given target landmarks then ICP.
fn initial_alignment(input: &RegisterInput, given: &HashMap<&str, &TargetLandmark>, target: &PreparedTarget, params: &RegisterParams) -> Result<Alignment> {
    let source = input.source;
    if given.is_empty() {
        let lm: Vec<u32> = input.source_landmarks.iter().map(|l| l.vertex).collect();
        let at = align::AlignTarget { mesh: &target.mesh, tree: &target.search.tree, normals: &target.search.normals, border: &target.search.border };
        return align::automatic_checked(source, &lm, &at, &params.align);
    }
    let what = input.names.target_landmarks.clone().unwrap_or_default();
    let (s, d): (Vec<DVec3>, Vec<DVec3>) =
        input.source_landmarks.iter().filter_map(|l| given.get(l.name.as_str()).map(|t| (source.positions[l.vertex as usize], t.point()))).unzip();
    let init = align::from_landmarks(&s, &d, &what)?;
    let src_normals = source.vertex_normals();
    let r = icp::icp(
        Cloud { points: &source.positions, normals: Some(&src_normals), border: Some(&source.border_vertices()) },
        target.icp_target(),
        init,
        &params.alignment_icp,
    )?;
    Ok(Alignment {
        target_from_source: r.target_from_source,
        method: "landmarks",
        hypotheses: 1,
        score: r.fitness,
        runner_up_score: 0.0,
        icp: Some(r),
        stage_seconds: [0.0, 0.0],
        check_seconds: 0.0,
        widened: false,
        candidates: Vec::new(),
        decision: "from the given target landmarks".into(),
        warnings: Vec::new(),
    })
}

/// What one landmark → (basis) → TPS → refinement pass needs.
struct PassContext<'a> {
    input: &'a RegisterInput<'a>,
    given: &'a HashMap<&'a str, &'a TargetLandmark>,
    target: &'a PreparedTarget,
    basis: Option<&'a ShapeBasis>,
    params: &'a RegisterParams,
}

/// What one pass produced.
struct PassResult {
    matches: Vec<LandmarkMatch>,
    landmark_tps: Tps,
    seed_positions: Vec<DVec3>,
    seed_error: metrics::SurfaceError,
    positions: Vec<DVec3>,
    pre_projection: Vec<DVec3>,
    refine_stages: Vec<RefineStage>,
    refine_tps_error: Option<ErrorStats>,
    basis_fit: Option<BasisFit>,
}

impl PassContext<'_> {
    /// The source landmarks without a given target position: the ones to search.
    fn to_search(&self) -> Vec<SourceLandmark> {
        self.input.source_landmarks.iter().filter(|l| !self.given.contains_key(l.name.as_str())).cloned().collect()
    }

    /// The landmark search from `aligned` (source positions in the target frame) merged with
    /// the given landmarks.
    fn landmarks(&self, rest: &Mesh, aligned: &[DVec3], to_search: &[SourceLandmark], clock: &mut Clock) -> Result<Vec<LandmarkMatch>> {
        clock.start("landmarks");
        let found = if to_search.is_empty() {
            Vec::new()
        } else {
            landmarks::search(rest, aligned, to_search, &self.target.search_target(), &self.params.landmark_search)?
        };
        let matches = merge_matches(self.input.source_landmarks, self.given, found, aligned, &self.target.bvh)?;
        clock.stop("landmarks");
        Ok(matches)
    }

    /// One pass from the similarity `target_from_source`.
    fn run(&self, target_from_source: crate::rigid::Similarity, first: bool, clock: &mut Clock, skipped: &mut Vec<Skipped>) -> Result<PassResult> {
        let (source, params) = (self.input.source, self.params);
        let to_search = self.to_search();
        if to_search.is_empty() && first {
            skipped.push(Skipped { stage: "landmark_search".into(), reason: "every source landmark has a given target position".into() });
        }
        let aligned: Vec<DVec3> = source.positions.iter().map(|&p| target_from_source.apply(p)).collect();
        let mut matches = self.landmarks(source, &aligned, &to_search, clock)?;

        // The rest shape the TPS starts from: the source, or the source plus its fitted basis.
        let (rest, basis_fit) = match self.basis {
            Some(b) if params.mode == Mode::Refined => {
                let (rest, fit) = self.fit_basis(b, &mut matches, target_from_source, &to_search, clock)?;
                (std::borrow::Cow::Owned(rest), Some(fit))
            }
            _ => (std::borrow::Cow::Borrowed(source), None),
        };
        let rest: &Mesh = &rest;

        clock.start("tps");
        let src_lm_pts: Vec<DVec3> = matches.iter().map(|m| rest.positions[m.vertex as usize]).collect();
        let lm_dst: Vec<DVec3> = matches.iter().map(|m| m.target.point()).collect();
        let landmark_tps = Tps::fit(&src_lm_pts, &lm_dst, params.tps_regularization * source.bounds().diagonal())?;
        let seed_positions = landmark_tps.warp(&rest.positions);
        clock.stop("tps");
        let seed_error = self.target.surface_error(&seed_positions, params.face_gate);

        let (positions, pre_projection, refine_stages, refine_tps_error) = match params.mode {
            Mode::Seed => {
                skipped.push(Skipped { stage: "refine".into(), reason: "mode seed: landmarks + TPS only".into() });
                (seed_positions.clone(), seed_positions.clone(), Vec::new(), None)
            }
            Mode::Refined => {
                clock.start("refine");
                let anchors: Vec<Anchor> = matches.iter().map(|m| Anchor { vertex: m.vertex, target: m.target.point(), given: m.given }).collect();
                let r = refine::refine(rest, &seed_positions, &anchors, &self.target.surface(), &params.refine, clock.progress)?;
                clock.stop("refine");
                let e = self.target.surface_error(&r.tps_positions, params.face_gate);
                (r.positions, r.tps_positions, r.stages, Some(e.stats))
            }
        };
        Ok(PassResult { matches, landmark_tps, seed_positions, seed_error, positions, pre_projection, refine_stages, refine_tps_error, basis_fit })
    }

    /// The shape-basis fit from the landmark matches: the fitted rest shape, and the matches
    /// updated for it (searched landmarks moved to where the fitted model puts their vertices,
    /// or searched again from it with `basis_landmark_search`).
    fn fit_basis(
        &self,
        b: &ShapeBasis,
        matches: &mut Vec<LandmarkMatch>,
        target_from_source: crate::rigid::Similarity,
        to_search: &[SourceLandmark],
        clock: &mut Clock,
    ) -> Result<(Mesh, BasisFit)> {
        let (source, params) = (self.input.source, self.params);
        clock.start("basis_fit");
        let lm_pairs: Vec<(u32, DVec3, f64)> = matches
            .iter()
            .map(|m| (m.vertex, m.target.point(), if m.given { 1.0 } else { params.basis.searched_landmark_weight * m.confidence }))
            .filter(|l| l.2 > 0.0)
            .collect();
        let init = if params.basis.init_from_landmarks { landmark_similarity(source, matches).unwrap_or(target_from_source) } else { target_from_source };
        let fit = basis::fit_basis(source, b, &lm_pairs, init, &self.target.surface(), &params.basis)?;
        let rest = source.with_positions(b.apply(&source.positions, &fit.coefficients));
        clock.stop("basis_fit");
        if !params.basis_landmark_search {
            // Searched landmarks move to where the fitted model puts their vertices, on the
            // surface — or, where the scan does not show that place, at the model's vertex
            // itself (`off_scan_landmarks_at_model`); given ones stay.
            let gate = params.refine.projection_max_distance * self.target.diagonal;
            let surface = self.target.surface();
            for m in matches.iter_mut().filter(|m| !m.given) {
                let p = fit.target_from_source.apply(rest.positions[m.vertex as usize]);
                if let Some(h) = self.target.bvh.closest_point(p, f64::INFINITY) {
                    let at = if params.off_scan_landmarks_at_model { shown_or_model(&m.name, p, &h, gate, &surface) } else { on_surface(&m.name, &h) };
                    m.moved_abs = at.point().distance(m.target.point());
                    m.residual_abs = h.distance;
                    m.target = at;
                }
            }
        } else if !to_search.is_empty() {
            let aligned: Vec<DVec3> = rest.positions.iter().map(|&p| fit.target_from_source.apply(p)).collect();
            *matches = self.landmarks(&rest, &aligned, to_search, clock)?;
        }
        Ok((rest, fit))
    }
}

/// A target landmark named `name` at a closest point.
fn on_surface(name: &str, h: &ClosestPoint) -> TargetLandmark {
    TargetLandmark { name: name.to_string(), position: h.point.to_array(), triangle: Some(h.triangle), barycentric: Some(h.barycentric.to_array()) }
}

/// The target of a landmark whose fitted model vertex is at `p`, with closest scan point `h`:
/// that point where the scan shows the place (within `gate_abs` of `p`, not on the scan's
/// border), else `p` itself (off the scan: [`RegisterParams::off_scan_landmarks_at_model`]).
fn shown_or_model(name: &str, p: DVec3, h: &ClosestPoint, gate_abs: f64, scan: &SurfaceTarget) -> TargetLandmark {
    if h.distance <= gate_abs && !foot_on_border(scan, h.triangle, h.barycentric) {
        on_surface(name, h)
    } else {
        TargetLandmark { name: name.to_string(), position: p.to_array(), triangle: None, barycentric: None }
    }
}

/// The output landmarks: given ones as given; searched ones where their vertex ended, on the
/// target surface (in seed mode that is the searched match itself, which the TPS interpolates).
fn place_output_landmarks(matches: &mut [LandmarkMatch], positions: &[DVec3], bvh: &Bvh) {
    for m in matches.iter_mut() {
        let p = positions[m.vertex as usize];
        m.fitted = Some(if m.given {
            m.target.clone()
        } else {
            match bvh.closest_point(p, f64::INFINITY) {
                Some(h) => on_surface(&m.name, &h),
                None => m.target.clone(),
            }
        });
    }
}

/// The landmark stage's summary: counts, the searched landmarks' residuals (relative to `diag`)
/// and their mean confidence.
fn summarize_landmarks(matches: &[LandmarkMatch], diag: f64) -> LandmarkSummary {
    let searched: Vec<&LandmarkMatch> = matches.iter().filter(|m| !m.given).collect();
    LandmarkSummary {
        given: matches.len() - searched.len(),
        searched: searched.len(),
        residual: metrics::stats(&searched.iter().map(|m| m.residual_abs).collect::<Vec<_>>(), diag),
        mean_confidence: if searched.is_empty() { 1.0 } else { searched.iter().map(|m| m.confidence).sum::<f64>() / searched.len() as f64 },
    }
}

/// The similarity that best maps the source's landmark vertices onto their matches (at least 4).
fn landmark_similarity(source: &Mesh, matches: &[LandmarkMatch]) -> Option<crate::rigid::Similarity> {
    if matches.len() < 4 {
        return None;
    }
    let (s, d): (Vec<DVec3>, Vec<DVec3>) = matches.iter().map(|m| (source.positions[m.vertex as usize], m.target.point())).unzip();
    crate::rigid::umeyama(&s, &d, None).ok()
}

/// One match per source landmark, in the source's order: given positions where the user gave
/// them (snapped distance reported), searched matches for the rest.
fn merge_matches(
    source_landmarks: &[SourceLandmark],
    given: &HashMap<&str, &TargetLandmark>,
    found: Vec<LandmarkMatch>,
    aligned: &[DVec3],
    bvh: &Bvh,
) -> Result<Vec<LandmarkMatch>> {
    let mut found: HashMap<String, LandmarkMatch> = found.into_iter().map(|m| (m.name.clone(), m)).collect();
    source_landmarks
        .iter()
        .map(|l| match given.get(l.name.as_str()) {
            Some(t) => Ok(LandmarkMatch {
                name: l.name.clone(),
                vertex: l.vertex,
                target: (*t).clone(),
                residual_abs: bvh.closest_point(t.point(), f64::INFINITY).map_or(f64::INFINITY, |h| h.distance),
                region_rmse_abs: 0.0,
                moved_abs: t.point().distance(aligned[l.vertex as usize]),
                confidence: 1.0,
                regions: Vec::new(),
                given: true,
                fitted: None,
            }),
            None => found.remove(&l.name).ok_or_else(|| Error::numerical("landmarks", format!("no match for {:?}", l.name))),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_landmark_the_scan_does_not_show_stays_at_the_model() {
        // The square (0,0)-(2,0)-(2,2)-(0,2) as four triangles around its centre (vertex 4, the
        // only one not on the border).
        let p = vec![DVec3::new(0.0, 0.0, 0.0), DVec3::new(2.0, 0.0, 0.0), DVec3::new(2.0, 2.0, 0.0), DVec3::new(0.0, 2.0, 0.0), DVec3::new(1.0, 1.0, 0.0)];
        let m = Mesh::new(p, vec![[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]);
        let (bvh, normals, border) = (Bvh::from_mesh(&m), m.face_normals(), m.border_vertices());
        assert_eq!(border, vec![true, true, true, true, false]);
        let scan = SurfaceTarget { mesh: &m, bvh: &bvh, face_normals: &normals, border: &border };
        let at = |p: DVec3| {
            let h = bvh.closest_point(p, f64::INFINITY).unwrap();
            shown_or_model("l", p, &h, 0.2, &scan).point()
        };
        // 0.1 above the inside: shown, on the surface below it.
        assert!(at(DVec3::new(1.0, 0.5, 0.1)).distance(DVec3::new(1.0, 0.5, 0.0)) < 1e-12);
        // 0.3 above (beyond the 0.2 gate): the model's vertex itself.
        assert_eq!(at(DVec3::new(1.0, 0.5, 0.3)), DVec3::new(1.0, 0.5, 0.3));
        // Beyond the edge 0–1, 0.1 from it: its closest point is on the border, so not shown.
        assert_eq!(at(DVec3::new(1.0, -0.1, 0.0)), DVec3::new(1.0, -0.1, 0.0));
    }
}
