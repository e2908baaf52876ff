//! The refiner network: shapes, gradients, identity when untrained, checkpoints, determinism.

mod common;

use tch::{Device, Kind, Tensor};
use terramesh_refine::tensors::Batch;
use terramesh_refine::train::score;
use terramesh_refine::{Precision, RefineInput, Refiner};

use common::{small_model, train_samples};

#[test]
fn forward_shapes_and_untrained_identity() {
    let model = small_model();
    let refiner = Refiner::new(model, Device::Cpu, 0).unwrap();
    let samples = train_samples(&model, 2);
    let batch = Batch::stack(&samples.iter().map(|s| &s.prepared).collect::<Vec<_>>(), Device::Cpu).unwrap();
    assert_eq!(batch.images.size(), vec![2, 5, 64, 64]);
    let stages = refiner.net().forward(&batch, false).unwrap();
    assert_eq!(stages.len(), 3);
    for s in &stages {
        assert_eq!(s.size(), vec![2, 256, 3]);
        // Zero-initialised heads: every stage returns its input exactly.
        assert_eq!((s - &batch.vertices_norm).abs().max().double_value(&[]), 0.0);
    }
    // Through the public API, in metres, against the initial mesh.
    let refined = refiner.refine_batch(&[]).err();
    assert!(refined.is_some(), "an empty batch is an error");
}

#[test]
fn refine_returns_the_initial_mesh_when_untrained() {
    let model = small_model();
    let refiner = Refiner::new(model, Device::Cpu, 1).unwrap();
    let s = common::sample(3, 10, 10, 20, 40);
    let mut cache = Default::default();
    let t = terramesh_refine::train::prepare_sample(&model, &s, &mut cache).unwrap();
    let mask = s.sparse.mask();
    let sparse: Vec<_> = s.sparse.points.iter().map(|p| terramesh_init::DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
    let input = RefineInput { camera: &s.camera, rgb: &s.rgb.pixels, initial: &t.truth.initial, sparse_mask: &mask, sparse: &sparse };
    let out = refiner.refine(&input).unwrap();
    assert_eq!(out.stages.len(), 3);
    for (a, b) in out.mesh().vertices.iter().zip(&t.truth.initial.vertices) {
        assert!((*a - *b).length() < 1e-4 * b.z, "{a} vs {b}");
    }
    assert_eq!(out.mesh().faces, t.truth.initial.faces);
    // A mesh of the wrong size is refused with a message, not a panic.
    let wrong = terramesh_mesh::GridMesh::new(5, 64, 64).unwrap().flat(&s.camera, 50.0).unwrap();
    let bad = RefineInput { initial: &wrong, ..input };
    let err = refiner.refine(&bad).unwrap_err().to_string();
    assert!(err.contains("25 vertices") && err.contains("256"), "{err}");
}

/// After one optimiser step (the zero heads block gradients before it), every trainable variable
/// receives a non-zero gradient from the loss surrogate.
#[test]
fn every_parameter_receives_a_gradient() {
    every_parameter_of(small_model());
}

/// The same with every extra input (residual channel, per-vertex residual features, image gradients):
/// their weights learn too.
#[test]
fn every_parameter_of_the_model_with_extra_inputs_receives_a_gradient() {
    let model = terramesh_refine::ModelConfig { extra: terramesh_refine::config::ExtraInputs::all(), ..small_model() };
    let samples = train_samples(&model, 1);
    let p = &samples[0].prepared;
    assert_eq!(p.image.size(), vec![8, 64, 64], "5 + 1 residual + 2 gradient channels");
    let f = p.vertex_features.as_ref().expect("vertex features");
    assert_eq!(f.size(), vec![256, 3]);
    // The block's sparse depths sit on the sagging initial mesh: some vertex reads a residual.
    assert!(f.abs().max().double_value(&[]) > 0.0);
    // The extended model refuses a batch prepared for the paper's inputs (no vertex features).
    let plain = train_samples(&small_model(), 1);
    let batch = Batch::stack(&[&plain[0].prepared], Device::Cpu).unwrap();
    let refiner = Refiner::new(model, Device::Cpu, 3).unwrap();
    assert!(refiner.net().forward(&batch, false).is_err());
    every_parameter_of(model);
}

fn every_parameter_of(model: terramesh_refine::ModelConfig) {
    let refiner = Refiner::new(model, Device::Cpu, 2).unwrap();
    let samples = train_samples(&model, 2);
    let batch = Batch::stack(&samples.iter().map(|s| &s.prepared).collect::<Vec<_>>(), Device::Cpu).unwrap();
    let mut adam = terramesh_refine::Adam::new(refiner.var_store(), 1e-3);
    for _ in 0..2 {
        adam.zero_grad();
        let stages = refiner.net().forward(&batch, true).unwrap();
        let target = Tensor::ones_like(&stages[0]) * 0.9;
        let loss = stages.iter().map(|s| (s - &target).square().mean(Kind::Float)).fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b);
        loss.backward();
        adam.step();
    }
    let mut without = Vec::new();
    for (name, t) in refiner.var_store().variables() {
        if !t.requires_grad() {
            continue;
        }
        let g = t.grad();
        if !g.defined() || g.abs().max().double_value(&[]) == 0.0 {
            without.push(name);
        }
    }
    assert!(without.is_empty(), "no gradient reached {without:?}");
}

