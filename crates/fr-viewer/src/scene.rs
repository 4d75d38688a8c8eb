//! The viewer's state, independent of any window or GPU: the loaded registration (source,
//! target and fitted meshes, landmarks, report figures), what is shown, and the landmark edits
//! with their undo history and the live TPS re-warp.
//!
//! Everything a bad file can reach returns `Err(String)` (shown in the window); nothing here
//! panics on input.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, TryRecvError};

use fr_core::Mesh;
use fr_core::bvh::Bvh;
use fr_core::landmarks::{SourceLandmark, TargetLandmark};
use fr_core::pipeline::{InputNames, RegisterInput, RegisterParams};
use fr_core::tps::Tps;
use glam::DVec3;
use serde_json::Value;

use crate::animation::Animation;
use crate::heatmap::Heatmap;
use crate::quality::VertexQuality;
use crate::worker::Worker;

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

/// How the meshes are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Shading {
    /// Each layer in its own colour, smooth-shaded.
    #[default]
    Smooth,
    /// The scan's texture on the target, the synthesized texture on the fitted model (layers
    /// without a texture fall back to their colour).
    Textured,
    /// The fitted mesh coloured by its distance to the target surface (see [`crate::heatmap`]).
    Heatmap,
    /// The fitted mesh coloured by the registration's per-vertex confidence (`quality.json`,
    /// see [`crate::quality`]).
    Confidence,
    /// The fitted mesh coloured by provenance: fitted, filled or rejected (`quality.json`).
    Provenance,
}

impl Shading {
    /// All modes, in UI order.
    pub const ALL: [Shading; 5] = [Shading::Smooth, Shading::Textured, Shading::Heatmap, Shading::Confidence, Shading::Provenance];

    /// Label in the UI.
    pub fn label(self) -> &'static str {
        match self {
            Shading::Smooth => "Smooth",
            Shading::Textured => "Textured",
            Shading::Heatmap => "Error heatmap",
            Shading::Confidence => "Confidence",
            Shading::Provenance => "Provenance",
        }
    }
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
    /// Colouring.
    pub shading: Shading,
    /// Distance shown fully red in the heatmap, relative to the target diagonal; `None`: set
    /// from the first heatmap (its 95th percentile, rounded up to 1, 2 or 5 × 10ⁿ).
    pub heat_range_rel: Option<f64>,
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
            shading: Shading::Smooth,
            heat_range_rel: None,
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

/// File name of the autosaved corrected landmarks, in the registration folder.
pub const AUTOSAVE_NAME: &str = "landmarks_corrected.autosave.json";
/// Default file name of the saved corrected landmarks, in the registration folder.
pub const CORRECTED_NAME: &str = "landmarks_corrected.json";

/// A dense-refinement re-run in a worker thread (see [`Scene::start_refinement`]).
pub struct RefineJob {
    /// The landmark state it runs for ([`Scene::landmarks_version`] when started).
    pub landmarks_version: u64,
    /// The worker running it (its stage: `alignment…`, `refine done`, …).
    pub worker: Worker<fr_core::pipeline::Registration>,
}

/// How the last refinement re-run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RefineOutcome {
    /// Swapped in: wall time (s) and the new surface error median (relative to D).
    Done { seconds: f64, median_rel: f64 },
    /// The landmarks changed while it ran; its result was dropped.
    Discarded,
    /// It failed.
    Failed(String),
}

/// Landmarks offered for restoring on opening (an autosave of an earlier session, or saved
/// corrections), when they differ from the registration's.
#[derive(Debug, Clone, PartialEq)]
pub struct OfferedLandmarks {
    /// Where they were read.
    pub path: PathBuf,
    /// Whether this is the autosave (else: saved corrections).
    pub autosave: bool,
    /// The landmarks, in the source's order.
    pub landmarks: Vec<TargetLandmark>,
}

