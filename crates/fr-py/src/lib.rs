//! `fr._fr`: the native half of the Python package `fr` (the pure-Python half, in
//! `python/fr/`, documents and wraps it).
//!
//! Every call checks its arrays (dtype, shape, C-contiguity, finiteness, index ranges) and
//! raises `BadInputError` naming the argument; the work runs with the GIL released. File inputs
//! go through the same fr-core functions as the `fr` command line, so results are bit-identical.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use fr_core::io::{self, batch, job, output};
use fr_core::job::{JobInputs, JobResult, TextureInput};
use fr_core::pipeline::{InputNames, Mode, RegisterParams};
use fr_core::{Mesh, UvChannel};
use glam::{DVec2, DVec3};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyArrayDescrMethods, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::PyDict;

create_exception!(_fr, FrError, PyException, "An fr operation failed (`.kind`, `.file` as the CLI's --json error).");
create_exception!(_fr, BadInputError, FrError, "Bad input: a file or argument fr refuses (`.kind`, `.file`, one-line message).");

/// An fr-core error as `BadInputError` (bad input) or `FrError` (runtime failure), with the
/// CLI's `kind` and `file`.
fn raise(py: Python<'_>, e: &fr_core::Error) -> PyErr {
    let msg = e.to_string();
    let err = if e.is_bad_input() { BadInputError::new_err(msg) } else { FrError::new_err(msg) };
    let v = err.value(py);
    let _ = v.setattr("kind", e.kind());
    let _ = v.setattr("file", e.subject());
    err
}

/// A `BadInputError` of kind `invalid_input` about argument `what`.
fn bad(py: Python<'_>, what: &str, message: impl std::fmt::Display) -> PyErr {
    raise(py, &fr_core::Error::input(what, message.to_string()))
}

/// A numpy array argument: checked dtype (`kind` letters, item size), shape (`cols` = width of
/// the last axis, `None` any) and C-contiguity; returns its shape.
pub(crate) fn check_array<'py>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    what: &str,
    dtype: Dtype,
    ndim: usize,
    cols: Option<&[usize]>,
) -> PyResult<Vec<usize>> {
    let Ok(a) = obj.cast::<PyUntypedArray>() else {
        return Err(bad(py, what, format!("expected a numpy array, got {}", obj.get_type().name()?)));
    };
    let dt = a.dtype();
    let ok = match dtype {
        Dtype::F64 => dt.kind() == b'f' && dt.itemsize() == 8,
        Dtype::U8 => dt.kind() == b'u' && dt.itemsize() == 1,
        Dtype::Int => matches!(dt.kind(), b'i' | b'u'),
    };
    if !ok {
        return Err(bad(py, what, format!("wrong dtype {} (expected {})", dt.str()?, dtype.name())));
    }
    let shape = a.shape().to_vec();
    let last_ok = cols.is_none_or(|c| shape.last().is_some_and(|l| c.contains(l)));
    if shape.len() != ndim || !last_ok {
        let want = match cols {
            Some(c) if ndim == 2 => format!("(N, {})", c.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" or ")),
            Some(c) => format!("(H, W, {})", c.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" or ")),
            None => format!("{ndim} dimensions"),
        };
        return Err(bad(py, what, format!("wrong shape {shape:?} (expected {want})")));
    }
    if !a.is_c_contiguous() {
        return Err(bad(py, what, "the array is not C-contiguous (pass numpy.ascontiguousarray(...))"));
    }
    Ok(shape)
}

/// The dtypes array arguments take.
#[derive(Clone, Copy)]
pub(crate) enum Dtype {
    F64,
    U8,
    /// Any integer dtype.
    Int,
}

impl Dtype {
    fn name(self) -> &'static str {
        match self {
            Dtype::F64 => "float64",
            Dtype::U8 => "uint8",
            Dtype::Int => "an integer dtype",
        }
    }
}

/// A checked float64 array's values.
fn f64_values<'py>(py: Python<'py>, obj: &Bound<'py, PyAny>, what: &str, cols: usize) -> PyResult<Vec<f64>> {
    check_array(py, obj, what, Dtype::F64, 2, Some(&[cols]))?;
    let arr = obj.cast::<PyArray2<f64>>().map_err(|_| bad(py, what, "wrong dtype (expected float64)"))?;
    let ro = arr.readonly();
    let v = ro.as_slice().map_err(|e| bad(py, what, e))?.to_vec();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(bad(py, what, format!("non-finite value (NaN or infinity) at row {}", i / cols)));
    }
    Ok(v)
}

