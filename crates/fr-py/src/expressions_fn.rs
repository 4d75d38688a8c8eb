//! `fr.expressions`: a person's own blendshapes from an expression session (`fr expressions`).

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use fr_core::io::{self, job, output, session};
use fr_core::job::{NeutralInput, ReusedNeutral, SessionInputs, SessionResult};
use fr_core::pipeline::{Mode, RegisterParams};
use fr_core::track::{SessionScan, TrackParams};
use glam::DVec3;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{LandmarkArg, MeshArg, PyMesh, Registration, bad, job_inputs, landmark_arg, load_mesh, mesh_arg, raise, rows3};

/// The result of `fr.expressions`.
#[pyclass(module = "fr._fr", frozen)]
pub struct Expressions {
    inputs: SessionInputs,
    result: SessionResult,
    /// `report.json`, as written by `save`.
    report_json: Vec<u8>,
}

fn stack<'py>(py: Python<'py>, fields: Vec<&[DVec3]>, n: usize) -> Bound<'py, PyArray3<f64>> {
    let flat: Vec<f64> = fields.iter().flat_map(|f| rows3(f)).collect();
    Array3::from_shape_vec((fields.len(), n, 3), flat).expect("k×n×3").into_pyarray(py)
}

#[pymethods]
impl Expressions {
    /// The fitted neutral's vertices, float64 (N, 3) (the source's vertex order).
    #[getter]
    fn neutral<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let p = &self.result.fitted.positions;
        Array2::from_shape_vec((p.len(), 3), rows3(p)).expect("n×3").into_pyarray(py)
    }

    /// The fitted neutral as an `fr.Mesh` (the source's faces and UVs).
    #[getter]
    fn mesh(&self) -> PyMesh {
        let texture = self.result.registration.as_ref().and_then(|r| r.images.as_ref()).map(|s| Arc::new(s.image.clone()));
        PyMesh { mesh: Arc::new(self.result.fitted.clone()), texture }
    }

    /// Names of the tracked scans (the morph targets), in the given order.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.result.tracking.targets.iter().map(|(n, _)| n.clone()).collect()
    }

    /// Each tracked scan's expression as a displacement of the fitted neutral, float64 (K, N, 3),
    /// in the neutral scan's frame with the head motion removed (the morph targets).
    #[getter]
    fn deltas<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        let t = &self.result.tracking.targets;
        stack(py, t.iter().map(|(_, t)| t.displacement.as_slice()).collect(), self.result.fitted.positions.len())
    }

    /// Each tracked scan's fit in its own scan's frame, float64 (K, N, 3) (NAME/registered.obj).
    #[getter]
    fn fits<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        let t = &self.result.tracking.targets;
        stack(py, t.iter().map(|(_, t)| t.positions.as_slice()).collect(), self.result.fitted.positions.len())
    }

    /// `report.json` as JSON text.
    #[getter]
    fn report_json(&self) -> String {
        String::from_utf8_lossy(&self.report_json).into_owned()
    }

    /// Writes the folder `fr expressions --out DIR` writes.
    fn save(&self, py: Python<'_>, dir: PathBuf) -> PyResult<()> {
        py.detach(|| -> fr_core::Result<()> {
            session::write_session_files(&dir, &self.inputs, &self.result)?;
            io::write_atomic(dir.join(output::REPORT), &self.report_json)
        })
        .map_err(|e| raise(py, &e))
    }
}

/// What `registered` is: a folder `fr register` wrote, or an `fr.Registration`.
enum Reuse {
    Folder(PathBuf),
    Fit { fitted: fr_core::Mesh, report: Vec<u8>, texture: Option<image::RgbaImage> },
}

