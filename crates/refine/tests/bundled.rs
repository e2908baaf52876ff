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
use terramesh_init::{DepthMeasurement, Initializer};
use terramesh_mesh::GridMesh;
use terramesh_refine::{ComputePrecision, ConsensusConfig, ConsensusMode, RefineInput, Refiner, bundled_model, consensus};

#[test]
fn bundled_model_refines_held_out_keyframes_below_their_initial_l2() {
    tch::set_num_threads(2);
    let refiner = Refiner::load(&bundled_model(), Device::Cpu).expect("the bundled model is in the repository");
    for (_, t) in refiner.var_store().variables() {
        assert!(t.kind() == tch::Kind::Float, "the bundled model must load as f32, got {:?}", t.kind());
    }
    let info = refiner.training().expect("the bundled model records its training");
    assert!(info.noisy && info.sparse_points == 1000, "{info:?}");
    // Its record says how it was trained (augmentation, rate); the records it was fine-tuned from, down to
    // those written before these fields existed, still read.
    let augment = info.augment.expect("the bundled model records its augmentation");
    assert!(augment.enabled && augment.photometric.sharpen_p > 0.0 && info.lr.is_some(), "{info:?}");
    assert!(info.fine_tuned_from.is_some(), "the bundled model is a fine-tuning");
    let lineage: Vec<_> = std::iter::successors(info.fine_tuned_from.as_deref(), |t| t.fine_tuned_from.as_deref()).collect();
    assert!(lineage.iter().any(|t| t.augment.is_none() && t.lr.is_none()), "an older record among {}", lineage.len());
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
    let frozen = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_precision(ComputePrecision::F32);
    assert!(frozen.net().is_frozen() && frozen.backbone_kind() == tch::Kind::Float);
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

#[test]
fn the_bfloat16_backbone_gives_the_f32_meshes_to_a_small_share_of_the_offsets() {
    // What `ComputePrecision::Auto` picks on a CPU with native bfloat16 (every command's default there):
    // the backbone and its projections in bfloat16, the rest in f32. Its meshes must stay within a small
    // share of the refiner's own offsets of the f32 ones, and score the same l2 on the fixtures.
    tch::set_num_threads(2);
    let f32 = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_precision(ComputePrecision::F32);
    let bf16 = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_precision(ComputePrecision::Bf16);
    assert_eq!(bf16.backbone_kind(), tch::Kind::BFloat16);
    assert_eq!(bf16.precision(), ComputePrecision::Bf16);
    let auto = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    assert_eq!(auto.precision(), ComputePrecision::Auto);
    let want = if terramesh_refine::compute::cpu_has_native_bf16() { tch::Kind::BFloat16 } else { tch::Kind::Float };
    assert_eq!(auto.backbone_kind(), want, "Auto follows the CPU");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let mut cache = HashMap::new();
    let mut samples = Vec::new();
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            samples.push(prepare_sample(f32.config(), &seq.sample(&id, 1000, true).unwrap(), &mut cache).unwrap());
        }
    }
    let a = refine_samples(&f32, &samples, 4).unwrap();
    let b = refine_samples(&bf16, &samples, 4).unwrap();
    let (mut gap, mut offset, mut worst) = (0f64, 0f64, 0f64);
    for ((ma, mb), s) in a.iter().zip(&b).zip(&samples) {
        for ((va, vb), v0) in ma.vertices.iter().zip(&mb.vertices).zip(&s.truth.initial.vertices) {
            gap += (*va - *vb).length();
            offset += (*va - *v0).length();
            worst = worst.max((*va - *vb).length() / v0.z);
        }
    }
    let l2_f32 = score(&samples, &a).unwrap().l2;
    let l2_bf16 = score(&samples, &b).unwrap().l2;
    eprintln!("bf16 against f32: mean vertex gap {:.2} % of the mean offset, worst {worst:.2e} of the depth; l2 {l2_bf16:.4} against {l2_f32:.4} m", 100.0 * gap / offset);
    assert!(offset > 0.0 && gap < 0.05 * offset, "bf16 meshes {gap} m from f32 over offsets of {offset} m");
    assert!(worst < 1e-2, "a bf16 vertex {worst} of its depth from the f32 one");
    assert!((l2_bf16 - l2_f32).abs() < 0.01 * l2_f32, "l2 {l2_bf16} (bf16) against {l2_f32} (f32)");
}

