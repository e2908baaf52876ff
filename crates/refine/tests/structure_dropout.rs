//! The structure dropout finds roofs in generated keyframes: on the fixture keyframes (generator-v4
//! `train-cpu` test-xd, both cameras) it marks raised patches whose true depths sit well above the
//! frame's median, and removes the sparse depths on them and only those.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use terramesh_data::Dataset;
use terramesh_refine::augment::{SparseAugment, structure_patch, without_a_roof};
use terramesh_refine::train::{prepare_sample, score};

#[test]
fn structure_dropout_finds_and_empties_roofs_in_generated_keyframes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let (mut frames, mut found, mut dropped) = (0, 0, 0);
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            frames += 1;
            let w = s.depth.width as usize;
            let mut valid: Vec<f64> = s.depth.depth_m.iter().copied().filter(|d| *d > 0.0).collect();
            valid.sort_by(f64::total_cmp);
            let median = valid[valid.len() / 2];
            for seed in 0..4 {
                let Some(mask) = structure_patch(&s.depth, &s.sparse, &mut ChaCha8Rng::seed_from_u64(seed)) else { continue };
                found += 1;
                let area = mask.iter().filter(|m| **m).count();
                let mean = s.depth.depth_m.iter().zip(&mask).filter(|(_, m)| **m).map(|(d, _)| d).sum::<f64>() / area as f64;
                eprintln!("{} {id}: patch {area} px, mean depth {mean:.1} m against median {median:.1} m", seq.name());
                assert!(mean < 0.98 * median, "{} {id}: the patch is not raised ({mean:.1} vs {median:.1} m)", seq.name());
                let on = s.sparse.points.iter().filter(|p| mask[p.row as usize * w + p.col as usize]).count();
                assert!(on > 0 && on < s.sparse.points.len() / 2, "{on} of {} points on the patch", s.sparse.points.len());
                // As an augmentation (nothing else drawn): the points that go are raised ones, fewer than half.
                let aug = SparseAugment { structure_dropout_p: 1.0, ..SparseAugment::none() };
                let mut t = s.clone();
                aug.apply(&mut t, &mut ChaCha8Rng::seed_from_u64(seed));
                let kept: std::collections::HashSet<(u32, u32)> = t.sparse.points.iter().map(|p| (p.row, p.col)).collect();
                let gone: Vec<f64> = s
                    .sparse
                    .points
                    .iter()
                    .filter(|p| !kept.contains(&(p.row, p.col)))
                    .map(|p| s.depth.depth_m[p.row as usize * w + p.col as usize])
                    .collect();
                assert!(gone.len() < s.sparse.points.len() / 2);
                if !gone.is_empty() {
                    dropped += 1;
                    let m = gone.iter().sum::<f64>() / gone.len() as f64;
                    assert!(m < 0.98 * median, "the dropped points are not raised ({m:.1} vs {median:.1} m)");
                }
            }
        }
    }
    eprintln!("{found} patches in {} draws, {dropped} dropouts", frames * 4);
    assert!(found * 4 >= frames, "roofs found in only {found} of {} draws", frames * 4);
    assert!(dropped * 4 >= frames, "roofs dropped in only {dropped} of {} draws", frames * 4);
}

/// What `terramesh bench --drop-roofs` scores: without the depths on a roof, the initial mesh sags it
/// towards the ground: its l2 rises on at least three in four fixture keyframes that have one (a small
/// roof seen from 500 m can go either way with the SfM noise), and by more than 5 % on average.
#[test]
fn without_a_roof_the_initial_mesh_sags_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let model = terramesh_refine::ModelConfig::transfer();
    let mut cache = std::collections::HashMap::new();
    let mut worse = Vec::new();
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            let Some(fewer) = without_a_roof(&s.depth, &s.sparse, 7) else { continue };
            assert!(fewer.points.len() < s.sparse.points.len());
            let t = terramesh_data::Sample { sparse: fewer, ..s.clone() };
            let [a, b] = [&s, &t].map(|x| {
                let p = prepare_sample(&model, x, &mut cache).unwrap();
                score(std::slice::from_ref(&p), std::slice::from_ref(&p.truth.initial)).unwrap().l2
            });
            eprintln!("{} {id}: initial l2 {a:.3} m with every depth, {b:.3} m without the roof's", seq.name());
            worse.push((a, b));
        }
    }
    let rose = worse.iter().filter(|(a, b)| b > a).count();
    let (sa, sb) = worse.iter().fold((0.0, 0.0), |(x, y), (a, b)| (x + a, y + b));
    assert!(worse.len() >= 4 && rose * 4 >= worse.len() * 3 && sb > 1.05 * sa, "{worse:?}");
}

