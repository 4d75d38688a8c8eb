//! `fr register`: argument validation, input loading, the pipeline, atomic outputs, the report.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::ValueEnum;
use fr_core::io;
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::common::{Run, same_file, usage};

/// Pipeline mode on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// The founding document's pipeline exactly: landmark correspondence + TPS.
    Seed,
    /// Seed + dense non-rigid refinement so the face lies on the scan (default).
    Refined,
}

/// Arguments of `fr register`.
#[derive(clap::Args, Debug, Clone)]
pub struct RegisterArgs {
    /// Source face mesh (.obj, .glb/.gltf or .ply): the clean model whose topology and UVs are kept.
    #[arg(long, value_name = "SRC")]
    pub src: PathBuf,
    /// Target scan (.obj, .glb/.gltf or .ply), in any unit, position and orientation.
    #[arg(long, value_name = "TGT")]
    pub tgt: PathBuf,
    /// Source landmarks: {"landmarks": [{"name": "...", "vertex": N}, ...]} (0-based vertex ids).
    #[arg(long, value_name = "SRC_LM.json")]
    pub src_landmarks: PathBuf,
    /// Known target landmark positions: {"landmarks": [{"name": "...", "position": [x, y, z]}]},
    /// matched to the source landmarks by name (at least 3). Without it the alignment and every
    /// landmark are found automatically; landmarks missing from the file are searched.
    #[arg(long, value_name = "TGT_LM.json")]
    pub tgt_landmarks: Option<PathBuf>,
    /// The source's linear shape basis: a glTF/GLB whose morph targets are on the source's
    /// vertices (identity modes, expression blendshapes); repeat to combine files. In refined
    /// mode the basis is fitted to the scan before the landmark TPS, which keeps the fit from
    /// sliding over the surface (the bundled ICT face has `ict_face_identity.glb` and
    /// `ict_face_expressions.glb`). The coefficients are in report.json.
    #[arg(long, value_name = "BASIS.glb")]
    pub src_basis: Vec<PathBuf>,
    /// seed: landmarks + TPS only (the document's method); refined: + dense refinement.
    #[arg(long, value_enum, default_value_t = ModeArg::Refined)]
    pub mode: ModeArg,
    /// Output folder (created if missing): registered.obj, registered.glb,
    /// landmarks_target.json, report.json.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Pipeline parameters as JSON (any subset of the fields of fr-core's `RegisterParams`, e.g.
    /// {"refine": {"control_points": 800}}); unknown fields are refused. --mode wins over the
    /// file's "mode". The parameters used are written in report.json.
    #[arg(long, value_name = "PARAMS.json")]
    pub config: Option<PathBuf>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    /// Texture transfer (--texture and its options).
    #[command(flatten)]
    pub texture: crate::texture::TextureOpts,
}

/// Report written by the CLI: the pipeline's report plus what the CLI did.
#[derive(Serialize)]
struct CliReport<'a> {
    #[serde(flatten)]
    run: Run,
    inputs: Inputs,
    outputs: Vec<String>,
    /// Wall time of the whole command, seconds (reading, registration, writing).
    total_seconds: f64,
    /// Reading inputs, seconds.
    read_seconds: f64,
    /// Registration (fr-core pipeline), seconds.
    register_seconds: f64,
    /// Writing outputs, seconds.
    write_seconds: f64,
    registration: &'a fr_core::pipeline::RegisterReport,
    /// Texture transfer (`--texture`): hit rates, texels covered, timings; null without --texture.
    texture: Option<&'a crate::texture::TextureSection>,
}

#[derive(Serialize)]
struct Inputs {
    src: String,
    tgt: String,
    src_landmarks: String,
    tgt_landmarks: Option<String>,
    src_basis: Vec<String>,
}

