//! One keyframe of a generated world: 256 x 256 (WHU field of view, 2x supersampled RGB, 1024 px
//! shadow map) and 512 x 512 (the paper preset: 2x supersampling, 2048 px shadow map), suburban scene.

use criterion::{Criterion, criterion_group, criterion_main};
use terramesh_synth::generate::CameraSpec;
use terramesh_synth::render::{RenderSettings, render_frame};
use terramesh_synth::trajectory::{Trajectory, TrajectorySpec};
use terramesh_synth::world::{SceneKind, World, WorldParams};
use terramesh_mesh::glam::DVec2;

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("render_frame");
    group.sample_size(10);
    for (size, shadow) in [(256u32, 1024u32), (512, 2048)] {
        let camera = CameraSpec::whu().resized(size, size).camera().unwrap();
        let spec = TrajectorySpec { per_row: 3, rows: 3, ..TrajectorySpec::paper() };
        let traj = Trajectory::sweep(&spec, &camera, DVec2::ZERO, 500.0, 1).unwrap();
        let world = World::generate(&WorldParams {
            kind: SceneKind::Suburban,
            seed: 3,
            extent: traj.ground_extent(&camera, -40.0).unwrap().expand(20.0),
            terrain_spacing_m: 1.0,
            max_building_m: 60.0,
            family: terramesh_synth::world::AppearanceFamily::Summer,
        })
        .unwrap();
        let settings = RenderSettings { supersample: 2, shadow_map_px: shadow, parallel: true };
        let pose = traj.keyframes[4].world_from_camera;
        group.bench_function(format!("suburban_{size}px"), |b| {
            b.iter(|| render_frame(&world, &camera, &pose, &settings).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
