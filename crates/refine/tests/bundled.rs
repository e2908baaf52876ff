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
