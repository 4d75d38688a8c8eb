//! `fr.retarget`: the source's animation replayed on the registered model (`fr retarget`).

use std::path::PathBuf;

use fr_core::animation::{self, RetargetParams, RetargetReport, ScaleMode};
use fr_core::io::{self, GlbOptions, MorphAnimation};
use glam::DVec3;
use numpy::PyArray3;
use numpy::PyArrayMethods;
use pyo3::prelude::*;

use crate::{Dtype, MeshArg, bad, check_array, fields_array, load_mesh, mesh_arg, raise};

/// The result of `fr.retarget`.
#[pyclass(module = "fr._fr", frozen)]
pub struct Retargeted {
    fitted: fr_core::Mesh,
    names: Vec<String>,
    fields: Vec<Vec<DVec3>>,
    animation: Option<MorphAnimation>,
    report: RetargetReport,
    scaling: io::RetargetScaling,
    /// The files read (source, registered model, animation, registration report): `save`
    /// never writes over one.
    inputs: Vec<PathBuf>,
}

#[pymethods]
impl Retargeted {
    /// Per-vertex displacements on the registered model, float64 (T, N, 3).
    #[getter]
    fn deltas<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        fields_array(py, &self.fields, self.fitted.positions.len())
    }

    /// The morph target names.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.names.clone()
    }

    /// What retargeting measured, as JSON text.
    #[getter]
    fn report_json(&self) -> String {
        // `fr retarget`'s `retarget` section, with its `scaling` section added.
        let mut v = serde_json::to_value(&self.report).unwrap_or_default();
        if let serde_json::Value::Object(m) = &mut v {
            m.insert("scaling".into(), serde_json::to_value(&self.scaling).unwrap_or_default());
        }
        v.to_string()
    }

    /// Writes the registered model with one morph target per displacement field (and the
    /// source's animation, when it had one) as GLB, as `fr retarget --out` does.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| -> fr_core::Result<()> {
            if let Some(i) = self.inputs.iter().find(|i| io::same_file(i, &path)) {
                return Err(fr_core::Error::input(path.display().to_string(), format!("would overwrite the input {}", i.display())));
            }
            let texture_png = io::read_texture_png(self.fitted.texture.as_ref(), &io::Limits::default())?;
            let morph_targets = self.names.iter().cloned().zip(self.fields.iter().cloned()).collect();
            let options = GlbOptions { texture_png, morph_targets, animation: self.animation.clone(), name: Some("retargeted".into()), ..Default::default() };
            io::write_glb(&path, &self.fitted, &options)
        })
        .map_err(|e| raise(py, &e))
    }
}

/// `fr.retarget`: see `python/fr/__init__.py`.
#[pyfunction]
#[pyo3(signature = (src, registered, anim, scale="auto", report_json=None, report_path=None))]
pub fn retarget<'py>(
    py: Python<'py>,
    src: &Bound<'py, PyAny>,
    registered: &Bound<'py, PyAny>,
    anim: &Bound<'py, PyAny>,
    scale: &str,
    report_json: Option<String>,
    report_path: Option<PathBuf>,
) -> PyResult<Retargeted> {
    let src = mesh_arg(py, src, "src")?;
    let fitted_arg = mesh_arg(py, registered, "registered")?;
    let requested = match scale {
        "jacobian" => Some(ScaleMode::Jacobian),
        "none" => Some(ScaleMode::None),
        "prior" => Some(ScaleMode::Prior),
        "auto" => None,
        other => return Err(bad(py, "scale", format!("`{other}`: expected \"auto\", \"prior\", \"jacobian\" or \"none\""))),
    };
    let frames: Result<PathBuf, Vec<Vec<DVec3>>> = match anim.extract::<PathBuf>() {
        Ok(p) => Ok(p),
        Err(_) => {
            let shape = check_array(py, anim, "anim", Dtype::F64, 3, Some(&[3]))?;
            let arr = anim.cast::<PyArray3<f64>>().map_err(|_| bad(py, "anim", "wrong dtype (expected float64)"))?;
            let ro = arr.readonly();
            let flat = ro.as_slice().map_err(|e| bad(py, "anim", e))?;
            if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
                return Err(bad(py, "anim", format!("non-finite value (NaN or infinity) in frame {}", i / (3 * shape[1].max(1)))));
            }
            let n = shape[1];
            Err(flat.chunks_exact(3 * n.max(1)).map(|f| f.chunks_exact(3).map(|c| DVec3::new(c[0], c[1], c[2])).collect()).collect())
        }
    };
    let mut inputs: Vec<PathBuf> = [&src, &fitted_arg].into_iter().filter_map(|m| if let MeshArg::File(p) = m { Some(p.clone()) } else { None }).collect();
    inputs.extend(frames.as_ref().ok().cloned());
    inputs.extend(report_path.clone());
    let done = py.detach(|| -> fr_core::Result<Retargeted> {
        let (src, _) = load_mesh(&src)?;
        let (fitted, _) = load_mesh(&fitted_arg)?;
        let (names, fields, animation) = match frames {
            Ok(p) => {
                let ms = io::read_glb_morph_targets_default(&p)?;
                (ms.names, ms.deltas, ms.animation)
            }
            Err(fields) => ((0..fields.len()).map(|i| format!("frame_{i:04}")).collect(), fields, None),
        };
        let labels: Vec<String> = names.iter().map(|n| format!("anim: {n:?}")).collect();
        animation::check_frames(&fields, &labels, src.positions.len(), "src")?;
        let source = match (&report_json, &report_path, &fitted_arg) {
            (Some(t), _, _) => io::ReportSource::Text(t),
            (None, Some(p), _) => io::ReportSource::Named(p),
            (None, None, MeshArg::File(p)) => io::ReportSource::Beside(p),
            _ => io::ReportSource::Nothing,
        };
        // The registration's report file, whatever the scale (the one auto reads).
        inputs.extend(source.file(None));
        let scaling = io::retarget_scaling(requested, source, src.positions.len())?;
        let params = RetargetParams { scale: scaling.mode, prior_pose: scaling.prior_pose, ..Default::default() };
        let (fields, report) = animation::retarget(&src, &fitted, &fields, &params)?;
        Ok(Retargeted { fitted, names, fields, animation, report, scaling, inputs })
    });
    done.map_err(|e| raise(py, &e))
}