#[test]
fn the_mirror_consensus_combines_the_keyframe_and_its_mirror_image_and_keeps_the_gain() {
    // `refine_gated` runs the keyframe and its mirror image in one batch; its consensus is the combination
    // of the two single runs, the mirrored run is a fair second opinion (about as good as the first, which
    // a mirror that put image, points, camera or initial mesh in the wrong place would not be), and the
    // gated consensus mesh beats the initial mesh on these cross-domain fixtures. Off, the refiner runs
    // once and gates its own mesh.
    tch::set_num_threads(2);
    let refiner = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    let single = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_consensus(ConsensusConfig::off()).unwrap();
    assert_eq!(refiner.consensus().mode, ConsensusMode::Mirror, "the default");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let init_config = refiner.config().initialiser.config();
    let grid = refiner.config().grid;
    let along_ray = refiner.config().offsets == terramesh_refine::Offsets::AlongRay;
    let mut inits: HashMap<[u64; 4], Initializer> = HashMap::new();
    let (mut l_init, mut l_ref, mut l_mirror, mut l_gated, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            let c = s.camera;
            let key = [c.fx.to_bits(), c.cx.to_bits(), c.width as u64, c.height as u64];
            let init = inits.entry(key).or_insert_with(|| Initializer::new(GridMesh::new(grid, c.width, c.height).unwrap(), c).unwrap());
            let meas: Vec<DepthMeasurement> = s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
            let initial = init.initialize(&meas, &init_config).unwrap().mesh;
            let mask = s.sparse.mask();
            let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
            let gated = refiner.refine_gated(&input).unwrap();
            let consensus = gated.consensus.as_ref().expect("the consensus runs by default");
            // The same from the two runs one at a time (batching changes only float rounding).
            let mirrored = refiner.mirror(&input, &init_config).unwrap();
            assert_eq!(mirrored.camera.cx, c.width as f64 - c.cx);
            let own = refiner.refine(&input).unwrap();
            let other = refiner.refine(&mirrored.input()).unwrap();
            let consensus::Consensus { mesh, report, .. } = consensus::combine(&initial, own.mesh(), other.mesh(), grid, consensus::MIRROR, along_ray, refiner.consensus()).unwrap();
            let gap = mesh.vertices.iter().zip(&consensus.mesh.vertices).map(|(a, b)| (*a - *b).length()).fold(0.0, f64::max);
            assert!(gap < 1e-3, "{}/{id}: consensus {gap} m from the single runs'", seq.name());
            assert!((report.mean_weight() - consensus.report.mean_weight()).abs() < 1e-3);
            assert!(consensus.report.mean_weight() > 0.2 && consensus.report.mean_weight() < 1.0, "{}", consensus.report.summary());
            // Off: one run, its own mesh gated.
            let plain = single.refine_gated(&input).unwrap();
            assert!(plain.consensus.is_none());
            // ... behind the gate told the initial fit's effective number of parameters.
            let fit_dof = single.fit_dof(&input, &init_config).unwrap();
            assert!(fit_dof.is_some_and(|p| p > 10.0 && p < meas.len() as f64), "{fit_dof:?}");
            assert_eq!(plain.report.fit_dof, fit_dof);
            let (own_gated, _) = terramesh_refine::gate::gate_fitted(&initial, plain.refined.mesh(), &c, grid, &meas, fit_dof, single.gate()).unwrap();
            assert_eq!(own_gated, plain.mesh);
            let l2 = |m: &terramesh_mesh::TriMesh| terramesh_loss::l2(m, &c, &s.depth.depth_m).unwrap().value;
            l_init += l2(&initial);
            l_ref += l2(gated.refined.mesh());
            l_mirror += l2(&consensus.mirrored);
            l_gated += l2(&gated.mesh);
            n += 1.0;
        }
    }
    let (l_init, l_ref, l_mirror, l_gated) = (l_init / n, l_ref / n, l_mirror / n, l_gated / n);
    eprintln!("{n} keyframes: initial {l_init:.3} m, refined {l_ref:.3} m, mirrored run {l_mirror:.3} m, gated consensus {l_gated:.3} m");
    assert!(n >= 4.0);
    assert!(l_mirror < 1.1 * l_ref, "mirrored run {l_mirror:.3} m against the keyframe's own {l_ref:.3} m");
    assert!(l_gated < l_init, "gated consensus {l_gated:.3} m, initial {l_init:.3} m");
}

