//! The real structure-from-motion path on the tiny preset (COLMAP through pycolmap), when the
//! interpreter named by `TERRAMESH_PYTHON` has pycolmap; skipped with a message otherwise.

use terramesh_data::generate::{GenConfig, Preset};
use terramesh_data::layout::Dataset;
use terramesh_data::sfm::{Alignment, pycolmap_version};
use terramesh_data::sparse::{NoiseStats, pair_up};
use terramesh_data::{NoProgress, generate_dataset};

#[test]
fn tiny_preset_with_pycolmap_gives_plausible_sfm_noise() {
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with pycolmap 4.2.1 to run the SfM test");
        return;
    };
    let version = match pycolmap_version(&python) {
        Ok(v) => v,
        Err(e) => {
            println!("skipped: {e}");
            return;
        }
    };
    let mut cfg = GenConfig::preset(Preset::Tiny);
    if let Some(s) = cfg.sfm.as_mut() {
        s.python = python;
    }
    let dir = tempfile::tempdir().unwrap();
    let report = generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    assert_eq!(report.manifest.pycolmap_version.as_deref(), Some(version.as_str()));
    let ds = Dataset::open(dir.path(), cfg.camera.depth_scale).unwrap();
    let (mut pairs, mut frames, mut with_points) = (Vec::new(), 0, 0);
    for seq in ds.all_sequences().unwrap() {
        for id in seq.frame_ids().unwrap() {
            let noisy = seq.sample(&id, 1000, true).unwrap();
            let gt = seq.read_sparse(&id, 1000, false).unwrap();
            // Same pixels; the noiseless depth is the dense depth there, exactly.
            let p = pair_up(&noisy.sparse, &gt).unwrap();
            for q in &gt.points {
                assert_eq!(q.depth_m, noisy.depth.get(q.row, q.col));
            }
            frames += 1;
            if !p.is_empty() {
                with_points += 1;
            }
            pairs.extend(p);
        }
    }
    assert_eq!(frames, 18);
    assert!(with_points >= 15, "SfM gave points for only {with_points} of 18 keyframes");
    let stats = NoiseStats::from_pairs(pairs.iter().copied());
    println!("tiny preset SfM noise (N = 1000): {stats:?}");
    // The noisy depth is not the ground truth ...
    let identical = pairs.iter().filter(|(a, b)| a == b).count();
    assert!(identical * 5 < pairs.len(), "{identical} of {} noisy depths equal the ground truth", pairs.len());
    // ... but close to it the way SfM is: at 500 m, a median error of centimetres to a few metres.
    assert!(
        (1e-4..0.01).contains(&stats.median_rel_error),
        "median relative error {} is implausible for SfM at ~500 m",
        stats.median_rel_error
    );
    assert!(stats.points > 18 * 300, "only {} points", stats.points);
    // The manifest records it all.
    let m = &report.manifest;
    assert_eq!(m.sequences.iter().map(|s| s.sfm_succeeded + s.sfm_failed.len()).sum::<usize>(), 18);
    assert_eq!(cfg.sfm.as_ref().unwrap().alignment, Alignment::CentresThenDepth);
    assert!(m.noise_total[&1000].points == stats.points);
    assert!(m.sequences.iter().all(|s| s.centres_only_median_abs_error_m.is_some()));
}
