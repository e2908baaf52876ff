//! The gradient-descent reference, the renderer agreement the solver relies on, and linear vs
//! gradient descent on the paper's objective.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_init::synthetic::SyntheticScene;
use terramesh_init::{
    DataLoss, DepthMeasurement, GradientDescentConfig, InitConfig, InitError, Initializer, gradient_descent_init,
    interpolate_depth, paper_objective, paper_objective_and_gradient,
};
use terramesh_mesh::{Camera, GridMesh};

fn camera() -> Camera {
    Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).unwrap()
}

#[test]
fn rendered_depth_of_a_lifted_grid_is_the_barycentric_inverse_depth() {
    // The identity the linear solver is built on (DESIGN.md): 1 / rho = sum_j b_j / z_j in the flat grid.
    let grid = GridMesh::new(12, 512, 512).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|_| rng.random_range(50.0..150.0)).collect();
    let mesh = grid.lift(&camera(), &depths).unwrap();
    let rendered = terramesh_render::render_depth(&mesh, &camera()).unwrap();
    let mut worst = 0.0f64;
    for (i, &rho) in rendered.iter().enumerate() {
        let expected = interpolate_depth(&grid, &depths, Camera::pixel_center(i / 512, i % 512)).unwrap();
        assert!(rho > 0.0, "pixel {i} not covered");
        worst = worst.max((rho - expected).abs() / expected);
    }
    assert!(worst < 1e-9, "renderer and barycentric inverse depth differ by {worst:e} (relative)");
}

#[test]
fn depth_gradient_of_the_paper_objective_matches_finite_differences() {
    let grid = GridMesh::new(6, 512, 512).unwrap();
    let scene = SyntheticScene::paraboloid(camera(), 100.0, 10.0);
    let sparse = scene.sample_exact(300, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Away from the data and from a flat mesh, so that every |residual| and Laplacian row norm is
    // differentiable at this point.
    let depths: Vec<f64> = (0..grid.num_vertices()).map(|_| rng.random_range(80.0..90.0)).collect();
    let (w2, w_v) = (1.0, 0.5);
    let (_, grad) = paper_objective_and_gradient(&grid, &camera(), &depths, &sparse, w2, w_v).unwrap();
    let h = 1e-4;
    for i in 0..grid.num_vertices() {
        let mut plus = depths.clone();
        plus[i] += h;
        let mut minus = depths.clone();
        minus[i] -= h;
        let fd = (paper_objective(&grid, &camera(), &plus, &sparse, w2, w_v).unwrap()
            - paper_objective(&grid, &camera(), &minus, &sparse, w2, w_v).unwrap())
            / (2.0 * h);
        assert!(
            (fd - grad[i]).abs() <= 1e-6 + 1e-5 * fd.abs(),
            "vertex {i}: analytic {} vs finite difference {fd}",
            grad[i]
        );
    }
}

#[test]
fn linear_solution_beats_100_adam_steps_on_the_paper_objective() {
    let grid = GridMesh::new(24, 512, 512).unwrap();
    let mut init = Initializer::new(grid.clone(), camera()).unwrap();
    let gd_config = GradientDescentConfig::default();
    for scene in [SyntheticScene::plane(camera(), 100.0, 0.6, -0.3), SyntheticScene::paraboloid(camera(), 100.0, 12.0)]
    {
        let sparse = scene.sample_exact(500, 4);
        let gd = gradient_descent_init(&grid, &camera(), &sparse, &gd_config).unwrap();
        assert_eq!(gd.objective_history.len(), 101);
        assert_eq!(gd.measurements_used, 500);
        let gd_objective = *gd.objective_history.last().unwrap();
        assert!(gd_objective < 0.2 * gd.objective_history[0], "Adam made no progress: {:?}", gd.objective_history);
        // The paper's objective is an L1 data term with the l2,1 Laplacian: solve that one (the default's
        // Huber data term minimises a different objective), and plain least squares.
        let paper = InitConfig { data_loss: DataLoss::L1, ..InitConfig::default() };
        for config in [paper, InitConfig::least_squares()] {
            let linear = init.initialize(&sparse, &config).unwrap();
            let linear_objective = paper_objective(&grid, &camera(), &linear.depths_m, &sparse, 1.0, 0.5).unwrap();
            assert!(
                linear_objective <= gd_objective,
                "{:?} {config:?}: linear {linear_objective} vs gradient descent {gd_objective}",
                scene.surface
            );
        }
    }
}

#[test]
fn gradient_descent_rejects_bad_input() {
    let grid = GridMesh::new(8, 512, 512).unwrap();
    let bad = [DepthMeasurement::new(1.5, 1.5, f64::NAN), DepthMeasurement::new(-3.0, 1.5, 10.0)];
    let err = gradient_descent_init(&grid, &camera(), &bad, &GradientDescentConfig::default()).unwrap_err();
    match err {
        InitError::NoValidMeasurement { given: 2, rejected } => {
            assert_eq!((rejected.non_finite, rejected.outside_image), (1, 1));
        }
        other => panic!("unexpected {other}"),
    }
    let config = GradientDescentConfig { learning_rate_m: 0.0, ..GradientDescentConfig::default() };
    let err = gradient_descent_init(&grid, &camera(), &[DepthMeasurement::at_pixel(3, 3, 9.0)], &config).unwrap_err();
    assert!(matches!(err, InitError::BadConfig { field: "learning_rate_m", .. }), "{err}");
    let other = GridMesh::new(8, 256, 256).unwrap();
    let err = gradient_descent_init(
        &other,
        &camera(),
        &[DepthMeasurement::at_pixel(3, 3, 9.0)],
        &GradientDescentConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(err, InitError::GridCameraMismatch { .. }), "{err}");
}
