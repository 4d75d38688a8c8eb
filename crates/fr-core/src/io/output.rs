//! The registration output folder: what `fr register --out DIR`, `fr batch` (one folder a job)
//! and Python's `Registration.save(dir)` write, in one place.
//!
//! | file | what |
//! | --- | --- |
//! | [`REGISTERED_OBJ`] | the fitted source (its topology and UVs), OBJ; `mtllib` + `usemtl` when textured |
//! | [`REGISTERED_GLB`] | the same as GLB; the texture embedded when textured; the vertex attributes `_FR_CONFIDENCE` and `_FR_PROVENANCE` (and `COLOR_0` when asked: [`super::GlbQuality`]) |
//! | [`LANDMARKS_TARGET`] | one target landmark per source landmark ([`super::write_target_landmarks`]) |
//! | [`QUALITY`] | [`crate::quality::Quality`]: per-vertex provenance and confidence, the summary, the regions |
//! | [`REPORT`] | [`RegisterReportFile`]: what the run measured |
//! | [`REGISTERED_MTL`], [`TEXTURE_PNG`], [`TEXTURE_COVERAGE_PNG`] | with the texture step only |
//!
//! Writers: [`write_register_files`] (every file but the report, in a fixed order) then
//! [`write_report`] (last, so a folder with a report is complete). Reader: [`read_register_folder`].
//! A new output file is a constant here, a line in [`write_register_files`] and its name in the
//! list that function returns; a new report field is a field of [`RegisterReportFile`].

use std::path::Path;

use image::RgbaImage;
use serde::{Deserialize, Serialize};

use super::{GlbOptions, GlbQuality, ObjMaterial, display, png_bytes, read_json, write_atomic, write_glb, write_json, write_obj, write_target_landmarks};
use crate::job::TextureSection;
use crate::landmarks::TargetLandmark;
use crate::mesh::Mesh;
use crate::pipeline::RegisterReport;
use crate::quality::{Provenance, Quality, QualitySummary};
use crate::{Error, Result};

/// The fitted model, OBJ.
pub const REGISTERED_OBJ: &str = "registered.obj";
/// Its material (textured folders only): `map_Kd texture.png`.
pub const REGISTERED_MTL: &str = "registered.mtl";
/// The fitted model, GLB.
pub const REGISTERED_GLB: &str = "registered.glb";
/// The target landmarks found (or given).
pub const LANDMARKS_TARGET: &str = "landmarks_target.json";
/// Per-vertex provenance and confidence, the headline, the filled and rejected regions.
pub const QUALITY: &str = "quality.json";
/// The run's report.
pub const REPORT: &str = "report.json";
/// The synthesized texture, in the source's UV layout.
pub const TEXTURE_PNG: &str = "texture.png";
/// Its coverage / confidence image.
pub const TEXTURE_COVERAGE_PNG: &str = "texture_coverage.png";
/// Files of every registration folder, in the order the report's `outputs` lists them.
pub const REGISTER_OUTPUTS: [&str; 5] = [REGISTERED_OBJ, REGISTERED_GLB, LANDMARKS_TARGET, QUALITY, REPORT];
/// Files the texture step adds.
pub const TEXTURE_OUTPUTS: [&str; 3] = [REGISTERED_MTL, TEXTURE_PNG, TEXTURE_COVERAGE_PNG];

/// What every report says about the run itself (flattened into the report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// Always "fr".
    pub tool: String,
    /// The subcommand ("register").
    pub command: String,
    /// fr-core's version.
    pub version: String,
    /// The command line after the program name (for a batch job or a Python call: the
    /// equivalent `fr register` arguments).
    pub arguments: Vec<String>,
    /// Worker threads.
    pub threads: usize,
}

impl RunInfo {
    /// A run of `fr <command>` with these arguments on `threads` threads.
    pub fn new(command: &str, arguments: Vec<String>, threads: usize) -> RunInfo {
        RunInfo { tool: "fr".into(), command: command.into(), version: crate::VERSION.into(), arguments, threads }
    }
}

/// The inputs of a registration, as named on the command line (or by the caller).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterInputs {
    /// Source mesh.
    pub src: String,
    /// Target scan.
    pub tgt: String,
    /// Source landmarks.
    pub src_landmarks: String,
    /// Target landmarks, if given.
    pub tgt_landmarks: Option<String>,
    /// Shape-basis files.
    pub src_basis: Vec<String>,
}

