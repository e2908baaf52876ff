//! The JSON half of a refiner checkpoint: any text gives a checked model description or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_refine::checkpoint::CheckpointMeta;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    if let Ok(meta) = CheckpointMeta::parse(text, Path::new("refiner.json")) {
        meta.model.validate().unwrap();
    }
});
