//! OBJ reader: any bytes give a validated mesh or a typed error (as `read_obj` does, non-UTF-8 is an error).
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_mesh::io::parse_obj;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    if let Ok(mesh) = parse_obj(text, Path::new("fuzz.obj")) {
        mesh.validate().unwrap();
    }
});