/// A trained-looking model saved as f32 reloads bit-exactly; as f16 it reloads into an f32 model with
/// outputs within half precision.
#[test]
fn checkpoint_round_trip_reproduces_outputs() {
    let model = small_model();
    let mut refiner = Refiner::new(model, Device::Cpu, 4).unwrap();
    // Perturb every variable so the heads are not zero.
    tch::no_grad(|| {
        for (_, mut t) in refiner.var_store().variables() {
            if t.kind() == Kind::Float && t.requires_grad() {
                let _ = t.f_add_(&(t.randn_like() * 0.01)).unwrap();
            }
        }
    });
    let samples = train_samples(&model, 2);
    let refs: Vec<_> = samples.iter().map(|s| &s.prepared).collect();
    // Frozen, as a loaded refiner is, so the two run the same arithmetic.
    refiner.freeze();
    let before = refiner.forward_prepared(&refs).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m");
    refiner.save(&path, Precision::F32, None).unwrap();
    let loaded = Refiner::load(&dir.path().join("m.safetensors"), Device::Cpu).unwrap();
    assert_eq!(loaded.forward_prepared(&refs).unwrap(), before);
    assert_ne!(before[0][2], samples[0].truth.initial.vertices, "the perturbed model moves vertices");

    refiner.save(&path, Precision::F16, None).unwrap();
    let half = Refiner::load(&path, Device::Cpu).unwrap();
    for (_, t) in half.var_store().variables() {
        assert!(t.kind() == Kind::Float || t.kind() == Kind::Int64, "loaded as {:?}", t.kind());
    }
    let h = half.forward_prepared(&refs).unwrap();
    let max_err = h[0][2].iter().zip(&before[0][2]).map(|(a, b)| (*a - *b).length()).fold(0.0, f64::max);
    let max_offset =
        before[0][2].iter().zip(&samples[0].truth.initial.vertices).map(|(a, b)| (*a - *b).length()).fold(0.0, f64::max);
    assert!(max_err < 0.01 * max_offset, "f16 storage moved a vertex by {max_err} m of offsets up to {max_offset} m");
    let meta = std::fs::read_to_string(dir.path().join("m.json")).unwrap();
    assert!(meta.contains("\"precision\": \"f16\""), "{meta}");

    // A checkpoint of another shape is refused by name.
    let other = Refiner::new(terramesh_refine::ModelConfig { hidden: 32, ..model }, Device::Cpu, 0).unwrap();
    other.save(&dir.path().join("other"), Precision::F32, None).unwrap();
    std::fs::copy(dir.path().join("m.json"), dir.path().join("other.json")).unwrap();
    let err = Refiner::load(&dir.path().join("other"), Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("shape"), "{err}");
}

#[test]
fn inference_is_deterministic_on_cpu() {
    let model = small_model();
    let samples = train_samples(&model, 3);
    let refs: Vec<_> = samples.iter().map(|s| &s.prepared).collect();
    let run = || {
        let r = Refiner::new(model, Device::Cpu, 9).unwrap();
        tch::no_grad(|| {
            for (_, mut t) in r.var_store().variables() {
                if t.requires_grad() {
                    let _ = t.f_add_(&(t.ones_like() * 0.003)).unwrap();
                }
            }
        });
        r.forward_prepared(&refs).unwrap()
    };
    assert_eq!(run(), run());
    // Batched and one by one agree (inference batch norms do not mix keyframes).
    let r = Refiner::new(model, Device::Cpu, 9).unwrap();
    let all = r.forward_prepared(&refs).unwrap();
    let one = r.forward_prepared(&refs[1..2]).unwrap();
    assert_eq!(all[1], one[0]);
    let s = score(&samples, &samples.iter().map(|s| s.truth.initial.clone()).collect::<Vec<_>>()).unwrap();
    assert!(s.l2 > 0.1 && s.coverage > 0.99, "{s:?}");
}

/// With offsets along the rays, a trained-looking model moves every vertex in depth only: its pixel
/// position stays where the grid put it.
#[test]
fn along_ray_offsets_keep_every_vertex_on_its_ray() {
    let model = terramesh_refine::ModelConfig { offsets: terramesh_refine::Offsets::AlongRay, ..small_model() };
    let refiner = Refiner::new(model, Device::Cpu, 5).unwrap();
    tch::no_grad(|| {
        for (_, mut t) in refiner.var_store().variables() {
            if t.kind() == Kind::Float && t.requires_grad() {
                let _ = t.f_add_(&(t.randn_like() * 0.01)).unwrap();
            }
        }
    });
    let samples = train_samples(&model, 1);
    let out = refiner.forward_prepared(&[&samples[0].prepared]).unwrap();
    let camera = samples[0].truth.camera;
    let mut moved = 0.0f64;
    for (v, v0) in out[0][2].iter().zip(&samples[0].truth.initial.vertices) {
        let (a, b) = (camera.project_unchecked(*v), camera.project_unchecked(*v0));
        assert!((a - b).length() < 1e-3, "vertex left its ray: {a} vs {b}");
        moved = moved.max((v.z - v0.z).abs());
    }
    assert!(moved > 1e-3, "the perturbed model moves vertices in depth");
}

