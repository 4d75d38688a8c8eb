//! `fr register`: argument validation, input loading, the pipeline, atomic outputs, the report.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Result;
use clap::ValueEnum;
use fr_core::io::job::{self, RegisterFiles, TextureOptions};
use fr_core::io::output::{self, RunInfo};
use fr_core::job::TextureInput;
use fr_core::pipeline::Mode;
use fr_core::quality::QualitySummary;
use indicatif::{ProgressBar, ProgressStyle};

use crate::common::{rayon_threads, same_file, usage};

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
    /// landmarks_target.json, quality.json (per-vertex provenance and confidence), report.json.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Pipeline parameters as JSON (any subset of the fields of fr-core's `RegisterParams`, e.g.
    /// {"refine": {"control_points": 800}}); unknown fields are refused. --mode wins over the
    /// file's "mode". The parameters used are written in report.json.
    #[arg(long, value_name = "PARAMS.json")]
    pub config: Option<PathBuf>,
    /// Do not fit fr's built-in face prior (ICT-FaceKit identity modes and expression
    /// blendshapes, carried onto any source topology) before the landmark TPS. The prior is
    /// used in refined mode when no --src-basis is given.
    #[arg(long)]
    pub no_prior: bool,
    /// Folder for the cached transfers of the prior onto source faces (default: $FR_CACHE_DIR,
    /// else $XDG_CACHE_HOME/fr, else $HOME/.cache/fr).
    #[arg(long, value_name = "DIR")]
    pub prior_cache: Option<PathBuf>,
    /// Also write the per-vertex confidence as COLOR_0 in registered.glb (red 0 → yellow →
    /// green 1), for viewers that show vertex colours. `_FR_CONFIDENCE` and `_FR_PROVENANCE`
    /// are always written.
    #[arg(long)]
    pub confidence_colors: bool,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    /// Texture transfer (--texture and its options).
    #[command(flatten)]
    pub texture: crate::texture::TextureOpts,
}

impl RegisterArgs {
    /// The job's input files and options, as fr-core's `io::job` takes them.
    pub fn files(&self) -> RegisterFiles {
        let t = &self.texture;
        RegisterFiles {
            src: self.src.clone(),
            tgt: self.tgt.clone(),
            src_landmarks: self.src_landmarks.clone(),
            tgt_landmarks: self.tgt_landmarks.clone(),
            src_basis: self.src_basis.clone(),
            config: self.config.clone(),
            mode: if self.mode == ModeArg::Seed { Mode::Seed } else { Mode::Refined },
            prior: !self.no_prior,
            prior_cache: self.prior_cache.clone(),
            confidence_colors: self.confidence_colors,
            texture: t.texture.then_some(TextureOptions { size: t.texture_size, padding: t.texture_padding, allow_missing: t.allow_missing_texture }),
        }
    }
}

/// Runs `fr register`.
pub fn run(args: &RegisterArgs, started: Instant) -> Result<()> {
    let files = args.files();
    check_out(args, &files)?;
    let show = !args.quiet && std::io::stderr().is_terminal();
    let t_read = Instant::now();
    let inputs = job::read_job_inputs(&files, Some(&args.out))?;
    let read_seconds = t_read.elapsed().as_secs_f64();
    if let Some((TextureInput::Skipped(reason), _)) = &inputs.texture
        && !args.quiet
    {
        eprintln!("fr: warning: texture skipped (--allow-missing-texture): {reason}");
    }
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
                b.set_message(match (done, total) {
                    (d, t) if d >= t => format!("{stage} done"),
                    (0, _) => format!("{stage}…"),
                    (d, t) => format!("{stage} {d}/{t}…"),
                });
            }
        }
    };
    let result = fr_core::job::run(&inputs, Some(&progress));
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let result = result?;
    let run = RunInfo::new("register", std::env::args().skip(1).collect(), rayon_threads());
    let total_seconds = job::write_job_folder(&args.out, &result, &run, &files.report_inputs(), read_seconds, started, None)?;
    for w in &result.registration.report.warnings {
        eprintln!("warning: {w}");
    }
    if !args.quiet {
        eprintln!("{}", headline(result.registration.fitted.positions.len(), total_seconds, &result.registration.quality.summary, &args.out));
        if let Some(t) = &result.texture {
            crate::texture::summary(t, &args.out);
        }
    }
    Ok(())
}

/// Usage checks before anything is read: `--out` a folder (or missing) none of whose outputs is
/// an input, and `--texture-size` in range.
fn check_out(args: &RegisterArgs, files: &RegisterFiles) -> Result<()> {
    let inputs = files.input_paths();
    if args.out.exists() && !args.out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", args.out.display())));
    }
    let texture_outputs: &[&str] = if args.texture.texture { &output::TEXTURE_OUTPUTS } else { &[] };
    for name in output::REGISTER_OUTPUTS.iter().chain(&[output::REGISTERED_MTL]).chain(texture_outputs) {
        let o = args.out.join(name);
        if let Some(i) = inputs.iter().find(|i| same_file(i, &o)) {
            return Err(usage(format!("--out {}: would overwrite the input {}", args.out.display(), i.display())));
        }
    }
    if args.texture.texture && (args.texture.texture_size == 0 || args.texture.texture_size > fr_core::texture::MAX_TEXTURE_SIZE) {
        return Err(usage(format!("--texture-size {}: must be 1..={}", args.texture.texture_size, fr_core::texture::MAX_TEXTURE_SIZE)));
    }
    Ok(())
}

/// The one-line summary: the surface error before the final projection (the figure that can
/// fail), the projection's own figure, the provenance shares, the worst landmark and the number
/// of warnings (printed above it, one a line). Every figure is the report's `summary`'s.
pub fn headline(vertices: usize, seconds: f64, s: &QualitySummary, out: &std::path::Path) -> String {
    let (b, a) = (&s.surface_error_before_projection, &s.surface_error_after_projection);
    let pct = |x: f64| format!("{:.1} %", 100.0 * x);
    let worst = s.worst_landmark.as_ref().map_or_else(|| "no landmarks".to_string(), |l| format!("worst landmark {} confidence {:.2}", l.name, l.confidence));
    let warnings = match s.warnings.len() {
        0 => "no warnings".to_string(),
        1 => "1 warning".to_string(),
        n => format!("{n} warnings"),
    };
    format!(
        "fr: registered {vertices} vertices in {seconds:.2} s: surface error before the final projection median {:.4} % of D ({:.3e} abs, {} face-area vertices), after it {:.4} %; fitted {} / filled {} / rejected {}; {worst}; {warnings}; outputs in {}",
        100.0 * b.median,
        b.median_abs,
        b.count,
        100.0 * a.median,
        pct(s.fitted_share),
        pct(s.filled_share),
        pct(s.rejected_share),
        out.display()
    )
}
