//! `Cams/NNNN.txt` parser: any text gives a valid camera and pose or a typed error, and what it gives
//! survives its own writer.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_mesh::CamsFile;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    let path = Path::new("fuzz.txt");
    if let Ok(cams) = CamsFile::parse(text, path) {
        cams.camera.validate().unwrap();
        let again = CamsFile::parse(&cams.to_text().unwrap(), path).unwrap();
        assert_eq!(again, cams);
    }
});