#[test]
fn a_second_pass_refines_the_first_pass_mesh_and_lowers_l2_on_held_out_keyframes() {
    // Two passes (the default with the consensus): the first is the one-pass refiner's result to the bit;
    // the second refines that mesh again, its offsets combined with the first pass's mirrored run and
    // gated against the first pass's mesh, and on these cross-domain fixtures it lowers the mean l2
    // further.
    tch::set_num_threads(2);
    let two = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    assert_eq!(two.passes(), terramesh_refine::DEFAULT_PASSES);
    assert_eq!(terramesh_refine::DEFAULT_PASSES, 2);
    let one = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_passes(1).unwrap();
    assert!(Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_passes(0).is_err());
    assert!(Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_passes(terramesh_refine::MAX_PASSES + 1).is_err());
    // With the consensus off the default is one pass; asked for, two.
    let off = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_consensus(ConsensusConfig::off()).unwrap();
    assert_eq!(off.passes(), 1);
    assert_eq!(off.with_passes(2).unwrap().passes(), 2);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let init_config = two.config().initialiser.config();
    let grid = two.config().grid;
    let along_ray = two.config().offsets == terramesh_refine::Offsets::AlongRay;
    let (mut l_init, mut l_one, mut l_two, mut n) = (0.0, 0.0, 0.0, 0.0);
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            let c = s.camera;
            let meas: Vec<DepthMeasurement> = s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
            let initial = Initializer::new(GridMesh::new(grid, c.width, c.height).unwrap(), c).unwrap().initialize(&meas, &init_config).unwrap().mesh;
            let mask = s.sparse.mask();
            let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
            let (a, b) = (one.refine_gated(&input).unwrap(), two.refine_gated(&input).unwrap());
            assert!(a.later.is_empty() && b.later.len() == 1 && b.passes() == 2);
            // The first pass is the one-pass result.
            assert!(a.refined == b.refined && a.report == b.report && a.consensus == b.consensus);
            // The second: the refiner on the first pass's mesh, judged by the first pass's mirrored run,
            // gated against the first pass's mesh.
            let second = &b.later[0];
            let from = RefineInput { initial: &a.mesh, ..input };
            assert_eq!(second.refined, two.refine(&from).unwrap());
            let first_mirrored = a.consensus.as_ref().unwrap().mirrored.clone();
            let agreed = consensus::combine_mirrored(&a.mesh, second.refined.mesh(), first_mirrored, grid, along_ray, two.consensus()).unwrap();
            assert_eq!(second.consensus.as_ref(), Some(&agreed));
            let (gated, report) = terramesh_refine::gate::gate_fitted(&a.mesh, &agreed.mesh, &c, grid, &meas, a.report.fit_dof, two.gate()).unwrap();
            assert!(gated == b.mesh && report == second.report);
            assert_eq!(b.kept_per_pass(), vec![a.report.mean_weight(), second.report.mean_weight()]);
            let l2 = |m: &terramesh_mesh::TriMesh| terramesh_loss::l2(m, &c, &s.depth.depth_m).unwrap().value;
            l_init += l2(&initial);
            l_one += l2(&a.mesh);
            l_two += l2(&b.mesh);
            n += 1.0;
        }
    }
    let (l_init, l_one, l_two) = (l_init / n, l_one / n, l_two / n);
    eprintln!("{n} keyframes: initial {l_init:.3} m, one pass {l_one:.3} m, two passes {l_two:.3} m");
    assert!(n >= 4.0);
    assert!(l_two < l_one && l_one < l_init, "two passes {l_two:.3} m, one {l_one:.3} m, initial {l_init:.3} m");
}

