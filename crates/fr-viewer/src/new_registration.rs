//! A new registration from loose files: source mesh, target scan, source landmarks and optional
//! target landmarks (dropped on the window or typed into the "New registration" panel), run in a
//! worker thread exactly as `fr register --src … --tgt … --src-landmarks … [--tgt-landmarks …]
//! --out DIR` does (fr-core's `io::job`, default `RegisterParams`), with the same outputs in
//! the output folder; the app then opens that folder as a registration.
//!
//! Roles come from the files: a mesh extension (`.obj`, `.ply`, `.glb`, `.gltf`) is a mesh, a
//! `.json` whose entries have `vertex` ids is the source landmarks, one with `position`s the
//! target landmarks. Of two meshes the target is the one the target landmarks (when given) lie
//! on (median distance to the nearest vertex under half the other's, relative to each mesh's
//! diagonal); else the source is the only one the source landmarks' vertex ids fit, else the
//! only one with texture coordinates, else the one with fewer vertices (the clean model; a scan
//! is denser). The panel shows the choice and why; "Swap" changes it before running.

use std::path::{Path, PathBuf};
use std::time::Instant;

use fr_core::io::job::{self, RegisterFiles};
use fr_core::io::output::{self, RunInfo};
use fr_core::io::same_file;
use fr_core::pipeline::Mode;

use crate::worker::Worker;

/// Files `fr register` writes into its `--out` folder (report.json last: a folder is only a
/// registration once the report is there): `fr_core::io::output`'s.
pub const OUTPUTS: [&str; 5] = output::REGISTER_OUTPUTS;

/// The "New registration" panel's fields (paths as typed; empty: not chosen).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NewRegistration {
    /// Source mesh (the clean model whose topology is kept).
    pub source: String,
    /// Target scan.
    pub target: String,
    /// Source landmarks (vertex ids).
    pub source_landmarks: String,
    /// Target landmarks (positions); empty: found automatically.
    pub target_landmarks: String,
    /// Output folder; defaults to [`default_out`] of the target until the user edits it.
    pub out: String,
    /// The user typed the output folder (it no longer follows the target).
    pub out_edited: bool,
    /// Why the source was chosen among two dropped meshes (shown in the panel).
    pub choice_note: Option<String>,
}

/// What a file is, read from its extension and content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A mesh file.
    Mesh,
    /// Source landmarks (`vertex` entries).
    SourceLandmarks,
    /// Target landmarks (`position` entries).
    TargetLandmarks,
}

fn ext(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

/// Whether `p` has a mesh file's extension.
pub fn is_mesh_file(p: &Path) -> bool {
    matches!(ext(p).as_str(), "obj" | "ply" | "glb" | "gltf")
}

/// The role of one file; errors name the file and say why it fits none.
pub fn classify(p: &Path) -> Result<Role, String> {
    if p.is_dir() {
        return Err(format!("{}: a folder, not a mesh or landmark file (drop a registration folder on its own)", p.display()));
    }
    if is_mesh_file(p) {
        return Ok(Role::Mesh);
    }
    if ext(p) != "json" {
        return Err(format!("{}: neither a mesh (.obj, .ply, .glb, .gltf) nor a landmark file (.json)", p.display()));
    }
    match fr_core::io::read_source_landmarks(p) {
        Ok(_) => Ok(Role::SourceLandmarks),
        Err(es) => match fr_core::io::read_target_landmarks(p) {
            Ok(_) => Ok(Role::TargetLandmarks),
            Err(et) => Err(format!("{}: not a landmark file with `vertex` (source) or `position` (target) entries: {es}; {et}", p.display())),
        },
    }
}

/// Median distance of `points` to the nearest vertex of `mesh`, relative to its diagonal.
fn median_offset(points: &[glam::DVec3], mesh: &fr_core::Mesh) -> f64 {
    let diag = mesh.bounds().diagonal();
    let mut d: Vec<f64> = points.iter().map(|p| mesh.positions.iter().map(|v| v.distance_squared(*p)).fold(f64::INFINITY, f64::min).sqrt() / diag).collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied().filter(|x| x.is_finite()).unwrap_or(f64::INFINITY)
}

/// Which of two meshes is the source (true: `a`), and why (see the module docs).
pub fn choose_source(
    a: &fr_core::Mesh,
    b: &fr_core::Mesh,
    source_landmarks: Option<&[fr_core::landmarks::SourceLandmark]>,
    target_points: Option<&[glam::DVec3]>,
) -> (bool, &'static str) {
    if let Some(t) = target_points.filter(|t| !t.is_empty()) {
        let (da, db) = (median_offset(t, a), median_offset(t, b));
        if db < 0.5 * da {
            return (true, "the target landmarks lie on the target");
        }
        if da < 0.5 * db {
            return (false, "the target landmarks lie on the target");
        }
    }
    if let Some(l) = source_landmarks {
        let fits = |m: &fr_core::Mesh| l.iter().all(|l| (l.vertex as usize) < m.positions.len());
        if fits(a) != fits(b) {
            return (fits(a), "only the source has every source-landmark vertex id");
        }
    }
    if a.uv.is_some() != b.uv.is_some() {
        return (a.uv.is_some(), "only the source has texture coordinates");
    }
    (a.positions.len() <= b.positions.len(), "the source has fewer vertices")
}

/// Default output folder: `<target folder>/<target stem>_fr`, or `_fr_2`, `_fr_3`, … when that
/// exists (always a new folder, so nothing is written over).
pub fn default_out(target: &Path) -> PathBuf {
    let stem = target.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "target".into());
    let parent = target.parent().unwrap_or(Path::new(""));
    let mut k = 1;
    loop {
        let name = if k == 1 { format!("{stem}_fr") } else { format!("{stem}_fr_{k}") };
        let d = parent.join(name);
        if !d.exists() {
            return d;
        }
        k += 1;
    }
}

