//! The one error type of fr-core.
//!
//! Every fallible function in the library returns [`Result`]. Variants say *what kind* of failure
//! happened so a binary can map them to exit codes: [`Error::is_bad_input`] is true for problems
//! with what the user gave (a broken file, a degenerate landmark set, a limit exceeded), false for
//! runtime failures (an I/O error while writing, a numerical breakdown).

use std::path::PathBuf;

/// Result alias used across fr-core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in fr-core.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io {
        /// File the operation was about.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be parsed.
    #[error("{}{}: {message}", path.display(), location.as_ref().map(|l| format!(" ({l})")).unwrap_or_default())]
    Parse {
        /// File being parsed.
        path: PathBuf,
        /// Where in the file, when known ("line 12", "byte 4096", "landmarks[3]").
        location: Option<String>,
        /// What was expected or found.
        message: String,
    },
    /// A mesh is unusable: empty, non-finite coordinates, out-of-range indices, …
    #[error("{what}: invalid mesh: {message}")]
    InvalidMesh {
        /// Which mesh (usually its file name).
        what: String,
        /// The problem.
        message: String,
    },
    /// A landmark set is unusable: out of range, duplicated, too few, collinear/coplanar, …
    #[error("{what}: invalid landmarks: {message}")]
    InvalidLandmarks {
        /// Which landmark set (usually its file name).
        what: String,
        /// The problem.
        message: String,
    },
    /// A region set (animation) is unusable.
    #[error("{what}: invalid regions: {message}")]
    InvalidRegions {
        /// Which region set.
        what: String,
        /// The problem.
        message: String,
    },
    /// Other invalid user input or parameters.
    #[error("{what}: {message}")]
    InvalidInput {
        /// Which input or option.
        what: String,
        /// The problem.
        message: String,
    },
    /// A size limit was exceeded (file size, vertex count, image size).
    #[error("{what}: {quantity} is {found}, above the limit of {limit}")]
    LimitExceeded {
        /// Which input.
        what: String,
        /// What was counted ("vertices", "bytes", "pixels").
        quantity: String,
        /// The count found (or announced by a header).
        found: u64,
        /// The configured limit.
        limit: u64,
    },
    /// A numerical method broke down (singular system, diverged iteration).
    #[error("numerical failure in {stage}: {message}")]
    Numerical {
        /// The stage ("tps", "icp", …).
        stage: String,
        /// The problem.
        message: String,
    },
}

impl Error {
    /// True when the error is the user's input (exit code 2), false for runtime failures (exit 1).
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, Error::Io { .. } | Error::Numerical { .. })
            || matches!(self, Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound || source.kind() == std::io::ErrorKind::PermissionDenied)
    }

    /// The variant as a stable lowercase word, for machine-readable output: `io`, `parse`,
    /// `invalid_mesh`, `invalid_landmarks`, `invalid_regions`, `invalid_input`,
    /// `limit_exceeded`, `numerical`.
    pub fn kind(&self) -> &'static str {
        match self {
            Error::Io { .. } => "io",
            Error::Parse { .. } => "parse",
            Error::InvalidMesh { .. } => "invalid_mesh",
            Error::InvalidLandmarks { .. } => "invalid_landmarks",
            Error::InvalidRegions { .. } => "invalid_regions",
            Error::InvalidInput { .. } => "invalid_input",
            Error::LimitExceeded { .. } => "limit_exceeded",
            Error::Numerical { .. } => "numerical",
        }
    }

    /// What the error is about: the file (or the named input / stage) it names.
    pub fn subject(&self) -> String {
        match self {
            Error::Io { path, .. } | Error::Parse { path, .. } => path.display().to_string(),
            Error::InvalidMesh { what, .. }
            | Error::InvalidLandmarks { what, .. }
            | Error::InvalidRegions { what, .. }
            | Error::InvalidInput { what, .. }
            | Error::LimitExceeded { what, .. } => what.clone(),
            Error::Numerical { stage, .. } => stage.clone(),
        }
    }

    /// Where in the file, when known (parse errors).
    pub fn location(&self) -> Option<&str> {
        match self {
            Error::Parse { location, .. } => location.as_deref(),
            _ => None,
        }
    }

    /// The error with its subject `placeholder` (a generic name such as `"rig"`, used where the
    /// file is not known) replaced by `what` (the file); other errors unchanged.
    pub fn about(mut self, placeholder: &str, what: &str) -> Error {
        match &mut self {
            Error::InvalidMesh { what: w, .. }
            | Error::InvalidLandmarks { what: w, .. }
            | Error::InvalidRegions { what: w, .. }
            | Error::InvalidInput { what: w, .. }
            | Error::LimitExceeded { what: w, .. }
                if w == placeholder =>
            {
                *w = what.to_string();
            }
            _ => {}
        }
        self
    }

    /// Shorthand for [`Error::Parse`].
    pub fn parse(path: impl Into<PathBuf>, location: Option<String>, message: impl Into<String>) -> Self {
        Error::Parse { path: path.into(), location, message: message.into() }
    }

    /// Shorthand for [`Error::InvalidMesh`].
    pub fn mesh(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidMesh { what: what.into(), message: message.into() }
    }

    /// Shorthand for [`Error::InvalidLandmarks`].
    pub fn landmarks(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidLandmarks { what: what.into(), message: message.into() }
    }

    /// Shorthand for [`Error::InvalidInput`].
    pub fn input(what: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { what: what.into(), message: message.into() }
    }

    /// Shorthand for [`Error::Numerical`].
    pub fn numerical(stage: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Numerical { stage: stage.into(), message: message.into() }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
