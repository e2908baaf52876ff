//! The fast initialiser on synthetic data: exact reproduction, cached vs fresh factorisation, IRLS
//! monotonicity and robustness.

use terramesh_init::synthetic::{NoiseModel, SyntheticScene};
use terramesh_init::{
    DataLoss, DataUnits, Factorization, FillOrdering, InitConfig, Initializer, SmoothnessNorm, SolverOptions,
    DepthMeasurement, interpolate_depth,
};
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh};

fn camera() -> Camera {
    Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).unwrap()
}

fn initializer(n: usize) -> Initializer {
    Initializer::new(GridMesh::new(n, 512, 512).unwrap(), camera()).unwrap()
}

/// Mean |rendered - measured| / mean measured depth at the measurements.
fn relative_fit(grid: &GridMesh, depths: &[f64], sparse: &[DepthMeasurement]) -> f64 {
    let (mut err, mut sum) = (0.0, 0.0);
    for s in sparse {
        let r = interpolate_depth(grid, depths, s.uv()).unwrap();
        err += (r - s.depth_m).abs();
        sum += s.depth_m;
    }
    err / sum
}

fn all_configs() -> Vec<InitConfig> {
    vec![InitConfig::default(), InitConfig::least_squares(), InitConfig::original(), InitConfig::huber()]
}

#[test]
fn tilted_plane_is_reproduced_by_every_configuration() {
    let scene = SyntheticScene::plane(camera(), 120.0, 0.8, -0.5);
    let sparse = scene.sample_exact(1000, 1);
    let mut init = initializer(32);
    for config in all_configs() {
        let r = init.initialize(&sparse, &config).unwrap();
        let fit = relative_fit(init.grid(), &r.depths_m, &sparse);
        assert!(fit < 1e-3, "{config:?}: relative l2 at the sparse pixels {fit:e}");
        // Inverse depth is linear in (u, v) on a plane, so the interior Laplacian term is zero and only the
        // border rows (and, for the robust terms, the smoothing of |e| below epsilon sigma or the linear
        // Huber tail beyond k sigma, which with the default's k = 0.5 holds half the residuals) keep the fit
        // from being exact: well below the 1e-3 requirement.
        assert!(fit < 2e-4, "{config:?}: relative l2 {fit:e}");
        assert_eq!(r.diagnostics.measurements_used, 1000);
        assert_eq!(r.diagnostics.clamped_vertices, 0);
        let error = scene.grid_error(init.grid(), &r.depths_m);
        assert!(error.l2_m < 1e-3 * 120.0, "{config:?}: dense l2 {} m", error.l2_m);
        assert_eq!(error.coverage, 1.0);
    }
}

#[test]
fn paraboloid_is_reproduced_at_the_sparse_pixels() {
    let scene = SyntheticScene::paraboloid(camera(), 100.0, 15.0);
    let sparse = scene.sample_exact(1000, 2);
    let mut init = initializer(32);
    for config in all_configs() {
        let r = init.initialize(&sparse, &config).unwrap();
        let fit = relative_fit(init.grid(), &r.depths_m, &sparse);
        assert!(fit < 1e-3, "{config:?}: relative l2 at the sparse pixels {fit:e}");
    }
}

#[test]
fn mesh_vertices_lie_on_their_rays_at_the_solved_depths() {
    let scene = SyntheticScene::paraboloid(camera(), 80.0, -10.0);
    let sparse = scene.sample_exact(500, 3);
    let mut init = initializer(24);
    let r = init.initialize(&sparse, &InitConfig::default()).unwrap();
    assert_eq!(r.mesh.vertices.len(), 576);
    assert_eq!(r.mesh.faces, init.grid().faces());
    for (i, (v, &d)) in r.mesh.vertices.iter().zip(&r.depths_m).enumerate() {
        let expected = camera().unproject(init.grid().vertex_uv(i), d);
        assert!((*v - expected).length() < 1e-12 * d);
        assert!(d > 0.0 && d.is_finite());
    }
    // Faces face the camera (normal · view ray < 0).
    for n in 0..r.mesh.faces.len() {
        let [a, b, c] = r.mesh.face_vertices(n);
        assert!((b - a).cross(c - a).dot(a + b + c) < 0.0);
    }
}