/// A loaded registration with its view state and edits.
pub struct Scene {
    /// Unique per loaded scene in this process (the renderer re-uploads on a new one).
    pub id: u64,
    /// Where it came from.
    pub files: RegistrationFiles,
    /// The clean source face.
    pub source: Mesh,
    /// The scan.
    pub target: Mesh,
    /// The fitted source, as currently edited (re-warped when landmarks move, replaced when a
    /// refinement re-run finishes).
    pub fitted: Mesh,
    /// The fitted source the live re-warp starts from: as loaded, or the last refinement re-run.
    fitted_base: Vec<DVec3>,
    /// Source landmarks (vertex ids).
    pub source_landmarks: Vec<SourceLandmark>,
    /// Target landmarks, as currently edited; index `i` pairs with `source_landmarks[i]`.
    pub target_landmarks: Vec<TargetLandmark>,
    /// TPS rest source → the target landmarks `fitted_base` was made with, and its warp of the source.
    tps_base: Vec<DVec3>,
    /// BVH over the target, for picking and the heatmap (shared with worker threads).
    pub target_bvh: Arc<Bvh>,
    /// Texture images per layer ([`Layer::index`]): the scan's, the synthesized one.
    pub textures: [Option<Arc<image::RgbaImage>>; 3],
    /// The fitted mesh's texture file (named by the saved OBJ's material), if it is a file.
    fitted_texture_file: Option<PathBuf>,
    /// The report.
    pub report: Value,
    /// Its figures (replaced by a refinement re-run's).
    pub figures: ReportFigures,
    /// What is shown.
    pub view: ViewOptions,
    /// Selected landmark (index into the landmark lists).
    pub selected: Option<usize>,
    /// Bumped whenever a mesh's positions change (the renderer re-uploads).
    pub geometry_version: u64,
    /// Bumped whenever the target landmarks change.
    pub landmarks_version: u64,
    undo: Vec<Snapshot>,
    redo: Vec<Snapshot>,
    /// Landmarks changed since loading or the last save.
    pub dirty: bool,
    /// Things worth knowing that did not prevent loading (a landmark off the scan, …).
    pub warnings: Vec<String>,
    /// The last heatmap computed.
    pub heatmap: Option<Heatmap>,
    heat_job: Option<(u64, Receiver<Heatmap>)>,
    /// The refinement re-run in flight, if any.
    pub refine_job: Option<RefineJob>,
    /// How the last re-run ended.
    pub refine_outcome: Option<RefineOutcome>,
    /// Landmarks found on opening that the user may restore.
    pub offered: Option<OfferedLandmarks>,
    /// Retargeted animation found in the folder.
    pub animation: Option<Animation>,
    /// Per-vertex provenance and confidence (`quality.json`; recomputed by a refinement re-run),
    /// `None` for a registration without it.
    pub quality: Option<VertexQuality>,
    /// How far the scan pokes out of the fitted layer where they coincide (target units,
    /// [`crate::quality::layer_gap`]): the renderer's least pull of the fitted layer. Measured
    /// on loading and after a refinement re-run.
    pub layer_gap_abs: f64,
    /// BVH over the fitted layer as displayed, for hovering (built on demand per geometry version).
    fitted_bvh: Option<(u64, Arc<Bvh>)>,
    /// Animation time shown (s); `None`: the rest pose.
    pub anim_time: Option<f64>,
    /// Fitted positions shown while an animation frame is shown.
    anim_positions: Option<Vec<DVec3>>,
}

/// Farthest a target landmark may lie from the target surface, relative to the target diagonal;
/// when more than half lie farther, the landmark file is taken to belong to another mesh.
pub const MAX_LANDMARK_OFF_SURFACE: f64 = 0.05;

/// Reads a target-landmark file and orders it like `source` (matched by name).
fn landmarks_in_source_order(path: &Path, source: &[SourceLandmark], source_path: &Path) -> Result<Vec<TargetLandmark>, String> {
    let loaded = fr_core::io::read_target_landmarks(path).map_err(|e| e.to_string())?;
    source
        .iter()
        .map(|s| {
            loaded.iter().find(|t| t.name == s.name).cloned().ok_or_else(|| {
                format!(
                    "{}: no landmark `{}`, which the source landmarks {} have (is this landmark file for another mesh?)",
                    path.display(),
                    s.name,
                    source_path.display()
                )
            })
        })
        .collect()
}

