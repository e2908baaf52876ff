//! COLMAP text model reader (`cameras.txt`, `images.txt`, `points3D.txt`): any text gives a checked
//! reconstruction or a typed error, never a panic. The input is the three files separated by NUL
//! bytes; seeds from crates/ingest/tests/python/fuzz_seeds.py.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_ingest::colmap::parse_text;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    let mut parts = text.splitn(3, '\0');
    let (cameras, images, points) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let dir = Path::new("model");
    if let Ok(rec) = parse_text(cameras, images, points, dir) {
        rec.validate(dir).unwrap();
        for id in rec.registered() {
            assert!(rec.images[&id].world_from_camera.unwrap().translation.is_finite());
        }
    }
});
