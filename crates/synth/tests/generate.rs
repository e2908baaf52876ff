//! The generator: layout and manifest, noiseless sparse depth equal to the dense depth, byte-identical
//! reproduction from the seed, and resuming.

mod common;

use std::path::Path;

use terramesh_synth::generate::{GenConfig, Preset, SequenceTiming, SplitSpec, read_manifest};
use terramesh_data::layout::Dataset;
use terramesh_synth::trajectory::TrajectorySpec;
use terramesh_synth::{NoProgress, generate_dataset};

use common::files;

/// A small, SfM-free configuration: 2 sequences of 3 x 2 keyframes at 96 x 96.
fn config() -> GenConfig {
    let mut c = GenConfig::preset(Preset::Tiny);
    c.seed = 17;
    c.splits = vec![SplitSpec::new("train", 1), SplitSpec::new("test", 1)];
    c.camera = c.camera.resized(96, 96);
    c.trajectory = TrajectorySpec { per_row: 3, rows: 2, ..c.trajectory };
    c.sparse_counts = vec![50, 200];
    c.terrain_spacing_m = 2.0;
    c.dsm_resolution_m = 1.0;
    c.render.shadow_map_px = 256;
    c.sfm = None;
    c.write_meshes = true;
    c
}


#[test]
fn generation_is_reproducible_complete_and_resumable() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let cfg = config();
    let report = generate_dataset(&cfg, a.path(), &NoProgress).unwrap();
    assert_eq!(report.timing.iter().map(|t| t.rendered).sum::<usize>(), 12);
    generate_dataset(&cfg, b.path(), &NoProgress).unwrap();
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{} differs between two runs with the same seed", k.display());
    }
    // 2 sequences x 6 frames x (Cams, Images, Depths, Meshes, 2 x Pcds_N_gt), plus per sequence
    // generation.json, dsm.png, dsm.json, plus manifest.json.
    assert_eq!(fa.len(), 2 * 6 * 6 + 2 * 3 + 1, "{:#?}", fa.keys().collect::<Vec<_>>());
    assert!(fa.keys().all(|k| !k.to_string_lossy().contains("Pcds_50/")), "no noisy depth without SfM");

    // One split of the plan alone: the test sequence keeps its number, world and every byte, and the
    // manifest lists only it.
    let only = tempfile::tempdir().unwrap();
    let test_only = GenConfig { only_splits: vec!["test".into()], ..cfg.clone() };
    let r = generate_dataset(&test_only, only.path(), &NoProgress).unwrap();
    assert_eq!(r.manifest.sequences.len(), 1);
    let fo = files(only.path());
    let in_test = |m: &std::collections::BTreeMap<std::path::PathBuf, Vec<u8>>| {
        m.iter().filter(|(k, _)| k.starts_with("test")).map(|(k, v)| (k.clone(), v.clone())).collect::<Vec<_>>()
    };
    assert!(!in_test(&fo).is_empty());
    assert_eq!(in_test(&fo), in_test(&fa), "the test split alone differs from the test split of the whole plan");
    assert!(fo.keys().all(|k| k.starts_with("test") || k == Path::new("manifest.json")), "{:?}", fo.keys().collect::<Vec<_>>());
    // ... but never into a folder that holds the plan's other splits: that run would remove them.
    let refused = generate_dataset(&test_only, a.path(), &NoProgress);
    assert!(matches!(&refused, Err(terramesh_synth::SynthError::BadParameter { name: "only_splits", value, .. }) if value.contains("train/000_suburban")), "{refused:?}");
    assert!(files(a.path()) == fa, "the refused run changed the dataset");
    // The other way round: the whole plan into the one-split folder completes it, keeping the test split.
    let whole = generate_dataset(&cfg, only.path(), &NoProgress).unwrap();
    assert_eq!(whole.timing.iter().map(|t| t.rendered).collect::<Vec<_>>(), vec![6, 0]);
    assert!(files(only.path()) == fa, "the completed folder differs from the whole plan's");

    // A different seed gives different images.
    let c = tempfile::tempdir().unwrap();
    generate_dataset(&GenConfig { seed: 18, ..cfg.clone() }, c.path(), &NoProgress).unwrap();
    let fc = files(c.path());
    let img = Path::new("train/000_suburban/Images/0000.png");
    assert_ne!(fa[img], fc[img]);

    // Re-running does nothing; losing one image re-renders exactly that frame, identically.
    let again = generate_dataset(&cfg, a.path(), &NoProgress).unwrap();
    assert_eq!(again.timing.iter().map(|t| t.rendered + t.sparse_written).sum::<usize>(), 0);
    // ... and timing.json still says what generating the sequences took, not the empty re-run.
    let recorded = |dir: &Path| -> Vec<usize> {
        let t: Vec<SequenceTiming> = serde_json::from_slice(&std::fs::read(dir.join("timing.json")).unwrap()).unwrap();
        t.iter().map(|t| t.rendered).collect()
    };
    assert_eq!(recorded(a.path()), vec![6, 6]);
    std::fs::remove_file(a.path().join(img)).unwrap();
    let again = generate_dataset(&cfg, a.path(), &NoProgress).unwrap();
    assert_eq!(again.timing.iter().map(|t| t.rendered).collect::<Vec<_>>(), vec![1, 0]);
    assert_eq!(recorded(a.path()), vec![1, 6], "the re-rendered sequence's timings are this run's, the other's kept");
    assert_eq!(files(a.path()), fa);

    // A changed parameter invalidates what depends on it: more sparse points rewrite the sparse depth
    // but keep the renders.
    let more = GenConfig { sparse_counts: vec![50, 300], ..cfg.clone() };
    let r = generate_dataset(&more, a.path(), &NoProgress).unwrap();
    assert_eq!(r.timing.iter().map(|t| (t.rendered, t.sparse_written)).collect::<Vec<_>>(), vec![(0, 6), (0, 6)]);

    let m = read_manifest(a.path()).unwrap();
    assert_eq!(m.config, more);
    assert_eq!(m.sequences.len(), 2);
    assert!(m.pycolmap_version.is_none() && m.noise_total.is_empty());
}

