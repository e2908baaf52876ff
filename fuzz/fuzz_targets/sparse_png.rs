//! Sparse depth PNG reader (`Pcds_N/NNNN.png`): any bytes give measurements inside the image, in pixel
//! order, or a typed error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use terramesh_data::image_io::parse_sparse_png;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(sparse) = parse_sparse_png(bytes, Path::new("fuzz.png"), 100.0) {
        assert!(sparse.points.iter().all(|p| p.row < sparse.height && p.col < sparse.width && p.depth_m > 0.0));
        assert!(sparse.points.windows(2).all(|w| (w[0].row, w[0].col) < (w[1].row, w[1].col)));
    }
});