/// `report.json` of a registration folder: the pipeline's report plus what the run did.
#[derive(Debug, Serialize)]
pub struct RegisterReportFile<'a> {
    /// The run.
    #[serde(flatten)]
    pub run: &'a RunInfo,
    /// The inputs.
    pub inputs: &'a RegisterInputs,
    /// Files of the folder (names relative to it).
    pub outputs: Vec<String>,
    /// Wall time of the whole command, seconds (reading, registration, writing).
    pub total_seconds: f64,
    /// Reading inputs, seconds.
    pub read_seconds: f64,
    /// Registration (fr-core pipeline), seconds.
    pub register_seconds: f64,
    /// Writing outputs, seconds.
    pub write_seconds: f64,
    /// Which shape prior the fit used, and where its modes came from.
    pub prior: &'a crate::job::PriorSection,
    /// The headline that can fail: the surface error before the final projection and the
    /// projection's own figure, the fitted / filled / rejected shares, the worst landmark, the
    /// warnings ([`QualitySummary`]; the same object as [`QUALITY`]'s `summary`).
    pub summary: &'a QualitySummary,
    /// The pipeline's report.
    pub registration: &'a RegisterReport,
    /// Texture transfer (`--texture`): hit rates, texels covered, timings; null without it.
    pub texture: Option<&'a TextureSection>,
    /// Content hash of the inputs and options (`fr batch` jobs only: a job whose folder holds a
    /// report with the same hash is skipped); absent for `fr register`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub input_hash: Option<&'a str>,
}

/// The synthesized texture images of a textured folder.
#[derive(Debug, Clone, Copy)]
pub struct TextureImages<'a> {
    /// `texture.png`.
    pub texture: &'a RgbaImage,
    /// `texture_coverage.png`.
    pub coverage: &'a RgbaImage,
}

/// The files of a registration folder, as its report's `outputs` lists them:
/// [`REGISTER_OUTPUTS`], then [`TEXTURE_OUTPUTS`] when textured.
pub fn output_names(textured: bool) -> Vec<String> {
    let texture: &[&str] = if textured { &TEXTURE_OUTPUTS } else { &[] };
    REGISTER_OUTPUTS.iter().chain(texture).map(|s| s.to_string()).collect()
}

/// Writes the fitted model into `dir`: untextured, `registered.obj` and `registered.glb`;
/// textured, `texture.png`, `texture_coverage.png`, `registered.obj` + `registered.mtl`
/// (`map_Kd texture.png`) and `registered.glb` (the PNG embedded). `quality`: the GLB's
/// per-vertex quality attributes ([`glb_quality`]). Returns the names written.
pub fn write_fitted(dir: &Path, fitted: &Mesh, texture: Option<TextureImages>, quality: Option<GlbQuality>) -> Result<Vec<&'static str>> {
    let Some(t) = texture else {
        write_obj(dir.join(REGISTERED_OBJ), fitted, None)?;
        write_glb(dir.join(REGISTERED_GLB), fitted, &GlbOptions { quality, ..Default::default() })?;
        return Ok(vec![REGISTERED_OBJ, REGISTERED_GLB]);
    };
    let png = png_bytes(t.texture, &dir.join(TEXTURE_PNG))?;
    write_atomic(dir.join(TEXTURE_PNG), &png)?;
    super::save_png(dir.join(TEXTURE_COVERAGE_PNG), t.coverage)?;
    let material = ObjMaterial { name: "fitted_face".into(), texture_file: Some(TEXTURE_PNG.into()) };
    write_obj(dir.join(REGISTERED_OBJ), fitted, Some(&material))?;
    write_glb(dir.join(REGISTERED_GLB), fitted, &GlbOptions { texture_png: Some(png), quality, ..Default::default() })?;
    Ok(vec![TEXTURE_PNG, TEXTURE_COVERAGE_PNG, REGISTERED_OBJ, REGISTERED_MTL, REGISTERED_GLB])
}

/// The GLB attributes of a fit's quality: `_FR_CONFIDENCE`, `_FR_PROVENANCE`, and `COLOR_0`
/// (the confidence's colour) when `colors`.
pub fn glb_quality(quality: &Quality, colors: bool) -> GlbQuality {
    let v = &quality.vertices;
    GlbQuality { confidence: v.confidence.iter().map(|&c| c as f32).collect(), provenance: v.provenance.iter().map(|p| p.code()).collect(), colors }
}

/// Writes every file of a registration folder but the report into `dir` (created if missing):
/// the fitted model ([`write_fitted`], with the quality attributes; `COLOR_0` when
/// `confidence_colors`), `landmarks_target.json`, then `quality.json`.
pub fn write_register_files(
    dir: &Path,
    fitted: &Mesh,
    target_landmarks: &[TargetLandmark],
    texture: Option<TextureImages>,
    quality: &Quality,
    confidence_colors: bool,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_fitted(dir, fitted, texture, Some(glb_quality(quality, confidence_colors)))?;
    write_target_landmarks(dir.join(LANDMARKS_TARGET), target_landmarks)?;
    write_json(dir.join(QUALITY), quality)
}

