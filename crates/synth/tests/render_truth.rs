//! Rendered depth is the world's surface: at sampled pixels it equals an exact ray cast against the
//! whole world mesh, and the ground-truth DSM agrees with the unprojected depth.

use terramesh_synth::dsm::Dsm;
use terramesh_synth::render::{RenderSettings, render_frame};
use terramesh_synth::trajectory::{Trajectory, TrajectorySpec, footprint};
use terramesh_synth::world::{SceneKind, World, WorldParams};
use terramesh_mesh::Camera;
use terramesh_mesh::glam::{DVec2, DVec3};

/// Nearest hit of the ray o + t d (t > 0) with any triangle (Möller-Trumbore), as t.
fn ray_cast(vertices: &[DVec3], faces: &[[u32; 3]], o: DVec3, d: DVec3) -> Option<f64> {
    let mut best: Option<f64> = None;
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let (e1, e2) = (b - a, c - a);
        let p = d.cross(e2);
        let det = e1.dot(p);
        if det.abs() < 1e-15 {
            continue;
        }
        let inv = 1.0 / det;
        let s = o - a;
        let u = s.dot(p) * inv;
        if !(-1e-12..=1.0 + 1e-12).contains(&u) {
            continue;
        }
        let q = s.cross(e1);
        let v = d.dot(q) * inv;
        if v < -1e-12 || u + v > 1.0 + 1e-12 {
            continue;
        }
        let t = e2.dot(q) * inv;
        if t > 0.0 && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    }
    best
}

#[test]
fn rendered_depth_is_the_world_surface() {
    let camera = Camera::new(640.0, 640.0, 64.0, 64.0, 128, 128).unwrap();
    let spec = TrajectorySpec { per_row: 2, rows: 2, attitude_noise_deg: 2.0, ..TrajectorySpec::paper() };
    for (i, kind) in [SceneKind::Urban, SceneKind::Suburban, SceneKind::Rural].into_iter().enumerate() {
        let traj = Trajectory::sweep(&spec, &camera, DVec2::new(30.0, -20.0), 500.0, 7 + i as u64).unwrap();
        let extent = traj.ground_extent(&camera, -40.0).unwrap().expand(20.0);
        let world = World::generate(&WorldParams {
            kind,
            seed: 100 + i as u64,
            extent,
            terrain_spacing_m: 2.0,
            max_building_m: 50.0,
            family: terramesh_synth::world::AppearanceFamily::Summer,
        })
        .unwrap();
        let key = &traj.keyframes[i % traj.keyframes.len()];
        let pose = key.world_from_camera;
        let frame = render_frame(&world, &camera, &pose, &RenderSettings { supersample: 1, shadow_map_px: 256, parallel: true }).unwrap();
        let all = world.mesh();
        let mut checked = 0;
        let mut hits_objects = 0;
        for row in (1..128).step_by(9) {
            for col in (2..128).step_by(11) {
                let uv = Camera::pixel_center(row, col);
                let dir = pose.transform_vector(camera.ray(uv));
                let t = ray_cast(&all.mesh.vertices, &all.mesh.faces, pose.translation, dir).expect("every nadir ray hits the ground");
                // With the ray scaled to camera z = 1, the hit's t is its depth.
                let rendered = frame.depth.get(row as u32, col as u32);
                assert!((rendered - t).abs() < 1e-6 * t, "{kind:?} pixel ({row}, {col}): rendered {rendered} m, ray cast {t} m");
                let hit = pose.translation + dir * t;
                if hit.z > world.terrain.height_at(hit.truncate()) + 1.0 {
                    hits_objects += 1;
                }
                checked += 1;
            }
        }
        assert_eq!(checked, 15 * 12);
        if kind != SceneKind::Rural {
            assert!(hits_objects > 5, "{kind:?}: only {hits_objects} sampled rays hit buildings or trees");
        }

        // The DSM of the world at 0.25 m against the unprojected depth of every pixel: equal where the
        // surface is flat at the cell scale (most pixels), different only at walls and canopy edges.
        let (z_lo, z_hi) = world.z_range();
        let area = footprint(&camera, &pose, z_lo, z_hi).unwrap().expand(2.0);
        let dsm = Dsm::from_mesh(&all.mesh, area, 0.25).unwrap();
        let mut diffs: Vec<f64> = (0..128 * 128)
            .map(|i| {
                let uv = Camera::pixel_center(i / 128, i % 128);
                let p = pose.transform_point(camera.unproject(uv, frame.depth.depth_m[i]));
                (dsm.height_at(p.truncate()).unwrap() - p.z).abs()
            })
            .collect();
        diffs.sort_by(f64::total_cmp);
        let (median, p80) = (diffs[diffs.len() / 2], diffs[diffs.len() * 8 / 10]);
        assert!(median < 0.05 && p80 < 0.3, "{kind:?}: DSM vs depth median {median} m, 80th percentile {p80} m");
    }
}

#[test]
fn the_same_seed_renders_the_same_image() {
    let camera = Camera::new(320.0, 320.0, 32.0, 32.0, 64, 64).unwrap();
    let spec = TrajectorySpec { per_row: 2, rows: 1, ..TrajectorySpec::paper() };
    let traj = Trajectory::sweep(&spec, &camera, DVec2::ZERO, 500.0, 1).unwrap();
    let make = |seed| {
        World::generate(&WorldParams {
            kind: SceneKind::Suburban,
            seed,
            extent: traj.ground_extent(&camera, -40.0).unwrap().expand(20.0),
            terrain_spacing_m: 1.0,
            max_building_m: 40.0,
            family: terramesh_synth::world::AppearanceFamily::Summer,
        })
        .unwrap()
    };
    let settings = RenderSettings { supersample: 2, shadow_map_px: 512, parallel: true };
    let pose = traj.keyframes[0].world_from_camera;
    let a = render_frame(&make(5), &camera, &pose, &settings).unwrap();
    let b = render_frame(&make(5), &camera, &pose, &RenderSettings { parallel: false, ..settings }).unwrap();
    let c = render_frame(&make(6), &camera, &pose, &settings).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.rgb, c.rgb);
    // Texture detail: neighbouring pixels differ almost everywhere.
    let same = a.rgb.pixels.windows(2).filter(|w| w[0] == w[1]).count();
    assert!(same < a.rgb.pixels.len() / 10, "{same} equal neighbours");
}
