//! The real structure-from-motion path on the tiny preset (COLMAP through pycolmap), when the
//! interpreter named by `TERRAMESH_PYTHON` has pycolmap; skipped with a message otherwise. A resumed run
//! writes the uninterrupted run's manifest, byte for byte.

use terramesh_synth::generate::{GenConfig, Preset};
use terramesh_data::layout::Dataset;
use terramesh_synth::sfm::{Alignment, pycolmap_version};
use terramesh_synth::sparse::{NoiseStats, pair_up};
use terramesh_synth::{NoProgress, generate_dataset};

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

    // Resuming recomputes every statistic from generation.json (the SfM noise of each frame) and the
    // files: with nothing left to do, the manifest comes out byte for byte as the uninterrupted run's.
    let manifest = dir.path().join("manifest.json");
    let written = std::fs::read(&manifest).unwrap();
    std::fs::remove_file(&manifest).unwrap();
    let again = generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    assert_eq!(again.timing.iter().map(|t| t.rendered + t.sparse_written).sum::<usize>(), 0);
    assert!(std::fs::read(&manifest).unwrap() == written, "the resumed run's manifest differs from the uninterrupted run's");
}

/// `sensat-tiny` through real COLMAP with the realism top-ups: the drone capture (holes, noise, blur,
/// JPEG) still reconstructs, the pipeline's own noise is SfM-like, and the written sparse depths land on
/// the real SensatUrban keyframe's tables (DESIGN.md "Real data"). The bands are what 18 keyframes of two
/// worlds allow: the real keyframe's numbers are 17 % outliers (0.52 % median relative error), by edge
/// band 28 / 20 / 18 / 7 % outliers, 91 % behind the surface, an outlier's nearest neighbour an outlier
/// 55 % of the time (base rate 17 %), structures' share of the points 1.2 times their share of the pixels.
/// A frame whose sparse depth is lost is redone identically (COLMAP, densification and errors are seeded).
#[test]
fn sensat_tiny_with_pycolmap_lands_on_the_real_statistics() {
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with pycolmap 4.2.1 to run the SfM test");
        return;
    };
    if let Err(e) = pycolmap_version(&python) {
        println!("skipped: {e}");
        return;
    }
    let mut cfg = GenConfig::preset(Preset::SensatTiny);
    if let Some(s) = cfg.sfm.as_mut() {
        s.python = python;
    }
    let sfm = cfg.sfm.as_ref().unwrap();
    assert!(sfm.densify.is_some() && sfm.structured_noise.is_some() && sfm.extra_noise.is_none() && cfg.capture.holes.is_some());
    let dir = tempfile::tempdir().unwrap();
    let report = generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    let m = &report.manifest;
    let ok: usize = m.sequences.iter().map(|s| s.sfm_succeeded).sum();
    assert!(ok >= 15, "SfM succeeded on only {ok} of 18 keyframes: {:?}", m.sequences.iter().map(|s| &s.sfm_failed).collect::<Vec<_>>());
    let stats = m.noise_total[&1000];
    println!("sensat-tiny noise (N = 1000): {stats:?}");
    for s in &m.sequences {
        println!("{}: holes {:.2} %, pipeline alone {:?}, realism {:?}", s.plan.name, 100.0 * s.hole_fraction, s.pipeline_noise, s.realism);
        // What COLMAP measured before the top-ups: not exact, not wild.
        let p = s.pipeline_noise.unwrap();
        assert!((2e-4..0.005).contains(&p.median_rel_error), "pipeline median relative error {}", p.median_rel_error);
        assert!((0.02..0.10).contains(&s.hole_fraction), "{:.3} of the pixels are holes", s.hole_fraction);
        // Densified to the full N where SfM worked.
        assert!(s.sparse[&1000].frames_full + s.sfm_failed.len() >= 8, "{}: {:?}", s.plan.name, s.sparse[&1000]);
    }
    assert!((0.003..0.009).contains(&stats.median_rel_error), "median relative error {}", stats.median_rel_error);
    assert!((0.10..0.25).contains(&stats.outlier_fraction), "outlier fraction {}", stats.outlier_fraction);
    let ratio = stats.mean_abs_error_m / stats.median_abs_error_m;
    assert!(ratio >= 3.0, "mean / median absolute error {ratio}");
    assert!(stats.points > 18 * 900, "only {} points", stats.points);

    let mut profiles = m.realism_by_split.values().map(|r| r.profile.unwrap());
    for p in profiles.by_ref() {
        // Points on structures in proportion to their area (real: 54 % of the points on 45 %).
        assert!(
            p.structure_point_share >= p.structure_pixel_share && p.structure_point_share <= 1.5 * p.structure_pixel_share + 0.02,
            "structures hold {:.3} of the pixels and {:.3} of the points",
            p.structure_pixel_share,
            p.structure_point_share
        );
        let bands = [(0.18, 0.36), (0.12, 0.28), (0.08, 0.28), (0.04, 0.11)];
        for (b, (lo, hi)) in bands.iter().enumerate() {
            assert!((*lo..*hi).contains(&p.band_outlier_rate[b]), "band {b} outlier rate {:?}", p.band_outlier_rate);
        }
        assert!(p.band_outlier_rate[0] > 2.5 * p.band_outlier_rate[3], "{:?}", p.band_outlier_rate);
        assert!((0.82..0.98).contains(&p.behind_share), "behind share {}", p.behind_share);
        assert!(p.outlier_neighbour_rate > 1.8 * p.outlier_rate, "neighbour rate {} at base rate {}", p.outlier_neighbour_rate, p.outlier_rate);
    }
    for r in m.realism_by_split.values() {
        // Shadows and texture like real capture (real: 7-15 % dark, median gradient 0.021, saturation 0.20-0.41).
        let i = r.images;
        assert!((0.04..0.25).contains(&i.dark_share), "dark share {}", i.dark_share);
        assert!((0.012..0.035).contains(&i.median_gradient), "median gradient {}", i.median_gradient);
        assert!((0.15..0.5).contains(&i.mean_saturation), "saturation {}", i.mean_saturation);
    }

    // A lost sparse depth is redone, through COLMAP and both top-ups, to the same bytes.
    let seq = dir.path().join("test/001_urban");
    let lost = seq.join("Pcds_1000/0004.png");
    let before = std::fs::read(&lost).unwrap();
    let manifest_before = std::fs::read(dir.path().join("manifest.json")).unwrap();
    std::fs::remove_file(&lost).unwrap();
    let again = generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    assert_eq!(again.timing.iter().map(|t| t.sparse_written).sum::<usize>(), 1);
    assert_eq!(std::fs::read(&lost).unwrap(), before);
    assert_eq!(std::fs::read(dir.path().join("manifest.json")).unwrap(), manifest_before);
}
