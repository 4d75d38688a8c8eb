//! Reading and writing files: the only module of fr-core that touches the file system.
//!
//! | what | read | write |
//! | --- | --- | --- |
//! | meshes | [`read_mesh`]: OBJ (+MTL), PLY (ascii, binary LE/BE), glTF / GLB | [`write_obj`] (+[`write_mtl`]), [`write_glb`] |
//! | morph targets + animation | [`read_glb_morph_targets`] | [`write_glb`] with [`GlbOptions`] |
//! | regions, markers, trajectories, OBJ frames | [`read_regions`], [`read_markers`], [`read_marker_csv`], [`read_obj_frames`] | [`write_regions`], [`write_markers`], [`write_marker_csv`] |
//! | landmarks | [`read_source_landmarks`], [`read_target_landmarks`] | [`write_source_landmarks`], [`write_target_landmarks`] |
//! | textures | [`load_texture`] | [`save_png`] |
//! | reports, parameters | [`read_json`], [`read_params`] | [`write_json`] |
//! | anything | | [`write_atomic`] (never over an input: [`same_file`]) |
//! | a registration's output folder | [`output::read_register_folder`] | [`output::write_register_files`], [`output::write_report`] |
//! | a registration job's inputs | [`job::read_job_inputs`] | [`job::write_job_folder`] |
//! | an expression session's inputs and folder | [`session::read_session_inputs`] | [`session::write_session_folder`] |
//!
//! Principles:
//! - **No panics on any input.** Every count a file announces is checked against [`Limits`]
//!   before anything is allocated for it; every index and byte range is checked before use.
//! - **Every error names the file** and says what is wrong with it (and where, when known).
//! - **Writes are atomic**: a temporary file in the target's directory is written, flushed to
//!   disk and renamed over the target, so a crash never leaves a half-written file behind.
//! - UVs are held in the OBJ convention (v up); the glTF reader and writer flip v.
//! - Vertex order is the file's: landmark vertex ids stay valid. (The OBJ reader is written
//!   here rather than taken from `tobj`, whose multi-index mode renumbers vertices by first use
//!   in the faces, drops unreferenced ones, and whose MTL parser can panic on short lines.)
//! - glTF meshes are seam-split; they are welded back into position vertices on read
//!   (by `mesh.extras.original_vertex_index` when present, else by bit-identical positions),
//!   and split again by unique (position, UV) pairs on write. A mesh written by [`write_glb`]
//!   reads back with the same positions, triangles, UV coordinates and UV indices (to f32
//!   precision).

use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::mesh::{Mesh, TextureRef};
use crate::{Error, Result};

mod animation;
pub mod batch;
mod gltf_read;
mod gltf_write;
pub mod job;
mod landmarks;
mod obj;
pub mod output;
mod ply;
pub mod prior;
pub mod session;
#[cfg(test)]
mod tests;

pub use animation::{
    ReportSource, RetargetScaling, read_marker_csv, read_markers, read_obj_frames, read_prior_pose, read_regions, read_texture_png, retarget_scaling,
    write_marker_csv, write_markers, write_regions,
};
// The animation stage's types and checks, where they were before they moved to their stage.
pub use crate::animation::{Marker, MarkerTrajectories, MorphAnimation, RegionFile, RegionSpec, check_markers, check_region_file};
pub use gltf_read::{MorphSet, read_glb_morph_targets, read_glb_morph_targets_default, read_shape_basis};
pub use gltf_write::{GlbOptions, GlbQuality, write_glb};
pub use landmarks::{
    read_source_landmarks, read_target_landmarks, source_landmarks_from_json, target_landmarks_from_json, write_source_landmarks, write_target_landmarks,
};
pub use obj::{ObjMaterial, write_mtl, write_obj};

/// Size limits applied by every reader, so a hostile or broken file fails fast with
/// [`Error::LimitExceeded`] instead of exhausting memory.
///
/// Counts announced by a header (PLY element counts, glTF accessor counts, PNG dimensions) are
/// checked *before* anything is allocated for them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest file read, in bytes (also applies to glTF external buffers and texture files).
    /// Default 2 GiB.
    pub max_file_bytes: u64,
    /// Most vertices in a mesh (also: texture coordinates, glTF vertices). Default 50 million.
    pub max_vertices: u64,
    /// Most triangles in a mesh (after fan triangulation of polygons). Default 100 million.
    pub max_triangles: u64,
    /// Most pixels (width × height) in a decoded image. Default 16384 × 16384 (268 million).
    pub max_image_pixels: u64,
    /// Largest width or height of a decoded image, in pixels. Default 32768.
    pub max_image_dimension: u32,
    /// Largest landmark, region or marker JSON file, in bytes: these are parsed into a generic
    /// JSON tree first, which takes several times the file's size. Default 64 MiB.
    pub max_json_bytes: u64,
    /// Most morph-target values in a glTF file: targets × vertices (each value a 3-vector).
    /// Default 50 million (e.g. 500 targets on a 100 000-vertex mesh).
    pub max_morph_values: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_file_bytes: 2 << 30,
            max_vertices: 50_000_000,
            max_triangles: 100_000_000,
            max_image_pixels: 16384 * 16384,
            max_image_dimension: 32768,
            max_json_bytes: 64 << 20,
            max_morph_values: 50_000_000,
        }
    }
}

