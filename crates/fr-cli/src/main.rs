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
mod batch;
mod common;
mod expressions;
// One nested `if let` in the progress callback (clippy's `collapsible_if`): register.rs is being
// rewritten for the output-folder module (issue 13); collapse it there and drop this allow.
#[allow(clippy::collapsible_if)]
mod register;
mod texture;

/// fr — face registration: fit a clean, animated source face onto a scanned target.
#[derive(Parser, Debug)]
#[command(name = "fr", version, about, long_about = None)]
struct Cli {
    /// On error, also print what kind of error it is, the file, the location in it, every cause
    /// and the outputs this run completed (one item a line, after the one-line message).
    #[arg(long, global = true)]
    verbose: bool,
    /// On error, print one JSON object on stderr instead of the text line:
    /// {"error": {"kind", "file", "location", "message", "causes", "exit_code", "complete_outputs"}}.
    #[arg(long, global = true)]
    json: bool,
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
    /// Register every job of a manifest (CSV or JSONL) into OUT/<id>/, as `fr register` would;
    /// OUT/batch.jsonl records how each job ended. Finished jobs are skipped on a rerun.
    Batch(batch::BatchArgs),
    /// A person's own blendshapes from an expression session: register the neutral scan (or
    /// reuse --registered), track each --scan NAME=SCAN from the neutral fit (head motion, then
    /// the expression), write DIR/blendshapes.glb (one morph target per scan on the fitted
    /// neutral), DIR/registered.obj, DIR/NAME/registered.obj and DIR/report.json.
    Expressions(expressions::ExpressionsArgs),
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

/// Where each command writes: the folders to watch, and a file-name prefix when the output is a
/// file beside others (RIG.json → its folder, names starting with `RIG`).
fn output_locations(command: &Command) -> Vec<common::Watched> {
    use common::Watched;
    let file = |p: &std::path::Path| Watched::file(p);
    match command {
        Command::Register(a) => vec![Watched::dir(&a.out)],
        Command::Demo(d) => vec![Watched::dir(&d.out)],
        Command::Texture(a) => vec![Watched::dir(&a.out)],
        Command::Expressions(a) => vec![Watched::dir(&a.out)],
        Command::TrainMarkers(a) => vec![file(&a.out)],
        Command::Animate(a) => std::iter::once(file(&a.out)).chain(a.obj_frames.as_deref().map(Watched::dir)).collect(),
        Command::Retarget(a) => std::iter::once(file(&a.out)).chain(a.obj_frames.as_deref().map(Watched::dir)).collect(),
        Command::Batch(a) => batch::watched(a),
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            if code == 2 && std::env::args().any(|a| a == "--json") {
                let msg = collapse_whitespace(&e.render().to_string());
                let report = common::ErrorReport {
                    kind: "usage",
                    file: None,
                    location: None,
                    message: msg.clone(),
                    causes: vec![msg],
                    exit_code: 2,
                    complete_outputs: Vec::new(),
                };
                eprintln!("{}", report.to_json());
            } else {
                let _ = e.print();
            }
            return ExitCode::from(code);
        }
    };
    let started = Instant::now();
    let style = common::ErrorStyle { verbose: cli.verbose, json: cli.json };
    let watch = std::sync::Arc::new(common::OutputWatch::new(output_locations(&cli.command)));
    common::on_interrupt(watch.clone(), style);
    let result = match cli.command {
        Command::Register(args) => register::run(&args, started),
        Command::Demo(d) => demo(&d, started),
        Command::TrainMarkers(a) => animate::train(&a, started),
        Command::Animate(a) => animate::animate(&a, started),
        Command::Retarget(a) => animate::retarget(&a, started),
        Command::Texture(a) => texture::run(&a, started),
        Command::Batch(a) => batch::run(&a, started),
        Command::Expressions(a) => expressions::run(&a, started),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            watch.remove_temporaries();
            let code = exit_code(&e);
            let report = error_report(&e, code, watch.complete_outputs());
            report.print(style);
            ExitCode::from(code)
        }
    }
}

/// The error as a report: its kind, file and location from fr-core's typed error when the chain
/// holds one, the one-line message, every cause.
fn error_report(e: &anyhow::Error, exit_code: u8, complete_outputs: Vec<String>) -> common::ErrorReport {
    let causes: Vec<String> = e.chain().map(|c| collapse_whitespace(&c.to_string())).collect();
    let typed = e.chain().find_map(|c| c.downcast_ref::<fr_core::Error>());
    let usage = e.chain().any(|c| c.downcast_ref::<common::UsageError>().is_some());
    common::ErrorReport {
        kind: match typed {
            Some(t) => t.kind(),
            None if usage => "usage",
            None => "runtime",
        },
        file: typed.map(|t| t.subject()),
        location: typed.and_then(|t| t.location().map(str::to_string)),
        message: common::dedup_chain(&causes),
        causes,
        exit_code,
        complete_outputs,
    }
}

/// A message on one line: line breaks and tabs (some libraries' messages carry them) become
/// spaces, runs of spaces one.
fn collapse_whitespace(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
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
        src_basis: Vec::new(),
        mode: d.mode,
        out: d.out.clone(),
        config: None,
        no_prior: false,
        prior_cache: None,
        confidence_colors: false,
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