impl Scene {
    /// Loads a registration folder. Errors name the file and say what is wrong.
    pub fn load(dir: &Path) -> Result<Scene, String> {
        let (files, report) = RegistrationFiles::find(dir)?;
        let limits = fr_core::io::Limits::default();
        let mesh = |p: &Path| fr_core::io::read_mesh(p, &limits).map_err(|e| e.to_string());
        let source = mesh(&files.source)?;
        let target = mesh(&files.target)?;
        let mut fitted = mesh(&files.fitted)?;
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
        // One target landmark per source landmark, in the source's order, matched by name.
        let target_landmarks = landmarks_in_source_order(&files.target_landmarks, &source_landmarks, &files.source_landmarks)?;
        let target_bvh = Arc::new(Bvh::from_mesh(&target));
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
        // Textures: a missing or corrupt image only warns (the layer is drawn in its colour).
        if fitted.uv.is_none() {
            fitted.uv = source.uv.clone();
        }
        let synthesized = files.dir.join("texture.png");
        let fitted_texture = fitted.texture.clone().or_else(|| synthesized.is_file().then_some(fr_core::TextureRef::File(synthesized)));
        let fitted_texture_file = match &fitted_texture {
            Some(fr_core::TextureRef::File(p)) => Some(p.clone()),
            _ => None,
        };
        let mut textures: [Option<Arc<image::RgbaImage>>; 3] = [None, None, None];
        for (layer, mesh, tex) in [(Layer::Target, &target, target.texture.clone()), (Layer::Fitted, &fitted, fitted_texture)] {
            let Some(tex) = tex else { continue };
            if mesh.uv.is_none() {
                warnings.push(format!("{}: has a texture but no texture coordinates; drawn untextured", layer.label()));
                continue;
            }
            match fr_core::io::load_texture(&tex, &limits) {
                Ok(img) => textures[layer.index()] = Some(Arc::new(img)),
                Err(e) => warnings.push(format!("{} texture not shown: {e}", layer.label())),
            }
        }
        let figures = ReportFigures::from_report(&report);
        let offered = Self::find_offered(&files, &source_landmarks, &target_landmarks, &mut warnings);
        let animation = match crate::animation::find(&files.dir, fitted.positions.len()) {
            Ok(a) => a,
            Err(e) => {
                warnings.push(e);
                None
            }
        };
        let quality = fr_core::io::output::read_quality(&files.dir, fitted.positions.len()).unwrap_or_else(|e| {
            warnings.push(format!("confidence and provenance not shown: {e}"));
            None
        });
        let layer_gap_abs = crate::quality::layer_gap(&fitted, &fitted.positions, &target);
        let mut view = ViewOptions::default();
        if textures.iter().any(Option::is_some) {
            view.shading = Shading::Textured;
        }
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let mut scene = Scene {
            id: NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            fitted_base: fitted.positions.clone(),
            files,
            source,
            target,
            fitted,
            source_landmarks,
            target_landmarks,
            tps_base: Vec::new(),
            target_bvh,
            textures,
            fitted_texture_file,
            report,
            figures,
            view,
            selected: None,
            geometry_version: 0,
            landmarks_version: 0,
            undo: Vec::new(),
            redo: Vec::new(),
            dirty: false,
            warnings,
            heatmap: None,
            heat_job: None,
            refine_job: None,
            refine_outcome: None,
            offered,
            animation,
            anim_time: None,
            anim_positions: None,
            quality,
            layer_gap_abs,
            fitted_bvh: None,
        };
        scene.tps_base = scene.landmark_warp()?;
        Ok(scene)
    }

