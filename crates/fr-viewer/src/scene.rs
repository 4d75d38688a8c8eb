//! The viewer's state, independent of any window or GPU: the loaded registration (source,
//! target and fitted meshes, landmarks, report figures), what is shown, and the landmark edits
//! with their undo history and the live TPS re-warp.
//!
//! Everything a bad file can reach returns `Err(String)` (shown in the window); nothing here
//! panics on input.

use std::path::{Path, PathBuf};

use fr_core::Mesh;
use fr_core::bvh::Bvh;
use fr_core::landmarks::{SourceLandmark, TargetLandmark};
use fr_core::tps::Tps;
use glam::DVec3;
use serde_json::Value;

/// The three meshes of a registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Layer {
    /// The clean source face, in its own (rest) frame.
    Source,
    /// The scan.
    Target,
    /// The fitted source (source topology, target frame).
    Fitted,
}

impl Layer {
    /// All layers, in drawing order.
    pub const ALL: [Layer; 3] = [Layer::Target, Layer::Fitted, Layer::Source];

    /// Label in the UI.
    pub fn label(self) -> &'static str {
        match self {
            Layer::Source => "Source",
            Layer::Target => "Target (scan)",
            Layer::Fitted => "Fitted",
        }
    }

    /// Index into per-layer arrays.
    pub fn index(self) -> usize {
        match self {
            Layer::Source => 0,
            Layer::Target => 1,
            Layer::Fitted => 2,
        }
    }

    /// Base colour (linear RGB).
    pub fn color(self) -> [f32; 3] {
        match self {
            Layer::Source => [0.55, 0.75, 0.55],
            Layer::Target => [0.78, 0.78, 0.80],
            Layer::Fitted => [0.85, 0.62, 0.45],
        }
    }
}

/// How one layer is shown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerView {
    /// Drawn at all.
    pub visible: bool,
    /// 0 (invisible) … 1 (opaque).
    pub opacity: f32,
}

/// Display options, shared by the UI and the renderer.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewOptions {
    /// Per layer, indexed by [`Layer::index`].
    pub layers: [LayerView; 3],
    /// Wireframe overlay on the visible meshes.
    pub wireframe: bool,
    /// Landmark markers (target landmarks and the fitted landmark vertices).
    pub landmarks: bool,
}

impl Default for ViewOptions {
    fn default() -> Self {
        ViewOptions {
            layers: [
                LayerView { visible: false, opacity: 1.0 }, // source: another frame, off by default
                LayerView { visible: true, opacity: 1.0 },  // target
                LayerView { visible: true, opacity: 1.0 },  // fitted
            ],
            wireframe: false,
            landmarks: true,
        }
    }
}

impl ViewOptions {
    /// The view of `layer`.
    pub fn layer(&self, layer: Layer) -> &LayerView {
        &self.layers[layer.index()]
    }
    /// The view of `layer`, mutable.
    pub fn layer_mut(&mut self, layer: Layer) -> &mut LayerView {
        &mut self.layers[layer.index()]
    }
}

/// One landmark's row in the report.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkFigure {
    /// Name.
    pub name: String,
    /// Distance of the match to the target surface, target units.
    pub residual_abs: f64,
    /// Search confidence in [0, 1] (1 for given landmarks).
    pub confidence: f64,
    /// Given by the user rather than searched.
    pub given: bool,
}

/// The report figures shown in the side panel. Missing fields are NaN / empty, never errors:
/// a report from an older version still opens.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportFigures {
    /// Target bounding-box diagonal D (target units).
    pub target_diagonal: f64,
    /// Surface error, relative to D: (mean, median, p95, max).
    pub surface_error: [f64; 4],
    /// Face-area vertices the error is over.
    pub face_area_vertices: u64,
    /// Alignment method.
    pub alignment: String,
    /// Per landmark.
    pub landmarks: Vec<LandmarkFigure>,
    /// Stage wall times, seconds.
    pub timings: Vec<(String, f64)>,
    /// Whole command, seconds.
    pub total_seconds: f64,
    /// Pipeline mode (`seed` / `refined`).
    pub mode: String,
}

impl ReportFigures {
    /// Reads the figures out of a `report.json` value (the CLI's report).
    pub fn from_report(report: &Value) -> ReportFigures {
        let r = &report["registration"];
        let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let e = &r["surface_error"];
        ReportFigures {
            target_diagonal: f(&r["target_diagonal"]),
            surface_error: [f(&e["mean"]), f(&e["median"]), f(&e["p95"]), f(&e["max"])],
            face_area_vertices: e["count"].as_u64().unwrap_or(0),
            alignment: r["alignment"]["method"].as_str().unwrap_or("?").to_string(),
            landmarks: r["landmarks"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .map(|l| LandmarkFigure {
                            name: l["name"].as_str().unwrap_or("?").to_string(),
                            residual_abs: f(&l["residual_abs"]),
                            confidence: f(&l["confidence"]),
                            given: l["given"].as_bool().unwrap_or(false),
                        })
                        .collect()
                })
                .unwrap_or_default(),
            timings: r["timings"]
                .as_array()
                .map(|a| a.iter().map(|t| (t["stage"].as_str().unwrap_or("?").to_string(), f(&t["seconds"]))).collect())
                .unwrap_or_default(),
            total_seconds: f(&report["total_seconds"]),
            mode: r["params"]["mode"].as_str().unwrap_or("?").to_string(),
        }
    }
}

