//! One job end to end, in memory: a registration (with its shape basis) and the optional
//! texture step, with the report sections and timings the output folder's report holds; and an
//! expression session ([`run_session`]): the neutral registered (or reused) and every expression
//! scan tracked from it. No file I/O: `io::job` and `io::session` read a job's inputs from files
//! and write its folder (`io::output`); the Python binding builds [`JobInputs`] and
//! [`SessionInputs`] from arrays.

use std::time::Instant;

use image::RgbaImage;
use serde::Serialize;

use crate::basis::ShapeBasis;
use crate::landmarks::{SourceLandmark, TargetLandmark};
use crate::pipeline::{self, InputNames, PreparedTarget, RegisterInput, RegisterParams, Registration};
use crate::texture::{self, SynthesizedTexture, TextureParams, TextureReport, TextureTarget};
use crate::{Mesh, Progress, Result};

/// The `texture` section of a report (`fr register --texture`, `fr texture`).
#[derive(Debug, Clone, Serialize)]
pub struct TextureSection {
    /// "textured" or "skipped".
    pub status: &'static str,
    /// Why it was skipped.
    pub reason: Option<String>,
    /// The target texture image used.
    pub target_texture: Option<String>,
    /// Parameters used.
    pub params: TextureParams,
    /// Per-vertex transfer: fraction of fitted vertices whose normal line (or closest-point
    /// fallback) hit the target.
    pub vertex_hit_rate: Option<f64>,
    /// Per-vertex transfer: fraction hit by the normal line alone.
    pub vertex_line_hit_rate: Option<f64>,
    /// Synthesis: covered texels / texels in the source's UV layout.
    pub texel_hit_rate: Option<f64>,
    /// Synthesis: texels covered by the scan.
    pub texels_covered: Option<u64>,
    /// Synthesis counts and timings (seconds).
    pub synthesis: Option<TextureReport>,
    /// Per-vertex transfer, seconds.
    pub vertex_transfer_seconds: Option<f64>,
    /// Texture step (transfer and synthesis; `fr texture`: and writing its images), seconds.
    pub seconds: f64,
}

impl TextureSection {
    /// The section of a skipped texture step.
    pub fn skipped(reason: String, params: TextureParams) -> TextureSection {
        TextureSection {
            status: "skipped",
            reason: Some(reason),
            target_texture: None,
            params,
            vertex_hit_rate: None,
            vertex_line_hit_rate: None,
            texel_hit_rate: None,
            texels_covered: None,
            synthesis: None,
            vertex_transfer_seconds: None,
            seconds: 0.0,
        }
    }
}

/// Transfers the texture of `target` (named `target_name`; `image` its texture, named
/// `image_name`) onto `fitted`: the per-vertex transfer's hit rates and the synthesized texture
/// in the source's UV layout, `fallback` filling what the scan does not cover.
pub fn texture_fitted(
    fitted: &Mesh,
    target: &Mesh,
    target_name: &str,
    image: &RgbaImage,
    image_name: &str,
    fallback: Option<&RgbaImage>,
    params: &TextureParams,
) -> Result<(TextureSection, SynthesizedTexture)> {
    let t0 = Instant::now();
    texture_on(fitted, &TextureTarget::new(target, target_name)?, image, image_name, fallback, params, t0)
}

