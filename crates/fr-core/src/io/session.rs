//! An expression session from files to its output folder: what `fr expressions` reads
//! ([`read_session_inputs`]) and writes ([`write_session_files`] then the report,
//! [`session_report`]), shared with the Python binding (`fr.expressions(...).save(dir)`).
//! [`crate::job::run_session`] is the work in between.
//!
//! | file | what |
//! | --- | --- |
//! | [`output::REGISTERED_OBJ`] | the fitted neutral (with `--texture` its material, `registered.mtl`) |
//! | [`output::REGISTERED_GLB`], [`output::LANDMARKS_TARGET`] | what `fr register` writes, when the session registered the neutral |
//! | [`output::TEXTURE_PNG`] (+ `texture_coverage.png` when registered) | with `--texture`: the neutral's texture |
//! | [`BLENDSHAPES_GLB`] | the fitted neutral with one morph target per tracked scan, named after it |
//! | `NAME/registered.obj` | each tracked scan's fit, in its own scan's frame |
//! | [`output::REPORT`] | [`SessionReportFile`] |

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use super::job::{RegisterFiles, TextureOptions, read_job_inputs};
use super::output::{self, RegisterInputs, RunInfo};
use super::{
    Limits, ObjMaterial, display, json_bytes, load_texture, read_json, read_limited, read_mesh, read_shape_basis, read_source_landmarks, write_atomic,
    write_glb, write_obj,
};
use crate::animation::RetargetReport;
use crate::basis::ShapeBasis;
use crate::job::{NeutralInput, PriorSection, ReusedNeutral, SessionInputs, SessionResult};
use crate::landmarks::SourceLandmark;
use crate::mesh::Mesh;
use crate::pipeline::Mode;
use crate::track::{ScanSection, SessionScan, TrackParams};
use crate::{Error, Result};

/// The morph-target GLB of a session.
pub const BLENDSHAPES_GLB: &str = "blendshapes.glb";
/// Each tracked scan's fit, in the folder named after the scan.
pub const SCAN_OBJ: &str = "registered.obj";

/// A session's input files and options, as `fr expressions` takes them.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionFiles {
    /// `--src`.
    pub src: PathBuf,
    /// `--src-landmarks`.
    pub src_landmarks: PathBuf,
    /// `--neutral`.
    pub neutral: PathBuf,
    /// `--registered`: an `fr register --out` folder of the neutral to reuse.
    pub registered: Option<PathBuf>,
    /// `--scan NAME=SCAN`, in order.
    pub scans: Vec<(String, PathBuf)>,
    /// `--src-basis`: the expression prior's blendshapes on the source.
    pub src_basis: Option<PathBuf>,
    /// `--config`: tracking parameters.
    pub config: Option<PathBuf>,
    /// `--texture` and its options.
    pub texture: Option<TextureOptions>,
}

impl SessionFiles {
    /// The neutral's registration, as the session runs it: `fr register` of the neutral scan,
    /// refined, with the built-in face prior (of which [`crate::job::JobInputs::for_neutral`]
    /// keeps the identity modes).
    pub fn register_files(&self) -> RegisterFiles {
        RegisterFiles {
            src: self.src.clone(),
            tgt: self.neutral.clone(),
            src_landmarks: self.src_landmarks.clone(),
            tgt_landmarks: None,
            src_basis: Vec::new(),
            config: None,
            mode: Mode::Refined,
            texture: self.texture,
            prior: true,
            prior_cache: None,
            confidence_colors: false,
        }
    }

    /// Every input file named (the scans' texture images aside).
    pub fn input_paths(&self) -> Vec<&Path> {
        let mut v: Vec<&Path> = vec![&self.src, &self.src_landmarks, &self.neutral];
        v.extend(self.src_basis.as_deref());
        v.extend(self.config.as_deref());
        v.extend(self.scans.iter().map(|(_, p)| p.as_path()));
        v
    }

    /// The equivalent `fr expressions` arguments (without `--out`).
    pub fn arguments(&self) -> Vec<String> {
        let mut a: Vec<String> = vec!["expressions".into()];
        let mut push = |flag: &str, v: String| a.extend([flag.to_string(), v]);
        push("--src", display(&self.src));
        push("--src-landmarks", display(&self.src_landmarks));
        push("--neutral", display(&self.neutral));
        if let Some(d) = &self.registered {
            push("--registered", display(d));
        }
        for (name, p) in &self.scans {
            push("--scan", format!("{name}={}", p.display()));
        }
        if let Some(p) = &self.src_basis {
            push("--src-basis", display(p));
        }
        if let Some(p) = &self.config {
            push("--config", display(p));
        }
        if let Some(t) = &self.texture {
            a.extend(t.arguments());
        }
        a
    }
}