#[test]
fn a_single_measurement_gives_a_fronto_parallel_mesh_at_its_depth() {
    let mut init = initializer(32);
    for config in all_configs() {
        let r = init.initialize(&[DepthMeasurement::new(100.25, 300.75, 87.5)], &config).unwrap();
        for &d in &r.depths_m {
            assert!((d - 87.5).abs() < 1e-6 * 87.5, "{config:?}: vertex depth {d}");
        }
        assert!(r.mesh.vertices.iter().all(|v| (v.z - 87.5).abs() < 1e-4));
        assert_eq!(r.diagnostics.measurements_used, 1);
    }
}

#[test]
fn cached_and_fresh_factorisations_agree() {
    let scene = SyntheticScene::city(camera(), 100.0, 8, 4);
    let sparse = scene.sample(1000, &NoiseModel::sfm_like(), 5);
    let configs = [
        InitConfig::least_squares(),
        InitConfig::default(),
        InitConfig {
            data_loss: DataLoss::Huber { k: 1.345 },
            smoothness: SmoothnessNorm::Squared,
            ..InitConfig::default()
        },
    ];
    for options in [
        SolverOptions::default(),
        SolverOptions { factorization: Factorization::Simplicial, ordering: FillOrdering::Amd },
        SolverOptions { factorization: Factorization::Auto, ordering: FillOrdering::NestedDissection },
    ] {
        let mut init = Initializer::with_options(GridMesh::new(32, 512, 512).unwrap(), camera(), options).unwrap();
        for config in &configs {
            let cached = init.initialize(&sparse, config).unwrap();
            let fresh = init.initialize_uncached(&sparse, config).unwrap();
            assert_eq!(cached.diagnostics.iterations, fresh.diagnostics.iterations);
            for (a, b) in cached.depths_m.iter().zip(&fresh.depths_m) {
                assert!((a - b).abs() <= 1e-9 * a, "{options:?} {config:?}: cached {a} vs fresh {b}");
            }
            // Reusing the initialiser's buffers for the next frame must not change anything.
            let again = init.initialize(&sparse, config).unwrap();
            assert_eq!(again.depths_m, cached.depths_m);
        }
    }
}

#[test]
fn the_dense_reference_solves_the_same_system() {
    // The original code's dense QR of the stacked [B; lambda G⁻¹L] system and our sparse Cholesky of its
    // normal equations must give the same mesh; the grid is small because the dense path is O(m n²).
    let scene = SyntheticScene::city(camera(), 100.0, 6, 8);
    let sparse = scene.sample(400, &NoiseModel::sfm_like(), 9);
    let mut init = Initializer::new(GridMesh::new(16, 512, 512).unwrap(), camera()).unwrap();
    for config in [InitConfig::original(), InitConfig::least_squares(), InitConfig::default()] {
        let sparse_solve = init.initialize(&sparse, &config).unwrap();
        let dense = init.initialize_dense_reference(&sparse, &config).unwrap();
        assert_eq!(dense.diagnostics.iterations, sparse_solve.diagnostics.iterations, "{config:?}");
        let worst = sparse_solve
            .depths_m
            .iter()
            .zip(&dense.depths_m)
            .map(|(a, b)| ((a - b) / a).abs())
            .fold(0.0f64, f64::max);
        assert!(worst < 1e-8, "{config:?}: dense and sparse depths differ by {worst:e} (relative)");
        // And it is a real fit: the depths differ from the flat start by metres.
        let spread = dense.depths_m.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
        assert!(spread.1 - spread.0 > 5.0, "{config:?}: {spread:?}");
    }
}

#[test]
fn cloned_initializers_share_the_grid_system_and_agree() {
    let sparse = SyntheticScene::city(camera(), 100.0, 5, 6).sample(600, &NoiseModel::sfm_like(), 7);
    let mut a = initializer(24);
    let mut b = a.clone();
    let ra = a.initialize(&sparse, &InitConfig::default()).unwrap();
    let rb = b.initialize(&sparse, &InitConfig::default()).unwrap();
    assert_eq!(ra, rb);
}