impl NewRegistration {
    /// Assigns roles to dropped files and fills the fields they name (the others keep their
    /// values). Nothing changes on an error (a file of no role, two files for one role, a mesh
    /// that does not read).
    pub fn assign(&mut self, paths: &[PathBuf]) -> Result<(), String> {
        let mut meshes = Vec::new();
        let (mut sl, mut tl): (Option<&PathBuf>, Option<&PathBuf>) = (None, None);
        for p in paths {
            match classify(p)? {
                Role::Mesh => meshes.push(p),
                Role::SourceLandmarks => {
                    if let Some(o) = sl {
                        return Err(format!("two source landmark files dropped: {} and {} (drop one)", o.display(), p.display()));
                    }
                    sl = Some(p);
                }
                Role::TargetLandmarks => {
                    if let Some(o) = tl {
                        return Err(format!("two target landmark files dropped: {} and {} (drop one)", o.display(), p.display()));
                    }
                    tl = Some(p);
                }
            }
        }
        if meshes.len() > 2 {
            return Err(format!("{} meshes dropped: drop one source and one target", meshes.len()));
        }
        let limits = fr_core::io::Limits::default();
        // Every dropped mesh must read (a corrupt one is reported now, not after running).
        let read: Vec<(PathBuf, fr_core::Mesh)> =
            meshes.iter().map(|p| fr_core::io::read_mesh(p, &limits).map(|m| ((*p).clone(), m)).map_err(|e| e.to_string())).collect::<Result<_, _>>()?;
        let mut next = self.clone();
        match read.as_slice() {
            [] => {}
            [(p, _)] => {
                let s = p.display().to_string();
                if next.source.is_empty() {
                    next.source = s
                } else {
                    next.target = s
                }
                next.choice_note = None;
            }
            [a, b] => {
                // Landmarks dropped now, else those already chosen in the panel.
                let field = |s: &str| Some(s.trim()).filter(|s| !s.is_empty()).map(PathBuf::from);
                let slp = sl.cloned().or_else(|| field(&self.source_landmarks));
                let tlp = tl.cloned().or_else(|| field(&self.target_landmarks));
                let sl_ids = slp.and_then(|p| fr_core::io::read_source_landmarks(p).ok());
                let tl_pts: Option<Vec<glam::DVec3>> =
                    tlp.and_then(|p| fr_core::io::read_target_landmarks(p).ok()).map(|l| l.iter().map(fr_core::landmarks::TargetLandmark::point).collect());
                let (a_first, why) = choose_source(&a.1, &b.1, sl_ids.as_deref(), tl_pts.as_deref());
                let (s, t) = if a_first { (a, b) } else { (b, a) };
                next.source = s.0.display().to_string();
                next.target = t.0.display().to_string();
                next.choice_note = Some(format!(
                    "source: {} ({} vertices), target: {} ({} vertices): {why}; Swap if wrong",
                    s.0.display(),
                    s.1.positions.len(),
                    t.0.display(),
                    t.1.positions.len()
                ));
            }
            _ => unreachable!("at most two meshes"),
        }
        if let Some(p) = sl {
            next.source_landmarks = p.display().to_string();
        }
        if let Some(p) = tl {
            next.target_landmarks = p.display().to_string();
        }
        next.refresh_out();
        *self = next;
        Ok(())
    }

