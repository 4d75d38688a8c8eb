//! `fr.texture`: the texture transfer of `fr texture` on a fitted model.

use std::path::PathBuf;
use std::sync::Arc;

use fr_core::io::{job, output};
use fr_core::job::TextureSection;
use fr_core::texture::TextureParams;
use numpy::PyArray3;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{MeshArg, PyMesh, bad, image_array, load_mesh, mesh_arg, raise};

/// The result of `fr.texture`.
#[pyclass(module = "fr._fr", frozen)]
pub struct Textured {
    fitted: Arc<fr_core::Mesh>,
    section: TextureSection,
    /// The texture and its coverage image (None when skipped).
    images: Option<(image::RgbaImage, image::RgbaImage)>,
}

#[pymethods]
impl Textured {
    /// The synthesized texture, uint8 (H, W, 4), or None when the step was skipped.
    #[getter]
    fn texture<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<u8>>> {
        self.images.as_ref().map(|i| image_array(py, &i.0))
    }

    /// The coverage image, uint8 (H, W, 4), or None.
    #[getter]
    fn coverage<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<u8>>> {
        self.images.as_ref().map(|i| image_array(py, &i.1))
    }

    /// The report's `texture` section as JSON text.
    #[getter]
    fn report_json(&self) -> String {
        serde_json::to_string(&self.section).unwrap_or_default()
    }

    /// The fitted model (with the source's UVs) and the texture.
    #[getter]
    fn mesh(&self) -> PyMesh {
        PyMesh { mesh: self.fitted.clone(), texture: self.images.as_ref().map(|i| Arc::new(i.0.clone())) }
    }

    /// Writes texture.png, texture_coverage.png, registered.obj (+ .mtl), registered.glb and
    /// report.json (`{"texture": …}`) into `dir`, as `fr texture` does.
    fn save(&self, py: Python<'_>, dir: PathBuf) -> PyResult<()> {
        py.detach(|| -> fr_core::Result<()> {
            std::fs::create_dir_all(&dir).map_err(|e| fr_core::Error::io(&dir, e))?;
            output::write_fitted(&dir, &self.fitted, self.images.as_ref().map(|(texture, coverage)| output::TextureImages { texture, coverage }), None)?;
            output::write_report(&dir, &serde_json::json!({ "texture": &self.section }))
        })
        .map_err(|e| raise(py, &e))
    }
}

/// `fr.texture`: see `python/fr/__init__.py`.
#[pyfunction]
#[pyo3(signature = (registered, tgt, size=2048, padding=16, params=None, allow_missing=false))]
pub fn texture<'py>(
    py: Python<'py>,
    registered: &Bound<'py, PyAny>,
    tgt: &Bound<'py, PyAny>,
    size: u32,
    padding: u32,
    params: Option<&Bound<'py, PyDict>>,
    allow_missing: bool,
) -> PyResult<Textured> {
    let fitted = match mesh_arg(py, registered, "registered")? {
        MeshArg::File(p) if p.is_dir() => MeshArg::File(p.join(output::REGISTERED_OBJ)),
        other => other,
    };
    let tgt_arg = mesh_arg(py, tgt, "tgt")?;
    let base: TextureParams = match params {
        Some(d) => {
            let json: String = py.import("json")?.call_method1("dumps", (d,))?.extract()?;
            serde_json::from_str(&json).map_err(|e| bad(py, "params", e))?
        }
        None => TextureParams::default(),
    };
    if size == 0 || size > fr_core::texture::MAX_TEXTURE_SIZE {
        return Err(bad(py, "size", format!("{size}: must be 1..={}", fr_core::texture::MAX_TEXTURE_SIZE)));
    }
    let params = TextureParams { width: size, height: size, padding, ..base };
    let done = py.detach(|| -> fr_core::Result<Textured> {
        let (fitted, fallback) = load_mesh(&fitted)?;
        if fitted.uv.is_none() {
            return Err(fr_core::Error::mesh("registered", "the fitted model has no texture coordinates (the texture is made in the source's UV layout)"));
        }
        let (target, target_tex) = load_mesh(&tgt_arg)?;
        let tgt_name = if let MeshArg::File(p) = &tgt_arg { p.clone() } else { PathBuf::from("tgt") };
        let input = match target_tex {
            Some(image) => fr_core::job::TextureInput::Ready { image, name: "tgt (array)".into(), fallback },
            None => job::prepare_texture(&target, &tgt_name, allow_missing, || fallback)?,
        };
        let (section, images) = match input {
            fr_core::job::TextureInput::Skipped(reason) => (TextureSection::skipped(reason, params), None),
            fr_core::job::TextureInput::Ready { image, name, fallback } => {
                let (s, synth) = fr_core::job::texture_fitted(&fitted, &target, &tgt_name.display().to_string(), &image, &name, fallback.as_ref(), &params)?;
                (s, Some((synth.image, synth.coverage)))
            }
        };
        Ok(Textured { fitted: Arc::new(fitted), section, images })
    });
    done.map_err(|e| raise(py, &e))
}
