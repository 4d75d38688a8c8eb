//! PLY loader (ascii and binary): a mesh that validates, or an error; never a panic or a hang.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = fr_fuzz::input_file("ply", data);
    match fr_core::io::read_mesh_default(&path) {
        Ok(mesh) => mesh.validate("fuzzed ply").expect("read_mesh returned an invalid mesh"),
        Err(e) => fr_fuzz::check_error(&e),
    }
});
