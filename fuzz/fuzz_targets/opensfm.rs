//! OpenSfM / OpenDroneMap reader (`reconstruction.json`, `tracks.csv`): any text gives a checked
//! reconstruction or a typed error, never a panic. The input is the two files separated by a NUL
//! byte; seeds from crates/ingest/tests/python/fuzz_seeds.py.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_ingest::opensfm::parse_opensfm;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    let (json, tracks) = text.split_once('\0').unwrap_or((text, ""));
    let dir = Path::new("project");
    if let Ok(rec) = parse_opensfm(json, tracks, dir) {
        rec.validate(dir).unwrap();
        for id in rec.registered() {
            assert!(rec.images[&id].world_from_camera.unwrap().translation.is_finite());
        }
    }
});