/// [`texture_fitted`] onto a prepared transfer target (`t0`: when the step started).
fn texture_on(
    fitted: &Mesh,
    tt: &TextureTarget,
    image: &RgbaImage,
    image_name: &str,
    fallback: Option<&RgbaImage>,
    params: &TextureParams,
    t0: Instant,
) -> Result<(TextureSection, SynthesizedTexture)> {
    let vertex = texture::transfer_vertex_uvs(fitted, tt, &params.cast)?;
    let synth = texture::synthesize_texture(fitted, tt, image, fallback, params)?;
    let section = TextureSection {
        status: "textured",
        reason: None,
        target_texture: Some(image_name.to_string()),
        params: params.clone(),
        vertex_hit_rate: Some(vertex.hit_rate),
        vertex_line_hit_rate: Some(vertex.line_hit_rate),
        texel_hit_rate: Some(synth.report.texel_hit_rate),
        texels_covered: Some(synth.report.covered_texels),
        synthesis: Some(synth.report.clone()),
        vertex_transfer_seconds: Some(vertex.seconds),
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((section, synth))
}

/// The target's texture for the texture step, loaded (and checked) before any work is done.
#[derive(Debug, Clone)]
pub enum TextureInput {
    /// The target's texture image (`name` says where it came from) and the source's own
    /// texture, if any, for what the scan does not cover.
    Ready {
        /// The target's texture.
        image: RgbaImage,
        /// Where it came from (a file, or "TGT (embedded image/png)").
        name: String,
        /// The source's texture, in the source's UV layout.
        fallback: Option<RgbaImage>,
    },
    /// Missing or unreadable and allowed to be: the reason.
    Skipped(String),
}

/// Everything one registration job needs, read and checked.
#[derive(Debug, Clone)]
pub struct JobInputs {
    /// The source face.
    pub source: Mesh,
    /// Its landmarks.
    pub source_landmarks: Vec<SourceLandmark>,
    /// The scan.
    pub target: Mesh,
    /// Known target landmarks.
    pub target_landmarks: Option<Vec<TargetLandmark>>,
    /// The source's shape basis (empty: none).
    pub basis: ShapeBasis,
    /// Registration parameters.
    pub params: RegisterParams,
    /// Names of the inputs for messages and the report.
    pub names: InputNames,
    /// The texture step: its input and parameters (`None`: no texture step).
    pub texture: Option<(TextureInput, TextureParams)>,
    /// Which shape prior `basis` is, for the report.
    pub prior: PriorSection,
    /// The output folder's `registered.glb` also gets `COLOR_0`, the confidence's colour
    /// (`--confidence-colors`).
    pub confidence_colors: bool,
}

impl JobInputs {
    /// The job as the neutral of an expression session: fitted with the built-in prior's identity
    /// modes only (a neutral face has no expression; fitted with the expression blendshapes too,
    /// a neutral takes some of them — a lid a little wider, a squint — to absorb its identity,
    /// and the session's tracked lids start from the wrong place). Other bases are kept.
    pub fn for_neutral(mut self) -> JobInputs {
        if self.prior.used == "builtin" {
            self.basis = crate::prior::identity_modes(&self.basis);
            self.prior.reason = Some("the neutral of an expression session: the built-in prior's identity modes only".into());
        }
        self
    }
}

/// The report's `prior` section: which shape prior the fit used, and where its modes came from.
#[derive(Debug, Clone, Serialize)]
pub struct PriorSection {
    /// "builtin" (fr's face prior), "src_basis" (the source's own basis files) or "none".
    pub used: &'static str,
    /// Why, when it is not the built-in prior.
    pub reason: Option<String>,
    /// The built-in prior's transfer onto this source (cached or computed).
    pub builtin: Option<crate::prior::PriorOrigin>,
}

impl PriorSection {
    /// No prior, and why.
    pub fn none(reason: &str) -> PriorSection {
        PriorSection { used: "none", reason: Some(reason.to_string()), builtin: None }
    }
}

/// What a job computed.
pub struct JobResult {
    /// The registration (fitted model, target landmarks, the pipeline's report, its quality:
    /// per-vertex provenance and confidence with the headline, [`crate::quality`]).
    pub registration: Registration,
    /// The texture step's report section (`None` without a texture step).
    pub texture: Option<TextureSection>,
    /// The synthesized texture (`None` unless the texture step ran).
    pub images: Option<SynthesizedTexture>,
    /// The registration, seconds.
    pub register_seconds: f64,
    /// The texture step, seconds.
    pub texture_seconds: f64,
    /// Which shape prior the fit used.
    pub prior: PriorSection,
    /// As [`JobInputs::confidence_colors`].
    pub confidence_colors: bool,
}

/// Runs a job: the registration, then the texture step when asked for. `progress` gets the
/// pipeline's stages.
pub fn run(inputs: &JobInputs, progress: Option<Progress>) -> Result<JobResult> {
    let input = RegisterInput {
        source: &inputs.source,
        source_landmarks: &inputs.source_landmarks,
        target: &inputs.target,
        target_landmarks: inputs.target_landmarks.as_deref(),
        names: inputs.names.clone(),
    };
    let t_reg = Instant::now();
    let basis = (!inputs.basis.is_empty()).then_some(&inputs.basis);
    // The scan is prepared once; its BVH also serves the texture transfer (see
    // `PreparedTarget::transfer_target`).
    pipeline::check_inputs(&input, basis, &inputs.params)?;
    let prepared = PreparedTarget::new(&inputs.target, &inputs.names.target, &inputs.params, progress)?;
    let registration = pipeline::register_prepared(&input, &prepared, basis, &inputs.params, progress)?;
    let register_seconds = t_reg.elapsed().as_secs_f64();
    let t_tex = Instant::now();
    let (texture, images) = match &inputs.texture {
        None => (None, None),
        Some((TextureInput::Skipped(reason), params)) => (Some(TextureSection::skipped(reason.clone(), params.clone())), None),
        Some((TextureInput::Ready { image, name, fallback }, params)) => {
            let tt = prepared.transfer_target(&inputs.target, &inputs.names.target)?;
            let (s, synth) = texture_on(&registration.fitted, &tt, image, name, fallback.as_ref(), params, t_tex)?;
            (Some(s), Some(synth))
        }
    };
    Ok(JobResult {
        registration,
        texture,
        images,
        register_seconds,
        texture_seconds: t_tex.elapsed().as_secs_f64(),
        prior: inputs.prior.clone(),
        confidence_colors: inputs.confidence_colors,
    })
}

/// The neutral of an expression session: registered by the session, or an existing fit reused.
#[derive(Debug, Clone)]
pub enum NeutralInput {
    /// Register the neutral scan (the job's target) as `fr register` does.
    Register(Box<JobInputs>),
    /// An existing fit of the neutral scan (`fr expressions --registered DIR`).
    Reuse(Box<ReusedNeutral>),
}

/// An existing fit of a session's neutral scan.
#[derive(Debug, Clone)]
pub struct ReusedNeutral {
    /// The fitted neutral: the source's topology, in the neutral scan's frame.
    pub fitted: Mesh,
    /// Its registration's report (`Null` when unknown).
    pub report: serde_json::Value,
    /// The neutral scan the fit is of (tracked from).
    pub scan: Mesh,
    /// The fit's texture (an encoded PNG, the folder's texture.png) when the session's outputs
    /// are textured.
    pub texture_png: Option<Vec<u8>>,
    /// Reading the fit, seconds.
    pub read_seconds: f64,
}

/// Everything an expression session needs, read and checked (`io::session` reads it from
/// files; the Python binding also from arrays).
#[derive(Debug, Clone)]
pub struct SessionInputs {
    /// The source face.
    pub source: Mesh,
    /// The neutral: registered here, or reused.
    pub neutral: NeutralInput,
    /// How messages and the report name the neutral scan.
    pub neutral_name: String,
    /// The neutral scan's texture image, when it has one (the texture cue).
    pub neutral_image: Option<RgbaImage>,
    /// The expression scans, as read (cleaned by [`run_session`]), in output order.
    pub scans: Vec<crate::track::SessionScan>,
    /// The expression prior on the source's vertices (`None`: a smooth free deformation).
    pub prior: Option<ShapeBasis>,
    /// What the prior is, for the report's `prior` (its file, or the built-in prior's name).
    pub prior_name: Option<String>,
    /// Which prior it is and where its modes came from, for the report.
    pub prior_source: PriorSection,
    /// Tracking parameters.
    pub params: crate::track::TrackParams,
    /// Reading the neutral's registration inputs, seconds (0 when built in memory).
    pub read_seconds: f64,
}

impl SessionInputs {
    /// The neutral scan.
    pub fn neutral_scan(&self) -> &Mesh {
        match &self.neutral {
            NeutralInput::Register(j) => &j.target,
            NeutralInput::Reuse(r) => &r.scan,
        }
    }

    /// Are the outputs textured (the neutral's texture step asked for, or the reused fit's
    /// texture carried over)?
    pub fn textured(&self) -> bool {
        match &self.neutral {
            NeutralInput::Register(j) => j.texture.is_some(),
            NeutralInput::Reuse(r) => r.texture_png.is_some(),
        }
    }
}

/// What an expression session computed.
pub struct SessionResult {
    /// The neutral's registration (`None` when reused).
    pub registration: Option<JobResult>,
    /// The fitted neutral every scan was tracked from (the registration's, or the reused one).
    pub fitted: Mesh,
    /// Registering the neutral, seconds (0 when reused).
    pub neutral_seconds: f64,
    /// The scans tracked.
    pub tracking: crate::track::SessionTracking,
}

/// Runs an expression session: the scans cleaned, the neutral registered (unless reused), every
/// scan tracked from the fitted neutral ([`crate::track::track_session`]). `progress` gets the
/// neutral registration's stages. A scan that fails to track is reported, not an error.
pub fn run_session(inputs: &SessionInputs, progress: Option<Progress>) -> Result<SessionResult> {
    let scans = crate::track::clean_scans(&inputs.scans, "scans")?;
    let t0 = Instant::now();
    let (registration, fitted) = match &inputs.neutral {
        NeutralInput::Register(job) => {
            let r = run(job, progress)?;
            let fitted = r.registration.fitted.clone();
            (Some(r), fitted)
        }
        NeutralInput::Reuse(r) => (None, r.fitted.clone()),
    };
    if fitted.triangles != inputs.source.triangles {
        return Err(crate::Error::input("registered", "the fitted neutral is not the source registered (other triangles)"));
    }
    let neutral_seconds = if registration.is_some() { t0.elapsed().as_secs_f64() } else { 0.0 };
    let neutral = crate::track::SessionNeutral {
        source: &inputs.source,
        fitted: &fitted,
        scan: inputs.neutral_scan(),
        scan_name: &inputs.neutral_name,
        image: inputs.neutral_image.as_ref(),
        prior_pose: match (&registration, &inputs.neutral) {
            (Some(r), _) => r.registration.report.basis_fit.as_ref().map(|b| b.target_from_source),
            // A reused fit's report that cannot tell (unknown, or of another source): the Jacobian.
            (None, NeutralInput::Reuse(r)) => {
                crate::animation::prior_pose_of_report(&r.report, inputs.source.positions.len(), std::path::Path::new("the reused registration's report"))
                    .ok()
                    .flatten()
            }
            (None, NeutralInput::Register(_)) => None,
        },
    };
    let tracking = crate::track::track_session(&neutral, inputs.prior.as_ref(), &scans, &inputs.params)?;
    Ok(SessionResult { registration, fitted, neutral_seconds, tracking })
}
