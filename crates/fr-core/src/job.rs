//! One registration job end to end, in memory: the registration (with its shape basis) and
//! the optional texture step, with the report sections and timings the output folder's report
//! holds. No file I/O: `io::job` reads a job's inputs from files and writes its folder
//! (`io::output`); the Python binding builds [`JobInputs`] from arrays.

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
    // The scan is prepared once: the registration's BVH also serves the texture transfer when
    // cleaning left the scan as it was (else the transfer indexes the scan as read).
    pipeline::check_inputs(&input, basis, &inputs.params)?;
    let prepared = PreparedTarget::new(&inputs.target, &inputs.names.target, &inputs.params, progress)?;
    let registration = pipeline::register_prepared(&input, &prepared, basis, &inputs.params, progress)?;
    let register_seconds = t_reg.elapsed().as_secs_f64();
    let t_tex = Instant::now();
    let (texture, images) = match &inputs.texture {
        None => (None, None),
        Some((TextureInput::Skipped(reason), params)) => (Some(TextureSection::skipped(reason.clone(), params.clone())), None),
        Some((TextureInput::Ready { image, name, fallback }, params)) => {
            let unchanged = prepared.mesh.positions == inputs.target.positions && prepared.mesh.triangles == inputs.target.triangles;
            let tt = if unchanged {
                TextureTarget::with_bvh(&inputs.target, &inputs.names.target, &prepared.bvh)?
            } else {
                TextureTarget::new(&inputs.target, &inputs.names.target)?
            };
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
