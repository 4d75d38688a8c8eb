//! A registration job from files to its output folder: what `fr register` reads
//! ([`read_job_inputs`]) and writes ([`write_job_folder`]), shared by `fr register`, `fr batch`
//! and the Python binding.

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::output::{self, RegisterInputs, RegisterReportFile, RunInfo, TextureImages};
use super::{Limits, display, load_texture, read_mesh, read_params, read_shape_basis, read_source_landmarks, read_target_landmarks};
use crate::basis::ShapeBasis;
use crate::job::{JobInputs, JobResult, PriorSection, TextureInput};
use crate::landmarks::SourceLandmark;
use crate::mesh::{Mesh, TextureRef};
use crate::pipeline::{InputNames, Mode, RegisterParams};
use crate::texture::{MAX_TEXTURE_SIZE, TextureParams, TextureTarget};
use crate::{Error, Result};

/// The texture step's options (`fr register --texture …`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TextureOptions {
    /// Size of the synthesized texture, pixels (square). `--texture-size`, default 2048.
    pub size: u32,
    /// Padding around the UV islands, pixels. `--texture-padding`, default 16.
    pub padding: u32,
    /// A missing or unreadable target texture skips the step instead of failing.
    pub allow_missing: bool,
}

impl Default for TextureOptions {
    fn default() -> Self {
        TextureOptions { size: 2048, padding: 16, allow_missing: false }
    }
}

/// A registration job's input files and options, as `fr register` takes them.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisterFiles {
    /// `--src`.
    pub src: PathBuf,
    /// `--tgt`.
    pub tgt: PathBuf,
    /// `--src-landmarks`.
    pub src_landmarks: PathBuf,
    /// `--tgt-landmarks`.
    pub tgt_landmarks: Option<PathBuf>,
    /// `--src-basis` (repeatable).
    pub src_basis: Vec<PathBuf>,
    /// `--config`.
    pub config: Option<PathBuf>,
    /// `--mode` (wins over the config's "mode").
    pub mode: Mode,
    /// `--texture` and its options.
    pub texture: Option<TextureOptions>,
    /// Fit fr's built-in face prior when no `src_basis` is given, in refined mode (`--no-prior`
    /// switches it off).
    pub prior: bool,
    /// `--prior-cache`: the folder of cached prior transfers (`None`: [`super::prior::default_cache_dir`]).
    pub prior_cache: Option<PathBuf>,
    /// `--confidence-colors`: `registered.glb` also gets `COLOR_0`, the confidence's colour.
    pub confidence_colors: bool,
}

impl RegisterFiles {
    /// Every input file named (the target's texture image aside).
    pub fn input_paths(&self) -> Vec<&Path> {
        let mut v: Vec<&Path> = vec![&self.src, &self.tgt, &self.src_landmarks];
        v.extend(self.tgt_landmarks.as_deref());
        v.extend(self.config.as_deref());
        v.extend(self.src_basis.iter().map(PathBuf::as_path));
        v
    }

    /// The inputs as the report names them.
    pub fn report_inputs(&self) -> RegisterInputs {
        RegisterInputs {
            src: display(&self.src),
            tgt: display(&self.tgt),
            src_landmarks: display(&self.src_landmarks),
            tgt_landmarks: self.tgt_landmarks.as_deref().map(display),
            src_basis: self.src_basis.iter().map(|p| display(p)).collect(),
        }
    }

    /// The equivalent `fr register` arguments (without `--out`).
    pub fn arguments(&self) -> Vec<String> {
        let mut a: Vec<String> = vec!["register".into()];
        let mut push = |flag: &str, v: String| a.extend([flag.to_string(), v]);
        push("--src", display(&self.src));
        push("--tgt", display(&self.tgt));
        push("--src-landmarks", display(&self.src_landmarks));
        if let Some(p) = &self.tgt_landmarks {
            push("--tgt-landmarks", display(p));
        }
        for p in &self.src_basis {
            push("--src-basis", display(p));
        }
        if let Some(p) = &self.config {
            push("--config", display(p));
        }
        push("--mode", if self.mode == Mode::Seed { "seed".into() } else { "refined".into() });
        if !self.prior {
            a.push("--no-prior".into());
        }
        if self.confidence_colors {
            a.push("--confidence-colors".into());
        }
        if let Some(t) = &self.texture {
            a.push("--texture".into());
            a.extend(["--texture-size".into(), t.size.to_string(), "--texture-padding".into(), t.padding.to_string()]);
            if t.allow_missing {
                a.push("--allow-missing-texture".into());
            }
        }
        a
    }
}

