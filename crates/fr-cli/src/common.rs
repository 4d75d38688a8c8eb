//! Small pieces every subcommand uses: the usage error (exit code 2), input/output clash checks,
//! the thread count written in reports, how errors are printed (`--verbose`, `--json`), and
//! which outputs a failed or interrupted run completed.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// A usage problem found by the CLI itself (exit code 2).
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// A [`UsageError`] as an `anyhow::Error`.
pub fn usage(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(UsageError(msg.into()))
}

pub use fr_core::io::same_file;

/// Joins an error chain into one line, dropping causes already contained in the message before.
pub fn dedup_chain(parts: &[String]) -> String {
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

/// Threads rayon uses (`RAYON_NUM_THREADS`, else the available parallelism).
pub fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// What every report says about the run itself (flattened into each command's report).
#[derive(Debug, serde::Serialize)]
pub struct Run {
    /// Always "fr".
    pub tool: &'static str,
    /// The subcommand.
    pub command: &'static str,
    /// fr-core's version.
    pub version: &'static str,
    /// The command line after the program name.
    pub arguments: Vec<String>,
    /// Worker threads.
    pub threads: usize,
}

impl Run {
    /// The current run of `command`.
    pub fn new(command: &'static str) -> Run {
        Run { tool: "fr", command, version: fr_core::VERSION, arguments: std::env::args().skip(1).collect(), threads: rayon_threads() }
    }
}

/// How errors are printed: the one-line message (default), with detail lines (`--verbose`), or
/// as one JSON object (`--json`).
#[derive(Debug, Clone, Copy, Default)]
pub struct ErrorStyle {
    /// `--verbose`.
    pub verbose: bool,
    /// `--json`.
    pub json: bool,
}

/// An error as `--json` prints it (and `--verbose` lists it).
#[derive(Debug, serde::Serialize)]
pub struct ErrorReport {
    /// `usage`, `runtime`, `interrupted`, or fr-core's kind (`parse`, `io`, `invalid_mesh`,
    /// `invalid_landmarks`, `invalid_regions`, `invalid_input`, `limit_exceeded`, `numerical`).
    pub kind: &'static str,
    /// The file (or input, or stage) the error is about, when known.
    pub file: Option<String>,
    /// Where in the file, when known ("line 12", "byte 4096", "landmarks[3]").
    pub location: Option<String>,
    /// The one-line message.
    pub message: String,
    /// The chain of causes, outermost first.
    pub causes: Vec<String>,
    /// The exit code.
    pub exit_code: u8,
    /// Outputs this run wrote completely before it stopped (each was written atomically); every
    /// other output was not written.
    pub complete_outputs: Vec<String>,
}

impl ErrorReport {
    /// `{"error": {…}}` on one line.
    pub fn to_json(&self) -> String {
        serde_json::json!({ "error": self }).to_string()
    }

    /// Prints the report on stderr in `style`.
    pub fn print(&self, style: ErrorStyle) {
        if style.json {
            eprintln!("{}", self.to_json());
            return;
        }
        let outputs = if self.complete_outputs.is_empty() {
            String::new()
        } else {
            format!(" (complete outputs: {}; nothing else was written)", self.complete_outputs.join(", "))
        };
        let head = if self.kind == "interrupted" { "fr: interrupted" } else { "fr: error" };
        eprintln!("{head}: {}{outputs}", self.message);
        if style.verbose {
            eprintln!("  kind: {}", self.kind);
            if let Some(f) = &self.file {
                eprintln!("  file: {f}");
            }
            if let Some(l) = &self.location {
                eprintln!("  location: {l}");
            }
            for (i, c) in self.causes.iter().enumerate() {
                eprintln!("  {} {c}", if i == 0 { "error:" } else { "caused by:" });
            }
            eprintln!("  exit code: {}", self.exit_code);
        }
    }
}

/// One output location: a folder (every file in it is an output), or a file beside others
/// (its folder, names starting with the file's stem: RIG.json and RIG.report.json).
#[derive(Debug, Clone)]
pub struct Watched {
    dir: PathBuf,
    prefix: Option<String>,
}

impl Watched {
    /// A folder of outputs.
    pub fn dir(p: &Path) -> Watched {
        Watched { dir: p.to_path_buf(), prefix: None }
    }

    /// An output file (and its siblings named after it).
    pub fn file(p: &Path) -> Watched {
        let dir = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let prefix = p.file_stem().map(|s| s.to_string_lossy().into_owned());
        Watched { dir, prefix }
    }

    fn entries(&self) -> Vec<(PathBuf, Option<SystemTime>)> {
        let Ok(rd) = std::fs::read_dir(&self.dir) else { return Vec::new() };
        let mut v: Vec<(PathBuf, Option<SystemTime>)> = rd
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
            .filter(|e| self.prefix.as_ref().is_none_or(|p| e.file_name().to_string_lossy().starts_with(p.as_str())))
            .map(|e| (e.path(), e.metadata().and_then(|m| m.modified()).ok()))
            .collect();
        v.sort();
        v
    }
}

/// The output locations of a run, with what was in them when it started: which outputs a
/// failed or interrupted run completed, and its temporary files to remove.
#[derive(Debug)]
pub struct OutputWatch {
    places: Vec<Watched>,
    before: Vec<(PathBuf, Option<SystemTime>)>,
}

impl OutputWatch {
    /// Records what `places` hold now.
    pub fn new(places: Vec<Watched>) -> OutputWatch {
        let before = places.iter().flat_map(Watched::entries).collect();
        OutputWatch { places, before }
    }

    /// True for a temporary file of `fr_core::io::write_atomic` made by this process
    /// (`.NAME.PID-N.tmp`).
    fn is_own_temporary(p: &Path) -> bool {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        name.starts_with('.') && name.ends_with(".tmp") && name.contains(&format!(".{}-", std::process::id()))
    }

    /// Files written (created or replaced) in the output locations since the run started,
    /// temporaries excluded: complete, since every output is written atomically.
    pub fn complete_outputs(&self) -> Vec<String> {
        self.places
            .iter()
            .flat_map(Watched::entries)
            .filter(|(p, t)| !Self::is_own_temporary(p) && !self.before.iter().any(|(q, u)| q == p && u == t))
            .map(|(p, _)| p.display().to_string())
            .collect()
    }

    /// Removes this process's temporary files from the output locations (an interrupted
    /// `write_atomic` leaves its temporary behind).
    pub fn remove_temporaries(&self) {
        for w in &self.places {
            for (p, _) in w.entries() {
                if Self::is_own_temporary(&p) {
                    let _ = std::fs::remove_file(&p);
                }
            }
        }
    }
}

/// Installs the SIGINT (Ctrl-C) handler: it removes the run's temporary files, says which
/// outputs are complete (every output is written atomically, so none is half-written) and exits
/// with code 130.
pub fn on_interrupt(watch: std::sync::Arc<OutputWatch>, style: ErrorStyle) {
    let _ = ctrlc::set_handler(move || {
        watch.remove_temporaries();
        let complete = watch.complete_outputs();
        let message = if complete.is_empty() { "stopped by SIGINT before any output was written".to_string() } else { "stopped by SIGINT".to_string() };
        ErrorReport {
            kind: "interrupted",
            file: None,
            location: None,
            message: message.clone(),
            causes: vec![message],
            exit_code: 130,
            complete_outputs: complete,
        }
        .print(style);
        std::process::exit(130);
    });
}