/// The mesh file formats [`read_mesh`] knows, chosen by extension (case-insensitive).
const MESH_EXTENSIONS: &str = ".obj, .ply, .glb or .gltf";

/// Reads a triangle mesh, choosing the format by the file extension (case-insensitive):
/// `.obj` (with its MTL's `map_Kd` texture), `.ply` (ascii or binary), `.glb` / `.gltf`.
///
/// The mesh is checked with [`Mesh::validate`] before it is returned, so NaN/Inf coordinates,
/// an empty mesh or out-of-range indices are errors naming the file.
///
/// - OBJ: all objects/groups merged into one mesh; polygons fan-triangulated; `vt` indices kept
///   as the UV channel's own triangles (a UV seam does not split position vertices); UVs
///   dropped if some faces have them and others do not; a missing MTL only means no texture.
/// - PLY: `x y z` (any numeric type), optional per-vertex `u v` / `s t` / `texture_u texture_v`,
///   faces from `vertex_indices` / `vertex_index` lists, polygons fan-triangulated.
/// - glTF / GLB: every triangle primitive of every mesh instance in the default scene, node
///   transforms applied, seam-split vertices welded back, `TEXCOORD_0` with v flipped, the
///   base-colour texture as [`TextureRef::Embedded`] (GLB buffer view) or [`TextureRef::File`].
pub fn read_mesh(path: impl AsRef<Path>, limits: &Limits) -> Result<Mesh> {
    let path = path.as_ref();
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let mesh = match ext.as_str() {
        "obj" => obj::read_obj(path, limits)?,
        "ply" => ply::read_ply(path, limits)?,
        "glb" | "gltf" => gltf_read::read_gltf_mesh(path, limits)?,
        "" => {
            return Err(Error::input(display(path), format!("cannot tell the mesh format: no file extension (expected {MESH_EXTENSIONS})")));
        }
        other => {
            return Err(Error::input(display(path), format!("unknown mesh format `.{other}` (expected {MESH_EXTENSIONS})")));
        }
    };
    mesh.validate(&display(path))?;
    Ok(mesh)
}

/// [`read_mesh`] with [`Limits::default`].
pub fn read_mesh_default(path: impl AsRef<Path>) -> Result<Mesh> {
    read_mesh(path, &Limits::default())
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory is written,
/// flushed to disk (`fsync`) and renamed over `path`. On any error the temporary file is removed
/// and `path` is left as it was.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let path = path.as_ref();
    let Some(file_name) = path.file_name() else {
        return Err(Error::input(display(path), "cannot write: the path does not name a file"));
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{}.{}-{}.tmp", file_name.to_string_lossy(), std::process::id(), n));
    let result = (|| -> std::io::Result<()> {
        let mut f = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)
    })();
    match result {
        Ok(()) => {
            // Make the rename itself durable; not all platforms can open a directory.
            if let Ok(d) = File::open(&dir) {
                let _ = d.sync_all();
            }
            Ok(())
        }
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            Err(Error::io(path, e))
        }
    }
}

/// Reads a JSON file into any deserialisable type. Syntax and type errors carry serde_json's
/// line and column. Files above [`Limits::default`]'s `max_file_bytes` are refused.
pub fn read_json<T: DeserializeOwned>(path: impl AsRef<Path>) -> Result<T> {
    let path = path.as_ref();
    let bytes = read_limited(path, Limits::default().max_file_bytes)?;
    serde_json::from_slice(&bytes).map_err(|e| json_error(path, &e))
}

/// Reads a parameter file into any deserialisable type (for a parameter struct with serde
/// defaults, a partial JSON object: missing fields keep their defaults) and checks it with
/// `check(&params, file name)`, so that its errors name the file. The caller names the type
/// and its check, e.g. `read_params(path, RegisterParams::check)`.
pub fn read_params<T: DeserializeOwned>(path: impl AsRef<Path>, check: impl FnOnce(&T, &str) -> Result<()>) -> Result<T> {
    let path = path.as_ref();
    let params: T = read_json(path)?;
    check(&params, &display(path))?;
    Ok(params)
}

/// True when both paths exist and name the same file (after resolving links and `..`): the
/// "never write over an input" test.
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (fs::canonicalize(a), fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Writes any serialisable value as pretty-printed JSON (with a final newline), atomically.
pub fn write_json<T: Serialize + ?Sized>(path: impl AsRef<Path>, value: &T) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, &json_bytes(value, path)?)
}

/// The bytes [`write_json`] writes: pretty-printed JSON with a final newline (`path` names the
/// file in errors).
pub fn json_bytes<T: Serialize + ?Sized>(value: &T, path: &Path) -> Result<Vec<u8>> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|e| Error::input(display(path), format!("cannot serialise to JSON: {e}")))?;
    bytes.push(b'\n');
    Ok(bytes)
}

