//! Refiner timings on one 512 x 512 keyframe (1024 vertices, 1000 sparse points) on the CPU with the
//! machine's cores: input preparation (render + EDT + resampling), the forward pass of the `cpu` model
//! (128 px backbone input), of the `transfer` model (256 px, extra inputs; also at 224 and 192 px) and of
//! the paper's (512 px), the forward with the backbone frozen for inference (`forward/*`, as loaded models
//! run) and not (`forward_unfrozen/*`), the frozen backbone alone at the transfer model's input
//! (`backbone/*`), the whole keyframe (initialise + prepare + refine), and what every command runs on top
//! of the transfer model's forward: the gate alone (`gated_single/*`), the mirror consensus with the gate
//! (`gated_consensus/*`: the mirrored keyframe's initial fit, both inputs prepared, one forward of two), both
//! in one pass, and the default's two passes (`gated_consensus_2pass/*`: the second pass one more forward
//! of the keyframe alone, judged by the first pass's mirrored run).
//! Frozen rows run the backbone in f32; the `*_bf16` rows run it in bfloat16 (`ComputePrecision::Bf16`,
//! what `Auto`, every command's default, picks on a CPU with native bfloat16; emulated and slow on one
//! without). `refine_4000x3000/*`: a 12-megapixel photograph, reduced to the model's working size first
//! (`tensors::Reduced`). Weights are random: time does not depend on them.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_init::{DepthMeasurement, InitConfig, Initializer};
use terramesh_mesh::{Camera, GridMesh};
use terramesh_refine::resnet::{FrozenResNet18, ResNet18};
use terramesh_refine::tch::{Device, Kind, Tensor};
use terramesh_refine::{ComputePrecision, ConsensusConfig, ModelConfig, RefineInput, Refiner};