/// Where a registration's files are.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistrationFiles {
    /// The folder.
    pub dir: PathBuf,
    /// Source mesh.
    pub source: PathBuf,
    /// Source landmarks.
    pub source_landmarks: PathBuf,
    /// Target mesh.
    pub target: PathBuf,
    /// `registered.obj`.
    pub fitted: PathBuf,
    /// `landmarks_target.json`.
    pub target_landmarks: PathBuf,
    /// `report.json`.
    pub report: PathBuf,
}

/// A path named in a report: absolute as is; relative ones are tried against the current
/// folder (where `fr register` usually ran), then against the registration folder.
fn resolve(dir: &Path, named: &str) -> PathBuf {
    let p = PathBuf::from(named);
    if p.is_absolute() || p.exists() {
        return p;
    }
    let in_dir = dir.join(&p);
    if in_dir.exists() { in_dir } else { p }
}

impl RegistrationFiles {
    /// Finds the files of the registration in `dir` (the `--out` folder of `fr register`) from
    /// its `report.json`; returns the report too.
    pub fn find(dir: &Path) -> Result<(RegistrationFiles, Value), String> {
        if !dir.is_dir() {
            return Err(format!("{} is not a folder", dir.display()));
        }
        let report_path = dir.join("report.json");
        if !report_path.is_file() {
            return Err(format!("{} is not a registration folder: it has no report.json (open the --out folder of `fr register`)", dir.display()));
        }
        let report: Value = fr_core::io::read_json(&report_path).map_err(|e| e.to_string())?;
        if report["command"].as_str().is_some_and(|c| c != "register") {
            return Err(format!("{}: a report of `fr {}`, not of `fr register`", report_path.display(), report["command"].as_str().unwrap_or("?")));
        }
        let inputs = &report["registration"]["inputs"];
        let cli_inputs = &report["inputs"];
        let named = |key: &str, cli_key: &str| -> Result<PathBuf, String> {
            inputs[key]
                .as_str()
                .or_else(|| cli_inputs[cli_key].as_str())
                .map(|s| resolve(dir, s))
                .ok_or_else(|| format!("{}: not a registration report: `registration.inputs.{key}` is missing", report_path.display()))
        };
        let files = RegistrationFiles {
            dir: dir.to_path_buf(),
            source: named("source", "src")?,
            source_landmarks: named("source_landmarks", "src_landmarks")?,
            target: named("target", "tgt")?,
            fitted: dir.join("registered.obj"),
            target_landmarks: dir.join("landmarks_target.json"),
            report: report_path,
        };
        for (what, p) in [("fitted mesh", &files.fitted), ("target landmarks", &files.target_landmarks)] {
            if !p.is_file() {
                return Err(format!("{} is not a complete registration folder: the {what} {} is missing", dir.display(), p.display()));
            }
        }
        Ok((files, report))
    }
}

/// One landmark-edit state, for undo/redo.
type Snapshot = Vec<TargetLandmark>;

/// A loaded registration with its view state and edits.
pub struct Scene {
    /// Where it came from.
    pub files: RegistrationFiles,
    /// The clean source face.
    pub source: Mesh,
    /// The scan.
    pub target: Mesh,
    /// The fitted source, as currently edited (re-warped when landmarks move).
    pub fitted: Mesh,
    /// The fitted source as loaded.
    fitted_loaded: Vec<DVec3>,
    /// Source landmarks (vertex ids).
    pub source_landmarks: Vec<SourceLandmark>,
    /// Target landmarks, as currently edited; index `i` pairs with `source_landmarks[i]`.
    pub target_landmarks: Vec<TargetLandmark>,
    /// TPS rest source → loaded target landmarks, and its warp of the source.
    tps_loaded: Vec<DVec3>,
    /// BVH over the target, for picking.
    pub target_bvh: Bvh,
    /// The report.
    pub report: Value,
    /// Its figures.
    pub figures: ReportFigures,
    /// What is shown.
    pub view: ViewOptions,
    /// Selected landmark (index into the landmark lists).
    pub selected: Option<usize>,
    /// Bumped whenever a mesh's positions change (the renderer re-uploads).
    pub geometry_version: u64,
    undo: Vec<Snapshot>,
    redo: Vec<Snapshot>,
    /// Landmarks changed since loading or the last save.
    pub dirty: bool,
    /// Things worth knowing that did not prevent loading (a landmark off the scan, …).
    pub warnings: Vec<String>,
}