#[test]
fn irls_lowers_the_l1_objective_monotonically_with_gross_outliers() {
    let scene = SyntheticScene::city(camera(), 100.0, 10, 8);
    let noise = NoiseModel { outlier_fraction: 0.1, ..NoiseModel::sfm_like() };
    let sparse = scene.sample(1000, &noise, 9);
    let mut init = initializer(32);
    // The L1 data term and the default's skewed Huber: each minimises its own objective F.
    for data_loss in [DataLoss::L1, InitConfig::default().data_loss] {
        for robust_start in [false, true] {
            let config = InitConfig { data_loss, max_iterations: 12, tolerance: 0.0, robust_start, ..InitConfig::default() };
            let r = init.initialize(&sparse, &config).unwrap();
            let f = &r.diagnostics.objective_history;
            let l1 = &r.diagnostics.l1_history;
            assert_eq!(f.len(), 13);
            assert_eq!(r.diagnostics.iterations, 12);
            for i in 1..f.len() {
                // Majorisation-minimisation: the smoothed objective never increases (up to rounding) ...
                assert!(f[i] <= f[i - 1] * (1.0 + 1e-12), "{data_loss}, start {robust_start}: F rose at {i}: {f:?}");
                // ... and with the L1 data term neither does the true L1 objective, which differs from it
                // by less than epsilon sigma per term.
                let slack = config.epsilon * r.diagnostics.residual_scale_m * (1000.0 + 1024.0);
                if data_loss == DataLoss::L1 {
                    assert!(l1[i] <= l1[i - 1] + slack, "start {robust_start}: L1 rose at {i}: {l1:?}");
                }
            }
            // From least squares IRLS has far to go; from the robust start it only polishes.
            let gain = if robust_start { 0.98 } else { 0.9 };
            assert!(f[12] < gain * f[0], "{data_loss}, start {robust_start}: IRLS barely moved: {f:?}");
        }
    }
}

#[test]
fn robust_losses_beat_least_squares_on_noisy_data() {
    let mut init = initializer(32);
    let (mut ls, mut robust, mut huber) = (0.0, 0.0, 0.0);
    for seed in 0..3 {
        let scene = SyntheticScene::city(camera(), 100.0, 8, 20 + seed);
        let sparse = scene.sample(1000, &NoiseModel::sfm_like(), 30 + seed);
        let grid = init.grid().clone();
        ls += scene.grid_error(&grid, &init.initialize(&sparse, &InitConfig::least_squares()).unwrap().depths_m).l2_m;
        robust += scene.grid_error(&grid, &init.initialize(&sparse, &InitConfig::default()).unwrap().depths_m).l2_m;
        huber += scene.grid_error(&grid, &init.initialize(&sparse, &InitConfig::huber()).unwrap().depths_m).l2_m;
    }
    assert!(robust < 0.75 * ls, "default {robust} vs least squares {ls}");
    assert!(huber < 0.85 * ls, "huber {huber} vs least squares {ls}");
    assert!(robust < huber, "default {robust} vs huber {huber}");
}

#[test]
fn outliers_are_counted_and_barely_move_the_surface() {
    // A plane with every tenth measurement 30% too far.
    let scene = SyntheticScene::plane(camera(), 100.0, 0.5, 0.2);
    let mut sparse = scene.sample_exact(1000, 10);
    for s in sparse.iter_mut().step_by(10) {
        s.depth_m *= 1.3;
    }
    let mut init = initializer(32);
    let ls = init.initialize(&sparse, &InitConfig::least_squares()).unwrap();
    let ls_error = scene.grid_error(init.grid(), &ls.depths_m).l2_m;
    assert!(ls_error > 2.0, "least squares is pulled by the outliers: {ls_error} m");
    for config in [
        InitConfig::default(),
        InitConfig::huber(),
        InitConfig { smoothness: SmoothnessNorm::Squared, ..InitConfig::default() },
    ] {
        let r = init.initialize(&sparse, &config).unwrap();
        let error = scene.grid_error(init.grid(), &r.depths_m).l2_m;
        assert!(error < ls_error / 8.0, "{config:?}: dense l2 {error} m vs least squares {ls_error} m");
        let outliers = r.diagnostics.outliers;
        assert!((100..=130).contains(&outliers), "{config:?}: {outliers} measurements flagged, 100 are outliers");
    }
}

/// A city scene's measurements with SfM-like inlier noise and every `every`-th measurement a gross outlier
/// 5-30 % behind the true surface (`sign` = 1) or in front of it (`sign` = -1), deterministic.
fn one_sided_outliers(scene: &SyntheticScene, every: usize, sign: f64, seed: u64) -> Vec<DepthMeasurement> {
    let noise = NoiseModel { outlier_fraction: 0.0, ..NoiseModel::sfm_like() };
    let mut sparse = scene.sample(1000, &noise, seed);
    for (i, s) in sparse.iter_mut().enumerate().filter(|(i, _)| i % every == 0) {
        let r = 0.05 + 0.25 * ((i as f64 * 0.618_034).fract());
        s.depth_m *= 1.0 + sign * r;
    }
    sparse
}

