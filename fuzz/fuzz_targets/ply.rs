//! PLY reader, ASCII and binary (both endians): any bytes give a validated mesh or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_mesh::io::parse_ply;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(mesh) = parse_ply(bytes, Path::new("fuzz.ply")) {
        mesh.validate().unwrap();
    }
});
