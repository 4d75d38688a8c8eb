//! `fr expressions`: a person's own blendshapes from an expression scan session — the neutral
//! registered (or reused), each expression scan tracked from the neutral fit, one morph target
//! per scan on the fitted neutral.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use fr_core::io::job::TextureOptions;
use fr_core::io::output::RunInfo;
use fr_core::io::session::{self, SessionFiles};

use crate::common::{rayon_threads, same_file, usage};

/// Arguments of `fr expressions`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExpressionsArgs {
    /// Source face mesh (.obj, .glb/.gltf or .ply), as for `fr register`.
    #[arg(long, value_name = "SRC")]
    pub src: PathBuf,
    /// Source landmarks, as for `fr register`.
    #[arg(long, value_name = "SRC_LM.json")]
    pub src_landmarks: PathBuf,
    /// The session's neutral scan: registered as `fr register` does (unless --registered).
    #[arg(long, value_name = "NEUTRAL_SCAN")]
    pub neutral: PathBuf,
    /// Reuse an existing `fr register --out` folder of the neutral scan (its registered.obj, and
    /// its texture.png with --texture) instead of registering it again.
    #[arg(long, value_name = "DIR")]
    pub registered: Option<PathBuf>,
    /// An expression scan of the same person, NAME=SCAN (NAME: letters, digits, '_' and '-';
    /// it names the morph target and the output folder). Repeat for each expression.
    #[arg(long = "scan", value_name = "NAME=SCAN", required = true)]
    pub scans: Vec<String>,
    /// The source's expression blendshapes (a GLB whose morph targets are on the source's
    /// vertices): the prior of what faces do. Default: the expression blendshapes of fr's
    /// built-in face prior (ICT-FaceKit's 53), carried onto the source as `fr register` carries
    /// the prior (for the bundled ICT neutral: ICT's own blendshapes); report.json's
    /// `prior_source` says which was used.
    #[arg(long, value_name = "BASIS.glb")]
    pub src_basis: Option<PathBuf>,
    /// Output folder (created if missing): registered.obj, blendshapes.glb, NAME/registered.obj,
    /// report.json (and what `fr register` writes for the neutral).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Tracking parameters as JSON (any subset of the fields of fr-core's `TrackParams`);
    /// unknown fields are refused. The parameters used are written in report.json.
    #[arg(long, value_name = "PARAMS.json")]
    pub config: Option<PathBuf>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    /// Texture transfer of the neutral (--texture and its options), as `fr register` does.
    #[command(flatten)]
    pub texture: crate::texture::TextureOpts,
}

/// Parses the --scan pairs: NAME=SCAN, names unique and safe as folder names, files present.
fn parse_scans(pairs: &[String]) -> Result<Vec<(String, PathBuf)>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for p in pairs {
        let Some((name, path)) = p.split_once('=') else {
            return Err(usage(format!("--scan {p}: expected NAME=SCAN")));
        };
        if let Err(why) = fr_core::track::check_scan_name(name) {
            return Err(usage(format!("--scan {p}: {why}")));
        }
        if path.is_empty() {
            return Err(usage(format!("--scan {p}: no scan file after '='")));
        }
        if !seen.insert(name.to_string()) {
            return Err(usage(format!("--scan {p}: the name {name:?} is given twice")));
        }
        let path = PathBuf::from(path);
        if !path.is_file() {
            return Err(usage(format!("--scan {p}: {} not found", path.display())));
        }
        out.push((name.to_string(), path));
    }
    Ok(out)
}

