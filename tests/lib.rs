//! Helpers shared by the workspace-level end-to-end tests (golden meshes, texture, animation).

use std::path::{Path, PathBuf};

use fr_core::io;
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams, Registration};

/// The bundled assets folder.
pub fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets")
}

/// The bundled ICT source face and its landmark file.
pub fn source() -> (PathBuf, PathBuf) {
    (assets().join("ict_face/ict_face_neutral.obj"), assets().join("ict_face/landmarks.json"))
}

/// A bundled synthetic case.
pub struct Case {
    /// `group/case_NNN`.
    pub name: String,
    /// Its folder.
    pub dir: PathBuf,
    /// A single-view scan (open, jagged border) rather than a whole-surface remesh.
    pub scan: bool,
}

/// Every bundled synthetic case, in a fixed order.
pub fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for group in ["ict_remesh_clean", "ict_remesh_fullrot_expr", "ict_scan_expr"] {
        let g = assets().join("cases").join(group);
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(&g).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
        dirs.sort();
        for d in dirs {
            v.push(Case { name: format!("{group}/{}", d.file_name().unwrap().to_string_lossy()), dir: d, scan: group.contains("scan") });
        }
    }
    assert_eq!(v.len(), 5, "expected the 5 bundled cases");
    v
}

/// The shape basis a test registration uses.
pub enum Basis<'a> {
    /// None: landmarks, TPS and the dense refinement only.
    None,
    /// fr's built-in face prior, carried onto the source (what `fr register` uses by default in
    /// refined mode).
    Prior,
    /// The source's own basis files (glTF morph targets).
    Files(&'a [PathBuf]),
}

/// Registers `src` onto `tgt` as `fr register` does by default (default parameters but `mode`;
/// in refined mode with the built-in face prior).
pub fn register(src: &Path, src_lm: &Path, tgt: &Path, tgt_lm: Option<&Path>, mode: Mode) -> Registration {
    register_as(src, src_lm, tgt, tgt_lm, Basis::Prior, mode)
}

/// The bundled ICT face's shape basis files: its 40 identity modes and 53 expression blendshapes.
pub fn ict_basis() -> Vec<PathBuf> {
    vec![assets().join("ict_face/ict_face_identity.glb"), assets().join("ict_face/ict_face_expressions.glb")]
}

/// [`register`] with the source's shape basis read from `basis` (glTF morph targets; none = no
/// basis and no prior).
pub fn register_with_basis(src: &Path, src_lm: &Path, tgt: &Path, tgt_lm: Option<&Path>, basis: &[PathBuf], mode: Mode) -> Registration {
    register_as(src, src_lm, tgt, tgt_lm, if basis.is_empty() { Basis::None } else { Basis::Files(basis) }, mode)
}

/// [`register`] with the shape basis chosen by `basis`.
pub fn register_as(src: &Path, src_lm: &Path, tgt: &Path, tgt_lm: Option<&Path>, basis: Basis, mode: Mode) -> Registration {
    let source = io::read_mesh(src, &io::Limits::default()).unwrap();
    let sl = io::read_source_landmarks(src_lm).unwrap();
    let target = io::read_mesh(tgt, &io::Limits::default()).unwrap();
    let tl = tgt_lm.map(|p| io::read_target_landmarks(p).unwrap());
    let input = RegisterInput {
        source: &source,
        source_landmarks: &sl,
        target: &target,
        target_landmarks: tl.as_deref(),
        names: InputNames {
            source: src.display().to_string(),
            source_landmarks: src_lm.display().to_string(),
            target: tgt.display().to_string(),
            target_landmarks: tgt_lm.map(|p| p.display().to_string()),
        },
    };
    let mut b = fr_core::basis::ShapeBasis::default();
    match basis {
        Basis::None => {}
        Basis::Prior => {
            if mode == Mode::Refined {
                let prior = io::prior::builtin_prior().unwrap();
                b = io::prior::source_prior(&prior, &source, &sl, &Default::default(), None).unwrap().0;
            }
        }
        Basis::Files(files) => {
            for p in files {
                b.extend(io::read_shape_basis(p, source.positions.len(), &io::Limits::default()).unwrap());
            }
        }
    }
    let b = (!b.is_empty()).then_some(&b);
    let params = RegisterParams { mode, ..Default::default() };
    pipeline::register_with_basis(&input, b, &params, None).unwrap()
}

/// The (upper) median.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