#[test]
fn the_skewed_huber_with_equal_thresholds_is_the_huber() {
    let scene = SyntheticScene::city(camera(), 100.0, 8, 41);
    let sparse = one_sided_outliers(&scene, 6, 1.0, 42);
    let mut init = initializer(32);
    for k in [0.5, 1.345] {
        let huber = init.initialize(&sparse, &InitConfig { data_loss: DataLoss::Huber { k }, ..InitConfig::default() }).unwrap();
        let skewed = InitConfig { data_loss: DataLoss::SkewedHuber { k, k_behind: k }, ..InitConfig::default() };
        assert_eq!(init.initialize(&sparse, &skewed).unwrap().depths_m, huber.depths_m, "k = {k}");
    }
}

#[test]
fn the_skewed_huber_discounts_depths_behind_the_mesh_sooner() {
    // Outliers that lie behind the surface (as 91 % of real SfM's do) pull the symmetric Huber's surface
    // back; the default's smaller threshold behind the mesh leaves the surface nearer the truth. With the
    // same outliers in front of the surface the skew works against the fit, which shows that the smaller
    // threshold is applied on the far side and nowhere else.
    let mut init = initializer(32);
    let symmetric = InitConfig { data_loss: DataLoss::Huber { k: 0.5 }, ..InitConfig::default() };
    let skewed = InitConfig::default();
    assert_eq!(skewed.data_loss, DataLoss::SkewedHuber { k: 0.5, k_behind: 0.35 });
    let (mut behind, mut front) = ([0.0; 2], [0.0; 2]);
    for seed in 0..3 {
        let scene = SyntheticScene::city(camera(), 100.0, 8, 50 + seed);
        let grid = init.grid().clone();
        for (sign, sums) in [(1.0, &mut behind), (-1.0, &mut front)] {
            let sparse = one_sided_outliers(&scene, 6, sign, 60 + seed);
            for (config, sum) in [(&symmetric, 0), (&skewed, 1)] {
                sums[sum] += scene.grid_error(&grid, &init.initialize(&sparse, config).unwrap().depths_m).l2_m;
            }
        }
    }
    assert!(behind[1] < 0.95 * behind[0], "outliers behind: skewed {} m against symmetric {} m", behind[1], behind[0]);
    assert!(front[1] > front[0], "outliers in front: skewed {} m against symmetric {} m", front[1], front[0]);
}

#[test]
fn depth_units_weight_far_points_more() {
    // Two clusters at very different depths that the smooth surface cannot both fit: depth units give the
    // far cluster's error more weight than inverse-depth units do.
    let mut sparse = Vec::new();
    for i in 0..20 {
        sparse.push(DepthMeasurement::at_pixel(100 + i, 250, 50.0));
        sparse.push(DepthMeasurement::at_pixel(100 + i, 262, 200.0));
    }
    let mut init = initializer(8);
    let mut far_error = |units| {
        let config = InitConfig { units, ..InitConfig::least_squares() };
        let r = init.initialize(&sparse, &config).unwrap();
        let far: Vec<f64> = sparse
            .iter()
            .filter(|s| s.depth_m > 100.0)
            .map(|s| (interpolate_depth(init.grid(), &r.depths_m, s.uv()).unwrap() - s.depth_m).abs())
            .collect();
        far.iter().sum::<f64>() / far.len() as f64
    };
    let depth = far_error(DataUnits::Depth);
    let inverse = far_error(DataUnits::InverseDepth);
    assert!(depth < inverse, "far-cluster error: depth units {depth}, inverse-depth units {inverse}");
}

#[test]
fn the_laplacian_weight_follows_the_original_scaling() {
    let sparse = SyntheticScene::plane(camera(), 100.0, 0.0, 0.0).sample_exact(700, 11);
    let mut init = initializer(32);
    let config = InitConfig { w2: 2.0, w_v: 0.5, ..InitConfig::least_squares() };
    let r = init.initialize(&sparse, &config).unwrap();
    let expected = 0.5 / 2.0 * 700.0 / 1024.0;
    assert!((r.diagnostics.laplacian_weight - expected).abs() < 1e-15);
    assert!((r.diagnostics.reference_depth_m - 100.0).abs() < 1e-9);
}