/// `fr.expressions`: see `python/fr/__init__.py`.
#[pyfunction]
#[pyo3(signature = (src, src_landmarks, neutral, scans, registered=None, params=None, texture=false, texture_size=2048, texture_padding=16, allow_missing_texture=false, src_basis=None))]
#[allow(clippy::too_many_arguments)]
pub fn expressions<'py>(
    py: Python<'py>,
    src: &Bound<'py, PyAny>,
    src_landmarks: &Bound<'py, PyAny>,
    neutral: &Bound<'py, PyAny>,
    scans: Vec<(String, Bound<'py, PyAny>)>,
    registered: Option<&Bound<'py, PyAny>>,
    params: Option<&Bound<'py, PyDict>>,
    texture: bool,
    texture_size: u32,
    texture_padding: u32,
    allow_missing_texture: bool,
    src_basis: Option<PathBuf>,
) -> PyResult<Expressions> {
    let started = Instant::now();
    let src = mesh_arg(py, src, "src")?;
    let slm = landmark_arg(py, src_landmarks, "src_landmarks", "vertex")?;
    let neutral = mesh_arg(py, neutral, "neutral")?;
    if scans.is_empty() {
        return Err(bad(py, "scans", "no expression scan given"));
    }
    let mut seen = BTreeSet::new();
    let mut scan_args = Vec::with_capacity(scans.len());
    for (name, obj) in &scans {
        if let Err(why) = fr_core::track::check_scan_name(name) {
            return Err(bad(py, "scans", format!("{name:?}: {why}")));
        }
        if !seen.insert(name.clone()) {
            return Err(bad(py, "scans", format!("the name {name:?} is given twice")));
        }
        let arg = mesh_arg(py, obj, &format!("scans['{name}']"))?;
        if let MeshArg::File(p) = &arg
            && !p.is_file()
        {
            return Err(bad(py, "scans", format!("{name}={}: file not found", p.display())));
        }
        scan_args.push((name.clone(), arg));
    }
    let reuse = match registered {
        None => None,
        Some(r) => Some(match r.cast::<Registration>() {
            Ok(reg) => {
                let reg = reg.get();
                let texture = reg.result.images.as_ref().map(|s| s.image.clone());
                Reuse::Fit { fitted: reg.result.registration.fitted.clone(), report: reg.report_json.clone(), texture }
            }
            Err(_) => {
                let dir: PathBuf = r.extract().map_err(|_| bad(py, "registered", "expected an `fr register` output folder or an fr.Registration"))?;
                if !dir.join(output::REGISTERED_OBJ).is_file() {
                    return Err(bad(py, "registered", format!("{}: not an `fr register` output folder (no registered.obj)", dir.display())));
                }
                Reuse::Folder(dir)
            }
        }),
    };
    let track_params: Option<TrackParams> = match params {
        Some(d) => {
            let json: String = py.import("json")?.call_method1("dumps", (d,)).map_err(|e| bad(py, "params", e))?.extract()?;
            let p: TrackParams = serde_json::from_str(&json).map_err(|e| bad(py, "params", e))?;
            p.check("params").map_err(|e| raise(py, &e))?;
            Some(p)
        }
        None => None,
    };
    if texture && (texture_size == 0 || texture_size > fr_core::texture::MAX_TEXTURE_SIZE) {
        return Err(bad(py, "texture_size", format!("{texture_size}: must be 1..={}", fr_core::texture::MAX_TEXTURE_SIZE)));
    }
    let tex = texture.then_some(job::TextureOptions { size: texture_size, padding: texture_padding, allow_missing: allow_missing_texture });
    let threads = rayon::current_num_threads();
    let done = py.detach(|| -> fr_core::Result<Expressions> {
        let (mut inputs, files) = session_inputs(&src, &slm, &neutral, &scan_args, reuse, tex, src_basis)?;
        if let Some(p) = track_params {
            inputs.params = p;
        }
        let result = fr_core::job::run_session(&inputs, None)?;
        if result.tracking.targets.is_empty() {
            let why = result.tracking.warnings().join("; ");
            return Err(fr_core::Error::numerical("tracking", format!("no expression scan was tracked: {why}")));
        }
        // The scans are not needed any more (the report and the folder come from the result).
        inputs.scans.clear();
        let run = output::RunInfo::new("expressions", files.arguments(), threads);
        let report = session::session_report(&inputs, &result, &run, session::SessionTimings { total: started.elapsed().as_secs_f64(), neutral_write: 0.0 })?;
        let report_json = io::json_bytes(&report, std::path::Path::new(output::REPORT))?;
        Ok(Expressions { inputs, result, report_json })
    });
    done.map_err(|e| raise(py, &e))
}