/// Reads and checks every input of a session before anything is written: the tracking
/// parameters, the neutral's registration inputs (or the reused folder and the neutral scan),
/// the prior, every scan and the scans' texture images. `out` is the folder the session will
/// write (a texture file that is one of its outputs is refused).
pub fn read_session_inputs(files: &SessionFiles, out: Option<&Path>) -> Result<SessionInputs> {
    let limits = Limits::default();
    let params = read_track_params(files.config.as_deref())?;
    let t_read = Instant::now();
    let (neutral, source) = match &files.registered {
        None => {
            let job = read_job_inputs(&files.register_files(), out)?.for_neutral();
            let source = job.source.clone();
            (NeutralInput::Register(Box::new(job)), source)
        }
        Some(dir) => {
            let source = read_mesh(&files.src, &limits)?;
            let scan = read_mesh(&files.neutral, &limits)?;
            (NeutralInput::Reuse(Box::new(read_reused_neutral(dir, scan, &source, files.texture.is_some())?)), source)
        }
    };
    let read_seconds = t_read.elapsed().as_secs_f64();
    let source_landmarks = match &neutral {
        NeutralInput::Register(j) => j.source_landmarks.clone(),
        NeutralInput::Reuse(_) => read_source_landmarks(&files.src_landmarks)?,
    };
    let (prior, prior_name, prior_source) = expression_prior(files.src_basis.as_deref(), &source, &source_landmarks)?;
    let scans = files.scans.iter().map(|(name, path)| read_scan(name, path, &limits)).collect::<Result<Vec<_>>>()?;
    let neutral_image = match &neutral {
        NeutralInput::Register(j) => scan_texture(&j.target, &limits),
        NeutralInput::Reuse(r) => scan_texture(&r.scan, &limits),
    };
    Ok(SessionInputs {
        source,
        neutral,
        neutral_name: display(&files.neutral),
        neutral_image,
        scans,
        prior: Some(prior),
        prior_name: Some(prior_name),
        prior_source,
        params,
        read_seconds,
    })
}

/// The expression prior on `source`: the blendshapes of the `src_basis` file (a GLB whose
/// morph targets are on the source's vertices), else the built-in face prior's expression
/// blendshapes carried onto the source ([`super::job::builtin_basis`], cached as `fr register`
/// caches it; on the prior's own template, the ICT neutral, they are ICT's blendshapes as the
/// prior stores them, 16-bit). Also what the report's `prior` names, and which prior it is.
pub fn expression_prior(src_basis: Option<&Path>, source: &Mesh, landmarks: &[SourceLandmark]) -> Result<(ShapeBasis, String, PriorSection)> {
    if let Some(p) = src_basis {
        let basis = read_shape_basis(p, source.positions.len(), &Limits::default())?;
        let section = PriorSection { used: "src_basis", reason: Some("--src-basis given: it replaces the built-in prior".into()), builtin: None };
        return Ok((basis, display(p), section));
    }
    let (all, section) = super::job::builtin_basis(source, landmarks, None)?;
    let name = section.builtin.as_ref().map_or_else(|| super::prior::BUILTIN_NAME.to_string(), |o| o.prior.clone());
    Ok((crate::prior::expression_modes(&all), name, section))
}

/// Tracking parameters: the `--config` file's (any subset of [`TrackParams`]' fields, checked,
/// naming the file in errors), else the defaults.
pub fn read_track_params(config: Option<&Path>) -> Result<TrackParams> {
    match config {
        Some(p) => super::read_params(p, TrackParams::check),
        None => Ok(TrackParams::default()),
    }
}

/// An `fr register --out` folder of the neutral scan `scan`, reused: its registered.obj (the
/// source registered: same triangles as `source`), its report (`Null` when unreadable) and,
/// when `textured`, the folder's texture.png.
pub fn read_reused_neutral(dir: &Path, scan: Mesh, source: &Mesh, textured: bool) -> Result<ReusedNeutral> {
    let t0 = Instant::now();
    let limits = Limits::default();
    let what = format!("--registered {}", dir.display());
    let fitted = read_mesh(dir.join(output::REGISTERED_OBJ), &limits)?;
    if fitted.triangles != source.triangles {
        return Err(Error::input(what, "its registered.obj is not the source registered (other triangles)"));
    }
    let report: serde_json::Value = read_json(dir.join(output::REPORT)).unwrap_or(serde_json::Value::Null);
    let texture_png = if textured {
        let png = dir.join(output::TEXTURE_PNG);
        let bytes = read_limited(&png, limits.max_file_bytes)
            .map_err(|_| Error::input(what.clone(), "--texture needs its texture.png (run fr register with --texture)"))?;
        Some(bytes)
    } else {
        None
    };
    Ok(ReusedNeutral { fitted, report, scan, texture_png, read_seconds: t0.elapsed().as_secs_f64() })
}