/// A checked integer (N, 3) index array: every id in `0..limit`.
fn index_triples<'py>(py: Python<'py>, obj: &Bound<'py, PyAny>, what: &str, limit: usize) -> PyResult<Vec<[u32; 3]>> {
    check_array(py, obj, what, Dtype::Int, 2, Some(&[3]))?;
    // Any integer dtype, as int64 (a no-op for int64; uint64 ids past i64 wrap negative and are refused).
    let as_i64 = obj.call_method1("astype", ("int64",))?;
    let arr = as_i64.cast::<PyArray2<i64>>().map_err(|_| bad(py, what, "cannot read as int64"))?;
    let ro = arr.readonly();
    let ids = ro.as_slice().map_err(|e| bad(py, what, e))?;
    if let Some(i) = ids.iter().position(|&x| x < 0 || x as u64 >= limit as u64) {
        return Err(bad(py, what, format!("id {} out of range at row {} (must be 0..{limit})", ids[i], i / 3)));
    }
    Ok(ids.chunks_exact(3).map(|c| [c[0] as u32, c[1] as u32, c[2] as u32]).collect())
}

/// A checked uint8 (H, W, 3|4) image as RGBA.
fn image_of<'py>(py: Python<'py>, obj: &Bound<'py, PyAny>, what: &str) -> PyResult<image::RgbaImage> {
    let shape = check_array(py, obj, what, Dtype::U8, 3, Some(&[3, 4]))?;
    let arr = obj.cast::<PyArray3<u8>>().map_err(|_| bad(py, what, "wrong dtype (expected uint8)"))?;
    let ro = arr.readonly();
    let px = ro.as_slice().map_err(|e| bad(py, what, e))?;
    let (h, w, c) = (shape[0], shape[1], shape[2]);
    if h == 0 || w == 0 {
        return Err(bad(py, what, "empty image"));
    }
    let rgba: Vec<u8> = if c == 4 { px.to_vec() } else { px.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect() };
    image::RgbaImage::from_raw(w as u32, h as u32, rgba).ok_or_else(|| bad(py, what, "inconsistent image size"))
}

fn rows3(v: &[DVec3]) -> Vec<f64> {
    v.iter().flat_map(|p| [p.x, p.y, p.z]).collect()
}

/// A triangle mesh: vertices, faces, optional UVs and texture image.
#[pyclass(name = "Mesh", module = "fr._fr", frozen)]
struct PyMesh {
    mesh: Arc<Mesh>,
    /// The texture as an image (a mesh built from arrays; a file's texture is a reference).
    texture: Option<Arc<image::RgbaImage>>,
}

#[pymethods]
impl PyMesh {
    #[new]
    #[pyo3(signature = (vertices, faces, uv=None, uv_faces=None, texture=None))]
    fn new<'py>(
        py: Python<'py>,
        vertices: &Bound<'py, PyAny>,
        faces: &Bound<'py, PyAny>,
        uv: Option<&Bound<'py, PyAny>>,
        uv_faces: Option<&Bound<'py, PyAny>>,
        texture: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<PyMesh> {
        let v = f64_values(py, vertices, "vertices", 3)?;
        let positions: Vec<DVec3> = v.chunks_exact(3).map(|c| DVec3::new(c[0], c[1], c[2])).collect();
        let triangles = index_triples(py, faces, "faces", positions.len())?;
        let mut mesh = Mesh::new(positions, triangles);
        if let Some(uv) = uv {
            let c = f64_values(py, uv, "uv", 2)?;
            let coords: Vec<DVec2> = c.chunks_exact(2).map(|c| DVec2::new(c[0], c[1])).collect();
            let tris = match uv_faces {
                Some(f) => index_triples(py, f, "uv_faces", coords.len())?,
                None if coords.len() == mesh.positions.len() => mesh.triangles.clone(),
                None => return Err(bad(py, "uv_faces", "needed when uv has not one row per vertex")),
            };
            if tris.len() != mesh.triangles.len() {
                return Err(bad(py, "uv_faces", format!("{} rows, faces has {}", tris.len(), mesh.triangles.len())));
            }
            mesh.uv = Some(UvChannel { coords, triangles: tris });
        } else if uv_faces.is_some() {
            return Err(bad(py, "uv_faces", "given without uv"));
        }
        let texture = texture.map(|t| image_of(py, t, "texture")).transpose()?.map(Arc::new);
        mesh.validate("mesh").map_err(|e| raise(py, &e))?;
        Ok(PyMesh { mesh: Arc::new(mesh), texture })
    }