/// Decodes a texture (PNG) into RGBA8.
///
/// The image header is read first and its width, height and pixel count are checked against
/// `limits` (a decompression bomb is refused with [`Error::LimitExceeded`] before any pixel
/// memory is allocated); the decoder also runs under the `image` crate's own limits.
pub fn load_texture(texture: &TextureRef, limits: &Limits) -> Result<image::RgbaImage> {
    match texture {
        TextureRef::File(p) => {
            let bytes = read_limited(p, limits.max_file_bytes)?;
            decode_image(&bytes, &display(p), limits)
        }
        TextureRef::Embedded { mime, bytes } => decode_image(bytes, &format!("embedded texture ({mime})"), limits),
    }
}

/// [`load_texture`] with [`Limits::default`].
pub fn load_texture_default(texture: &TextureRef) -> Result<image::RgbaImage> {
    load_texture(texture, &Limits::default())
}

/// Encodes `image` as PNG and writes it atomically.
pub fn save_png(path: impl AsRef<Path>, image: &image::RgbaImage) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, &png_bytes(image, path)?)
}

/// `image` encoded as PNG (`path` names it in errors).
pub fn png_bytes(image: &image::RgbaImage, path: &Path) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png).map_err(|e| Error::input(display(path), format!("cannot encode PNG: {e}")))?;
    Ok(buf)
}

// ---------------------------------------------------------------------------------------------
// Helpers shared by the submodules.

/// The path as text, for error messages.
pub(crate) fn display(path: &Path) -> String {
    path.display().to_string()
}

/// Reads a whole file, refusing directories and files larger than `max_bytes`.
pub(crate) fn read_limited(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let meta = fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_dir() {
        return Err(Error::input(display(path), "is a directory, not a file"));
    }
    check_limit(path, "bytes", meta.len(), max_bytes)?;
    let f = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // `take` guards against a file that grows while it is read.
    f.take(max_bytes.saturating_add(1)).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    check_limit(path, "bytes", bytes.len() as u64, max_bytes)?;
    Ok(bytes)
}

/// Reads a JSON file into a generic tree (landmarks, regions, markers), refusing files above
/// [`Limits::default`]'s `max_json_bytes`.
pub(crate) fn read_json_value(path: &Path) -> Result<serde_json::Value> {
    let bytes = read_limited(path, Limits::default().max_json_bytes)?;
    serde_json::from_slice(&bytes).map_err(|e| json_error(path, &e))
}

/// `Err(LimitExceeded)` when `found > limit`.
pub(crate) fn check_limit(path: &Path, quantity: &str, found: u64, limit: u64) -> Result<()> {
    if found > limit {
        return Err(Error::LimitExceeded { what: display(path), quantity: quantity.to_string(), found, limit });
    }
    Ok(())
}

/// A serde_json error as [`Error::Parse`] with its line and column as the location.
pub(crate) fn json_error(path: &Path, e: &serde_json::Error) -> Error {
    let msg = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let msg = msg.strip_suffix(&suffix).map(str::to_string).unwrap_or(msg);
    let location = if e.line() > 0 { Some(format!("line {}, column {}", e.line(), e.column())) } else { None };
    Error::parse(path, location, msg)
}

/// Decodes an image under `limits`; `what` names it in errors.
fn decode_image(bytes: &[u8], what: &str, limits: &Limits) -> Result<image::RgbaImage> {
    use image::ImageReader;
    use std::io::Cursor;
    let open = || -> Result<ImageReader<Cursor<&[u8]>>> {
        let r = ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| Error::parse(what, None, format!("cannot read image: {e}")))?;
        if r.format().is_none() {
            return Err(Error::parse(what, None, "not a PNG image (unrecognised image format)"));
        }
        Ok(r)
    };
    let (w, h) = open()?.into_dimensions().map_err(|e| Error::parse(what, None, format!("cannot read image header: {e}")))?;
    let lim = |quantity: &str, found: u64, limit: u64| {
        if found > limit { Err(Error::LimitExceeded { what: what.to_string(), quantity: quantity.to_string(), found, limit }) } else { Ok(()) }
    };
    lim("image width (pixels)", w as u64, limits.max_image_dimension as u64)?;
    lim("image height (pixels)", h as u64, limits.max_image_dimension as u64)?;
    lim("image pixels", w as u64 * h as u64, limits.max_image_pixels)?;
    let mut reader = open()?;
    let mut il = image::Limits::default();
    il.max_image_width = Some(limits.max_image_dimension);
    il.max_image_height = Some(limits.max_image_dimension);
    // 16-bit RGBA is 8 bytes a pixel; leave room for the decoder's own buffers.
    il.max_alloc = Some(limits.max_image_pixels.saturating_mul(8).saturating_add(64 << 20));
    reader.limits(il);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(l) => Error::input(what, format!("image refused by decoder limits: {l}")),
        other => Error::parse(what, None, format!("cannot decode image: {other}")),
    })?;
    Ok(img.into_rgba8())
}
