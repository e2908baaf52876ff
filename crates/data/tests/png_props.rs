//! Property tests of the depth and sparse-depth PNG writers: for random images (1 x 1 up to 40 x 40,
//! every storable depth from the smallest to 65535 / scale, holes, scales from 0.5 to 1000 values per
//! metre), what the writer stores reads back as the image quantised to 1 / scale metres, through the
//! file readers and the in-memory ones alike. Fixed seed, no failure files.

use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use terramesh_data::image_io::{
    DepthImage, SparseDepthImage, SparsePoint, depth_to_u16, parse_depth_png, parse_sparse_png, read_depth_png,
    read_sparse_png, write_depth_png, write_sparse_png,
};

fn config() -> Config {
    Config { cases: 128, rng_seed: RngSeed::Fixed(13), failure_persistence: None, ..Config::default() }
}

/// Depth scales of real data (64, 100) and extremes.
fn scale() -> impl Strategy<Value = f64> {
    prop_oneof![Just(64.0), Just(100.0), Just(0.5), Just(1.0), Just(1000.0), 0.5f64..1000.0]
}

/// A stored 16-bit value: 0 (no data) or anything up to 65535, extremes weighted up.
fn stored() -> impl Strategy<Value = u16> {
    prop_oneof![2 => Just(0u16), 1 => Just(1u16), 1 => Just(65535u16), 6 => any::<u16>()]
}

/// A depth image at `scale`: each pixel a stored value / scale, nudged by up to a third of a step so
/// that the writer has to round.
fn depth_image(scale: f64) -> impl Strategy<Value = DepthImage> {
    (1u32..=40, 1u32..=40).prop_flat_map(move |(w, h)| {
        proptest::collection::vec((stored(), -0.33f64..0.33), (w * h) as usize).prop_map(move |px| {
            let depth_m = px
                .into_iter()
                .map(|(v, nudge)| if v == 0 { 0.0 } else { ((f64::from(v) + nudge).clamp(0.51, 65535.49)) / scale })
                .collect();
            DepthImage::new(w, h, depth_m).unwrap()
        })
    })
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn depth_png_round_trips_to_the_quantised_image((scale, image) in scale().prop_flat_map(|s| (Just(s), depth_image(s)))) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        write_depth_png(&path, &image, scale).unwrap();
        let expected = image.quantized(scale).unwrap();
        let back = read_depth_png(&path, scale).unwrap();
        prop_assert_eq!(&back, &expected);
        prop_assert_eq!(&parse_depth_png(&std::fs::read(&path).unwrap(), &path, scale).unwrap(), &expected);
        // Quantisation moves a depth by at most half a step and never turns data into a hole.
        for (a, b) in image.depth_m.iter().zip(&back.depth_m) {
            prop_assert!((a - b).abs() <= 0.5 / scale + 1e-12 * a, "{} -> {}", a, b);
            prop_assert_eq!(*a == 0.0, *b == 0.0);
        }
    }

    #[test]
    fn sparse_png_round_trips_to_the_quantised_points(
        (scale, w, h, points) in (scale(), 1u32..=40, 1u32..=40).prop_flat_map(|(s, w, h)| {
            (Just(s), Just(w), Just(h), proptest::collection::btree_map((0..h, 0..w), 1u16..=65535, 0..=((w * h).min(200) as usize)))
        })
    ) {
        let points: Vec<SparsePoint> = points.iter().map(|(&(row, col), &v)| SparsePoint { row, col, depth_m: f64::from(v) / scale }).collect();
        let sparse = SparseDepthImage::from_points(w, h, points.clone()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.png");
        write_sparse_png(&path, &sparse, scale).unwrap();
        let back = read_sparse_png(&path, scale).unwrap();
        prop_assert_eq!((back.width, back.height), (w, h));
        prop_assert_eq!(back.points.len(), points.len());
        for (p, q) in points.iter().zip(&back.points) {
            prop_assert_eq!((p.row, p.col), (q.row, q.col));
            // Stored as round(depth * scale); reading divides by scale again.
            prop_assert_eq!(q.depth_m, f64::from(depth_to_u16(p.depth_m, scale).unwrap()) / scale);
        }
        prop_assert_eq!(&parse_sparse_png(&std::fs::read(&path).unwrap(), Path::new("s.png"), scale).unwrap(), &back);
    }
}
