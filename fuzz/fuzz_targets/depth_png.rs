//! Dense depth PNG reader (`Depths/NNNN.png`): any bytes give a depth image or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_data::image_io::parse_depth_png;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(depth) = parse_depth_png(bytes, Path::new("fuzz.png"), 64.0) {
        assert_eq!(depth.depth_m.len(), depth.width as usize * depth.height as usize);
        assert!(depth.depth_m.iter().all(|d| (0.0..=65535.0 / 64.0).contains(d)));
    }
});