#[test]
fn a_keyframe_without_sparse_depths_is_refined_once_and_left_to_the_gate() {
    // The Python API refines an initial mesh from elsewhere: with no usable sparse depth there is nothing
    // to fit the mirrored keyframe's initial mesh to, so the refiner runs once (no consensus) and the gate,
    // with nothing to judge by, passes its mesh.
    tch::set_num_threads(2);
    let refiner = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let seq = dataset.sequences("test").unwrap().remove(0);
    let s = seq.sample(&seq.frame_ids().unwrap()[0], 1000, true).unwrap();
    let c = s.camera;
    let meas: Vec<DepthMeasurement> = s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
    let grid = refiner.config().grid;
    let initial = Initializer::new(GridMesh::new(grid, c.width, c.height).unwrap(), c).unwrap().initialize(&meas, &refiner.config().initialiser.config()).unwrap().mesh;
    let mask = vec![false; s.rgb.pixels.len()];
    let outside = [DepthMeasurement::new(-5.0, 3.0, 60.0)];
    for sparse in [&[][..], &outside[..]] {
        let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse };
        let gated = refiner.refine_gated(&input).unwrap();
        assert!(gated.consensus.is_none() && gated.later.is_empty(), "one pass: a second would have no judge");
        assert_eq!(&gated.mesh, gated.refined.mesh());
    }
    // A depth on the image's left edge stays in the mirrored keyframe (on its right edge).
    let edge = [DepthMeasurement::new(0.0, 10.5, 60.0)];
    let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &edge };
    let mirrored = refiner.mirror(&input, &refiner.config().initialiser.config()).unwrap();
    assert!(mirrored.sparse[0].check(&mirrored.camera).is_none() && mirrored.sparse[0].u < c.width as f64);
}

