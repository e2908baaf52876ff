//! COLMAP binary model reader (`cameras.bin`, `images.bin`, `points3D.bin`): any bytes give a checked
//! reconstruction or a typed error, never a panic or an allocation the bytes do not back. The input is
//! u32 LE length of cameras.bin, u32 LE length of images.bin, then the three files (points3D.bin is
//! the rest); seeds from crates/ingest/tests/python/fuzz_seeds.py.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_ingest::colmap::parse_binary;

fuzz_target!(|bytes: &[u8]| {
    if bytes.len() < 8 {
        return;
    }
    let a = u32::from_le_bytes(bytes[0..4].try_into().unwrap()) as usize;
    let b = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
    let rest = &bytes[8..];
    let a = a.min(rest.len());
    let b = b.min(rest.len() - a);
    let (cameras, rest) = rest.split_at(a);
    let (images, points) = rest.split_at(b);
    let dir = Path::new("model");
    if let Ok(rec) = parse_binary(cameras, images, points, dir) {
        rec.validate(dir).unwrap();
        for id in rec.registered() {
            assert!(rec.images[&id].world_from_camera.unwrap().translation.is_finite());
        }
    }
});