    /// Reads a mesh file (.obj, .ply, .glb/.gltf) as the CLI does.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<PyMesh> {
        let mesh = py.detach(|| io::read_mesh_default(&path)).map_err(|e| raise(py, &e))?;
        Ok(PyMesh { mesh: Arc::new(mesh), texture: None })
    }

    /// Vertex positions, float64 (N, 3).
    #[getter]
    fn vertices<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = self.mesh.positions.len();
        Array2::from_shape_vec((n, 3), rows3(&self.mesh.positions)).expect("n×3").into_pyarray(py)
    }

    /// Triangles, int64 (M, 3).
    #[getter]
    fn faces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        tri_array(py, &self.mesh.triangles)
    }

    /// Texture coordinates, float64 (K, 2) (OBJ convention, v up), or None.
    #[getter]
    fn uv<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.mesh.uv.as_ref().map(|u| {
            let flat: Vec<f64> = u.coords.iter().flat_map(|c| [c.x, c.y]).collect();
            Array2::from_shape_vec((u.coords.len(), 2), flat).expect("k×2").into_pyarray(py)
        })
    }

    /// UV triangles, int64 (M, 3), or None.
    #[getter]
    fn uv_faces<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<i64>>> {
        self.mesh.uv.as_ref().map(|u| tri_array(py, &u.triangles))
    }

    /// The texture image given to the constructor, uint8 (H, W, 4), or None.
    #[getter]
    fn texture<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<u8>>> {
        self.texture.as_deref().map(|t| image_array(py, t))
    }
}

fn tri_array<'py>(py: Python<'py>, t: &[[u32; 3]]) -> Bound<'py, PyArray2<i64>> {
    let flat: Vec<i64> = t.iter().flat_map(|f| f.map(i64::from)).collect();
    Array2::from_shape_vec((t.len(), 3), flat).expect("m×3").into_pyarray(py)
}

fn image_array<'py>(py: Python<'py>, t: &image::RgbaImage) -> Bound<'py, PyArray3<u8>> {
    Array3::from_shape_vec((t.height() as usize, t.width() as usize, 4), t.as_raw().clone()).expect("h×w×4").into_pyarray(py)
}

/// A mesh argument: a path (read as the CLI does) or an `fr.Mesh`.
enum MeshArg {
    File(PathBuf),
    Memory(Arc<Mesh>, Option<Arc<image::RgbaImage>>),
}

fn mesh_arg(py: Python<'_>, obj: &Bound<'_, PyAny>, what: &str) -> PyResult<MeshArg> {
    if let Ok(m) = obj.cast::<PyMesh>() {
        let m = m.get();
        return Ok(MeshArg::Memory(m.mesh.clone(), m.texture.clone()));
    }
    obj.extract::<PathBuf>()
        .map(MeshArg::File)
        .map_err(|_| bad(py, what, format!("expected a path or an fr.Mesh, got {}", obj.get_type().name().map(|n| n.to_string()).unwrap_or_default())))
}

/// A landmark argument: a path, or JSON (the file's content, or `{name: value}`).
enum LandmarkArg {
    File(PathBuf),
    Json(serde_json::Value),
}

/// `key` is "vertex" (source) or "position" (target): a plain `{name: value}` dict becomes
/// `{"landmarks": [{"name", key}]}`.
fn landmark_arg(py: Python<'_>, obj: &Bound<'_, PyAny>, what: &str, key: &str) -> PyResult<LandmarkArg> {
    if let Ok(d) = obj.cast::<PyDict>() {
        let json: String = py.import("json")?.call_method1("dumps", (d,)).map_err(|e| bad(py, what, format!("not JSON-serialisable: {e}")))?.extract()?;
        let v: serde_json::Value = serde_json::from_str(&json).map_err(|e| bad(py, what, e))?;
        let known = ["landmarks", "vertex_indices", "points"].iter().any(|k| v.get(k).is_some());
        if known {
            return Ok(LandmarkArg::Json(v));
        }
        let list: Vec<serde_json::Value> = v.as_object().into_iter().flatten().map(|(n, x)| serde_json::json!({"name": n, key: x})).collect();
        return Ok(LandmarkArg::Json(serde_json::json!({ "landmarks": list })));
    }
    obj.extract::<PathBuf>().map(LandmarkArg::File).map_err(|_| bad(py, what, "expected a path or a dict"))
}