/// Reads and checks every input of a job before anything is written: meshes, landmarks, the
/// shape basis, the target's texture (with the texture step), the parameters. `out` is the
/// folder the job will write: a target texture file that is one of its outputs is refused.
pub fn read_job_inputs(files: &RegisterFiles, out: Option<&Path>) -> Result<JobInputs> {
    let limits = Limits::default();
    let source = read_mesh(&files.src, &limits)?;
    let source_landmarks = read_source_landmarks(&files.src_landmarks)?;
    let target = read_mesh(&files.tgt, &limits)?;
    let target_landmarks = files.tgt_landmarks.as_ref().map(read_target_landmarks).transpose()?;
    let mut basis = ShapeBasis::default();
    for p in &files.src_basis {
        basis.extend(read_shape_basis(p, source.positions.len(), &limits)?);
    }
    let texture = match &files.texture {
        Some(t) => Some(read_texture_input(&source, &files.src, &target, &files.tgt, t, out)?),
        None => None,
    };
    let base: RegisterParams = match &files.config {
        Some(p) => read_params(p, RegisterParams::check)?,
        None => RegisterParams::default(),
    };
    let params = RegisterParams { mode: files.mode, ..base };
    let (basis, prior) = choose_basis(files, params.mode, &source, &source_landmarks, basis)?;
    let names = InputNames {
        source: display(&files.src),
        source_landmarks: display(&files.src_landmarks),
        target: display(&files.tgt),
        target_landmarks: files.tgt_landmarks.as_deref().map(display),
    };
    Ok(JobInputs { source, source_landmarks, target, target_landmarks, basis, params, names, texture, prior, confidence_colors: files.confidence_colors })
}

/// The shape basis the fit uses: the `src_basis` files', else the built-in prior carried onto
/// the source (refined mode, unless switched off).
pub fn choose_basis(
    files: &RegisterFiles,
    mode: Mode,
    source: &Mesh,
    source_landmarks: &[SourceLandmark],
    basis: ShapeBasis,
) -> Result<(ShapeBasis, PriorSection)> {
    prior_basis(files.prior, files.prior_cache.clone(), mode, source, source_landmarks, basis)
}

/// The basis `fr register` fits by default (no `--src-basis`, no `--no-prior`, the default
/// cache): the built-in prior on `source` in refined mode, none in seed mode. What the viewer's
/// registrations use, so they give `fr register`'s results.
pub fn default_basis(mode: Mode, source: &Mesh, source_landmarks: &[SourceLandmark]) -> Result<ShapeBasis> {
    Ok(prior_basis(true, None, mode, source, source_landmarks, ShapeBasis::default())?.0)
}

fn prior_basis(
    prior: bool,
    cache: Option<PathBuf>,
    mode: Mode,
    source: &Mesh,
    source_landmarks: &[SourceLandmark],
    basis: ShapeBasis,
) -> Result<(ShapeBasis, PriorSection)> {
    if !basis.is_empty() {
        return Ok((basis, PriorSection { used: "src_basis", reason: Some("--src-basis given: it replaces the built-in prior".into()), builtin: None }));
    }
    if mode == Mode::Seed {
        return Ok((basis, PriorSection::none("mode seed: landmarks + TPS only")));
    }
    if !prior {
        return Ok((basis, PriorSection::none("--no-prior")));
    }
    let prior = super::prior::builtin_prior()?;
    let cache = cache.or_else(super::prior::default_cache_dir);
    let (basis, origin) = super::prior::source_prior(&prior, source, source_landmarks, &Default::default(), cache.as_deref())?;
    Ok((basis, PriorSection { used: "builtin", reason: None, builtin: Some(origin) }))
}