    /// Swaps source and target.
    pub fn swap(&mut self) {
        std::mem::swap(&mut self.source, &mut self.target);
        self.choice_note = None;
        self.refresh_out();
    }

    /// Sets the output folder to [`default_out`] of the target unless the user typed one.
    pub fn refresh_out(&mut self) {
        if !self.out_edited && !self.target.trim().is_empty() {
            self.out = default_out(Path::new(self.target.trim())).display().to_string();
        }
    }

    /// The paths to run with, checked: the three required ones given, the output folder not a
    /// file and none of its outputs an input.
    pub fn request(&self) -> Result<Request, String> {
        let req = |s: &str, what: &str| -> Result<PathBuf, String> {
            let s = s.trim();
            if s.is_empty() { Err(format!("choose the {what}")) } else { Ok(PathBuf::from(s)) }
        };
        let r = Request {
            source: req(&self.source, "source mesh")?,
            target: req(&self.target, "target scan")?,
            source_landmarks: req(&self.source_landmarks, "source landmarks")?,
            target_landmarks: Some(self.target_landmarks.trim()).filter(|s| !s.is_empty()).map(PathBuf::from),
            out: req(&self.out, "output folder")?,
        };
        if r.out.exists() && !r.out.is_dir() {
            return Err(format!("output folder {}: exists and is not a folder", r.out.display()));
        }
        let inputs: Vec<&PathBuf> = [&r.source, &r.target, &r.source_landmarks].into_iter().chain(&r.target_landmarks).collect();
        for name in OUTPUTS.iter().chain(&["registered.mtl"]) {
            let o = r.out.join(name);
            if let Some(i) = inputs.iter().find(|i| same_file(i, &o)) {
                return Err(format!("output folder {}: would overwrite the input {}", r.out.display(), i.display()));
            }
        }
        if same_file(&r.source, &r.target) {
            return Err(format!("{}: chosen as both source and target", r.source.display()));
        }
        Ok(r)
    }
}

/// A checked new registration (see [`NewRegistration::request`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// Source mesh.
    pub source: PathBuf,
    /// Target scan.
    pub target: PathBuf,
    /// Source landmarks.
    pub source_landmarks: PathBuf,
    /// Target landmarks, if given.
    pub target_landmarks: Option<PathBuf>,
    /// Output folder.
    pub out: PathBuf,
}

/// Reads the inputs, registers and writes the output folder exactly as `fr register` does
/// (`fr_core::io::job`: default parameters, the built-in face prior, the same files: the fitted
/// model, `landmarks_target.json`, `quality.json`, `report.json` last); `progress` gets the
/// stages. Returns the output folder.
pub fn run(r: &Request, progress: fr_core::Progress) -> Result<PathBuf, String> {
    let started = Instant::now();
    let e = |e: fr_core::Error| e.to_string();
    let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let files = RegisterFiles {
        src: abs(&r.source),
        tgt: abs(&r.target),
        src_landmarks: abs(&r.source_landmarks),
        tgt_landmarks: r.target_landmarks.as_deref().map(abs),
        src_basis: Vec::new(),
        config: None,
        mode: Mode::Refined,
        texture: None,
        prior: true,
        prior_cache: None,
        confidence_colors: false,
    };
    let inputs = job::read_job_inputs(&files, Some(&r.out)).map_err(e)?;
    let read_seconds = started.elapsed().as_secs_f64();
    let result = fr_core::job::run(&inputs, Some(progress)).map_err(e)?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let run = RunInfo::new("register", files.arguments(), threads);
    job::write_job_folder(&r.out, &result, &run, &files.report_inputs(), read_seconds, started, None).map_err(e)?;
    Ok(r.out.clone())
}

/// A new registration running in a worker thread.
pub struct RegisterJob {
    /// What it runs.
    pub request: Request,
    /// The worker running it.
    pub worker: Worker<PathBuf>,
}

impl RegisterJob {
    /// Starts [`run`] in a worker thread.
    pub fn start(request: Request) -> Result<RegisterJob, String> {
        let r = request.clone();
        let worker = Worker::start("registration", "reading the inputs", move |progress| run(&r, progress))?;
        Ok(RegisterJob { request, worker })
    }
}