/// Checks the plain arguments before any work: files present, --out a folder that overwrites no
/// input.
fn check_args(args: &ExpressionsArgs, scans: &[(String, PathBuf)]) -> Result<()> {
    let mut files: Vec<(&str, &Path)> = vec![("--src", &args.src), ("--src-landmarks", &args.src_landmarks), ("--neutral", &args.neutral)];
    files.extend(args.src_basis.as_deref().map(|p| ("--src-basis", p)));
    files.extend(args.config.as_deref().map(|p| ("--config", p)));
    for (flag, p) in &files {
        if !p.is_file() {
            return Err(usage(format!("{flag} {}: file not found", p.display())));
        }
    }
    if let Some(d) = &args.registered {
        if !d.join("registered.obj").is_file() {
            return Err(usage(format!("--registered {}: not an `fr register` output folder (no registered.obj)", d.display())));
        }
        if same_file(d, &args.out) {
            return Err(usage(format!("--out {}: must not be the --registered folder", args.out.display())));
        }
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", args.out.display())));
    }
    let t = &args.texture;
    if t.texture && (t.texture_size == 0 || t.texture_size > fr_core::texture::MAX_TEXTURE_SIZE) {
        return Err(usage(format!("--texture-size {}: must be 1..={}", t.texture_size, fr_core::texture::MAX_TEXTURE_SIZE)));
    }
    let inputs: Vec<&Path> = files.iter().map(|(_, p)| *p).chain(scans.iter().map(|(_, p)| p.as_path())).collect();
    let mut outputs: Vec<PathBuf> =
        ["registered.obj", "registered.mtl", "registered.glb", "blendshapes.glb", "report.json", "texture.png", "texture_coverage.png"]
            .iter()
            .map(|n| args.out.join(n))
            .collect();
    outputs.extend(scans.iter().map(|(n, _)| args.out.join(n).join("registered.obj")));
    for o in &outputs {
        if let Some(i) = inputs.iter().find(|i| same_file(i, o)) {
            return Err(usage(format!("--out {}: would overwrite the input {}", args.out.display(), i.display())));
        }
    }
    Ok(())
}

impl ExpressionsArgs {
    /// The session's input files and options, as fr-core's `io::session` takes them (`scans`
    /// parsed by [`parse_scans`]).
    fn files(&self, scans: Vec<(String, PathBuf)>) -> SessionFiles {
        let t = &self.texture;
        SessionFiles {
            src: self.src.clone(),
            src_landmarks: self.src_landmarks.clone(),
            neutral: self.neutral.clone(),
            registered: self.registered.clone(),
            scans,
            src_basis: self.src_basis.clone(),
            config: self.config.clone(),
            texture: t.texture.then_some(TextureOptions { size: t.texture_size, padding: t.texture_padding, allow_missing: t.allow_missing_texture }),
        }
    }
}

/// Runs `fr expressions`.
pub fn run(args: &ExpressionsArgs, started: Instant) -> Result<()> {
    let scans = parse_scans(&args.scans)?;
    check_args(args, &scans)?;
    let files = args.files(scans);
    let inputs = session::read_session_inputs(&files, Some(&args.out)).map_err(|e| name_the_argument(e, &files))?;
    let result = fr_core::job::run_session(&inputs, None)?;
    if let Some(reg) = &result.registration {
        for w in &reg.registration.report.warnings {
            eprintln!("warning: {w}");
        }
    }
    let run = RunInfo::new("expressions", std::env::args().skip(1).collect(), rayon_threads());
    let report = session::write_session_folder(&args.out, &inputs, &result, &run, started)?;
    let tracked = report.tracked;
    for w in &report.warnings {
        eprintln!("fr: warning: {w}");
    }
    if tracked == 0 {
        anyhow::bail!("no expression scan was tracked (see {})", args.out.join("report.json").display());
    }
    if !args.quiet {
        eprintln!(
            "fr: tracked {tracked} of {} expression scans in {:.2} s after the neutral ({:.2} s); outputs in {}",
            report.scans.len(),
            report.tracking_seconds,
            report.neutral_seconds,
            args.out.display()
        );
    }
    Ok(())
}

/// An error reading the session's inputs, with the `--scan NAME=SCAN` or `--registered DIR`
/// argument it is about when it is about one of those files.
fn name_the_argument(e: fr_core::Error, files: &SessionFiles) -> anyhow::Error {
    let subject = e.subject();
    let scan = files.scans.iter().find(|(_, p)| p.display().to_string() == subject);
    let registered = files.registered.as_ref().filter(|d| subject == d.join("registered.obj").display().to_string());
    match (scan, registered) {
        (Some((name, p)), _) => anyhow::Error::new(e).context(format!("--scan {name}={}", p.display())),
        (None, Some(d)) => anyhow::Error::new(e).context(format!("--registered {}", d.display())),
        _ => e.into(),
    }
}
