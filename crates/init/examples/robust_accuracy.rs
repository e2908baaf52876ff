//! Which robust option gives the lowest l2 against ground truth on noisy synthetic data?
//!
//! Scenes: "city" surfaces (rolling ground at ~100 m with 6-14 box buildings 5-30 m tall, i.e. step
//! edges) seen by a 512 x 512 camera with f = 2560; 1000 sparse depths per frame with Student-t (3 dof,
//! 0.4 m) errors and 10% gross outliers up to +-35% of the depth; 32 x 32 grid. Prints the mean l2 (metres,
//! mean |rendered - true| over all pixels) over 20 seeded frames for every configuration, on the noisy
//! samples and on exact samples of the same scenes, with the IRLS iterations used and the wall time per
//! frame (a rough guide; `benches/init.rs` measures speed), plus SD-tri.
//!
//! `cargo run --release -p terramesh-init --example robust_accuracy`

use terramesh_init::synthetic::{NoiseModel, SyntheticScene};
use terramesh_init::{
    DataLoss, DataUnits, GradientDescentConfig, InitConfig, Initializer, SmoothnessNorm, gradient_descent_init, sd_tri,
};
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, GridMesh};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let camera = Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512)?;
    let grid = GridMesh::new(32, 512, 512)?;
    let mut init = Initializer::new(grid.clone(), camera)?;
    let frames = 20;
    let points = 1000;

    let mut configs: Vec<(String, InitConfig)> = Vec::new();
    for units in [DataUnits::InverseDepth, DataUnits::Depth] {
        for data in [DataLoss::Squared, DataLoss::Huber { k: 1.345 }, DataLoss::L1] {
            for smooth in [SmoothnessNorm::Squared, SmoothnessNorm::L21] {
                let config = InitConfig { units, data_loss: data, smoothness: smooth, ..InitConfig::default() };
                configs.push((format!("{units:?} / {data:?} / {smooth:?}"), config));
            }
        }
    }
    configs.push((
        "default, started from least squares".into(),
        InitConfig { robust_start: false, ..InitConfig::default() },
    ));
    configs.push((
        "default, started from least squares, 16 iterations".into(),
        InitConfig { robust_start: false, max_iterations: 16, tolerance: 0.0, ..InitConfig::default() },
    ));
    for iters in [0, 1, 3, 4, 8] {
        let config = InitConfig { max_iterations: iters, tolerance: 0.0, ..InitConfig::default() };
        configs.push((format!("default with exactly {iters} iterations"), config));
    }
    for k in [0.5, 1.0, 2.0] {
        let config = InitConfig { data_loss: DataLoss::Huber { k }, ..InitConfig::default() };
        configs.push((format!("default with Huber k = {k}"), config));
    }
    for w_v in [0.1, 0.25, 1.0, 2.0] {
        configs.push((format!("default with w_v = {w_v}"), InitConfig { w_v, ..InitConfig::default() }));
    }
    for epsilon in [1e-4, 1e-2] {
        configs.push((format!("default with epsilon = {epsilon}"), InitConfig { epsilon, ..InitConfig::default() }));
    }
    configs.push(("least_squares()".into(), InitConfig::least_squares()));
    configs.push(("original() (the original linear solver)".into(), InitConfig::original()));
    configs.push(("huber()".into(), InitConfig::huber()));
    configs.push(("Default".into(), InitConfig::default()));

    let scenes: Vec<_> = (0..frames)
        .map(|f| {
            let scene = SyntheticScene::city(camera, 100.0, 6 + (f as usize % 9), 1000 + f);
            let sparse = scene.sample(points, &NoiseModel::sfm_like(), 2000 + f);
            let truth = scene.depth_image();
            (scene, sparse, truth)
        })
        .collect();

    let exact: Vec<_> = scenes.iter().map(|(scene, sparse, _)| scene.sample_exact(sparse.len(), 3)).collect();
    let mut noise = (0.0, 0.0);
    for (scene, sparse, _) in &scenes {
        let mut errs: Vec<f64> = sparse.iter().map(|s| (s.depth_m - scene.depth_at(s.uv())).abs()).collect();
        errs.sort_by(f64::total_cmp);
        noise.0 += errs.iter().sum::<f64>() / errs.len() as f64 / frames as f64;
        noise.1 += errs[errs.len() / 2] / frames as f64;
    }
    println!("sparse depth error: mean {:.3} m, median {:.3} m (ratio {:.1})", noise.0, noise.1, noise.0 / noise.1);
    println!("{:<54} {:>10} {:>10} {:>6} {:>8}", "configuration", "noisy l2", "exact l2", "iters", "ms");
    for (name, config) in &configs {
        let (mut l2, mut l2_exact, mut iters, mut secs) = (0.0, 0.0, 0.0, 0.0);
        for (((scene, sparse, _), exact), _) in scenes.iter().zip(&exact).zip(0..) {
            let t = std::time::Instant::now();
            let r = init.initialize(sparse, config)?;
            secs += t.elapsed().as_secs_f64() / frames as f64;
            l2 += scene.grid_error(&grid, &r.depths_m).l2_m / frames as f64;
            iters += r.diagnostics.iterations as f64 / frames as f64;
            let r = init.initialize(exact, config)?;
            l2_exact += scene.grid_error(&grid, &r.depths_m).l2_m / frames as f64;
        }
        println!("{name:<54} {l2:>10.4} {l2_exact:>10.4} {iters:>6.1} {:>8.3}", secs * 1e3);
    }

    // The paper's own initialiser: 100 Adam steps on eq. (8) through the renderer and the losses.
    let (mut l2, mut l2_exact, mut secs) = (0.0, 0.0, 0.0);
    let gd = GradientDescentConfig::default();
    for ((scene, sparse, _), exact) in scenes.iter().zip(&exact) {
        let t = std::time::Instant::now();
        let r = gradient_descent_init(&grid, &camera, sparse, &gd)?;
        secs += t.elapsed().as_secs_f64() / frames as f64;
        l2 += scene.grid_error(&grid, &r.depths_m).l2_m / frames as f64;
        let r = gradient_descent_init(&grid, &camera, exact, &gd)?;
        l2_exact += scene.grid_error(&grid, &r.depths_m).l2_m / frames as f64;
    }
    println!("{:<54} {l2:>10.4} {l2_exact:>10.4} {:>6} {:>8.3}", "gradient descent (Adam, 100 steps)", 100, secs * 1e3);

    // SD-tri, scored on the pixels it covers (its coverage is below 1: it stops at the convex hull).
    let (mut l2, mut coverage) = (0.0, 0.0);
    for (_, sparse, truth) in &scenes {
        let tri = sd_tri(sparse, &camera)?;
        let e = sd_tri_error(&tri, truth, &camera);
        l2 += e.0 / frames as f64;
        coverage += e.1 / frames as f64;
    }
    let (mut l2_exact, mut coverage_exact) = (0.0, 0.0);
    for ((_, _, truth), sparse) in scenes.iter().zip(&exact) {
        let e = sd_tri_error(&sd_tri(sparse, &camera)?, truth, &camera);
        l2_exact += e.0 / frames as f64;
        coverage_exact += e.1 / frames as f64;
    }
    println!("{:<54} {l2:>10.4} {l2_exact:>10.4}   (coverage {coverage:.3} / {coverage_exact:.3})", "SD-tri");
    Ok(())
}