/// Registration parameters from the `params` dict (the JSON of `--config`), checked.
fn params_arg(py: Python<'_>, params: Option<&Bound<'_, PyDict>>, mode: &str) -> PyResult<RegisterParams> {
    let mode = match mode {
        "refined" => Mode::Refined,
        "seed" => Mode::Seed,
        other => return Err(bad(py, "mode", format!("`{other}`: expected \"refined\" or \"seed\""))),
    };
    let base: RegisterParams = match params {
        Some(d) => {
            let json: String = py.import("json")?.call_method1("dumps", (d,)).map_err(|e| bad(py, "params", e))?.extract()?;
            serde_json::from_str(&json).map_err(|e| bad(py, "params", e))?
        }
        None => RegisterParams::default(),
    };
    base.check("params").map_err(|e| raise(py, &e))?;
    Ok(RegisterParams { mode, ..base })
}

fn name_of(arg: &str, p: Option<&Path>) -> String {
    p.map(|p| p.display().to_string()).unwrap_or_else(|| arg.to_string())
}

/// The result of `fr.register`.
#[pyclass(module = "fr._fr", frozen)]
struct Registration {
    result: JobResult,
    /// `report.json`, as written by `save`.
    report_json: Vec<u8>,
}

#[pymethods]
impl Registration {
    /// The fitted source's vertices, float64 (N, 3).
    #[getter]
    fn vertices<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let p = &self.result.registration.fitted.positions;
        Array2::from_shape_vec((p.len(), 3), rows3(p)).expect("n×3").into_pyarray(py)
    }

    /// The fitted model as an `fr.Mesh` (the source's faces and UVs).
    #[getter]
    fn mesh(&self) -> PyMesh {
        let texture = self.result.images.as_ref().map(|s| Arc::new(s.image.clone()));
        PyMesh { mesh: Arc::new(self.result.registration.fitted.clone()), texture }
    }

    /// `landmarks_target.json` as JSON text.
    #[getter]
    fn landmarks_json(&self) -> String {
        serde_json::json!({ "landmarks": self.result.registration.target_landmarks }).to_string()
    }

    /// `report.json` as JSON text.
    #[getter]
    fn report_json(&self) -> String {
        String::from_utf8_lossy(&self.report_json).into_owned()
    }

    /// The synthesized texture, uint8 (H, W, 4), or None.
    #[getter]
    fn texture<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<u8>>> {
        self.result.images.as_ref().map(|s| image_array(py, &s.image))
    }

    /// `quality.json` as JSON text.
    #[getter]
    fn quality_json(&self) -> String {
        serde_json::to_string(&self.result.registration.quality).unwrap_or_default()
    }

    /// Writes the folder `fr register --out DIR` writes.
    fn save(&self, py: Python<'_>, dir: PathBuf) -> PyResult<()> {
        py.detach(|| -> fr_core::Result<()> {
            job::write_job_files(&dir, &self.result)?;
            io::write_atomic(dir.join(output::REPORT), &self.report_json)
        })
        .map_err(|e| raise(py, &e))
    }
}

/// `fr.register`: see `python/fr/__init__.py`.
#[pyfunction]
#[pyo3(signature = (src, tgt, src_landmarks, tgt_landmarks=None, params=None, mode="refined", texture=false, texture_size=2048, texture_padding=16, allow_missing_texture=false, confidence_colors=false))]
#[allow(clippy::too_many_arguments)]
fn register<'py>(
    py: Python<'py>,
    src: &Bound<'py, PyAny>,
    tgt: &Bound<'py, PyAny>,
    src_landmarks: &Bound<'py, PyAny>,
    tgt_landmarks: Option<&Bound<'py, PyAny>>,
    params: Option<&Bound<'py, PyDict>>,
    mode: &str,
    texture: bool,
    texture_size: u32,
    texture_padding: u32,
    allow_missing_texture: bool,
    confidence_colors: bool,
) -> PyResult<Registration> {
    let started = Instant::now();
    let src = mesh_arg(py, src, "src")?;
    let tgt = mesh_arg(py, tgt, "tgt")?;
    let slm = landmark_arg(py, src_landmarks, "src_landmarks", "vertex")?;
    let tlm = tgt_landmarks.map(|t| landmark_arg(py, t, "tgt_landmarks", "position")).transpose()?;
    let params = params_arg(py, params, mode)?;
    let tex = texture.then_some(job::TextureOptions { size: texture_size, padding: texture_padding, allow_missing: allow_missing_texture });
    let threads = rayon::current_num_threads();
    let done = py.detach(|| -> fr_core::Result<(JobResult, Vec<u8>)> {
        let (inputs, files) = job_inputs(&src, &tgt, &slm, tlm.as_ref(), params, tex, confidence_colors)?;
        let read_seconds = started.elapsed().as_secs_f64();
        let result = fr_core::job::run(&inputs, None)?;
        let report = report_bytes(&result, &files, threads, read_seconds, started)?;
        Ok((result, report))
    });
    let (result, report_json) = done.map_err(|e| raise(py, &e))?;
    Ok(Registration { result, report_json })
}

