//! Binary glTF reader: any bytes give a validated mesh (and texture) or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_mesh::io::parse_glb;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(contents) = parse_glb(bytes, Path::new("fuzz.glb")) {
        contents.mesh.validate().unwrap();
        if let Some(texture) = contents.texture {
            texture.validate().unwrap();
        }
    }
});
