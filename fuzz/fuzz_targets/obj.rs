//! OBJ loader: any bytes must give a mesh that validates, or an error; never a panic or a hang.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    fr_fuzz::check_mesh_loader("obj", data);
});
