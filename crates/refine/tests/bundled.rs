//! The model TerraMesh ships: it loads (half-precision storage into an f32 model) and refines held-out
//! test keyframes of both camera models to a lower mean l2 than their initial meshes.
//!
//! The fixtures under `test_data/keyframes` are keyframes 0000 and 0006 of each sequence of the
//! cross-domain test split (`test-xd`) of the generator-v4 `train-cpu` dataset: a world kind and
//! appearance families the model never saw in training; in the dataset layout, depth scale 100.

use std::collections::HashMap;
use std::path::Path;

use tch::Device;
use terramesh_data::Dataset;
use terramesh_refine::train::{prepare_sample, refine_samples, score};
use terramesh_refine::{Refiner, bundled_model};

#[test]
fn bundled_model_refines_held_out_keyframes_below_their_initial_l2() {
    tch::set_num_threads(2);
    let refiner = Refiner::load(&bundled_model(), Device::Cpu).expect("the bundled model is in the repository");
    for (_, t) in refiner.var_store().variables() {
        assert!(t.kind() == tch::Kind::Float, "the bundled model must load as f32, got {:?}", t.kind());
    }
    let info = refiner.training().expect("the bundled model records its training");
    assert!(info.noisy && info.sparse_points == 1000, "{info:?}");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let mut cache = HashMap::new();
    let mut samples = Vec::new();
    let mut focal = std::collections::BTreeSet::new();
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            focal.insert(s.camera.fx as i64);
            samples.push(prepare_sample(refiner.config(), &s, &mut cache).unwrap());
        }
    }
    assert!(samples.len() >= 4 && focal.len() == 2, "fixtures of both camera models: {focal:?}");
    let initial = score(&samples, &samples.iter().map(|s| s.truth.initial.clone()).collect::<Vec<_>>()).unwrap();
    let refined = score(&samples, &refine_samples(&refiner, &samples, 4).unwrap()).unwrap();
    assert_eq!(refined.lost, 0);
    assert!(refined.l2 < initial.l2, "refined l2 {:.3} m, initial {:.3} m", refined.l2, initial.l2);
    assert!(refined.coverage > 0.95 * initial.coverage, "{refined:?} vs {initial:?}");
}

#[test]
fn the_frozen_inference_path_gives_the_trainable_networks_meshes() {
    tch::set_num_threads(2);
    // A loaded refiner runs frozen (batch norms folded, channels-last, the reduce layers moved before
    // the sampling); the same weights in the trainable network give the same meshes up to rounding.
    let frozen = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    assert!(frozen.net().is_frozen());
    let (weights, _) = terramesh_refine::checkpoint::checkpoint_paths(&bundled_model());
    let plain = Refiner::new(*frozen.config(), Device::Cpu, 0).unwrap();
    terramesh_refine::checkpoint::load_into(plain.var_store(), terramesh_refine::checkpoint::read_tensors(&weights).unwrap(), &weights).unwrap();
    assert!(!plain.net().is_frozen());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let mut cache = HashMap::new();
    let mut samples = Vec::new();
    for seq in dataset.sequences("test").unwrap().into_iter().take(2) {
        let id = seq.frame_ids().unwrap()[0].clone();
        samples.push(prepare_sample(frozen.config(), &seq.sample(&id, 1000, true).unwrap(), &mut cache).unwrap());
    }
    let a = refine_samples(&frozen, &samples, 2).unwrap();
    let b = refine_samples(&plain, &samples, 2).unwrap();
    let (mut worst, mut moved) = (0f64, 0f64);
    for ((ma, mb), s) in a.iter().zip(&b).zip(&samples) {
        for ((va, vb), v0) in ma.vertices.iter().zip(&mb.vertices).zip(&s.truth.initial.vertices) {
            worst = worst.max((*va - *vb).length() / v0.z);
            moved = moved.max((*vb - *v0).length());
        }
    }
    assert!(moved > 0.05, "the model moves vertices (max {moved} m), so the comparison means something");
    assert!(worst < 1e-5, "frozen and trainable meshes differ by {worst} of the depth");
}