fn bench(c: &mut Criterion) {
    terramesh_refine::set_threads_from_cores();
    let camera = Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let rgb: Vec<[u8; 3]> = (0..512 * 512).map(|_| [rng.random(), rng.random(), rng.random()]).collect();
    let measurements: Vec<DepthMeasurement> = (0..1000)
        .map(|_| DepthMeasurement::at_pixel(rng.random_range(0..512), rng.random_range(0..512), 60.0 + rng.random_range(-5.0..5.0)))
        .collect();
    let mut mask = vec![false; 512 * 512];
    for m in &measurements {
        mask[m.uv().y as usize * 512 + m.uv().x as usize] = true;
    }
    let mut init = Initializer::new(GridMesh::new(32, 512, 512).unwrap(), camera).unwrap();
    let initial = init.initialize(&measurements, &InitConfig::default()).unwrap().mesh;
    let input = RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &measurements };
    let mut group = c.benchmark_group("refine_512px");
    group.sample_size(10);
    for (name, config) in [
        ("cpu_model", ModelConfig::cpu()),
        // The transfer preset's model: 256 px backbone input and every extra input (residual channel,
        // per-vertex residuals, image gradients); its forward budget is 60 ms on 2 cores.
        ("transfer_model", ModelConfig::transfer()),
        ("paper_model", ModelConfig::paper()),
    ] {
        let refiner = Refiner::new(config, Device::Cpu, 0).unwrap();
        let prepared = refiner.prepare(&input).unwrap();
        group.bench_function(format!("prepare/{name}"), |b| b.iter(|| refiner.prepare(&input).unwrap()));
        // The trainable backbone (batch norms, NCHW), then frozen as every loaded model is.
        group.bench_function(format!("forward_unfrozen/{name}"), |b| b.iter(|| refiner.forward_prepared(&[&prepared]).unwrap()));
        let refiner = refiner.with_precision(ComputePrecision::Bf16);
        group.bench_function(format!("forward_bf16/{name}"), |b| b.iter(|| refiner.forward_prepared(&[&prepared]).unwrap()));
        let refiner = refiner.with_precision(ComputePrecision::F32);
        group.bench_function(format!("forward/{name}"), |b| b.iter(|| refiner.forward_prepared(&[&prepared]).unwrap()));
        group.bench_function(format!("whole_keyframe/{name}"), |b| {
            b.iter(|| {
                let initial = init.initialize(&measurements, &InitConfig::default()).unwrap().mesh;
                let input = RefineInput { initial: &initial, ..input };
                refiner.refine(&input).unwrap()
            })
        });
    }
    // Refine + gate with the mirror consensus and without, in one pass, and as every command runs it (the
    // consensus and two passes), the backbone in f32 and in bfloat16.
    for (precision, suffix) in [(ComputePrecision::F32, ""), (ComputePrecision::Bf16, "_bf16")] {
        for (name, consensus, passes) in [
            ("gated_consensus", ConsensusConfig::default(), 1),
            ("gated_single", ConsensusConfig::off(), 1),
            ("gated_consensus_2pass", ConsensusConfig::default(), 2),
        ] {
            let refiner = Refiner::new(ModelConfig::transfer(), Device::Cpu, 0)
                .unwrap()
                .with_consensus(consensus)
                .unwrap()
                .with_passes(passes)
                .unwrap()
                .with_precision(precision);
            group.bench_function(format!("{name}{suffix}/transfer_model"), |b| b.iter(|| refiner.refine_gated(&input).unwrap()));
        }
    }
    // The transfer model at smaller backbone inputs (the same weights run at any size): what a lower
    // resolution would buy against the 60 ms budget (docs/MODEL.md "Speed").
    for px in [224i64, 192] {
        let refiner =
            Refiner::new(ModelConfig { backbone_px: px, ..ModelConfig::transfer() }, Device::Cpu, 0).unwrap().with_precision(ComputePrecision::F32);
        let prepared = refiner.prepare(&input).unwrap();
        group.bench_function(format!("forward/transfer_model_{px}px"), |b| b.iter(|| refiner.forward_prepared(&[&prepared]).unwrap()));
    }
    // The frozen ResNet-18 alone on the transfer model's backbone input (8 channels, 256 px): how much of
    // the forward is the backbone (docs/MODEL.md "Speed").
    {
        let _guard = terramesh_refine::tch::no_grad_guard();
        let vs = terramesh_refine::tch::nn::VarStore::new(Device::Cpu);
        let channels = ModelConfig::transfer().image_channels();
        let net = ResNet18::new(&vs.root(), channels);
        let images = Tensor::randn([1, channels, 256, 256], (Kind::Float, Device::Cpu));
        for (kind, name) in [(Kind::Float, "resnet18_frozen_8ch_256px"), (Kind::BFloat16, "resnet18_frozen_bf16_8ch_256px")] {
            let backbone = FrozenResNet18::new(&net, kind);
            group.bench_function(format!("backbone/{name}"), |b| b.iter(|| backbone.forward(&images)));
        }
    }
    group.finish();
    // A 12-megapixel photograph (4000 x 3000, f = 4000 px) as a drone camera gives it: reduced to the
    // working size before its planes are computed and gated, so it costs about what a 512 px keyframe
    // does (`refine_512px/gated_consensus_bf16/transfer_model`, the same model and point count).
    let (w, h) = (4000u32, 3000u32);
    let camera = Camera::new(4000.0, 4000.0, 2000.0, 1500.0, w, h).unwrap();
    let rgb: Vec<[u8; 3]> = (0..w as usize * h as usize).map(|_| [rng.random(), rng.random(), rng.random()]).collect();
    let measurements: Vec<DepthMeasurement> = (0..1000)
        .map(|_| DepthMeasurement::at_pixel(rng.random_range(0..h as usize), rng.random_range(0..w as usize), 60.0 + rng.random_range(-5.0..5.0)))
        .collect();
    let mut mask = vec![false; w as usize * h as usize];
    for m in &measurements {
        mask[m.uv().y as usize * w as usize + m.uv().x as usize] = true;
    }
    let initial = Initializer::new(GridMesh::new(32, w, h).unwrap(), camera).unwrap().initialize(&measurements, &InitConfig::default()).unwrap().mesh;
    let input = RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &measurements };
    let mut group = c.benchmark_group("refine_4000x3000");
    group.sample_size(10);
    let refiner = Refiner::new(ModelConfig::transfer(), Device::Cpu, 0).unwrap().with_passes(1).unwrap().with_precision(ComputePrecision::Bf16);
    group.bench_function("prepare/transfer_model", |b| b.iter(|| refiner.prepare(&input).unwrap()));
    group.bench_function("gated_consensus_bf16/transfer_model", |b| b.iter(|| refiner.refine_gated(&input).unwrap()));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