/// Runs `fr register`.
pub fn run(args: &RegisterArgs, started: Instant) -> Result<()> {
    const OUTPUTS: [&str; 4] = ["registered.obj", "registered.glb", "landmarks_target.json", "report.json"];
    let mut inputs = vec![&args.src, &args.tgt, &args.src_landmarks];
    inputs.extend(args.tgt_landmarks.iter().chain(&args.config).chain(&args.src_basis));
    if args.out.exists() && !args.out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", args.out.display())));
    }
    let texture_outputs: &[&str] = if args.texture.texture { &crate::texture::TEXTURE_OUTPUTS } else { &[] };
    for name in OUTPUTS.iter().chain(&["registered.mtl"]).chain(texture_outputs) {
        let o = args.out.join(name);
        if let Some(i) = inputs.iter().find(|i| same_file(i, &o)) {
            return Err(usage(format!("--out {}: would overwrite the input {}", args.out.display(), i.display())));
        }
    }

    let show = !args.quiet && std::io::stderr().is_terminal();
    let t_read = Instant::now();
    let limits = io::Limits::default();
    let source = io::read_mesh(&args.src, &limits)?;
    let source_landmarks = io::read_source_landmarks(&args.src_landmarks)?;
    let target = io::read_mesh(&args.tgt, &limits)?;
    let target_landmarks = args.tgt_landmarks.as_ref().map(io::read_target_landmarks).transpose()?;
    let mut basis = fr_core::basis::ShapeBasis::default();
    for p in &args.src_basis {
        basis.extend(io::read_shape_basis(p, source.positions.len(), &limits)?);
    }
    // With --texture the target's UVs and texture image are checked before any work is done.
    let texture_params = fr_core::texture::TextureParams {
        width: args.texture.texture_size,
        height: args.texture.texture_size,
        padding: args.texture.texture_padding,
        ..Default::default()
    };
    let prepared = if args.texture.texture {
        if args.texture.texture_size == 0 || args.texture.texture_size > fr_core::texture::MAX_TEXTURE_SIZE {
            return Err(usage(format!("--texture-size {}: must be 1..={}", args.texture.texture_size, fr_core::texture::MAX_TEXTURE_SIZE)));
        }
        if source.uv.is_none() {
            return Err(anyhow::Error::new(fr_core::Error::mesh(
                args.src.display().to_string(),
                "--texture: the source has no texture coordinates (the texture is made in its UV layout)",
            )));
        }
        if let Some(fr_core::TextureRef::File(p)) = &target.texture {
            for name in crate::texture::TEXTURE_OUTPUTS.iter().chain(&OUTPUTS) {
                if same_file(p, &args.out.join(name)) {
                    return Err(usage(format!("--out {}: would overwrite the input {}", args.out.display(), p.display())));
                }
            }
        }
        Some(crate::texture::prepare(&target, &args.tgt, args.texture.allow_missing_texture)?)
    } else {
        None
    };
    // The source's own texture, if it has one, fills what the scan does not cover.
    let source_texture = match (&prepared, &source.texture) {
        (Some(crate::texture::Prepared::Ready { .. }), Some(t)) => io::load_texture(t, &limits).ok(),
        _ => None,
    };
    let read_seconds = t_read.elapsed().as_secs_f64();

    let base: RegisterParams = match &args.config {
        Some(p) => io::read_register_params(p)?,
        None => RegisterParams::default(),
    };
    let params = RegisterParams { mode: if args.mode == ModeArg::Seed { Mode::Seed } else { Mode::Refined }, ..base };
    let names = InputNames {
        source: args.src.display().to_string(),
        source_landmarks: args.src_landmarks.display().to_string(),
        target: args.tgt.display().to_string(),
        target_landmarks: args.tgt_landmarks.as_ref().map(|p| p.display().to_string()),
    };
    let input = RegisterInput { source: &source, source_landmarks: &source_landmarks, target: &target, target_landmarks: target_landmarks.as_deref(), names };
    let bar = show.then(|| {
        let b = ProgressBar::new_spinner();
        b.set_style(ProgressStyle::with_template("{spinner} {elapsed_precise} {msg}").unwrap_or_else(|_| ProgressStyle::default_spinner()));
        b.enable_steady_tick(std::time::Duration::from_millis(100));
        b
    });
    let bar_ref = Mutex::new(bar.clone());
    let progress = move |stage: &str, done: u64, total: u64| {
        if let Ok(b) = bar_ref.lock() {
            if let Some(b) = b.as_ref() {
                b.set_message(if done < total { format!("{stage}…") } else { format!("{stage} done") });
            }
        }
    };
    let t_reg = Instant::now();
    let reg = pipeline::register_with_basis(&input, (!basis.is_empty()).then_some(&basis), &params, Some(&progress));
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let reg = reg?;
    let register_seconds = t_reg.elapsed().as_secs_f64();

    let t_write = Instant::now();
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
    let out = |n: &str| args.out.join(n);
    let mut outputs: Vec<String> = OUTPUTS.iter().map(|s| s.to_string()).collect();
    let texture_section = match &prepared {
        Some(crate::texture::Prepared::Ready { image, name }) => {
            let s = crate::texture::synthesize_and_write(&args.out, &reg.fitted, &target, &args.tgt, image, name, source_texture.as_ref(), &texture_params)?;
            outputs.extend(crate::texture::TEXTURE_OUTPUTS.iter().map(|s| s.to_string()));
            Some(s)
        }
        other => {
            io::write_obj(out("registered.obj"), &reg.fitted, None)?;
            io::write_glb(out("registered.glb"), &reg.fitted, &io::GlbOptions::default())?;
            match other {
                Some(crate::texture::Prepared::Skipped(reason)) => Some(crate::texture::skipped(reason.clone(), texture_params.clone(), args.quiet)),
                _ => None,
            }
        }
    };
    io::write_target_landmarks(out("landmarks_target.json"), &reg.target_landmarks)?;
    let write_seconds = t_write.elapsed().as_secs_f64();
    let report = CliReport {
        run: Run::new("register"),
        inputs: Inputs {
            src: args.src.display().to_string(),
            tgt: args.tgt.display().to_string(),
            src_landmarks: args.src_landmarks.display().to_string(),
            tgt_landmarks: args.tgt_landmarks.as_ref().map(|p| p.display().to_string()),
            src_basis: args.src_basis.iter().map(|p| p.display().to_string()).collect(),
        },
        outputs,
        total_seconds: started.elapsed().as_secs_f64(),
        read_seconds,
        register_seconds,
        write_seconds,
        registration: &reg.report,
        texture: texture_section.as_ref(),
    };
    io::write_json(out("report.json"), &report)?;
    for w in &reg.report.warnings {
        eprintln!("warning: {w}");
    }
    if !args.quiet {
        let e = &reg.report.surface_error;
        eprintln!(
            "fr: registered {} vertices in {:.2} s: surface error median {:.4} % of D ({:.3e} abs), {} face-area vertices; outputs in {}",
            reg.fitted.positions.len(),
            report.total_seconds,
            100.0 * e.median,
            e.median_abs,
            e.count,
            args.out.display()
        );
        if let Some(t) = &texture_section {
            crate::texture::summary(t, &args.out);
        }
    }
    Ok(())
}