    /// An autosave from an earlier session, else saved corrections, when they differ from the
    /// registration's landmarks. Unreadable files only warn.
    fn find_offered(files: &RegistrationFiles, source: &[SourceLandmark], loaded: &[TargetLandmark], warnings: &mut Vec<String>) -> Option<OfferedLandmarks> {
        for (name, autosave) in [(AUTOSAVE_NAME, true), (CORRECTED_NAME, false)] {
            let path = files.dir.join(name);
            if !path.is_file() {
                continue;
            }
            match landmarks_in_source_order(&path, source, &files.source_landmarks) {
                Ok(l) if l != loaded => return Some(OfferedLandmarks { path, autosave, landmarks: l }),
                Ok(_) => {}
                Err(e) => warnings.push(format!("not offered for restoring: {e}")),
            }
        }
        None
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

    /// Re-warps the fitted mesh after a landmark change: the base fitted mesh (as loaded, or the
    /// last refinement re-run) plus the change of the landmark TPS
    /// (`fitted = base + TPS_now(source) − TPS_base(source)`), so the dense refinement's detail
    /// is kept and the mesh follows the landmarks live.
    pub fn rewarp(&mut self) -> Result<(), String> {
        let now = self.landmark_warp()?;
        self.fitted.positions = self.fitted_base.iter().zip(now.iter().zip(&self.tps_base)).map(|(&f, (&n, &l))| f + (n - l)).collect();
        self.geometry_changed();
        Ok(())
    }

    fn geometry_changed(&mut self) {
        self.geometry_version += 1;
        if let Some(t) = self.anim_time {
            self.set_anim_time(Some(t));
        }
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
        self.landmarks_version += 1;
        Ok(())
    }

    /// Undoes the last edit. False when there is none.
    pub fn undo(&mut self) -> bool {
        match self.undo.pop() {
            Some(s) => {
                let now = std::mem::replace(&mut self.target_landmarks, s);
                self.redo.push(now);
                self.dirty = true;
                self.landmarks_version += 1;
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
                self.landmarks_version += 1;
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
        // Saved: the autosave has nothing more to keep.
        let autosave = self.autosave_path();
        if autosave.is_file() && autosave != path {
            let _ = std::fs::remove_file(&autosave);
        }
        Ok(())
    }

    /// Where the autosave goes: `DIR/landmarks_corrected.autosave.json`.
    pub fn autosave_path(&self) -> PathBuf {
        self.files.dir.join(AUTOSAVE_NAME)
    }

    /// Writes the current landmarks to [`Scene::autosave_path`] (atomically) when they have
    /// unsaved changes; the app calls this after every finished edit. Returns whether it wrote.
    pub fn autosave(&mut self) -> Result<bool, String> {
        if !self.dirty {
            return Ok(false);
        }
        let p = self.autosave_path();
        fr_core::io::write_target_landmarks(&p, &self.target_landmarks).map_err(|e| format!("autosave failed: {e}"))?;
        Ok(true)
    }

    /// Takes the offered landmarks (an autosave or saved corrections) as an edit: undoable,
    /// re-warped, unsaved (for an autosave). False when nothing was offered.
    pub fn restore_offered(&mut self) -> Result<bool, String> {
        let Some(o) = self.offered.take() else { return Ok(false) };
        self.begin_edit();
        let old = std::mem::replace(&mut self.target_landmarks, o.landmarks);
        if let Err(e) = self.rewarp() {
            self.target_landmarks = old;
            self.undo.pop();
            return Err(format!("{}: {e}", o.path.display()));
        }
        self.landmarks_version += 1;
        self.dirty = o.autosave;
        Ok(true)
    }

    /// Declines the offered landmarks; an autosave is deleted.
    pub fn discard_offered(&mut self) {
        if let Some(o) = self.offered.take()
            && o.autosave
        {
            let _ = std::fs::remove_file(&o.path);
        }
    }

    /// The parameters the registration ran with (the report's `registration.params`), for the
    /// re-run; the CLI reads the same JSON with `--config`.
    pub fn register_params(&self) -> Result<RegisterParams, String> {
        let v = &self.report["registration"]["params"];
        if v.is_null() {
            return Err(format!("{}: no `registration.params`; cannot re-run the refinement", self.files.report.display()));
        }
        serde_json::from_value(v.clone()).map_err(|e| format!("{}: `registration.params`: {e}", self.files.report.display()))
    }

    /// Re-runs the registration (fr-core's `pipeline::register`, the report's parameters, the
    /// current target landmarks as given landmarks, [`as_saved`]: what `fr register
    /// --tgt-landmarks SAVED.json --config PARAMS.json` does with the saved landmarks) in
    /// a worker thread. A run already in flight is abandoned (its result will not be used). The
    /// result is swapped in by [`Scene::poll`] if the landmarks did not change meanwhile.
    pub fn start_refinement(&mut self) -> Result<(), String> {
        let params = self.register_params()?;
        let (source, target, sl, tl) = (self.source.clone(), self.target.clone(), self.source_landmarks.clone(), as_saved(&self.target_landmarks));
        let names = InputNames {
            source: self.files.source.display().to_string(),
            source_landmarks: self.files.source_landmarks.display().to_string(),
            target: self.files.target.display().to_string(),
            target_landmarks: Some("landmarks edited in fr-viewer".into()),
        };
        let worker = Worker::start("refinement", "starting", move |progress| {
            let input = RegisterInput { source: &source, source_landmarks: &sl, target: &target, target_landmarks: Some(&tl), names };
            let basis = fr_core::io::job::default_basis(params.mode, &source, &sl).map_err(|e| e.to_string())?;
            fr_core::pipeline::register_with_basis(&input, (!basis.is_empty()).then_some(&basis), &params, Some(progress)).map_err(|e| e.to_string())
        })?;
        self.refine_job = Some(RefineJob { landmarks_version: self.landmarks_version, worker });
        Ok(())
    }

    /// Starts a heatmap computation for the current geometry in a worker thread, unless one is
    /// in flight (when it lands and is stale, [`Scene::poll`] starts the next).
    fn start_heatmap(&mut self) {
        if self.heat_job.is_some() {
            return;
        }
        let positions = self.display_positions(Layer::Fitted).to_vec();
        let bvh = self.target_bvh.clone();
        let version = self.geometry_version;
        let (tx, rx) = std::sync::mpsc::channel();
        let spawned = std::thread::Builder::new().name("fr-viewer heatmap".into()).spawn(move || {
            let _ = tx.send(Heatmap::compute(&positions, &bvh, version));
        });
        if spawned.is_ok() {
            self.heat_job = Some((version, rx));
        }
    }

    /// Whether the heatmap is missing or older than the geometry.
    pub fn heatmap_stale(&self) -> bool {
        self.heatmap.as_ref().is_none_or(|h| h.geometry_version != self.geometry_version)
    }

    /// Collects finished background work (call every frame): swaps in a refinement re-run whose
    /// landmarks are still current (else drops it), installs a landed heatmap, and starts a
    /// heatmap when the heatmap view needs one. Returns whether anything changed or is still
    /// running (the app then asks for another frame).
    pub fn poll(&mut self) -> bool {
        let mut busy = false;
        if let Some(job) = &self.refine_job {
            busy = true;
            if let Some(r) = job.worker.try_result() {
                let job = self.refine_job.take().expect("checked");
                self.finish_refinement(job, r);
            }
        }
        if let Some((_, rx)) = &self.heat_job {
            match rx.try_recv() {
                Ok(h) => {
                    self.heat_job = None;
                    if self.view.heat_range_rel.is_none() && h.p95_abs.is_finite() && h.p95_abs > 0.0 {
                        self.view.heat_range_rel = Some(nice_ceil(h.p95_abs / self.target_diagonal()));
                    }
                    self.heatmap = Some(h);
                    busy = true;
                }
                Err(TryRecvError::Empty) => busy = true,
                Err(TryRecvError::Disconnected) => self.heat_job = None,
            }
        }
        if self.view.shading == Shading::Heatmap && self.heatmap_stale() {
            self.start_heatmap();
            busy = true;
        }
        busy
    }

    /// Blocks until the background work in flight is done and collected (tests, scripts).
    pub fn wait_background(&mut self) {
        while self.refine_job.is_some() || self.heat_job.is_some() || (self.view.shading == Shading::Heatmap && self.heatmap_stale()) {
            self.poll();
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
    }

    fn finish_refinement(&mut self, job: RefineJob, r: Result<fr_core::pipeline::Registration, String>) {
        let reg = match r {
            Ok(reg) => reg,
            Err(e) => {
                self.refine_outcome = Some(RefineOutcome::Failed(e));
                return;
            }
        };
        if job.landmarks_version != self.landmarks_version || reg.fitted.positions.len() != self.fitted.positions.len() {
            self.refine_outcome = Some(RefineOutcome::Discarded);
            return;
        }
        // The re-run's own quality (the same computation as `fr register`'s quality.json).
        self.quality = Some(crate::quality::of_registration(&reg.quality));
        self.layer_gap_abs = crate::quality::layer_gap(&self.fitted, &reg.fitted.positions, &self.target);
        self.fitted_base = reg.fitted.positions.clone();
        self.fitted.positions = reg.fitted.positions;
        self.tps_base = match self.landmark_warp() {
            Ok(w) => w,
            Err(e) => {
                self.refine_outcome = Some(RefineOutcome::Failed(e));
                return;
            }
        };
        let seconds = job.worker.started.elapsed().as_secs_f64();
        let report = serde_json::to_value(&reg.report).unwrap_or(Value::Null);
        self.figures = ReportFigures::from_report(&serde_json::json!({"registration": report, "total_seconds": seconds}));
        self.refine_outcome = Some(RefineOutcome::Done { seconds, median_rel: reg.report.surface_error.median });
        self.geometry_changed();
    }

    /// The fitted vertex under the ray `origin + t·dir` (t ≥ 0) on the fitted layer as displayed:
    /// the corner nearest the hit of the first triangle hit.
    pub fn fitted_vertex_at(&mut self, origin: DVec3, dir: DVec3) -> Option<usize> {
        if self.fitted_bvh.as_ref().is_none_or(|(v, _)| *v != self.geometry_version) {
            let bvh = Bvh::new(self.display_positions(Layer::Fitted), &self.fitted.triangles);
            self.fitted_bvh = Some((self.geometry_version, Arc::new(bvh)));
        }
        let (_, bvh) = self.fitted_bvh.as_ref()?;
        let hit = bvh.ray_hit(origin, dir, 0.0, f64::INFINITY)?;
        let tri = self.fitted.triangles.get(hit.triangle as usize)?;
        let b = hit.barycentric.to_array();
        let k = (0..3).max_by(|&i, &j| b[i].total_cmp(&b[j]))?;
        Some(tri[k] as usize)
    }

    /// The heatmap's full-red distance in target units (the view's relative range × D).
    pub fn heat_range_abs(&self) -> Option<f64> {
        self.view.heat_range_rel.map(|r| r * self.target_diagonal()).filter(|r| r.is_finite() && *r > 0.0)
    }

    /// Target bounding-box diagonal D (the unit of relative figures).
    pub fn target_diagonal(&self) -> f64 {
        self.target.bounds().diagonal()
    }

    /// Positions drawn for a layer: the fitted mesh posed by the animation frame when one is shown.
    pub fn display_positions(&self, layer: Layer) -> &[DVec3] {
        match (layer, &self.anim_positions) {
            (Layer::Fitted, Some(p)) => p,
            _ => &self.mesh(layer).positions,
        }
    }

    /// Shows the animation at time `t` (s; clamped to the clip), or the rest pose for `None`.
    pub fn set_anim_time(&mut self, t: Option<f64>) {
        match (t, &self.animation) {
            (Some(t), Some(a)) => {
                let t = t.clamp(0.0, a.duration());
                self.anim_positions = Some(a.pose(&self.fitted.positions, t));
                self.anim_time = Some(t);
            }
            _ => {
                self.anim_positions = None;
                self.anim_time = None;
            }
        }
        self.geometry_version += 1;
    }

    /// Saves the landmarks to `path` and the re-warped fitted mesh beside it
    /// (`<stem>.obj`, e.g. `landmarks_corrected.obj`), both atomically. Returns the mesh path.
    pub fn save_edits(&mut self, path: &Path) -> Result<PathBuf, String> {
        let mesh_path = path.with_extension("obj");
        if mesh_path == self.files.fitted || mesh_path == self.files.source || mesh_path == self.files.target {
            return Err(format!("{}: would overwrite an input of the registration", mesh_path.display()));
        }
        // Textured: the OBJ names the fitted texture through `<stem>.mtl` (relative when beside it).
        let material = self.fitted_texture_file.as_ref().filter(|_| self.fitted.uv.is_some()).map(|t| {
            let beside = t.parent() == mesh_path.parent()
                || (t.parent().is_some_and(|p| p.as_os_str().is_empty()) && mesh_path.parent().is_some_and(|p| p.as_os_str().is_empty()));
            let name = if beside { t.file_name().map(|n| n.to_string_lossy().into_owned()) } else { None };
            fr_core::io::ObjMaterial { name: "fitted_face".into(), texture_file: Some(name.unwrap_or_else(|| t.display().to_string())) }
        });
        if material.is_some() && mesh_path.with_extension("mtl").file_name().is_some_and(|n| n == "registered.mtl") {
            return Err(format!("{}: would overwrite registered.mtl", mesh_path.display()));
        }
        fr_core::io::write_obj(&mesh_path, &self.fitted, material.as_ref()).map_err(|e| e.to_string())?;
        self.save_landmarks(path)?;
        Ok(mesh_path)
    }

    /// Bounds of what is visible (all meshes when none is), in world coordinates.
    pub fn visible_bounds(&self) -> fr_core::Aabb {
        let mut b = fr_core::Aabb::EMPTY;
        for layer in Layer::ALL {
            if self.view.layer(layer).visible {
                b = b.union(fr_core::Aabb::from_points(self.display_positions(layer)));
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

/// Smallest 1, 2 or 5 × 10ⁿ at or above `x` (> 0).
pub fn nice_ceil(x: f64) -> f64 {
    let e = 10f64.powf(x.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * e).find(|&v| v >= x * (1.0 - 1e-12)).unwrap_or(10.0 * e)
}

/// The landmarks as `fr register --tgt-landmarks` reads them back from the JSON the viewer saves:
/// serde_json's decimal parsing is not always exact to the last bit, so the re-run uses these,
/// not the in-memory values, to give the CLI's result for the saved file.
pub fn as_saved(landmarks: &[TargetLandmark]) -> Vec<TargetLandmark> {
    serde_json::to_string(landmarks).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_else(|| landmarks.to_vec())
}
