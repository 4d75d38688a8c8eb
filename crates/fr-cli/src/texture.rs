//! Texture transfer on the command line: `fr texture`, and the `--texture` step of `fr register`.
//!
//! Both read the target's texture *before* anything is written (a missing or corrupt image is a
//! one-line error naming the file, exit 2; with `--allow-missing-texture` a warning line, a
//! `texture.status = "skipped"` report entry and untextured outputs), synthesize the texture in
//! the source's UV layout (fr-core `texture`), and write `texture.png`, `texture_coverage.png`,
//! `registered.obj` + `registered.mtl` (map_Kd texture.png, the source's UVs) and `registered.glb`
//! (the texture embedded).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use fr_core::io::{self, job, output};
use fr_core::job::TextureInput;
use fr_core::texture::{self, RgbaImage, TextureParams};
use fr_core::{Mesh, TextureRef};
use serde::Serialize;

use crate::common::{Run, same_file, usage};

/// Texture options of `fr register`.
#[derive(clap::Args, Debug, Clone)]
pub struct TextureOpts {
    /// Also transfer the target's texture onto the fitted face: writes DIR/texture.png (in the
    /// source's UV layout), DIR/texture_coverage.png, and makes registered.obj (+ registered.mtl)
    /// and registered.glb textured. The target needs texture coordinates and a texture image.
    #[arg(long)]
    pub texture: bool,
    /// Size of the synthesized texture in pixels (square).
    #[arg(long, value_name = "N", default_value_t = 2048, requires = "texture")]
    pub texture_size: u32,
    /// Padding around the UV islands of the synthesized texture, in pixels.
    #[arg(long, value_name = "PX", default_value_t = 16, requires = "texture")]
    pub texture_padding: u32,
    /// When the target's texture image is missing or unreadable, write untextured outputs and a
    /// report line instead of failing.
    #[arg(long, requires = "texture")]
    pub allow_missing_texture: bool,
}

impl Default for TextureOpts {
    /// No texture step; the sizes are the command line's defaults.
    fn default() -> Self {
        TextureOpts { texture: false, texture_size: 2048, texture_padding: 16, allow_missing_texture: false }
    }
}

/// Arguments of `fr texture`.
#[derive(clap::Args, Debug, Clone)]
pub struct TextureArgs {
    /// The fitted model: a folder written by `fr register` (its registered.obj is used) or a mesh
    /// file (.obj, .glb/.gltf, .ply) with the source's texture coordinates.
    #[arg(long, value_name = "DIR_OR_OBJ")]
    pub registered: PathBuf,
    /// Target scan with texture coordinates and a texture image (OBJ + MTL map_Kd, or glTF/GLB),
    /// the one the model was fitted to.
    #[arg(long, value_name = "TGT")]
    pub tgt: PathBuf,
    /// Output folder (created if missing): texture.png, texture_coverage.png, registered.obj,
    /// registered.mtl, registered.glb, report.json. Must not be the folder of --registered.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Size of the synthesized texture in pixels (square).
    #[arg(long, value_name = "N", default_value_t = 2048)]
    pub size: u32,
    /// Padding around the UV islands, in pixels.
    #[arg(long, value_name = "PX", default_value_t = 16)]
    pub padding: u32,
    /// A texture in the source's UV layout used where the scan does not cover the face.
    #[arg(long, value_name = "PNG")]
    pub fallback_texture: Option<PathBuf>,
    /// Texture parameters as JSON (any subset of fr-core's `TextureParams`, e.g.
    /// {"cast": {"max_distance": 0.03}}); unknown fields are refused; --size and --padding win.
    #[arg(long, value_name = "PARAMS.json")]
    pub config: Option<PathBuf>,
    /// When the target's texture image is missing or unreadable, write untextured outputs and a
    /// report line instead of failing.
    #[arg(long)]
    pub allow_missing_texture: bool,
    /// No summary line.
    #[arg(long)]
    pub quiet: bool,
}

pub use fr_core::job::TextureSection;

/// Synthesizes the texture of `fitted` from `target` and writes texture.png,
/// texture_coverage.png, registered.obj (+ registered.mtl) and registered.glb into `out`.
/// Returns the report section.
#[allow(clippy::too_many_arguments)]
pub fn synthesize_and_write(
    out: &Path,
    fitted: &Mesh,
    target: &Mesh,
    tgt: &Path,
    image: &RgbaImage,
    image_name: &str,
    fallback: Option<&RgbaImage>,
    params: &TextureParams,
) -> Result<TextureSection> {
    let t0 = Instant::now();
    let (mut section, synth) = fr_core::job::texture_fitted(fitted, target, &tgt.display().to_string(), image, image_name, fallback, params)?;
    output::write_fitted(out, fitted, Some(output::TextureImages { texture: &synth.image, coverage: &synth.coverage }), None)?;
    section.seconds = t0.elapsed().as_secs_f64();
    Ok(section)
}

/// A skipped texture step: the report section (and the warning line unless `quiet`).
pub fn skipped(reason: String, params: TextureParams, quiet: bool) -> TextureSection {
    if !quiet {
        eprintln!("fr: warning: texture skipped (--allow-missing-texture): {reason}");
    }
    TextureSection::skipped(reason, params)
}

