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
use fr_core::io;
use fr_core::texture::{self, RgbaImage, TextureParams, TextureReport, TextureTarget};
use fr_core::{Mesh, TextureRef};
use serde::Serialize;

use crate::common::{Run, error_chain_line, same_file, usage};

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

/// The `texture` section of a report.
#[derive(Debug, Serialize)]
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
    /// Texture step including writing its images, seconds.
    pub seconds: f64,
}

impl TextureSection {
    fn skipped(reason: String, params: TextureParams) -> TextureSection {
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

/// The target's texture, loaded up front.
pub enum Prepared {
    /// Image loaded; `name` says where from.
    Ready { image: RgbaImage, name: String },
    /// Missing or unreadable, and the user allowed it: the reason.
    Skipped(String),
}

/// Checks that `target` (read from `tgt`) can give a texture and loads its image. A target
/// without texture coordinates is always an error; a missing/unreadable image is an error unless
/// `allow_missing`.
pub fn prepare(target: &Mesh, tgt: &Path, allow_missing: bool) -> Result<Prepared> {
    TextureTarget::new(target, &tgt.display().to_string())?;
    let loaded = match &target.texture {
        None => Err(anyhow::Error::new(fr_core::Error::input(
            tgt.display().to_string(),
            "the target has no texture image (no map_Kd in its MTL, or no base-colour texture in the glTF)",
        ))),
        Some(t) => {
            let name = match t {
                TextureRef::File(p) => p.display().to_string(),
                TextureRef::Embedded { mime, .. } => format!("{} (embedded {mime})", tgt.display()),
            };
            io::load_texture(t, &io::Limits::default()).with_context(|| format!("texture of {}", tgt.display())).map(|img| Prepared::Ready { image: img, name })
        }
    };
    match loaded {
        Ok(p) => Ok(p),
        Err(e) if allow_missing => Ok(Prepared::Skipped(error_chain_line(&e))),
        Err(e) => Err(e),
    }
}

/// File names written by the texture step.
pub const TEXTURE_OUTPUTS: [&str; 3] = ["registered.mtl", "texture.png", "texture_coverage.png"];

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
    let tt = TextureTarget::new(target, &tgt.display().to_string())?;
    let vertex = texture::transfer_vertex_uvs(fitted, &tt, &params.cast)?;
    let synth = texture::synthesize_texture(fitted, &tt, image, fallback, params)?;
    let png = out.join("texture.png");
    io::save_png(&png, &synth.image)?;
    io::save_png(out.join("texture_coverage.png"), &synth.coverage)?;
    let bytes = std::fs::read(&png).with_context(|| format!("cannot read back {}", png.display()))?;
    let material = io::ObjMaterial { name: "fitted_face".into(), texture_file: Some("texture.png".into()) };
    io::write_obj(out.join("registered.obj"), fitted, Some(&material))?;
    io::write_glb(out.join("registered.glb"), fitted, &io::GlbOptions { texture_png: Some(bytes), ..Default::default() })?;
    Ok(TextureSection {
        status: "textured",
        reason: None,
        target_texture: Some(image_name.to_string()),
        params: params.clone(),
        vertex_hit_rate: Some(vertex.hit_rate),
        vertex_line_hit_rate: Some(vertex.line_hit_rate),
        texel_hit_rate: Some(synth.report.texel_hit_rate),
        texels_covered: Some(synth.report.covered_texels),
        synthesis: Some(synth.report),
        vertex_transfer_seconds: Some(vertex.seconds),
        seconds: t0.elapsed().as_secs_f64(),
    })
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
    let prepared = prepare(&target, &args.tgt, args.allow_missing_texture)?;
    let read_seconds = t_read.elapsed().as_secs_f64();

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
    let (section, outputs): (TextureSection, Vec<&str>) = match &prepared {
        Prepared::Ready { image, name } => {
            let s = synthesize_and_write(&args.out, &fitted, &target, &args.tgt, image, name, fallback.as_ref(), &params)?;
            (s, OUTPUTS.to_vec())
        }
        Prepared::Skipped(reason) => {
            io::write_obj(args.out.join("registered.obj"), &fitted, None)?;
            io::write_glb(args.out.join("registered.glb"), &fitted, &io::GlbOptions::default())?;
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