/// Mean |rendered - true| of an SD-tri mesh over the pixels it covers, by barycentric interpolation of
/// inverse depth on the image plane (what a perspective-correct renderer gives), and its coverage.
fn sd_tri_error(tri: &terramesh_init::SdTriResult, truth: &[f64], camera: &Camera) -> (f64, f64) {
    let w = camera.width as usize;
    let mut image = vec![0.0; truth.len()];
    for f in &tri.mesh.faces {
        let [a, b, c] = f.map(|i| tri.vertex_uvs[i as usize]);
        let [za, zb, zc] = f.map(|i| tri.mesh.vertices[i as usize].z);
        let (lo, hi) = (a.min(b).min(c), a.max(b).max(c));
        let area = (b - a).perp_dot(c - a);
        if area == 0.0 {
            continue;
        }
        for row in (lo.y - 0.5).ceil().max(0.0) as usize
            ..=((hi.y - 0.5).floor().max(0.0) as usize).min(camera.height as usize - 1)
        {
            for col in (lo.x - 0.5).ceil().max(0.0) as usize..=((hi.x - 0.5).floor().max(0.0) as usize).min(w - 1) {
                let p = DVec2::new(col as f64 + 0.5, row as f64 + 0.5);
                let l0 = (b - p).perp_dot(c - p) / area;
                let l1 = (c - p).perp_dot(a - p) / area;
                let l2 = 1.0 - l0 - l1;
                if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 {
                    image[row * w + col] = 1.0 / (l0 / za + l1 / zb + l2 / zc);
                }
            }
        }
    }
    let (mut sum, mut n) = (0.0, 0usize);
    for (r, t) in image.iter().zip(truth) {
        if *r > 0.0 {
            sum += (r - t).abs();
            n += 1;
        }
    }
    (sum / n.max(1) as f64, n as f64 / truth.len() as f64)
}