/// `quality.json` read back: what a reader of a registration folder needs of it.
#[derive(Debug, Clone, PartialEq)]
pub struct QualityFile {
    /// Provenance per fitted vertex.
    pub provenance: Vec<Provenance>,
    /// Confidence in [0, 1] per fitted vertex.
    pub confidence: Vec<f64>,
    /// The `summary` object.
    pub summary: serde_json::Value,
}

impl QualityFile {
    /// Vertices per provenance, in [`Provenance::code`] order: fitted, filled, rejected.
    pub fn counts(&self) -> [usize; 3] {
        let mut c = [0; 3];
        for p in &self.provenance {
            c[p.code() as usize] += 1;
        }
        c
    }
}

/// Reads `dir/quality.json` of a fitted mesh of `vertices` vertices: `Ok(None)` when the folder
/// has none (a registration from before it existed); an error naming the file when it is not
/// what [`write_register_files`] writes (a list missing, a provenance that is none of fitted /
/// filled / rejected, a confidence outside [0, 1], counts that are not the mesh's).
pub fn read_quality(dir: &Path, vertices: usize) -> Result<Option<QualityFile>> {
    let path = dir.join(QUALITY);
    if !path.is_file() {
        return Ok(None);
    }
    let q: serde_json::Value = read_json(&path)?;
    let bad = |m: String| Error::input(display(&path), m);
    let list = |key: &str| q["vertices"][key].as_array().ok_or_else(|| bad(format!("no `vertices.{key}` list")));
    let provenance = list("provenance")?
        .iter()
        .enumerate()
        .map(|(i, p)| {
            p.as_str().and_then(Provenance::from_name).ok_or_else(|| bad(format!("provenance {i} is {p}, not \"fitted\", \"filled\" or \"rejected\"")))
        })
        .collect::<Result<Vec<_>>>()?;
    let confidence = list("confidence")?
        .iter()
        .enumerate()
        .map(|(i, c)| c.as_f64().filter(|c| (0.0..=1.0).contains(c)).ok_or_else(|| bad(format!("confidence {i} is {c}, not a number in [0, 1]"))))
        .collect::<Result<Vec<_>>>()?;
    if provenance.len() != vertices || confidence.len() != vertices {
        return Err(bad(format!("{} provenance and {} confidence values for a fitted mesh of {vertices} vertices", provenance.len(), confidence.len())));
    }
    Ok(Some(QualityFile { provenance, confidence, summary: q["summary"].clone() }))
}

/// Writes `report.json` into `dir` (last: a folder whose report exists is complete).
pub fn write_report<T: Serialize + ?Sized>(dir: &Path, report: &T) -> Result<()> {
    write_json(dir.join(REPORT), report)
}

/// Reads the report of a registration folder as JSON (`Ok(None)` when the folder has none).
pub fn read_report(dir: &Path) -> Result<Option<serde_json::Value>> {
    let p = dir.join(REPORT);
    if !p.is_file() {
        return Ok(None);
    }
    read_json(&p).map(Some)
}

/// A registration folder read back.
#[derive(Debug, Clone)]
pub struct RegisterFolder {
    /// `registered.obj` (its texture, when textured, as a file reference).
    pub fitted: Mesh,
    /// `landmarks_target.json`.
    pub target_landmarks: Vec<TargetLandmark>,
    /// `report.json`.
    pub report: serde_json::Value,
    /// `texture.png`, when the folder is textured.
    pub texture: Option<RgbaImage>,
    /// `quality.json` ([`read_quality`]), when the folder has one.
    pub quality: Option<QualityFile>,
}

/// Reads a folder written by [`write_register_files`] + [`write_report`]; every file its
/// report lists must be there.
pub fn read_register_folder(dir: &Path) -> Result<RegisterFolder> {
    let report = read_report(dir)?.ok_or_else(|| Error::input(display(dir), format!("not a registration folder: it has no {REPORT}")))?;
    let listed = report.get("outputs").and_then(|o| o.as_array()).cloned().unwrap_or_default();
    for name in listed.iter().filter_map(|n| n.as_str()) {
        if !dir.join(name).is_file() {
            return Err(Error::input(display(dir), format!("incomplete registration folder: {name} (listed in its {REPORT}) is missing")));
        }
    }
    let limits = super::Limits::default();
    let fitted = super::read_mesh(dir.join(REGISTERED_OBJ), &limits)?;
    let target_landmarks = super::read_target_landmarks(dir.join(LANDMARKS_TARGET))?;
    let png = dir.join(TEXTURE_PNG);
    let textured = listed.iter().any(|n| n.as_str() == Some(TEXTURE_PNG));
    let texture = if textured { Some(super::load_texture(&crate::TextureRef::File(png), &limits)?) } else { None };
    let quality = read_quality(dir, fitted.positions.len())?;
    Ok(RegisterFolder { fitted, target_landmarks, report, texture, quality })
}