#[test]
fn a_photograph_larger_than_the_working_size_is_refined_as_its_reduction() {
    // A 2048 px keyframe whose every pixel is a 4 x 4 block of a 512 px one (its camera, sparse depths and
    // mask scaled alike) is reduced to that 512 px keyframe before the planes are computed, and its mirror
    // made from the reduction: the gated mesh, the consensus and the gate's decision are the 512 px
    // keyframe's, while the planes of a 12-megapixel photograph no longer cost 64 times those of 512 px.
    tch::set_num_threads(2);
    let refiner = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    assert_eq!(terramesh_refine::tensors::working_side(refiner.config()), 512);
    let grid = refiner.config().grid;
    let init_config = refiner.config().initialiser.config();
    let small_cam = terramesh_mesh::Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap();
    let scene = terramesh_init::synthetic::SyntheticScene::city(small_cam, 65.0, 8, 2);
    let meas = scene.sample(800, &terramesh_init::synthetic::NoiseModel::sfm_like(), 5);
    let rgb: Vec<[u8; 3]> = scene.depth_image().iter().map(|d| [(d * 3.0) as u8, 90, (255.0 - d * 2.0) as u8]).collect();
    let mask_of = |m: &[DepthMeasurement], w: usize, h: usize| {
        let mut mask = vec![false; w * h];
        for p in m {
            mask[p.v.floor() as usize * w + p.u.floor() as usize] = true;
        }
        mask
    };
    let k = 4usize;
    let big_cam = terramesh_mesh::Camera::new(2048.0, 2048.0, 1024.0, 1024.0, 2048, 2048).unwrap();
    let big_meas: Vec<DepthMeasurement> = meas.iter().map(|m| DepthMeasurement::new(m.u * k as f64, m.v * k as f64, m.depth_m)).collect();
    let big_rgb: Vec<[u8; 3]> = (0..2048 * 2048).map(|i| rgb[(i / 2048 / k) * 512 + (i % 2048) / k]).collect();
    let (mask, big_mask) = (mask_of(&meas, 512, 512), mask_of(&big_meas, 2048, 2048));
    let fit = |cam: &terramesh_mesh::Camera, m: &[DepthMeasurement]| {
        Initializer::new(GridMesh::new(grid, cam.width, cam.height).unwrap(), *cam).unwrap().initialize(m, &init_config).unwrap().mesh
    };
    // One initial surface for both (camera-frame vertices do not depend on the image size).
    let initial = fit(&small_cam, &meas);
    let gap = |a: &terramesh_mesh::TriMesh, b: &terramesh_mesh::TriMesh| a.vertices.iter().zip(&b.vertices).map(|(p, q)| (*p - *q).length()).fold(0.0, f64::max);
    let big_initial = initial.clone();
    let small = RefineInput { camera: &small_cam, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &meas };
    let big = RefineInput { camera: &big_cam, rgb: &big_rgb, initial: &big_initial, sparse_mask: &big_mask, sparse: &big_meas };
    let reduced = terramesh_refine::tensors::Reduced::of(refiner.config(), &big).unwrap().expect("2048 px is reduced");
    assert_eq!((reduced.factor, reduced.camera), (4, small_cam));
    assert!(reduced.rgb == rgb && reduced.sparse_mask == mask);
    assert!(reduced.sparse.iter().zip(&meas).all(|(a, b)| (a.u, a.v, a.depth_m) == (b.u, b.v, b.depth_m)));
    assert!(terramesh_refine::tensors::Reduced::of(refiner.config(), &small).unwrap().is_none(), "512 px is left alone");
    // An image that is not the camera's size is an error, not a panic.
    let short = RefineInput { rgb: &big_rgb[..1000], ..big };
    assert!(refiner.refine_gated(&short).is_err());
    let (a, b) = (refiner.refine_gated(&small).unwrap(), refiner.refine_gated(&big).unwrap());
    // The network saw the same keyframe twice: the same offsets, to the bit.
    assert!(a.refined.mesh().vertices == b.refined.mesh().vertices, "refined {} m apart", gap(a.refined.mesh(), b.refined.mesh()));
    let (ca, cb) = (a.consensus.as_ref().unwrap(), b.consensus.as_ref().unwrap());
    assert!(ca.report.weights == cb.report.weights && ca.mesh.vertices == cb.mesh.vertices);
    // The gate judged the reduction too (at the resolution it was chosen at): the same decision.
    assert_eq!((a.report.fit_dof, a.report.sigma, a.report.allowance), (b.report.fit_dof, b.report.sigma, b.report.allowance));
    assert!(a.report.weights == b.report.weights && a.mesh == b.mesh, "meshes {} m apart", gap(&a.mesh, &b.mesh));
    assert!(a.report.mean_weight() > 0.0 && gap(&a.mesh, &initial) > 0.01, "{}", a.report.summary());
}

