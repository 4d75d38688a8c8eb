//! Helpers shared by the fuzz targets.
//!
//! fr's loaders read files (they name the file in every error), so each input is written to a
//! scratch file, private to this process, and loaded from there.

use std::path::PathBuf;

/// Writes `data` to `<scratch>/input.<ext>` and returns the path. The scratch folder is under
/// `/dev/shm` when it exists (no disk traffic), else the system temporary folder.
pub fn input_file(ext: &str, data: &[u8]) -> PathBuf {
    let base = if std::path::Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
    let dir = base.join(format!("fr-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch folder");
    let path = dir.join(format!("input.{ext}"));
    std::fs::write(&path, data).expect("write fuzz input");
    path
}

/// Every error must name what it is about: a non-empty message.
pub fn check_error(e: &fr_core::Error) {
    assert!(!e.to_string().trim().is_empty(), "empty error message: {e:?}");
}

/// Loads `data` as a `.ext` mesh file: the mesh must validate, or the error must name the
/// problem. Returns the input file's path (for targets that read it again).
pub fn check_mesh_loader(ext: &str, data: &[u8]) -> PathBuf {
    let path = input_file(ext, data);
    match fr_core::io::read_mesh_default(&path) {
        Ok(mesh) => mesh.validate(&format!("fuzzed {ext}")).expect("read_mesh returned an invalid mesh"),
        Err(e) => check_error(&e),
    }
    path
}