/// One expression scan read: the mesh and its texture image (when it has texture coordinates
/// and an image that can be read).
pub fn read_scan(name: &str, path: &Path, limits: &Limits) -> Result<SessionScan> {
    let t0 = Instant::now();
    let mesh = read_mesh(path, limits)?;
    let image = scan_texture(&mesh, limits);
    Ok(SessionScan { name: name.to_string(), label: display(path), mesh, image, read_seconds: t0.elapsed().as_secs_f64() })
}

/// A scan's texture image, when it has one (and UVs) that can be read.
pub fn scan_texture(mesh: &Mesh, limits: &Limits) -> Option<image::RgbaImage> {
    mesh.uv.as_ref()?;
    load_texture(mesh.texture.as_ref()?, limits).ok()
}

/// `report.json` of a session's folder.
#[derive(Debug, Serialize)]
pub struct SessionReportFile<'a> {
    /// The run (`command` "expressions").
    #[serde(flatten)]
    pub run: &'a RunInfo,
    /// Files of the folder (names relative to it).
    pub outputs: Vec<String>,
    /// The prior used: the blendshape file, the built-in prior's name, or null (a smooth free
    /// deformation).
    pub prior: Option<&'a str>,
    /// Modes of the prior.
    pub prior_modes: usize,
    /// How the prior was carried onto the fitted neutral.
    pub prior_transfer: Option<&'a RetargetReport>,
    /// Which prior it is: "builtin" (fr's face prior's expression blendshapes, with its transfer
    /// onto the source) or "src_basis" (the `--src-basis` file).
    pub prior_source: &'a PriorSection,
    /// The tracking parameters used.
    pub params: &'a TrackParams,
    /// The neutral's registration: the `fr register` report (its own, or the reused folder's),
    /// as its report.json reads back.
    pub neutral_registration: serde_json::Value,
    /// Registering (or reading) the neutral, seconds.
    pub neutral_seconds: f64,
    /// Tracking every scan after the neutral registration (the neutral scan's cleaning, the
    /// prior's transfer and the tracking), seconds.
    pub tracking_seconds: f64,
    /// Per scan, in the given order.
    pub scans: Vec<ScanSection>,
    /// Scans tracked and written as morph targets.
    pub tracked: usize,
    /// Scans rejected or failed.
    pub not_tracked: usize,
    /// One line per scan not tracked.
    pub warnings: Vec<String>,
    /// Wall time of the whole run, seconds.
    pub total_seconds: f64,
}

/// Timings of a session's report, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct SessionTimings {
    /// The whole run.
    pub total: f64,
    /// Writing the neutral's files (0 before they are written).
    pub neutral_write: f64,
}

/// Does the session write the neutral's texture (texture.png, embedded in blendshapes.glb)?
fn writes_texture(inputs: &SessionInputs, result: &SessionResult) -> bool {
    match &result.registration {
        Some(r) => r.images.is_some(),
        None => inputs.textured(),
    }
}

/// The files of a session's folder, as its report's `outputs` lists them.
pub fn output_names(inputs: &SessionInputs, result: &SessionResult) -> Vec<String> {
    let mut outputs = vec![output::REGISTERED_OBJ.to_string()];
    if result.registration.is_some() {
        // What `fr register` writes for the neutral.
        outputs.extend([output::REGISTERED_GLB, output::LANDMARKS_TARGET].map(String::from));
    }
    if writes_texture(inputs, result) {
        outputs.push(output::TEXTURE_PNG.into());
    }
    let targets = &result.tracking.targets;
    if !targets.is_empty() {
        outputs.push(BLENDSHAPES_GLB.into());
    }
    outputs.extend(targets.iter().map(|(name, _)| format!("{name}/{SCAN_OBJ}")));
    outputs.push(output::REPORT.into());
    outputs
}

