//! Helpers shared by the `fr` binary's end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The bundled assets folder.
pub fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets")
}

/// Runs the `fr` binary.
pub fn fr(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fr")).args(args).output().expect("run fr")
}

/// A fresh, empty scratch folder, unique to this test process and `name`.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fr-cli-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A path as `&str` (test paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The bundled ICT source face and its landmarks.
pub fn ict() -> (PathBuf, PathBuf) {
    (assets().join("ict_face/ict_face_neutral.obj"), assets().join("ict_face/landmarks.json"))
}

/// Runs the Khronos glTF validator on `glb` when it is installed (scripts/test.sh installs it and
/// sets FR_REQUIRE_GLTF_VALIDATOR=1, which makes its absence a failure).
pub fn validate_gltf(glb: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/validate_gltf.mjs");
    let required = std::env::var_os("FR_REQUIRE_GLTF_VALIDATOR").is_some();
    match Command::new("node").arg(&script).arg(glb).output() {
        Ok(o) if o.status.code() == Some(2) && !required => eprintln!("glTF validator not installed: {} not validated", glb.display()),
        Ok(o) => assert!(o.status.success(), "glTF validator: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)),
        Err(e) if !required => eprintln!("node not found ({e}): {} not validated", glb.display()),
        Err(e) => panic!("node not found: {e}"),
    }
}
