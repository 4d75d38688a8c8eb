//! GLB loader (mesh and morph targets): a result or an error; never a panic or a hang.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = fr_fuzz::check_mesh_loader("glb", data);
    match fr_core::io::read_glb_morph_targets_default(&path) {
        Ok(set) => assert_eq!(set.names.len(), set.deltas.len()),
        Err(e) => fr_fuzz::check_error(&e),
    }
});
