//! Small pieces every subcommand uses: the usage error (exit code 2), input/output clash checks,
//! the thread count written in reports.

use std::path::Path;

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

/// True when both paths exist and name the same file.
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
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