/// The report of a session (`run` as given; `inputs` and `result` as run).
pub fn session_report<'a>(inputs: &'a SessionInputs, result: &'a SessionResult, run: &'a RunInfo, t: SessionTimings) -> Result<SessionReportFile<'a>> {
    let (neutral_registration, neutral_seconds) = match (&result.registration, &inputs.neutral) {
        (Some(reg), NeutralInput::Register(job)) => {
            let register_run = RunInfo::new("register", run.arguments.clone(), run.threads);
            let names = &job.names;
            let reg_inputs = RegisterInputs {
                src: names.source.clone(),
                tgt: names.target.clone(),
                src_landmarks: names.source_landmarks.clone(),
                tgt_landmarks: names.target_landmarks.clone(),
                src_basis: Vec::new(),
            };
            let seconds = inputs.read_seconds + result.neutral_seconds + t.neutral_write;
            let timings = super::job::ReportTimings { total: seconds, read: inputs.read_seconds, write: t.neutral_write };
            let report = super::job::job_report(reg, &register_run, &reg_inputs, timings, None);
            // As its report.json reads back: a registered and a reused neutral give the same section.
            let bytes = json_bytes(&report, Path::new(output::REPORT))?;
            let value = serde_json::from_slice(&bytes).map_err(|e| Error::input(output::REPORT, e.to_string()))?;
            (value, seconds)
        }
        (_, NeutralInput::Reuse(r)) => (r.report.clone(), r.read_seconds + t.neutral_write),
        (None, NeutralInput::Register(_)) => return Err(Error::input("session", "the neutral was to be registered and was not")),
    };
    let tracking = &result.tracking;
    let mut scans = tracking.scans.clone();
    for s in &mut scans {
        if tracking.targets.iter().any(|(n, _)| *n == s.name) {
            s.output = Some(format!("{}/{SCAN_OBJ}", s.name));
        }
    }
    let tracked = tracking.targets.len();
    Ok(SessionReportFile {
        run,
        outputs: output_names(inputs, result),
        prior: inputs.prior_name.as_deref(),
        prior_modes: tracking.prior_transfer.as_ref().map_or(0, |t| t.fields),
        prior_transfer: tracking.prior_transfer.as_ref(),
        prior_source: &inputs.prior_source,
        params: &inputs.params,
        neutral_registration,
        neutral_seconds,
        tracking_seconds: tracking.seconds,
        not_tracked: scans.len() - tracked,
        scans,
        tracked,
        warnings: tracking.warnings(),
        total_seconds: t.total,
    })
}

/// Writes every file of a session's folder but the report into `dir` (created if missing): the
/// neutral's files (what `fr register` writes, or the reused fit and its texture), then
/// blendshapes.glb (when a scan was tracked) and each tracked scan's NAME/registered.obj.
/// Returns the seconds spent writing the neutral's files.
pub fn write_session_files(dir: &Path, inputs: &SessionInputs, result: &SessionResult) -> Result<f64> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let t0 = Instant::now();
    let material = ObjMaterial { name: "fitted_face".into(), texture_file: Some(output::TEXTURE_PNG.into()) };
    let texture_png = match (&result.registration, &inputs.neutral) {
        (Some(reg), _) => {
            super::job::write_job_files(dir, reg)?;
            match reg.images.is_some() {
                true => Some(read_limited(&dir.join(output::TEXTURE_PNG), Limits::default().max_file_bytes)?),
                false => None,
            }
        }
        (None, NeutralInput::Reuse(r)) if r.texture_png.is_some() => {
            let png = r.texture_png.clone().unwrap_or_default();
            write_atomic(dir.join(output::TEXTURE_PNG), &png)?;
            write_obj(dir.join(output::REGISTERED_OBJ), &result.fitted, Some(&material))?;
            Some(png)
        }
        (None, _) => {
            write_obj(dir.join(output::REGISTERED_OBJ), &result.fitted, None)?;
            None
        }
    };
    let neutral_write = t0.elapsed().as_secs_f64();
    let targets = &result.tracking.targets;
    if !targets.is_empty() {
        let morph_targets = targets.iter().map(|(n, t)| (n.clone(), t.displacement.clone())).collect();
        let texture_png = texture_png.filter(|_| result.fitted.uv.is_some());
        let options = super::GlbOptions { morph_targets, texture_png, name: Some("blendshapes".into()), ..Default::default() };
        write_glb(dir.join(BLENDSHAPES_GLB), &result.fitted, &options)?;
    }
    for (name, t) in targets {
        let sub = dir.join(name);
        std::fs::create_dir_all(&sub).map_err(|e| Error::io(&sub, e))?;
        write_obj(sub.join(SCAN_OBJ), &result.fitted.with_positions(t.positions.clone()), None)?;
    }
    Ok(neutral_write)
}

/// Writes a session's folder into `dir`: every file ([`write_session_files`]), then the report
/// ([`session_report`], its total the time since `started`). Returns the report.
pub fn write_session_folder<'a>(
    dir: &Path,
    inputs: &'a SessionInputs,
    result: &'a SessionResult,
    run: &'a RunInfo,
    started: Instant,
) -> Result<SessionReportFile<'a>> {
    let neutral_write = write_session_files(dir, inputs, result)?;
    let report = session_report(inputs, result, run, SessionTimings { total: started.elapsed().as_secs_f64(), neutral_write })?;
    output::write_report(dir, &report)?;
    Ok(report)
}
