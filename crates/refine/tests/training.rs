//! Learning is checked by learning: overfitting one keyframe halves its l2; a killed run resumes to the
//! same numbers as an uninterrupted one.

mod common;

use tch::Device;
use terramesh_refine::train::{RunDir, RunOptions, Silent, TrainConfig, recalibrate_batch_norm, refine_samples, score, train};

use common::{small_model, train_samples};

fn config() -> TrainConfig {
    TrainConfig {
        preset: "test".into(),
        model: small_model(),
        epochs: 2,
        batch_size: 2,
        lr: 1e-3,
        l3_samples: 2000,
        state_every_steps: 1,
        ..TrainConfig::cpu()
    }
}

/// 100 steps (two epochs of 50) on one keyframe bring its refined l2 below half the initial mesh's.
#[test]
fn overfitting_one_keyframe_halves_its_l2() {
    tch::set_num_threads(2);
    let samples = common::repeated(&small_model(), 50);
    let one = &samples[..1];
    let initial = score(one, &[samples[0].truth.initial.clone()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { epochs: 2, batch_size: 1, lr: 3e-3, plateau_patience: 1000, state_every_steps: 1000, ..config() };
    let out = train(&cfg, &samples, one, &RunDir(dir.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    assert!(out.finished);
    let best = terramesh_refine::Refiner::load(&RunDir(dir.path().to_path_buf()).best(), Device::Cpu).unwrap();
    let refined = score(one, &refine_samples(&best, one, 1).unwrap()).unwrap();
    assert!(
        refined.l2 < 0.5 * initial.l2,
        "refined l2 {:.3} m vs initial {:.3} m (log: first {:?}, last {:?})",
        refined.l2,
        initial.l2,
        out.records.first().map(|r| r.train.total),
        out.records.last().map(|r| r.train.total)
    );
    // l2 alone rewards a mesh that shrinks; it must still cover most of the image.
    assert!(refined.coverage > 0.85, "{refined:?}");
    // The log has one line per epoch, and the training loss fell.
    let log = std::fs::read_to_string(dir.path().join("train.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    assert!(out.records.last().unwrap().train.total < out.records[0].train.total);
}

/// Stopping after 3 steps (mid second epoch of three) and resuming gives the uninterrupted run's losses
/// for the epoch it stopped in and for the next one, to 1e-6, and its weights exactly; so does a finished
/// shorter run resumed with more epochs.
#[test]
fn killed_training_resumes_to_the_same_result() {
    tch::set_num_threads(2);
    let model = small_model();
    let train_set = train_samples(&model, 4);
    let val_set = train_samples(&model, 2);
    let cfg = TrainConfig { epochs: 3, ..config() };
    let a = tempfile::tempdir().unwrap();
    let whole = train(&cfg, &train_set, &val_set, &RunDir(a.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    assert!(whole.finished && whole.records.len() == 3);

    let b = tempfile::tempdir().unwrap();
    let run = RunDir(b.path().to_path_buf());
    let stop = RunOptions { stop_after_steps: Some(3), ..Default::default() };
    let first = train(&cfg, &train_set, &val_set, &run, Device::Cpu, &stop, &Silent).unwrap();
    assert!(!first.finished && first.records.len() == 1);
    // Without --resume the folder is refused rather than overwritten.
    let err = train(&cfg, &train_set, &val_set, &run, Device::Cpu, &RunOptions::default(), &Silent).unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");
    // One tensor file beside state.json, the one it names. A kill after the next save's tensors were
    // written but before state.json was replaced leaves a newer, unreferenced file: resuming ignores it.
    let state_files = |dir: &std::path::Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("state") && n.ends_with(".safetensors"))
            .collect();
        v.sort();
        v
    };
    let named = state_files(b.path());
    assert_eq!(named.len(), 1, "{named:?}");
    assert!(std::fs::read_to_string(b.path().join("state.json")).unwrap().contains(&named[0]));
    std::fs::write(b.path().join("state-e1-s9.safetensors"), b"half a file").unwrap();
    let resume = RunOptions { resume: true, ..Default::default() };
    let rest = train(&cfg, &train_set, &val_set, &run, Device::Cpu, &resume, &Silent).unwrap();
    assert!(rest.finished && rest.records.len() == 3);
    for (x, y) in whole.records.iter().zip(&rest.records) {
        assert!((x.train.total - y.train.total).abs() < 1e-6, "{:?} vs {:?}", x.train, y.train);
        assert!((x.val.l2 - y.val.l2).abs() < 1e-6, "{:?} vs {:?}", x.val, y.val);
    }
    let wa = std::fs::read(a.path().join("last.safetensors")).unwrap();
    let wb = std::fs::read(b.path().join("last.safetensors")).unwrap();
    assert!(wa == wb, "resumed weights differ from the uninterrupted run's");
    assert_eq!(state_files(b.path()).len(), 1, "{:?}", state_files(b.path()));

    // A finished 2-epoch run resumed with 3 epochs trains the third as the 3-epoch run did: same
    // losses, same weights. Any other change of options is still refused.
    let c = tempfile::tempdir().unwrap();
    let short = RunDir(c.path().to_path_buf());
    let two = TrainConfig { epochs: 2, ..cfg.clone() };
    assert!(train(&two, &train_set, &val_set, &short, Device::Cpu, &RunOptions::default(), &Silent).unwrap().finished);
    let other = TrainConfig { lr: cfg.lr * 2.0, ..cfg.clone() };
    let err = train(&other, &train_set, &val_set, &short, Device::Cpu, &resume, &Silent).unwrap_err();
    assert!(err.to_string().contains("another training configuration"), "{err}");
    let longer = train(&cfg, &train_set, &val_set, &short, Device::Cpu, &resume, &Silent).unwrap();
    assert!(longer.finished && longer.records.len() == 3);
    let (x, y) = (&whole.records[2], &longer.records[2]);
    assert!((x.train.total - y.train.total).abs() < 1e-6 && (x.val.l2 - y.val.l2).abs() < 1e-6, "{x:?} vs {y:?}");
    assert!(std::fs::read(c.path().join("last.safetensors")).unwrap() == wa, "the extended run's weights differ");
}

/// Augmented training (every augmentation at once: symmetries, photometric, density, dropout, noise
/// level) trains, draws the same keyframes in a resumed run as in an uninterrupted one, and refuses
/// keyframes without their dataset sample.
#[test]
fn augmented_training_is_deterministic_and_resumes() {
    tch::set_num_threads(2);
    let model = terramesh_refine::ModelConfig { extra: terramesh_refine::config::ExtraInputs::all(), ..small_model() };
    let mut cache = std::collections::HashMap::new();
    let train_set: Vec<_> = (0..4)
        .map(|i| {
            let s = common::sample(i, 8 + (i as u32 * 7) % 30, 12 + (i as u32 * 11) % 26, 22, 60);
            terramesh_refine::train::prepare_sample(&model, &s, &mut cache).unwrap().with_source(s)
        })
        .collect();
    let val_set = train_samples(&model, 2);
    let mut augment = terramesh_refine::AugmentConfig::transfer();
    augment.sparse.points_min = 20;
    augment.sparse.points_max = 60;
    let cfg = TrainConfig { epochs: 2, augment, model, ..config() };
    let a = tempfile::tempdir().unwrap();
    let provenance = RunOptions { git_commit: Some("abc".into()), git_modified: Some(true), ..Default::default() };
    let whole = train(&cfg, &train_set, &val_set, &RunDir(a.path().to_path_buf()), Device::Cpu, &provenance, &Silent).unwrap();
    assert!(whole.finished && whole.records.iter().all(|r| r.train.total.is_finite()));
    // The checkpoint records how it was trained: the augmentation, the learning rate, the code's state.
    let info = terramesh_refine::Refiner::load(&RunDir(a.path().to_path_buf()).last(), Device::Cpu).unwrap().training().cloned().unwrap();
    assert_eq!((info.augment, info.lr, info.git_commit.as_deref(), info.git_modified), (Some(augment), Some(cfg.lr), Some("abc"), Some(true)));
    let b = tempfile::tempdir().unwrap();
    let run = RunDir(b.path().to_path_buf());
    let stop = RunOptions { stop_after_steps: Some(3), ..Default::default() };
    assert!(!train(&cfg, &train_set, &val_set, &run, Device::Cpu, &stop, &Silent).unwrap().finished);
    let rest = train(&cfg, &train_set, &val_set, &run, Device::Cpu, &RunOptions { resume: true, ..Default::default() }, &Silent).unwrap();
    for (x, y) in whole.records.iter().zip(&rest.records) {
        assert!((x.train.total - y.train.total).abs() < 1e-6, "{:?} vs {:?}", x.train, y.train);
    }
    let wa = std::fs::read(a.path().join("last.safetensors")).unwrap();
    let wb = std::fs::read(b.path().join("last.safetensors")).unwrap();
    assert!(wa == wb, "resumed augmented run differs from the uninterrupted one");
    // Keyframes prepared without their source cannot be augmented: a clear error, not silence.
    let c = tempfile::tempdir().unwrap();
    let plain = train_samples(&model, 2);
    let err = train(&cfg, &plain, &val_set, &RunDir(c.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap_err();
    assert!(err.to_string().contains("keep_source"), "{err}");
}

/// Fine-tuning (`init_from`) starts from the checkpoint's weights: with a vanishing learning rate its
/// first epoch scores about what the checkpoint scored, where a fresh run scores the initial meshes; the new
/// checkpoint records the one it came from, also after a resume; a checkpoint of another model is refused,
/// one that differs only in the backbone's input size is not.
#[test]
fn fine_tuning_starts_from_the_checkpoint_it_is_given() {
    tch::set_num_threads(2);
    let model = small_model();
    let train_set = train_samples(&model, 4);
    let val_set = train_samples(&model, 2);
    let a = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { epochs: 2, lr: 3e-3, ..config() };
    let parent = train(&cfg, &train_set, &val_set, &RunDir(a.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    let parent_l2 = parent.records.last().unwrap().val.l2;
    let initial_l2 = parent.records[0].val_initial.l2;
    assert!((parent_l2 - initial_l2).abs() > 1e-3, "the parent run did not move: {parent_l2} vs {initial_l2}");

    let still = TrainConfig { epochs: 1, lr: 1e-12, ..config() };
    let fresh_dir = tempfile::tempdir().unwrap();
    let fresh = train(&still, &train_set, &val_set, &RunDir(fresh_dir.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    assert!((fresh.records[0].val.l2 - initial_l2).abs() < 1e-4, "{:?}", fresh.records[0].val);

    let tuned_cfg = TrainConfig { init_from: Some(RunDir(a.path().to_path_buf()).last()), ..still.clone() };
    let b = tempfile::tempdir().unwrap();
    let tuned = train(&tuned_cfg, &train_set, &val_set, &RunDir(b.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    // Not equal: the training-mode forward still moves the batch-norm statistics.
    let tuned_l2 = tuned.records[0].val.l2;
    assert!(
        (tuned_l2 - parent_l2).abs() < 0.2 * (initial_l2 - parent_l2).abs(),
        "{tuned_l2} vs the parent's {parent_l2} (initial meshes {initial_l2})"
    );
    let best = terramesh_refine::Refiner::load(&RunDir(b.path().to_path_buf()).best(), Device::Cpu).unwrap();
    let lineage = best.training().and_then(|t| t.fine_tuned_from.as_deref()).expect("lineage recorded");
    assert_eq!((lineage.epochs, lineage.preset.as_str()), (2, "test"));
    let info = best.training().unwrap();
    assert_eq!((info.augment, info.lr, info.git_modified), (None, Some(1e-12), None), "no augmentation, this run's rate");

    let other = TrainConfig { model: terramesh_refine::ModelConfig { hidden: model.hidden * 2, ..model }, ..tuned_cfg.clone() };
    let c = tempfile::tempdir().unwrap();
    let err = train(&other, &train_set, &val_set, &RunDir(c.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap_err();
    assert!(err.to_string().contains("another configuration"), "{err}");

    // Another backbone input size has the same weights: the parent's moves carry over (a fresh model
    // would return the initial meshes exactly), at a resolution it was not trained at.
    let smaller = terramesh_refine::ModelConfig { backbone_px: model.backbone_px / 2, ..model };
    let (train_small, val_small) = (train_samples(&smaller, 4), train_samples(&smaller, 2));
    let resized = TrainConfig { model: smaller, ..tuned_cfg.clone() };
    let d = tempfile::tempdir().unwrap();
    let moved = train(&resized, &train_small, &val_small, &RunDir(d.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent)
        .unwrap();
    let l2 = moved.records[0].val.l2;
    assert!((l2 - moved.records[0].val_initial.l2).abs() > 1e-3, "{l2} vs the initial meshes' {initial_l2}");

    // A resumed fine-tuning run keeps the lineage it started with, even when the file it started from was
    // replaced in between (here by the fresh run's checkpoint, trained for 1 epoch, not 2).
    let parent_copy = tempfile::tempdir().unwrap();
    let stem = parent_copy.path().join("parent");
    for ext in ["json", "safetensors"] {
        std::fs::copy(a.path().join(format!("last.{ext}")), stem.with_extension(ext)).unwrap();
    }
    let two = TrainConfig { epochs: 2, state_every_steps: 1, init_from: Some(stem.clone()), ..still };
    let e = tempfile::tempdir().unwrap();
    let run = RunDir(e.path().to_path_buf());
    let stop = RunOptions { stop_after_steps: Some(1), ..Default::default() };
    assert!(!train(&two, &train_set, &val_set, &run, Device::Cpu, &stop, &Silent).unwrap().finished);
    for ext in ["json", "safetensors"] {
        std::fs::copy(fresh_dir.path().join(format!("last.{ext}")), stem.with_extension(ext)).unwrap();
    }
    let resume = RunOptions { resume: true, ..Default::default() };
    assert!(train(&two, &train_set, &val_set, &run, Device::Cpu, &resume, &Silent).unwrap().finished);
    let resumed = terramesh_refine::Refiner::load(&run.last(), Device::Cpu).unwrap();
    let lineage = resumed.training().and_then(|t| t.fine_tuned_from.as_deref()).expect("lineage recorded");
    assert_eq!(lineage.epochs, 2, "the lineage of the replaced file ({} epochs), not the parent's", lineage.epochs);
}

/// Unrolled passes (`unroll`): a model overfitted to one keyframe overshoots when it refines its own
/// output again (its second pass worse than its first); fine-tuned with every step starting from its own
/// refinement, its second pass improves on its first and beats the second pass of as many plain
/// fine-tuning steps. The run records its share and resumes to the same weights.
#[test]
fn unrolled_training_learns_to_refine_its_own_output_and_resumes() {
    tch::set_num_threads(2);
    let model = small_model();
    let s = common::sample(0, 8, 12, 22, 40);
    let mut cache = std::collections::HashMap::new();
    let samples: Vec<_> = (0..20)
        .map(|_| terramesh_refine::train::prepare_sample(&model, &s, &mut cache).unwrap().with_source(s.clone()))
        .collect();
    let one = &samples[..1];
    let mask = s.sparse.mask();
    let sparse: Vec<_> =
        s.sparse.points.iter().map(|p| terramesh_init::DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
    // Trains `cfg` and returns the run and the l2 of one pass and of two (the second refining the first's mesh).
    let run = |cfg: &TrainConfig| -> (tempfile::TempDir, f64, f64) {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir(dir.path().to_path_buf());
        assert!(train(cfg, &samples, one, &run, Device::Cpu, &RunOptions::default(), &Silent).unwrap().finished);
        let refiner = terramesh_refine::Refiner::load(&run.last(), Device::Cpu).unwrap();
        assert_eq!(refiner.training().unwrap().unroll, (cfg.unroll > 0.0).then_some(cfg.unroll));
        let refine = |mesh: &terramesh_mesh::TriMesh| {
            let input =
                terramesh_refine::RefineInput { camera: &s.camera, rgb: &s.rgb.pixels, initial: mesh, sparse_mask: &mask, sparse: &sparse };
            refiner.refine(&input).unwrap().mesh().clone()
        };
        let first = refine(&one[0].truth.initial);
        let second = refine(&first);
        (dir, score(one, &[first]).unwrap().l2, score(one, &[second]).unwrap().l2)
    };
    let initial = score(one, &[one[0].truth.initial.clone()]).unwrap().l2;
    let base = TrainConfig { epochs: 2, batch_size: 1, lr: 3e-3, plateau_patience: 1000, state_every_steps: 1000, ..config() };
    let (parent, parent_1, parent_2) = run(&base);
    let tune = TrainConfig { epochs: 1, lr: 1e-3, init_from: Some(RunDir(parent.path().to_path_buf()).last()), ..base.clone() };
    let (_, plain_1, plain_2) = run(&tune);
    let unrolled = TrainConfig { unroll: 1.0, ..tune.clone() };
    let (_, unrolled_1, unrolled_2) = run(&unrolled);
    eprintln!(
        "initial {initial:.3}; parent {parent_1:.3} / {parent_2:.3}; plain {plain_1:.3} / {plain_2:.3}; unrolled {unrolled_1:.3} / {unrolled_2:.3}"
    );
    assert!(parent_2 > parent_1, "the parent's second pass was to overshoot: {parent_1} -> {parent_2}");
    assert!(unrolled_2 < plain_2, "two passes: unrolled {unrolled_2} against plain {plain_2}");
    assert!(unrolled_2 < unrolled_1, "the unrolled model's second pass was to improve on its first: {unrolled_1} -> {unrolled_2}");
    assert!(unrolled_2 < parent_2, "two passes: unrolled {unrolled_2} against the parent's {parent_2}");

    // Killed after 3 steps and resumed: the uninterrupted run's weights (the unrolled keyframes are drawn
    // from the position and refined with the restored weights).
    let short = TrainConfig { state_every_steps: 1, unroll: 0.5, ..tune };
    let few = &samples[..6];
    let a = tempfile::tempdir().unwrap();
    assert!(train(&short, few, one, &RunDir(a.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap().finished);
    let b = tempfile::tempdir().unwrap();
    let run = RunDir(b.path().to_path_buf());
    let stop = RunOptions { stop_after_steps: Some(3), ..Default::default() };
    assert!(!train(&short, few, one, &run, Device::Cpu, &stop, &Silent).unwrap().finished);
    assert!(train(&short, few, one, &run, Device::Cpu, &RunOptions { resume: true, ..Default::default() }, &Silent).unwrap().finished);
    let wa = std::fs::read(a.path().join("last.safetensors")).unwrap();
    let wb = std::fs::read(b.path().join("last.safetensors")).unwrap();
    assert!(wa == wb, "a resumed unrolled run differs from the uninterrupted one");
    // Keyframes without their dataset sample cannot be prepared again: a clear error; a share outside
    // 0-1 is refused.
    let plain = train_samples(&model, 2);
    let c = tempfile::tempdir().unwrap();
    let err = train(&short, &plain, one, &RunDir(c.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap_err();
    assert!(err.to_string().contains("keep_source"), "{err}");
    assert!(TrainConfig { unroll: 1.5, ..base }.validate().is_err());
}

/// Frozen batch norms (`freeze_batch_norm`): fine-tuned so, every running mean and variance of the
/// backbone is its parent's, while the convolutions and the norms' scales learn and the refined l2 of the
/// keyframe it trains on drops below the parent's; with batch statistics (the default) the running ones
/// move. The run records it.
#[test]
fn frozen_batch_norms_keep_their_statistics_and_still_learn() {
    tch::set_num_threads(2);
    let model = small_model();
    let s = common::sample(0, 8, 12, 22, 40);
    let mut cache = std::collections::HashMap::new();
    let samples: Vec<_> = (0..10).map(|_| terramesh_refine::train::prepare_sample(&model, &s, &mut cache).unwrap()).collect();
    let one = &samples[..1];
    let vars = |dir: &std::path::Path| -> std::collections::BTreeMap<String, tch::Tensor> {
        let r = terramesh_refine::Refiner::load(&RunDir(dir.to_path_buf()).last(), Device::Cpu).unwrap();
        r.var_store().variables().into_iter().collect()
    };
    let base = TrainConfig { epochs: 1, batch_size: 2, lr: 3e-3, plateau_patience: 1000, state_every_steps: 1000, ..config() };
    let parent = tempfile::tempdir().unwrap();
    let p = train(&base, &samples, one, &RunDir(parent.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    let parent_l2 = p.records[0].val.l2;
    let before = vars(parent.path());
    let stats: Vec<&String> = before.keys().filter(|k| k.ends_with("running_mean") || k.ends_with("running_var")).collect();
    assert!(stats.len() >= 40, "{} running statistics", stats.len());
    let tune = TrainConfig { epochs: 2, lr: 1e-3, init_from: Some(RunDir(parent.path().to_path_buf()).last()), ..base };
    let run = |frozen: bool| {
        let dir = tempfile::tempdir().unwrap();
        let c = TrainConfig { freeze_batch_norm: frozen, ..tune.clone() };
        let out = train(&c, &samples, one, &RunDir(dir.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
        let r = terramesh_refine::Refiner::load(&RunDir(dir.path().to_path_buf()).last(), Device::Cpu).unwrap();
        assert_eq!(r.training().unwrap().frozen_batch_norm, frozen.then_some(true));
        (out.records.last().unwrap().val.l2, vars(dir.path()))
    };
    let moved = |a: &tch::Tensor, b: &tch::Tensor| (a - b).abs().max().double_value(&[]);
    let (frozen_l2, after) = run(true);
    for k in &stats {
        assert_eq!(moved(&before[*k], &after[*k]), 0.0, "{k} moved with frozen batch norms");
    }
    for k in ["backbone.conv1.weight", "backbone.bn1.weight", "backbone.layer4.1.bn2.bias"] {
        assert!(moved(&before[k], &after[k]) > 1e-6, "{k} did not learn");
    }
    let (plain_l2, after) = run(false);
    eprintln!("initial {:.3}; parent {parent_l2:.3}; fine-tuned: frozen {frozen_l2:.3}, batch statistics {plain_l2:.3}", p.records[0].val_initial.l2);
    assert!(frozen_l2 < parent_l2 - 1e-3, "frozen batch norms: l2 {parent_l2} -> {frozen_l2}");
    let drift: f64 = stats.iter().map(|k| moved(&before[*k], &after[*k])).fold(0.0, f64::max);
    assert!(drift > 1e-4, "batch statistics left the running ones where they were ({drift})");
}

/// Batch-norm recalibration (`recalibrate_batch_norm`): the first batch norm's running mean from one
/// batch of every keyframe is the per-channel mean of the first convolution's output over them, worked
/// out here; recalibrated on one batch, a model whose statistics were scrambled to nonsense refines that
/// batch with its running statistics as it does with the batch's own (every layer's statistics are the
/// batch's); the same on a second run with the seed, and no weight but the statistics changes.
#[test]
fn recalibrated_batch_norms_are_the_mean_batch_statistics_and_repair_scrambled_ones() {
    tch::set_num_threads(2);
    let model = small_model();
    let train_set = train_samples(&model, 6);
    let val_set = train_samples(&model, 2);
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { epochs: 2, lr: 3e-3, ..config() };
    train(&cfg, &train_set, &val_set, &RunDir(dir.path().to_path_buf()), Device::Cpu, &RunOptions::default(), &Silent).unwrap();
    let load = || terramesh_refine::Refiner::load(&RunDir(dir.path().to_path_buf()).last(), Device::Cpu).unwrap();
    let vars = |r: &terramesh_refine::Refiner| -> std::collections::BTreeMap<String, tch::Tensor> {
        r.var_store().variables().into_iter().map(|(k, v)| (k, v.copy())).collect()
    };
    let is_stat = |k: &str| k.ends_with("running_mean") || k.ends_with("running_var");
    let trained_vars = vars(&load());
    let whole = TrainConfig { batch_size: train_set.len(), ..cfg.clone() };
    let prepared: Vec<_> = train_set.iter().map(|s| &s.prepared).collect();
    let batch = terramesh_refine::tensors::Batch::stack(&prepared, Device::Cpu).unwrap();

    // One batch holding every keyframe: bn1's running mean is the mean of conv1's output.
    let mut one = load();
    assert_eq!(recalibrate_batch_norm(&mut one, &whole, &train_set, 1).unwrap(), train_set.len());
    let images = batch.images.to_kind(tch::Kind::Float);
    let w = &trained_vars["backbone.conv1.weight"];
    let want = images.conv2d(w, None::<tch::Tensor>, [2, 2], [3, 3], [1, 1], 1).mean_dim([0i64, 2, 3].as_slice(), false, tch::Kind::Float);
    let got = &vars(&one)["backbone.bn1.running_mean"];
    let err = (got - &want).abs().max().double_value(&[]);
    assert!(err < 1e-4 * (1.0 + want.abs().max().double_value(&[])), "bn1 running mean off by {err}");

    // Scrambled statistics, recalibrated on that one batch: the running-statistics forward of the batch
    // is its batch-statistics forward (up to the unbiased variance's n / (n - 1)).
    let scrambled = || {
        let mut r = load();
        for (k, t) in r.var_store().variables() {
            if k.ends_with("running_mean") {
                let _ = t.shallow_clone().fill_(3.0);
            } else if k.ends_with("running_var") {
                let _ = t.shallow_clone().fill_(25.0);
            }
        }
        r.freeze();
        r
    };
    let _guard = tch::no_grad_guard();
    let last = |r: &terramesh_refine::Refiner, batch_statistics: bool| {
        r.net().forward_with_batch_norm(&batch, true, batch_statistics).unwrap().pop().unwrap()
    };
    let broken = scrambled();
    let own = last(&broken, true);
    let off = |a: &tch::Tensor| (a - &own).abs().max().double_value(&[]);
    let before = off(&last(&broken, false));
    let mut fixed = scrambled();
    assert_eq!(recalibrate_batch_norm(&mut fixed, &whole, &train_set, 1).unwrap(), train_set.len());
    let after = off(&last(&fixed, false));
    eprintln!("running against batch statistics, last stage: scrambled {before:.2e}, recalibrated {after:.2e}");
    assert!(before > 1e-3, "scrambling did not matter: {before}");
    // The last layers' few positions per channel leave the unbiased variance a few % above the biased one.
    assert!(after < 0.1 * before, "recalibrated {after}, scrambled {before}");
    let fixed_vars = vars(&fixed);
    for (k, t) in &trained_vars {
        if !is_stat(k) {
            assert_eq!((t - &fixed_vars[k]).abs().max().double_value(&[]), 0.0, "{k} is a weight and changed");
        }
    }
    // Several batches of 2 in a seeded order: the same statistics on a second run.
    let (mut a, mut b) = (scrambled(), scrambled());
    assert_eq!(recalibrate_batch_norm(&mut a, &cfg, &train_set, 5).unwrap(), 10);
    recalibrate_batch_norm(&mut b, &cfg, &train_set, 5).unwrap();
    let va = vars(&a);
    for (k, t) in vars(&b) {
        assert_eq!((&t - &va[&k]).abs().max().double_value(&[]), 0.0, "{k} differs on a second run");
    }
    assert!(recalibrate_batch_norm(&mut b, &cfg, &train_set, 0).is_err());
}