/// Weight-space averaging (`checkpoint::average`): every float tensor the shares' weighted mean of the
/// members' (an f16 member upcast), the record listing both members;
/// a model averaged with itself is that model to the bit; other models and bad shares are refused.
#[test]
fn averaged_checkpoints_are_the_weighted_mean_of_their_members() {
    use terramesh_refine::TrainingInfo;
    use terramesh_refine::checkpoint::{average, read_tensors, save_average};
    let model = small_model();
    let dir = tempfile::tempdir().unwrap();
    let perturbed = |seed: u64| {
        let r = Refiner::new(model, Device::Cpu, seed).unwrap();
        tch::no_grad(|| {
            // Every variable, the batch-norm statistics too (running variances stay near 1).
            for (_, mut t) in r.var_store().variables() {
                if t.kind() == Kind::Float {
                    let _ = t.f_add_(&(t.randn_like() * 0.01)).unwrap();
                }
            }
        });
        r
    };
    let (a, b) = (perturbed(11), perturbed(12));
    let record = |seed| TrainingInfo { preset: "transfer".into(), seed, epochs: 3, ..Default::default() };
    a.save(&dir.path().join("a"), Precision::F32, Some(record(11))).unwrap();
    b.save(&dir.path().join("b"), Precision::F16, Some(record(12))).unwrap();
    let (pa, pb, pc) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let meta = save_average(&[&pa, &pb], &[1.0, 3.0], &pc).unwrap();
    let info = meta.training.clone().unwrap();
    assert_eq!((info.seed, info.averaged.len()), (11, 2), "the first member's record, both members listed");
    assert_eq!(info.averaged.iter().map(|m| m.share).collect::<Vec<_>>(), vec![0.25, 0.75]);
    assert_eq!(info.averaged[1].training.as_ref().map(|t| t.seed), Some(12));
    let (ta, tb, tc) = (read_tensors(&pa.with_extension("safetensors")).unwrap(), read_tensors(&pb.with_extension("safetensors")).unwrap(), read_tensors(&pc.with_extension("safetensors")).unwrap());
    assert_eq!(tc.len(), ta.len());
    for (name, c) in &tc {
        let (x, y) = (&ta[name], &tb[name]);
        assert_eq!(c.kind(), Kind::Float, "{name}");
        let want = x.to_kind(Kind::Double) * 0.25 + y.to_kind(Kind::Double) * 0.75;
        let err = (c.to_kind(Kind::Double) - want).abs().max().double_value(&[]);
        assert!(err < 1e-6, "{name}: {err}");
        assert!((x.to_kind(Kind::Double) - y.to_kind(Kind::Double)).abs().max().double_value(&[]) > 1e-4, "{name}: the members differ");
    }
    // The average loads and refines between its members: not either one.
    let samples = train_samples(&model, 1);
    let refs = [&samples[0].prepared];
    let forward = |r: Refiner| r.forward_prepared(&refs).unwrap();
    let avg = forward(Refiner::load(&pc, Device::Cpu).unwrap());
    let (fa, fb) = (forward(Refiner::load(&pa, Device::Cpu).unwrap()), forward(Refiner::load(&pb, Device::Cpu).unwrap()));
    assert!(avg != fa && avg != fb);
    // With itself, at any shares: the same model to the bit.
    let pself = dir.path().join("self");
    save_average(&[&pa, &pa], &[0.3, 0.7], &pself).unwrap();
    assert_eq!(forward(Refiner::load(&pself, Device::Cpu).unwrap()), fa);
    // Refused: another model, bad shares, a missing member.
    let other = Refiner::new(terramesh_refine::ModelConfig { hidden: 32, ..model }, Device::Cpu, 0).unwrap();
    other.save(&dir.path().join("other"), Precision::F32, None).unwrap();
    let err = average(&[&pa, &dir.path().join("other")], &[1.0, 1.0]).unwrap_err().to_string();
    assert!(err.contains("another model"), "{err}");
    for shares in [vec![1.0, -1.0], vec![0.0, 0.0], vec![1.0, f64::NAN], vec![1.0]] {
        let err = average(&[&pa, &pb], &shares).unwrap_err().to_string();
        assert!(err.contains("averaging checkpoints"), "{shares:?}: {err}");
    }
    assert!(average(&[&pa, &dir.path().join("missing")], &[1.0, 1.0]).is_err());
}