#[test]
fn noiseless_sparse_depth_equals_the_dense_depth_at_its_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config();
    generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    let ds = Dataset::open(dir.path(), cfg.camera.depth_scale).unwrap();
    assert_eq!(ds.splits().unwrap(), vec!["train", "test"]);
    let mut frames = 0;
    for seq in ds.all_sequences().unwrap() {
        assert_eq!(seq.sparse_counts(false).unwrap(), vec![50, 200]);
        assert!(seq.sparse_counts(true).unwrap().is_empty());
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 200, false).unwrap();
            assert_eq!(s.sparse.len(), 200);
            assert!(s.depth.valid_count() == 96 * 96, "nadir views see ground everywhere");
            for p in &s.sparse.points {
                assert_eq!(p.depth_m, s.depth.get(p.row, p.col), "{} {id} ({}, {})", seq.name(), p.row, p.col);
            }
            // The 50 are among the 200.
            let small = seq.read_sparse(&id, 50, false).unwrap();
            assert_eq!(small.len(), 50);
            assert!(small.points.iter().all(|p| s.sparse.points.contains(p)));
            // Depth is the nominal ~500 m.
            let mean = s.depth.depth_m.iter().sum::<f64>() / s.depth.depth_m.len() as f64;
            assert!((440.0..540.0).contains(&mean), "{mean}");
            // The visible ground-truth mesh is in the camera frame, in front of the camera.
            let mesh = terramesh_mesh::io::read_ply(&seq.mesh_path(&id, "ply")).unwrap();
            assert!(!mesh.faces.is_empty() && mesh.vertices.iter().all(|v| v.z > 300.0));
            frames += 1;
        }
        let dsm = terramesh_synth::dsm::Dsm::read(seq.dir(), "dsm").unwrap();
        assert!(dsm.heights.iter().all(|h| h.is_finite()));
    }
    assert_eq!(frames, 12);
}