/// The session's inputs: read from files as the CLI reads them when every input is a file
/// (`io::session::read_session_inputs`, so results are the CLI's), else assembled from the
/// arrays. Also the files as the report names them (an array input by its argument's name).
fn session_inputs(
    src: &MeshArg,
    slm: &LandmarkArg,
    neutral: &MeshArg,
    scans: &[(String, MeshArg)],
    reuse: Option<Reuse>,
    texture: Option<job::TextureOptions>,
    src_basis: Option<PathBuf>,
) -> fr_core::Result<(SessionInputs, session::SessionFiles)> {
    let path = |m: &MeshArg, arg: &str| if let MeshArg::File(p) = m { p.clone() } else { PathBuf::from(arg) };
    let files = session::SessionFiles {
        src: path(src, "src"),
        src_landmarks: if let LandmarkArg::File(p) = slm { p.clone() } else { "src_landmarks".into() },
        neutral: path(neutral, "neutral"),
        registered: match &reuse {
            Some(Reuse::Folder(d)) => Some(d.clone()),
            Some(Reuse::Fit { .. }) => Some("registered".into()),
            None => None,
        },
        scans: scans.iter().map(|(n, m)| (n.clone(), path(m, &format!("scans['{n}']")))).collect(),
        src_basis: src_basis.clone(),
        config: None,
        texture,
    };
    let is_file = |m: &MeshArg| matches!(m, MeshArg::File(_));
    let all_files = is_file(src)
        && is_file(neutral)
        && matches!(slm, LandmarkArg::File(_))
        && scans.iter().all(|(_, m)| is_file(m))
        && !matches!(reuse, Some(Reuse::Fit { .. }));
    if all_files {
        return Ok((session::read_session_inputs(&files, None)?, files));
    }
    let t0 = Instant::now();
    let limits = io::Limits::default();
    // An array mesh's texture is its image; a file's, the image its material names.
    let image_of = |m: &MeshArg, mesh: &fr_core::Mesh| match m {
        MeshArg::Memory(_, t) => t.as_deref().cloned(),
        MeshArg::File(_) => session::scan_texture(mesh, &limits),
    };
    let (neutral_input, source, source_landmarks, image) = match reuse {
        None => {
            let params = RegisterParams { mode: Mode::Refined, ..Default::default() };
            let (job, _) = job_inputs(src, neutral, "neutral", slm, None, params, texture, true, false)?;
            let job = job.for_neutral();
            let image = image_of(neutral, &job.target);
            let (source, landmarks) = (job.source.clone(), job.source_landmarks.clone());
            (NeutralInput::Register(Box::new(job)), source, landmarks, image)
        }
        Some(reuse) => {
            let (source, _) = load_mesh(src)?;
            let landmarks = match slm {
                LandmarkArg::File(p) => io::read_source_landmarks(p)?,
                LandmarkArg::Json(v) => io::source_landmarks_from_json(v, std::path::Path::new("src_landmarks"))?,
            };
            let (scan, _) = load_mesh(neutral)?;
            let image = image_of(neutral, &scan);
            let fit = match reuse {
                Reuse::Folder(dir) => session::read_reused_neutral(&dir, scan, &source, texture.is_some())?,
                Reuse::Fit { fitted, report, texture: fit_texture } => {
                    let report = serde_json::from_slice(&report).unwrap_or(serde_json::Value::Null);
                    let texture_png = match (texture, fit_texture) {
                        (None, _) => None,
                        (Some(_), Some(t)) => Some(io::png_bytes(&t, std::path::Path::new(output::TEXTURE_PNG))?),
                        (Some(_), None) => return Err(fr_core::Error::input("registered", "texture=True needs a registration made with texture=True")),
                    };
                    if fitted.triangles != source.triangles {
                        return Err(fr_core::Error::input("registered", "not a registration of src (other triangles)"));
                    }
                    ReusedNeutral { fitted, report, scan, texture_png, read_seconds: 0.0 }
                }
            };
            (NeutralInput::Reuse(Box::new(fit)), source, landmarks, image)
        }
    };
    let (prior, prior_name, prior_source) = session::expression_prior(src_basis.as_deref(), &source, &source_landmarks)?;
    let mut session_scans = Vec::with_capacity(scans.len());
    for (name, m) in scans {
        session_scans.push(match m {
            MeshArg::File(p) => session::read_scan(name, p, &limits)?,
            MeshArg::Memory(mesh, image) => SessionScan {
                name: name.clone(),
                label: format!("scans['{name}']"),
                mesh: (**mesh).clone(),
                image: image.as_deref().cloned(),
                read_seconds: 0.0,
            },
        });
    }
    let inputs = SessionInputs {
        source,
        neutral: neutral_input,
        neutral_name: files.neutral.display().to_string(),
        neutral_image: image,
        scans: session_scans,
        prior: Some(prior),
        prior_name: Some(prior_name),
        prior_source,
        params: TrackParams::default(),
        read_seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((inputs, files))
}