/// Farthest a target landmark may lie from the target surface, relative to the target diagonal;
/// when more than half lie farther, the landmark file is taken to belong to another mesh.
pub const MAX_LANDMARK_OFF_SURFACE: f64 = 0.05;

impl Scene {
    /// Loads a registration folder. Errors name the file and say what is wrong.
    pub fn load(dir: &Path) -> Result<Scene, String> {
        let (files, report) = RegistrationFiles::find(dir)?;
        let limits = fr_core::io::Limits::default();
        let mesh = |p: &Path| fr_core::io::read_mesh(p, &limits).map_err(|e| e.to_string());
        let source = mesh(&files.source)?;
        let target = mesh(&files.target)?;
        let fitted = mesh(&files.fitted)?;
        if fitted.positions.len() != source.positions.len() || fitted.triangles != source.triangles {
            return Err(format!(
                "{}: the fitted mesh does not have the source's topology ({} vertices / {} triangles vs the source {}'s {} / {})",
                files.fitted.display(),
                fitted.positions.len(),
                fitted.triangles.len(),
                files.source.display(),
                source.positions.len(),
                source.triangles.len()
            ));
        }
        let source_landmarks = fr_core::io::read_source_landmarks(&files.source_landmarks).map_err(|e| e.to_string())?;
        fr_core::landmarks::validate_source(&source_landmarks, &source, &files.source_landmarks.display().to_string())
            .map_err(|e| format!("{e} (is this landmark file for another mesh?)"))?;
        let loaded = fr_core::io::read_target_landmarks(&files.target_landmarks).map_err(|e| e.to_string())?;
        // One target landmark per source landmark, in the source's order, matched by name.
        let mut target_landmarks = Vec::with_capacity(source_landmarks.len());
        for s in &source_landmarks {
            match loaded.iter().find(|t| t.name == s.name) {
                Some(t) => target_landmarks.push(t.clone()),
                None => {
                    return Err(format!(
                        "{}: no landmark `{}`, which the source landmarks {} have (is this landmark file for another mesh?)",
                        files.target_landmarks.display(),
                        s.name,
                        files.source_landmarks.display()
                    ));
                }
            }
        }
        let target_bvh = Bvh::from_mesh(&target);
        // A landmark file for another mesh has (nearly) all its landmarks off this target's
        // surface; single landmarks off it (given in a removed region of the scan) only warn.
        let diag = target.bounds().diagonal();
        let off: Vec<(&TargetLandmark, f64)> = target_landmarks
            .iter()
            .map(|t| (t, target_bvh.closest_point(t.point(), f64::INFINITY).map_or(f64::INFINITY, |h| h.distance)))
            .filter(|(_, d)| d.is_nan() || *d > MAX_LANDMARK_OFF_SURFACE * diag)
            .collect();
        let describe =
            |(t, d): &(&TargetLandmark, f64)| format!("`{}` lies {:.3} ({:.1} % of the target's diagonal) off the surface", t.name, d, 100.0 * d / diag);
        let mut warnings = Vec::new();
        if 2 * off.len() > target_landmarks.len() {
            return Err(format!(
                "{}: {} of {} landmarks lie off the target surface {} (e.g. {}): this landmark file is for another mesh",
                files.target_landmarks.display(),
                off.len(),
                target_landmarks.len(),
                files.target.display(),
                describe(&off[0])
            ));
        }
        for o in &off {
            warnings.push(format!("{}: landmark {}", files.target_landmarks.display(), describe(o)));
        }
        let figures = ReportFigures::from_report(&report);
        let mut scene = Scene {
            fitted_loaded: fitted.positions.clone(),
            files,
            source,
            target,
            fitted,
            source_landmarks,
            target_landmarks,
            tps_loaded: Vec::new(),
            target_bvh,
            report,
            figures,
            view: ViewOptions::default(),
            selected: None,
            geometry_version: 0,
            undo: Vec::new(),
            redo: Vec::new(),
            dirty: false,
            warnings,
        };
        scene.tps_loaded = scene.landmark_warp()?;
        Ok(scene)
    }

    /// Source landmark positions (rest frame).
    pub fn source_landmark_points(&self) -> Vec<DVec3> {
        self.source_landmarks.iter().map(|l| self.source.positions[l.vertex as usize]).collect()
    }

    /// Where the fitted mesh's landmark vertices are.
    pub fn fitted_landmark_points(&self) -> Vec<DVec3> {
        self.source_landmarks.iter().map(|l| self.fitted.positions[l.vertex as usize]).collect()
    }