#[test]
fn bad_configurations_are_rejected_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    for bad in [
        GenConfig { sparse_counts: vec![], ..config() },
        GenConfig { splits: vec![], ..config() },
        GenConfig { dsm_resolution_m: 0.0, ..config() },
        GenConfig { only_splits: vec!["val".into()], ..config() },
        GenConfig { camera: terramesh_synth::generate::CameraSpec { altitude_m: 2000.0, ..config().camera }, ..config() },
    ] {
        assert!(matches!(generate_dataset(&bad, dir.path(), &NoProgress), Err(terramesh_synth::SynthError::BadParameter { .. })));
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// A resumed generation recomputes its manifest statistics from `generation.json` (the SfM noise of
/// frames done before the kill), so that record must give back exactly the f64 it was written with; the
/// values are ones a parser without correct rounding returns one ulp off.
#[test]
fn generation_records_read_back_their_statistics_exactly() {
    use terramesh_synth::generate::{FrameRecord, SequenceState, SfmRecord};
    use terramesh_synth::sparse::NoiseStats;
    let tricky = [1.7546217903306627, 7.2316896362404055, 0.1 + 0.2, 1e-300 / 3.0, 5e-324, 123456.78901234567];
    let mut state = SequenceState::default();
    for (k, &v) in tricky.iter().enumerate() {
        let noise = NoiseStats {
            points: k,
            median_abs_error_m: v,
            mean_abs_error_m: v * 3.0,
            rmse_m: v / 7.0,
            p90_abs_error_m: v * 1.1,
            max_abs_error_m: v * 9.0,
            median_rel_error: v / 500.0,
            outlier_fraction: v / 11.0,
            mean_gt_depth_m: 500.0 + v,
        };
        let sfm = SfmRecord {
            ok: true,
            reason: None,
            attempts: 1,
            registered: 5,
            triangulated: 1000,
            centre_rms_m: Some(v / 13.0),
            centres_only_noise: Some(noise),
            pipeline_noise: Some(noise),
            refinement: Some([v, v / 17.0]),
            densified: k * 3,
        };
        let record = FrameRecord {
            row: 0,
            col: k,
            render_fingerprint: "r".into(),
            sparse_fingerprint: Some("s".into()),
            sfm: Some(sfm),
            counts: Default::default(),
            dropped: None,
        };
        state.frames.insert(format!("{k:04}"), record);
    }
    let text = serde_json::to_string_pretty(&state).unwrap();
    let back: SequenceState = serde_json::from_str(&text).unwrap();
    assert_eq!(back, state);
}

/// Regenerating into the folder of another configuration removes the sequences only the earlier one
/// planned (they would otherwise be trained on), and keeps folders the generator never wrote.
#[test]
fn regenerating_removes_sequences_an_earlier_generation_left() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config();
    let planned: Vec<String> = cfg.sequences().iter().map(|p| format!("{}/{}", p.split, p.name)).collect();
    let old = dir.path().join("train/007_rural");
    std::fs::create_dir_all(old.join("Images")).unwrap();
    std::fs::write(old.join("generation.json"), b"{}").unwrap();
    std::fs::write(old.join("Images/0000.png"), b"old").unwrap();
    std::fs::create_dir_all(dir.path().join("preview")).unwrap();
    std::fs::write(dir.path().join("preview/train_007_rural.png"), b"old").unwrap();
    // The sheet of a planned sequence whose frames are (re)rendered now is stale too.
    let redrawn = dir.path().join(format!("preview/{}.png", planned[0].replace('/', "_")));
    std::fs::write(&redrawn, b"old").unwrap();
    let foreign = dir.path().join("test/my_flight");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), b"mine").unwrap();
    generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    assert!(!old.exists() && !dir.path().join("preview/train_007_rural.png").exists());
    assert!(!redrawn.exists());
    assert!(foreign.join("notes.txt").is_file());
    for p in &planned {
        assert!(dir.path().join(p).join("generation.json").is_file(), "{p}");
    }
    let mut names: Vec<String> = ["train", "test"]
        .iter()
        .flat_map(|s| std::fs::read_dir(dir.path().join(s)).unwrap().map(move |e| format!("{s}/{}", e.unwrap().file_name().to_string_lossy())))
        .collect();
    names.sort();
    let mut want = planned.clone();
    want.push("test/my_flight".to_string());
    want.sort();
    assert_eq!(names, want);
}
