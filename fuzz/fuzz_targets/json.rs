//! JSON loaders: source / target landmarks, regions, markers, registration parameters (checked),
//! and the marker CSV, all on the same bytes; each gives a value or an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = fr_fuzz::input_file("json", data);
    if let Err(e) = fr_core::io::read_source_landmarks(&path) {
        fr_fuzz::check_error(&e);
    }
    if let Err(e) = fr_core::io::read_target_landmarks(&path) {
        fr_fuzz::check_error(&e);
    }
    if let Err(e) = fr_core::io::read_regions(&path) {
        fr_fuzz::check_error(&e);
    }
    if let Err(e) = fr_core::io::read_markers(&path) {
        fr_fuzz::check_error(&e);
    }
    if let Err(e) = fr_core::io::read_params(&path, fr_core::pipeline::RegisterParams::check) {
        fr_fuzz::check_error(&e);
    }
    let csv = fr_fuzz::input_file("csv", data);
    if let Err(e) = fr_core::io::read_marker_csv(&csv) {
        fr_fuzz::check_error(&e);
    }
});