/// The job's inputs: read from files as the CLI reads them when every input is a file
/// (`io::job::read_job_inputs`, so results are the CLI's), else assembled from the arrays.
/// Also the files as the report names them (an array input by its argument's name).
fn job_inputs(
    src: &MeshArg,
    tgt: &MeshArg,
    slm: &LandmarkArg,
    tlm: Option<&LandmarkArg>,
    params: RegisterParams,
    texture: Option<job::TextureOptions>,
    confidence_colors: bool,
) -> fr_core::Result<(JobInputs, job::RegisterFiles)> {
    let path = |m: &MeshArg| if let MeshArg::File(p) = m { Some(p.clone()) } else { None };
    let lpath = |l: &LandmarkArg| if let LandmarkArg::File(p) = l { Some(p.clone()) } else { None };
    let files = job::RegisterFiles {
        src: path(src).unwrap_or_else(|| "src".into()),
        tgt: path(tgt).unwrap_or_else(|| "tgt".into()),
        src_landmarks: lpath(slm).unwrap_or_else(|| "src_landmarks".into()),
        tgt_landmarks: tlm.map(|l| lpath(l).unwrap_or_else(|| "tgt_landmarks".into())),
        src_basis: Vec::new(),
        config: None,
        mode: params.mode,
        texture,
        prior: true,
        prior_cache: None,
        confidence_colors,
    };
    let all_files = path(src).is_some() && path(tgt).is_some() && lpath(slm).is_some() && tlm.is_none_or(|l| lpath(l).is_some());
    if all_files {
        let mut inputs = job::read_job_inputs(&files, None)?;
        inputs.params = params;
        return Ok((inputs, files));
    }
    let (source, source_tex) = load_mesh(src)?;
    let (target, target_tex) = load_mesh(tgt)?;
    let source_landmarks = match slm {
        LandmarkArg::File(p) => io::read_source_landmarks(p)?,
        LandmarkArg::Json(v) => io::source_landmarks_from_json(v, Path::new("src_landmarks"))?,
    };
    let target_landmarks = match tlm {
        None => None,
        Some(LandmarkArg::File(p)) => Some(io::read_target_landmarks(p)?),
        Some(LandmarkArg::Json(v)) => Some(io::target_landmarks_from_json(v, Path::new("tgt_landmarks"))?),
    };
    let names = InputNames {
        source: name_of("src", path(src).as_deref()),
        source_landmarks: name_of("src_landmarks", lpath(slm).as_deref()),
        target: name_of("tgt", path(tgt).as_deref()),
        target_landmarks: tlm.map(|l| name_of("tgt_landmarks", lpath(l).as_deref())),
    };
    let texture = match texture {
        None => None,
        Some(t) => Some(texture_input(&source, source_tex, &target, target_tex, &files.tgt, t)?),
    };
    let (basis, prior) = job::choose_basis(&files, params.mode, &source, &source_landmarks, Default::default())?;
    let inputs = JobInputs { source, source_landmarks, target, target_landmarks, basis, params, names, texture, prior, confidence_colors };
    Ok((inputs, files))
}

fn load_mesh(m: &MeshArg) -> fr_core::Result<(Mesh, Option<image::RgbaImage>)> {
    match m {
        MeshArg::File(p) => Ok((io::read_mesh_default(p)?, None)),
        MeshArg::Memory(m, t) => Ok(((**m).clone(), t.as_deref().cloned())),
    }
}