/// The texture step's input: the checks of `--texture` (size, the source's UVs, the target's
/// UVs and image) and the images loaded.
fn read_texture_input(source: &Mesh, src: &Path, target: &Mesh, tgt: &Path, t: &TextureOptions, out: Option<&Path>) -> Result<(TextureInput, TextureParams)> {
    if t.size == 0 || t.size > MAX_TEXTURE_SIZE {
        return Err(Error::input("--texture-size", format!("{}: must be 1..={MAX_TEXTURE_SIZE}", t.size)));
    }
    if source.uv.is_none() {
        return Err(Error::mesh(display(src), "--texture: the source has no texture coordinates (the texture is made in its UV layout)"));
    }
    if let (Some(TextureRef::File(p)), Some(out)) = (&target.texture, out) {
        for name in output::TEXTURE_OUTPUTS.iter().chain(&output::REGISTER_OUTPUTS) {
            if super::same_file(p, &out.join(name)) {
                return Err(Error::input(display(out), format!("would overwrite the input {}", p.display())));
            }
        }
    }
    let params = TextureParams { width: t.size, height: t.size, padding: t.padding, ..Default::default() };
    // The source's own texture, if it has one, fills what the scan does not cover.
    let fallback = || source.texture.as_ref().and_then(|s| load_texture(s, &Limits::default()).ok());
    Ok((prepare_texture(target, tgt, t.allow_missing, fallback)?, params))
}

/// The texture step's input from `target` (read from `tgt`): its texture image, loaded, and
/// `fallback()` for what the scan does not cover. A target without texture coordinates is always
/// an error; a missing or unreadable image is one unless `allow_missing` (then the step is
/// skipped, with the reason).
pub fn prepare_texture(target: &Mesh, tgt: &Path, allow_missing: bool, fallback: impl FnOnce() -> Option<image::RgbaImage>) -> Result<TextureInput> {
    TextureTarget::check(target, &display(tgt))?;
    match target_texture(target, tgt) {
        Ok((image, name)) => Ok(TextureInput::Ready { image, name, fallback: fallback() }),
        Err((e, _)) if !allow_missing => Err(e),
        Err((e, of_image)) => Ok(TextureInput::Skipped(if of_image { format!("texture of {}: {e}", tgt.display()) } else { e.to_string() })),
    }
}

/// The target's texture image and where it came from. The error says whether it is the
/// image's own (missing, unreadable).
fn target_texture(target: &Mesh, tgt: &Path) -> std::result::Result<(image::RgbaImage, String), (Error, bool)> {
    let Some(t) = &target.texture else {
        let e = Error::input(display(tgt), "the target has no texture image (no map_Kd in its MTL, or no base-colour texture in the glTF)");
        return Err((e, false));
    };
    let name = match t {
        TextureRef::File(p) => display(p),
        TextureRef::Embedded { mime, .. } => format!("{} (embedded {mime})", tgt.display()),
    };
    let image = load_texture(t, &Limits::default()).map_err(|e| (e, true))?;
    Ok((image, name))
}

/// Timings a job's report gives, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct ReportTimings {
    /// The whole run.
    pub total: f64,
    /// Reading inputs.
    pub read: f64,
    /// Writing outputs.
    pub write: f64,
}

/// The report of a job (`run` and `inputs` as given; `input_hash` for a batch job).
pub fn job_report<'a>(
    result: &'a JobResult,
    run: &'a RunInfo,
    inputs: &'a RegisterInputs,
    t: ReportTimings,
    input_hash: Option<&'a str>,
) -> RegisterReportFile<'a> {
    RegisterReportFile {
        run,
        inputs,
        outputs: output::output_names(result.images.is_some()),
        total_seconds: t.total,
        read_seconds: t.read,
        register_seconds: result.register_seconds,
        write_seconds: t.write,
        prior: &result.prior,
        summary: &result.registration.quality.summary,
        registration: &result.registration.report,
        texture: result.texture.as_ref(),
        input_hash,
    }
}

/// Writes every output file of a job but the report into `dir`.
pub fn write_job_files(dir: &Path, result: &JobResult) -> Result<()> {
    let images = result.images.as_ref().map(|s| TextureImages { texture: &s.image, coverage: &s.coverage });
    let reg = &result.registration;
    output::write_register_files(dir, &reg.fitted, &reg.target_landmarks, images, &reg.quality, result.confidence_colors)
}

/// Writes a job's folder into `dir`: every output file, then the report ([`job_report`]).
/// Returns the report's total seconds.
pub fn write_job_folder(
    dir: &Path,
    result: &JobResult,
    run: &RunInfo,
    inputs: &RegisterInputs,
    read_seconds: f64,
    started: Instant,
    input_hash: Option<&str>,
) -> Result<f64> {
    let t_write = Instant::now();
    write_job_files(dir, result)?;
    let write = t_write.elapsed().as_secs_f64();
    let total = started.elapsed().as_secs_f64();
    output::write_report(dir, &job_report(result, run, inputs, ReportTimings { total, read: read_seconds, write }, input_hash))?;
    Ok(total)
}