#[test]
fn vertices_far_from_any_measurement_stay_finite_and_positive() {
    // All measurements in one corner; the rest of the grid is extrapolated by the Laplacian term.
    let scene = SyntheticScene::plane(camera(), 100.0, 3.0, 3.0);
    let sparse: Vec<_> =
        scene.sample_exact(20_000, 12).into_iter().filter(|s| s.u < 60.0 && s.v < 60.0).take(200).collect();
    let mut init = initializer(32);
    for config in all_configs() {
        let r = init.initialize(&sparse, &config).unwrap();
        assert!(r.depths_m.iter().all(|d| d.is_finite() && *d > 0.0));
        assert!(r.mesh.vertices.iter().all(|v: &DVec3| v.is_finite()));
    }
}

#[test]
fn initializers_can_move_between_threads() {
    fn check<T: Send + Sync>() {}
    check::<Initializer>();
    let sparse = SyntheticScene::plane(camera(), 90.0, 0.1, 0.1).sample_exact(300, 13);
    let init = initializer(16);
    let handles: Vec<_> = (0..2)
        .map(|_| {
            let mut init = init.clone();
            let sparse = sparse.clone();
            std::thread::spawn(move || init.initialize(&sparse, &InitConfig::default()).unwrap().depths_m)
        })
        .collect();
    let results: Vec<Vec<f64>> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    assert_eq!(results[0], results[1]);
}

/// The hat matrix's trace is the sum of the fit's sensitivities d(fitted 1 / d_k) / d(measured 1 / d_k):
/// for the linear fit (squared terms, inverse-depth units) each of those is a finite difference of two
/// solves, which checks the exact trace independently of how it is computed; Hutchinson's estimate lies
/// within its error of it, and the fit's freedom per measurement grows as the measurements get fewer.
#[test]
fn the_effective_dof_is_the_sum_of_the_fits_own_sensitivities() {
    let scene = SyntheticScene::city(camera(), 100.0, 6, 3);
    let sparse = scene.sample(60, &NoiseModel::sfm_like(), 4);
    let mut init = initializer(8);
    let config = InitConfig::original();
    let fitted_inv = |init: &mut Initializer, pts: &[DepthMeasurement], k: usize| {
        let r = init.initialize(pts, &config).unwrap();
        1.0 / interpolate_depth(init.grid(), &r.depths_m, pts[k].uv()).unwrap()
    };
    let mut by_differences = 0.0;
    for k in 0..sparse.len() {
        let h = 1e-6 / sparse[k].depth_m;
        let mut up = sparse.clone();
        up[k].depth_m = 1.0 / (1.0 / sparse[k].depth_m + h);
        let mut down = sparse.clone();
        down[k].depth_m = 1.0 / (1.0 / sparse[k].depth_m - h);
        by_differences += (fitted_inv(&mut init, &up, k) - fitted_inv(&mut init, &down, k)) / (2.0 * h);
    }
    let exact = init.initialize_with_dof(&sparse, &config, sparse.len()).unwrap().diagnostics.effective_dof.unwrap();
    assert!((exact - by_differences).abs() < 1e-4 * by_differences, "exact {exact}, finite differences {by_differences}");
    assert!(exact > 3.0 && exact < 60.0, "{exact}");
    // The plain initialiser does not compute it.
    assert_eq!(init.initialize(&sparse, &config).unwrap().diagnostics.effective_dof, None);
    assert!(init.initialize_with_dof(&sparse, &config, 0).is_err());

    // Hutchinson's estimate on the default (robust) fit, 1000 and 500 measurements on a 32 x 32 grid,
    // against the exact trace of the same final solve.
    let mut init = initializer(32);
    let mut per_point = Vec::new();
    for count in [1000, 500] {
        let pts = scene.sample(count, &NoiseModel::sfm_like(), 5);
        let cfg = InitConfig::default();
        let exact = init.initialize_with_dof(&pts, &cfg, pts.len()).unwrap().diagnostics.effective_dof.unwrap();
        let estimate = init.initialize_with_dof(&pts, &cfg, 32).unwrap().diagnostics.effective_dof.unwrap();
        let again = init.initialize_with_dof(&pts, &cfg, 32).unwrap().diagnostics.effective_dof.unwrap();
        assert_eq!(estimate, again, "seeded: the same input gives the same estimate");
        // sqrt(2 / (32 p)) is at most 4.5 % for p >= 30: four of those.
        assert!((estimate - exact).abs() < 0.18 * exact, "{count} points: estimate {estimate}, exact {exact}");
        assert!(exact > 10.0 && exact < 0.9 * count as f64, "{count} points: {exact}");
        per_point.push(exact / count as f64);
    }
    assert!(per_point[1] > 1.2 * per_point[0], "freedom per measurement, 1000 then 500 points: {per_point:?}");
}