    /// The source warped by the TPS through the current landmarks.
    fn landmark_warp(&self) -> Result<Vec<DVec3>, String> {
        let dst: Vec<DVec3> = self.target_landmarks.iter().map(TargetLandmark::point).collect();
        let tps = Tps::fit(&self.source_landmark_points(), &dst, 0.0).map_err(|e| e.to_string())?;
        Ok(tps.warp(&self.source.positions))
    }

    /// Re-warps the fitted mesh after a landmark change: the loaded fitted mesh plus the change
    /// of the landmark TPS (`fitted = loaded + TPS_now(source) − TPS_loaded(source)`), so the
    /// dense refinement's detail is kept and the mesh follows the landmarks live.
    pub fn rewarp(&mut self) -> Result<(), String> {
        let now = self.landmark_warp()?;
        self.fitted.positions = self.fitted_loaded.iter().zip(now.iter().zip(&self.tps_loaded)).map(|(&f, (&n, &l))| f + (n - l)).collect();
        self.geometry_version += 1;
        Ok(())
    }

    /// Starts an edit: remembers the current landmarks for undo. Call once per drag.
    pub fn begin_edit(&mut self) {
        self.undo.push(self.target_landmarks.clone());
        self.redo.clear();
    }

    /// Moves landmark `i` onto the target surface at `hit` (a ray hit on [`Scene::target_bvh`])
    /// and re-warps. A position the TPS cannot use (two landmarks at one place) is refused and
    /// the landmark stays where it was.
    pub fn move_landmark(&mut self, i: usize, hit: &fr_core::bvh::RayHit) -> Result<(), String> {
        let Some(old) = self.target_landmarks.get(i).cloned() else {
            return Err(format!("no landmark {i}"));
        };
        let l = &mut self.target_landmarks[i];
        l.position = hit.point.to_array();
        l.triangle = Some(hit.triangle);
        l.barycentric = Some(hit.barycentric.to_array());
        if let Err(e) = self.rewarp() {
            self.target_landmarks[i] = old;
            return Err(e);
        }
        self.dirty = true;
        Ok(())
    }

    /// Undoes the last edit. False when there is none.
    pub fn undo(&mut self) -> bool {
        match self.undo.pop() {
            Some(s) => {
                let now = std::mem::replace(&mut self.target_landmarks, s);
                self.redo.push(now);
                self.dirty = true;
                let _ = self.rewarp();
                true
            }
            None => false,
        }
    }

    /// Redoes the last undone edit. False when there is none.
    pub fn redo(&mut self) -> bool {
        match self.redo.pop() {
            Some(s) => {
                let now = std::mem::replace(&mut self.target_landmarks, s);
                self.undo.push(now);
                self.dirty = true;
                let _ = self.rewarp();
                true
            }
            None => false,
        }
    }

    /// Whether undo / redo have something to do.
    pub fn can_undo(&self) -> bool {
        !self.undo.is_empty()
    }
    /// See [`Scene::can_undo`].
    pub fn can_redo(&self) -> bool {
        !self.redo.is_empty()
    }

    /// Saves the current target landmarks (same JSON as the CLI) to `path`, atomically.
    pub fn save_landmarks(&mut self, path: &Path) -> Result<(), String> {
        fr_core::io::write_target_landmarks(path, &self.target_landmarks).map_err(|e| e.to_string())?;
        self.dirty = false;
        Ok(())
    }

    /// Saves the landmarks to `path` and the re-warped fitted mesh beside it
    /// (`<stem>.obj`, e.g. `landmarks_corrected.obj`), both atomically. Returns the mesh path.
    pub fn save_edits(&mut self, path: &Path) -> Result<PathBuf, String> {
        let mesh_path = path.with_extension("obj");
        if mesh_path == self.files.fitted || mesh_path == self.files.source || mesh_path == self.files.target {
            return Err(format!("{}: would overwrite an input of the registration", mesh_path.display()));
        }
        fr_core::io::write_obj(&mesh_path, &self.fitted, None).map_err(|e| e.to_string())?;
        self.save_landmarks(path)?;
        Ok(mesh_path)
    }

    /// Bounds of what is visible (all meshes when none is), in world coordinates.
    pub fn visible_bounds(&self) -> fr_core::Aabb {
        let mut b = fr_core::Aabb::EMPTY;
        for layer in Layer::ALL {
            if self.view.layer(layer).visible {
                b = b.union(self.mesh(layer).bounds());
            }
        }
        if b.diagonal().is_nan() || b.diagonal() <= 0.0 {
            b = self.target.bounds().union(self.fitted.bounds());
        }
        b
    }

    /// The mesh of a layer.
    pub fn mesh(&self, layer: Layer) -> &Mesh {
        match layer {
            Layer::Source => &self.source,
            Layer::Target => &self.target,
            Layer::Fitted => &self.fitted,
        }
    }
}
