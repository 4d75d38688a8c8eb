//! `fr`: fit a clean source face onto a scanned target, from the command line.
//!
//! A thin binary over fr-core: it parses and validates arguments, reads the inputs, runs the
//! library's pipeline, writes outputs atomically and a JSON report. Exit codes: 0 ok, 1 runtime
//! failure, 2 bad input or usage.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Result;
use clap::{Parser, Subcommand};

mod animate;
mod common;
mod register;
mod texture;

/// fr — face registration: fit a clean, animated source face onto a scanned target.
#[derive(Parser, Debug)]
#[command(name = "fr", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Fit the source face onto the target scan (landmark correspondence → TPS → dense refinement).
    ///
    /// Writes DIR/registered.obj, DIR/registered.glb, DIR/landmarks_target.json and
    /// DIR/report.json. Inputs are read fully and validated before anything is written; each
    /// output is written to a temporary file and renamed, so an interrupted run leaves no
    /// half-written file.
    Register(register::RegisterArgs),
    /// Register the bundled ICT face onto the bundled Lee Perry-Smith scan and print where the
    /// outputs are.
    Demo(DemoArgs),
    /// Train a marker rig: MVC regions + markers → boundary maps (seed A = U V⁺ and ridge) from
    /// example frames. Writes RIG.json and RIG.report.json (held-out errors of both methods).
    TrainMarkers(animate::TrainArgs),
    /// Animate the rest mesh from marker trajectories (CSV frame,marker,x,y,z) with a trained
    /// rig: markers → boundary → interior (MVC). Writes a GLB with one morph target per frame.
    Animate(animate::AnimateArgs),
    /// Replay the source's animation (GLB morph targets or OBJ frames) on the registered model,
    /// displacements optionally mapped by the registration's Jacobian. Writes a GLB (+ report).
    Retarget(animate::RetargetArgs),
    /// Transfer the scan's texture onto a fitted model: synthesize a texture in the source's UV
    /// layout (a line along the fitted normal per texel, bilinear sample of the scan's texture,
    /// seam-aware padding). Writes DIR/texture.png, DIR/texture_coverage.png, a textured
    /// DIR/registered.obj (+ .mtl) and DIR/registered.glb, and DIR/report.json.
    Texture(texture::TextureArgs),
}

#[derive(clap::Args, Debug)]
struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Folder holding the bundled assets.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets"))]
    assets: PathBuf,
    /// Pipeline mode.
    #[arg(long, value_enum, default_value_t = register::ModeArg::Refined)]
    mode: register::ModeArg,
    /// Skip the texture transfer (by default the demo also carries the scan's texture over).
    #[arg(long)]
    no_texture: bool,
}

/// Maps an error to the documented exit code: 2 for bad input, 1 otherwise.
fn exit_code(e: &anyhow::Error) -> u8 {
    for cause in e.chain() {
        if let Some(fe) = cause.downcast_ref::<fr_core::Error>() {
            return if fe.is_bad_input() { 2 } else { 1 };
        }
        if cause.downcast_ref::<common::UsageError>().is_some() {
            return 2;
        }
    }
    1
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let started = Instant::now();
    let result = match cli.command {
        Command::Register(args) => register::run(&args, started),
        Command::Demo(d) => demo(&d, started),
        Command::TrainMarkers(a) => animate::train(&a, started),
        Command::Animate(a) => animate::animate(&a, started),
        Command::Retarget(a) => animate::retarget(&a, started),
        Command::Texture(a) => texture::run(&a, started),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One readable line: the outermost context, then the root cause.
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("fr: error: {}", dedup_chain(&msg));
            ExitCode::from(exit_code(&e))
        }
    }
}

/// Joins an error chain into one line, dropping causes already contained in the message before.
fn dedup_chain(parts: &[String]) -> String {
    let mut out = String::new();
    for p in parts {
        if !out.contains(p.as_str()) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(p);
        }
    }
    out
}

fn demo(d: &DemoArgs, started: Instant) -> Result<()> {
    let a = |p: &str| -> Result<PathBuf> {
        let path = d.assets.join(p);
        if !path.exists() {
            return Err(common::usage(format!("bundled asset {} not found (use --assets DIR)", path.display())));
        }
        Ok(path)
    };
    let args = register::RegisterArgs {
        src: a("ict_face/ict_face_neutral.obj")?,
        tgt: a("lee_perry_smith/lee_perry_smith.obj")?,
        src_landmarks: a("ict_face/landmarks.json")?,
        tgt_landmarks: None,
        mode: d.mode,
        out: d.out.clone(),
        config: None,
        quiet: false,
        texture: texture::TextureOpts { texture: !d.no_texture, ..Default::default() },
    };
    register::run(&args, started)?;
    let out = std::fs::canonicalize(&d.out).unwrap_or_else(|_| d.out.clone());
    println!("demo: ICT face registered onto the Lee Perry-Smith scan");
    let mut files = vec!["registered.obj", "registered.glb", "landmarks_target.json", "report.json"];
    if !d.no_texture {
        files.extend(["registered.mtl", "texture.png", "texture_coverage.png"]);
    }
    for f in files {
        println!("  {}", out.join(f).display());
    }
    Ok(())
}
