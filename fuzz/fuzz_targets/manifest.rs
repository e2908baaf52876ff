//! Dataset `manifest.json` reader: any text gives a manifest or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_synth::generate::parse_manifest;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    if let Ok(manifest) = parse_manifest(text, Path::new("manifest.json")) {
        let _ = manifest.dataset_depth_scale();
    }
});