#[test]
fn turns_take_the_median_of_the_turned_keyframes_are_the_same_from_a_turned_keyframe_and_lower_l2() {
    // Four turns: each vertex at the median depth of the keyframe refined as it is and turned by each
    // quarter (each turn the whole default path). The same keyframe given turned by a quarter has the same
    // four turns, so its result, turned back, is the same depths (a 4:3 crop too); and on these
    // cross-domain fixtures four turns have a lower mean l2 than one.
    use terramesh_refine::augment::Symmetry;
    use terramesh_refine::turns;
    tch::set_num_threads(2);
    let one = Refiner::load(&bundled_model(), Device::Cpu).unwrap();
    let four = Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_turns(4).unwrap();
    assert_eq!((one.turns(), four.turns()), (1, 4));
    assert!(Refiner::load(&bundled_model(), Device::Cpu).unwrap().with_turns(3).is_err());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("test_data/keyframes");
    let dataset = Dataset::open(&root, 100.0).unwrap();
    let init_config = one.config().initialiser.config();
    let grid = one.config().grid;
    let quarter = Symmetry { mirror: false, quarter_turns: 1 };
    let fit = |s: &terramesh_data::Sample| {
        let c = s.camera;
        let meas: Vec<DepthMeasurement> = s.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
        let initial = Initializer::new(GridMesh::new(grid, c.width, c.height).unwrap(), c).unwrap().initialize(&meas, &init_config).unwrap().mesh;
        (meas, initial, s.sparse.mask())
    };
    let (mut l_one, mut l_four, mut n) = (0.0, 0.0, 0.0);
    for seq in dataset.sequences("test").unwrap() {
        for id in seq.frame_ids().unwrap() {
            let s = seq.sample(&id, 1000, true).unwrap();
            let c = s.camera;
            let (meas, initial, mask) = fit(&s);
            let input = RefineInput { camera: &c, rgb: &s.rgb.pixels, initial: &initial, sparse_mask: &mask, sparse: &meas };
            let (a, b) = (one.refine_gated(&input).unwrap(), four.refine_gated(&input).unwrap());
            // The record is the keyframe's own turn's; every vertex stays on its initial ray.
            assert!(a.refined == b.refined && a.report == b.report);
            for (v, v0) in b.mesh.vertices.iter().zip(&initial.vertices) {
                assert!((v.x / v.z - v0.x / v0.z).abs() < 1e-9 && (v.y / v.z - v0.y / v0.z).abs() < 1e-9);
            }
            if n == 0.0 {
                // The keyframe and its top three quarters (a 4:3 frame, where a quarter turn swaps the sides).
                let h = c.height * 3 / 4;
                let mut crop = s.clone();
                crop.camera = terramesh_mesh::Camera::new(c.fx, c.fy, c.cx, c.cy, c.width, h).unwrap();
                crop.rgb.pixels.truncate((c.width * h) as usize);
                crop.rgb.height = h;
                crop.depth.depth_m.truncate((c.width * h) as usize);
                crop.depth.height = h;
                crop.sparse.points.retain(|p| p.row < h);
                crop.sparse.height = h;
                for k in [s.clone(), crop] {
                    let (km, ki, kk) = fit(&k);
                    let kin = RefineInput { camera: &k.camera, rgb: &k.rgb.pixels, initial: &ki, sparse_mask: &kk, sparse: &km };
                    let want = four.refine_gated(&kin).unwrap().mesh;
                    let t = quarter.sample(&k).unwrap();
                    let (tm, ti, tk) = fit(&t);
                    let tin = RefineInput { camera: &t.camera, rgb: &t.rgb.pixels, initial: &ti, sparse_mask: &tk, sparse: &tm };
                    let back = turns::depths_back(&four.refine_gated(&tin).unwrap().mesh, quarter, grid).unwrap();
                    let worst = back.iter().zip(&want.vertices).map(|(z, v)| (z - v.z).abs()).fold(0.0, f64::max);
                    assert!(worst < 1e-6, "{} x {}: turned back {worst} m from the keyframe's", k.camera.width, k.camera.height);
                    assert!(want.vertices.iter().zip(&ki.vertices).any(|(v, v0)| (v.z - v0.z).abs() > 0.1));
                }
            }
            let l2 = |m: &terramesh_mesh::TriMesh| terramesh_loss::l2(m, &c, &s.depth.depth_m).unwrap().value;
            l_one += l2(&a.mesh);
            l_four += l2(&b.mesh);
            n += 1.0;
        }
    }
    let (l_one, l_four) = (l_one / n, l_four / n);
    eprintln!("{n} keyframes: one turn {l_one:.3} m, four turns {l_four:.3} m");
    assert!(n >= 4.0);
    assert!(l_four < l_one, "four turns {l_four:.3} m, one {l_one:.3} m");
}
