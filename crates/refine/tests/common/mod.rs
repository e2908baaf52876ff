//! A synthetic keyframe with a known answer: a ground plane at 60 m with a 12 m tall block, seen by a
//! 64 x 64 camera; RGB shows the block brighter; the sparse depths are exact ground truth at seeded pixels.

#![allow(dead_code)]

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_data::{DepthImage, RgbImage, Sample, SparseDepthImage, SparsePoint};
use terramesh_mesh::{Camera, Pose};
use terramesh_refine::train::{TrainSample, prepare_sample};
use terramesh_refine::ModelConfig;

pub const SIDE: u32 = 64;

/// A keyframe whose block sits at `(col0, row0)` (pixels, top-left) with side `size`.
pub fn sample(seed: u64, col0: u32, row0: u32, size: u32, points: usize) -> Sample {
    let camera = Camera::new(64.0, 64.0, 32.0, 32.0, SIDE, SIDE).unwrap();
    let mut depth = vec![60.0; (SIDE * SIDE) as usize];
    let mut rgb = vec![[60u8, 90, 50]; (SIDE * SIDE) as usize];
    for r in row0..(row0 + size).min(SIDE) {
        for c in col0..(col0 + size).min(SIDE) {
            depth[(r * SIDE + c) as usize] = 48.0;
            rgb[(r * SIDE + c) as usize] = [220, 210, 200];
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut used = std::collections::HashSet::new();
    let mut pts = Vec::new();
    while pts.len() < points {
        let (row, col) = (rng.random_range(0..SIDE), rng.random_range(0..SIDE));
        if used.insert((row, col)) {
            pts.push(SparsePoint { row, col, depth_m: depth[(row * SIDE + col) as usize] });
        }
    }
    Sample {
        split: "test".into(),
        sequence: "synthetic".into(),
        frame_id: format!("{seed:04}"),
        rgb: RgbImage::new(SIDE, SIDE, rgb).unwrap(),
        camera,
        world_from_camera: Pose::default(),
        depth: DepthImage::new(SIDE, SIDE, depth).unwrap(),
        sparse: SparseDepthImage::from_points(SIDE, SIDE, pts).unwrap(),
        n_requested: points,
        noisy: false,
    }
}

/// A small model for these 64 px keyframes: 16 x 16 grid, 64 px backbone input.
pub fn small_model() -> ModelConfig {
    ModelConfig { grid: 16, backbone_px: 64, ..ModelConfig::paper() }
}

/// Prepared training samples with blocks at different places.
pub fn train_samples(model: &ModelConfig, n: usize) -> Vec<TrainSample> {
    let mut cache = HashMap::new();
    (0..n)
        .map(|i| {
            let s = sample(i as u64, 8 + (i as u32 * 7) % 30, 12 + (i as u32 * 11) % 26, 22, 40);
            prepare_sample(model, &s, &mut cache).unwrap()
        })
        .collect()
}

/// The same keyframe `n` times (an epoch of `n` steps at batch 1 overfits it).
pub fn repeated(model: &ModelConfig, n: usize) -> Vec<TrainSample> {
    let mut cache = HashMap::new();
    let s = sample(0, 8, 12, 22, 40);
    (0..n).map(|_| prepare_sample(model, &s, &mut cache).unwrap()).collect()
}