/// The texture step's input for array meshes: the target's image array (or file texture), the
/// source's image array as the fallback.
fn texture_input(
    source: &Mesh,
    source_tex: Option<image::RgbaImage>,
    target: &Mesh,
    target_tex: Option<image::RgbaImage>,
    tgt: &Path,
    t: job::TextureOptions,
) -> fr_core::Result<(TextureInput, fr_core::texture::TextureParams)> {
    if t.size == 0 || t.size > fr_core::texture::MAX_TEXTURE_SIZE {
        return Err(fr_core::Error::input("texture_size", format!("{}: must be 1..={}", t.size, fr_core::texture::MAX_TEXTURE_SIZE)));
    }
    if source.uv.is_none() {
        return Err(fr_core::Error::mesh("src", "texture=True: the source has no texture coordinates (the texture is made in its UV layout)"));
    }
    let params = fr_core::texture::TextureParams { width: t.size, height: t.size, padding: t.padding, ..Default::default() };
    let fallback = move || source_tex.or_else(|| source.texture.as_ref().and_then(|s| io::load_texture_default(s).ok()));
    let input = match target_tex {
        Some(image) => {
            fr_core::texture::TextureTarget::check(target, "tgt")?;
            TextureInput::Ready { image, name: "tgt (array)".into(), fallback: fallback() }
        }
        None => job::prepare_texture(target, tgt, t.allow_missing, fallback)?,
    };
    Ok((input, params))
}

/// `report.json` of a registration made from Python (nothing written yet: `write_seconds` 0).
fn report_bytes(result: &JobResult, files: &job::RegisterFiles, threads: usize, read_seconds: f64, started: Instant) -> fr_core::Result<Vec<u8>> {
    let run = output::RunInfo::new("register", files.arguments(), threads);
    let inputs = files.report_inputs();
    let timings = job::ReportTimings { total: started.elapsed().as_secs_f64(), read: read_seconds, write: 0.0 };
    io::json_bytes(&job::job_report(result, &run, &inputs, timings, None), Path::new(output::REPORT))
}

/// `fr.read_manifest`: the jobs of a manifest as (id, equivalent `fr register` arguments).
#[pyfunction]
fn read_manifest(py: Python<'_>, manifest: PathBuf) -> PyResult<Vec<(String, Vec<String>)>> {
    let jobs = py.detach(|| batch::read_manifest(&manifest)).map_err(|e| raise(py, &e))?;
    Ok(jobs.into_iter().map(|j| (j.id.clone(), j.files.arguments())).collect())
}

/// `fr.run_batch_job`: runs job `id` of `manifest` into `out/<id>/` exactly as `fr batch`
/// does; returns its `batch.jsonl` record as JSON text. Never raises for a failing job.
#[pyfunction]
fn run_batch_job(py: Python<'_>, manifest: PathBuf, id: String, out: PathBuf) -> PyResult<String> {
    let threads = rayon::current_num_threads();
    let record = py.detach(|| -> fr_core::Result<batch::JobRecord> {
        let jobs = batch::read_manifest(&manifest)?;
        let job = jobs.iter().find(|j| j.id == id).ok_or_else(|| fr_core::Error::input(manifest.display().to_string(), format!("no job `{id}`")))?;
        std::fs::create_dir_all(&out).map_err(|e| fr_core::Error::io(&out, e))?;
        Ok(batch::run_job(job, &out, threads))
    });
    let record = record.map_err(|e| raise(py, &e))?;
    serde_json::to_string(&record).map_err(|e| FrError::new_err(e.to_string()))
}

/// `fr.input_hash`: the content hash `fr batch` writes in a job's report.
#[pyfunction]
fn job_input_hash(py: Python<'_>, manifest: PathBuf, id: String) -> PyResult<String> {
    py.detach(|| -> fr_core::Result<String> {
        let jobs = batch::read_manifest(&manifest)?;
        let job = jobs.iter().find(|j| j.id == id).ok_or_else(|| fr_core::Error::input(manifest.display().to_string(), format!("no job `{id}`")))?;
        batch::input_hash(&job.files)
    })
    .map_err(|e| raise(py, &e))
}

#[pymodule]
fn _fr(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("FrError", py.get_type::<FrError>())?;
    m.add("BadInputError", py.get_type::<BadInputError>())?;
    m.add("VERSION", fr_core::VERSION)?;
    m.add_class::<PyMesh>()?;
    m.add_class::<Registration>()?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    m.add_function(wrap_pyfunction!(read_manifest, m)?)?;
    m.add_function(wrap_pyfunction!(run_batch_job, m)?)?;
    m.add_function(wrap_pyfunction!(job_input_hash, m)?)?;
    m.add_function(wrap_pyfunction!(texture_fn::texture, m)?)?;
    m.add_class::<texture_fn::Textured>()?;
    m.add_function(wrap_pyfunction!(retarget_fn::retarget, m)?)?;
    m.add_class::<retarget_fn::Retargeted>()?;
    Ok(())
}

mod retarget_fn;
mod texture_fn;