/// Checks `--out`: a folder (or missing), and no output overwrites one of `inputs`.
pub fn check_out(out: &Path, names: &[&str], inputs: &[&Path]) -> Result<()> {
    if out.exists() && !out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", out.display())));
    }
    for name in names {
        let o = out.join(name);
        if let Some(i) = inputs.iter().find(|i| same_file(i, &o)) {
            return Err(usage(format!("--out {}: would overwrite the input {}", out.display(), i.display())));
        }
    }
    Ok(())
}

/// Report of `fr texture`.
#[derive(Serialize)]
struct CliReport<'a> {
    #[serde(flatten)]
    run: Run,
    inputs: Inputs,
    outputs: Vec<String>,
    /// Wall time of the whole command, seconds.
    total_seconds: f64,
    /// Reading inputs, seconds.
    read_seconds: f64,
    texture: &'a TextureSection,
}

#[derive(Serialize)]
struct Inputs {
    registered: String,
    tgt: String,
    fallback_texture: Option<String>,
    config: Option<String>,
}

/// Runs `fr texture`.
pub fn run(args: &TextureArgs, started: Instant) -> Result<()> {
    const OUTPUTS: [&str; 6] = ["registered.obj", "registered.mtl", "registered.glb", "texture.png", "texture_coverage.png", "report.json"];
    let registered = if args.registered.is_dir() {
        let p = args.registered.join("registered.obj");
        if !p.is_file() {
            return Err(usage(format!("--registered {}: the folder has no registered.obj", args.registered.display())));
        }
        p
    } else {
        args.registered.clone()
    };
    let t_read = Instant::now();
    let limits = io::Limits::default();
    let fitted = io::read_mesh(&registered, &limits)?;
    if fitted.uv.is_none() {
        return Err(anyhow::Error::new(fr_core::Error::mesh(
            registered.display().to_string(),
            "the fitted model has no texture coordinates (the texture is made in the source's UV layout)",
        )));
    }
    let target = io::read_mesh(&args.tgt, &limits)?;
    let mut inputs: Vec<&Path> = vec![&registered, &args.tgt];
    inputs.extend(args.fallback_texture.as_deref());
    inputs.extend(args.config.as_deref());
    let tex_file = match &target.texture {
        Some(TextureRef::File(p)) => Some(p.clone()),
        _ => None,
    };
    inputs.extend(tex_file.as_deref());
    check_out(&args.out, &OUTPUTS, &inputs)?;
    let base: TextureParams = match &args.config {
        Some(p) => io::read_json(p)?,
        None => TextureParams::default(),
    };
    let params = TextureParams { width: args.size, height: args.size, padding: args.padding, ..base };
    if args.size == 0 || args.size > texture::MAX_TEXTURE_SIZE {
        return Err(usage(format!("--size {}: must be 1..={}", args.size, texture::MAX_TEXTURE_SIZE)));
    }
    let fallback = match &args.fallback_texture {
        Some(p) => Some(io::load_texture(&TextureRef::File(p.clone()), &limits)?),
        None => None,
    };
    let prepared =
        job::prepare_texture(&target, &args.tgt, args.allow_missing_texture, || fallback).with_context(|| format!("texture of {}", args.tgt.display()))?;
    let read_seconds = t_read.elapsed().as_secs_f64();

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
    let (section, outputs): (TextureSection, Vec<&str>) = match &prepared {
        TextureInput::Ready { image, name, fallback } => {
            let s = synthesize_and_write(&args.out, &fitted, &target, &args.tgt, image, name, fallback.as_ref(), &params)?;
            (s, OUTPUTS.to_vec())
        }
        TextureInput::Skipped(reason) => {
            output::write_fitted(&args.out, &fitted, None, None)?;
            (skipped(reason.clone(), params.clone(), args.quiet), vec!["registered.obj", "registered.glb", "report.json"])
        }
    };
    let report = CliReport {
        run: Run::new("texture"),
        inputs: Inputs {
            registered: registered.display().to_string(),
            tgt: args.tgt.display().to_string(),
            fallback_texture: args.fallback_texture.as_ref().map(|p| p.display().to_string()),
            config: args.config.as_ref().map(|p| p.display().to_string()),
        },
        outputs: outputs.iter().map(|s| s.to_string()).collect(),
        total_seconds: started.elapsed().as_secs_f64(),
        read_seconds,
        texture: &section,
    };
    io::write_json(args.out.join("report.json"), &report)?;
    if !args.quiet {
        summary(&section, &args.out);
    }
    Ok(())
}

/// One summary line on stderr.
pub fn summary(s: &TextureSection, out: &Path) {
    if let Some(r) = &s.synthesis {
        eprintln!(
            "fr: texture {}×{}: {:.2} % of {} layout texels covered by the scan, vertex hit rate {:.2} %, {:.2} s; outputs in {}",
            r.width,
            r.height,
            100.0 * r.texel_hit_rate,
            r.layout_texels,
            100.0 * s.vertex_hit_rate.unwrap_or(0.0),
            s.seconds,
            out.display()
        );
    }
}
