//! Bad input gets a typed error or is skipped and counted; never a panic or a NaN mesh.

use terramesh_init::{
    DepthMeasurement, InitConfig, InitError, Initializer, Rejections, depth_image_from_sparse, sd_tri,
    sparse_from_depth_image,
};
use terramesh_mesh::{Camera, GridMesh};

fn camera() -> Camera {
    Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap()
}

fn initializer() -> Initializer {
    Initializer::new(GridMesh::new(16, 512, 512).unwrap(), camera()).unwrap()
}

fn bad_measurements() -> Vec<DepthMeasurement> {
    vec![
        DepthMeasurement::new(10.5, 10.5, f64::NAN),
        DepthMeasurement::new(11.5, 10.5, f64::INFINITY),
        DepthMeasurement::new(f64::NAN, 10.5, 50.0),
        DepthMeasurement::new(12.5, f64::NEG_INFINITY, 50.0),
        DepthMeasurement::new(13.5, 10.5, 0.0),
        DepthMeasurement::new(14.5, 10.5, -3.0),
        DepthMeasurement::new(-0.5, 10.5, 50.0),
        DepthMeasurement::new(512.0, 10.5, 50.0),
        DepthMeasurement::new(10.5, 600.0, 50.0),
    ]
}

const BAD_COUNTS: Rejections = Rejections { non_finite: 4, non_positive_depth: 2, outside_image: 3 };

#[test]
fn no_measurement_at_all_is_an_error() {
    let err = initializer().initialize(&[], &InitConfig::default()).unwrap_err();
    assert!(matches!(err, InitError::NoValidMeasurement { given: 0, .. }), "{err}");
}

#[test]
fn only_invalid_measurements_is_an_error_that_counts_them() {
    let err = initializer().initialize(&bad_measurements(), &InitConfig::default()).unwrap_err();
    match err {
        InitError::NoValidMeasurement { given, rejected } => {
            assert_eq!(given, 9);
            assert_eq!(rejected, BAD_COUNTS);
        }
        other => panic!("unexpected error {other}"),
    }
    let message = initializer().initialize(&bad_measurements(), &InitConfig::default()).unwrap_err().to_string();
    assert!(message.contains("9 given") && message.contains("non-finite 4"), "{message}");
}

#[test]
fn invalid_measurements_are_skipped_and_counted() {
    let mut sparse = bad_measurements();
    sparse.extend((0..50).map(|i| DepthMeasurement::at_pixel(5 * i + 3, 7 * i + 2, 40.0)));
    for config in [InitConfig::default(), InitConfig::least_squares()] {
        let r = initializer().initialize(&sparse, &config).unwrap();
        assert_eq!(r.diagnostics.measurements_given, 59);
        assert_eq!(r.diagnostics.measurements_used, 50);
        assert_eq!(r.diagnostics.rejected, BAD_COUNTS);
        assert!(r.depths_m.iter().all(|d| (d - 40.0).abs() < 1e-6));
        assert!(r.mesh.vertices.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn grid_and_camera_of_different_sizes_are_rejected() {
    let err = Initializer::new(GridMesh::new(16, 640, 480).unwrap(), camera()).unwrap_err();
    assert!(matches!(err, InitError::GridCameraMismatch { grid_width: 640, camera_width: 512, .. }), "{err}");
}

#[test]
fn invalid_configurations_are_rejected() {
    let sparse = [DepthMeasurement::at_pixel(10, 10, 50.0)];
    let cases = [
        ("w2", InitConfig { w2: 0.0, ..InitConfig::default() }),
        ("w2", InitConfig { w2: f64::NAN, ..InitConfig::default() }),
        ("w_v", InitConfig { w_v: 0.0, ..InitConfig::default() }),
        ("w_v", InitConfig { w_v: -1.0, ..InitConfig::default() }),
        ("data_loss.k", InitConfig { data_loss: terramesh_init::DataLoss::Huber { k: 0.0 }, ..InitConfig::default() }),
        ("data_loss.k", InitConfig { data_loss: terramesh_init::DataLoss::SkewedHuber { k: -1.0, k_behind: 0.3 }, ..InitConfig::default() }),
        ("data_loss.k_behind", InitConfig { data_loss: terramesh_init::DataLoss::SkewedHuber { k: 0.5, k_behind: 0.0 }, ..InitConfig::default() }),
        ("data_loss.k_behind", InitConfig { data_loss: terramesh_init::DataLoss::SkewedHuber { k: 0.5, k_behind: f64::NAN }, ..InitConfig::default() }),
        ("tolerance", InitConfig { tolerance: -1.0, ..InitConfig::default() }),
        ("epsilon", InitConfig { epsilon: 0.0, ..InitConfig::default() }),
        ("epsilon", InitConfig { epsilon: 1.0, ..InitConfig::default() }),
    ];
    for (field, config) in cases {
        match initializer().initialize(&sparse, &config) {
            Err(InitError::BadConfig { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: expected BadConfig, got {other:?}"),
        }
    }
}

#[test]
fn extreme_but_valid_depths_give_a_finite_mesh() {
    let sparse = [
        DepthMeasurement::at_pixel(100, 100, 1e-3),
        DepthMeasurement::at_pixel(100, 400, 1e6),
        DepthMeasurement::at_pixel(400, 100, 5.0),
        DepthMeasurement::at_pixel(400, 400, 5e4),
    ];
    for config in [InitConfig::default(), InitConfig::least_squares(), InitConfig::original()] {
        match initializer().initialize(&sparse, &config) {
            Ok(r) => {
                assert!(r.depths_m.iter().all(|d| d.is_finite() && *d > 0.0));
                assert!(r.mesh.vertices.iter().all(|v| v.is_finite()));
            }
            Err(e) => {
                assert!(matches!(e, InitError::Factorization { .. } | InitError::NonFiniteSolution { .. }), "{e}")
            }
        }
    }
}

#[test]
fn dense_depth_images_convert_to_measurements_and_back() {
    let cam = Camera::new(10.0, 10.0, 2.0, 1.5, 4, 3).unwrap();
    let mut image = vec![0.0; 12];
    image[1] = 5.0; // row 0, col 1
    image[6] = 7.5; // row 1, col 2
    image[11] = f64::NAN; // row 2, col 3: kept so that the initialiser counts it
    let sparse = sparse_from_depth_image(&image, 4, 3).unwrap();
    assert_eq!(sparse.len(), 3);
    assert_eq!(sparse[0], DepthMeasurement::new(1.5, 0.5, 5.0));
    assert_eq!(sparse[1], DepthMeasurement::new(2.5, 1.5, 7.5));
    assert!(sparse[2].depth_m.is_nan());
    let back = depth_image_from_sparse(&sparse, &cam);
    assert_eq!(back[1], 5.0);
    assert_eq!(back[6], 7.5);
    assert_eq!(back[11], 0.0);
    assert_eq!(back.iter().filter(|&&d| d != 0.0).count(), 2);
    let err = sparse_from_depth_image(&image, 4, 4).unwrap_err();
    assert!(matches!(err, InitError::DepthImageSize { expected: 16, got: 12, .. }), "{err}");
}

#[test]
fn sd_tri_rejects_too_few_and_collinear_points() {
    let cam = camera();
    let err = sd_tri(&[], &cam).unwrap_err();
    assert!(matches!(err, InitError::TooFewPoints { distinct: 0 }), "{err}");
    let two = [DepthMeasurement::at_pixel(1, 1, 5.0), DepthMeasurement::at_pixel(1, 1, 6.0), DepthMeasurement::at_pixel(3, 9, 5.0)];
    let err = sd_tri(&two, &cam).unwrap_err();
    assert!(matches!(err, InitError::TooFewPoints { distinct: 2 }), "{err}");
    let line: Vec<_> = (0..10).map(|i| DepthMeasurement::at_pixel(2 * i, 3 * i, 5.0)).collect();
    let err = sd_tri(&line, &cam).unwrap_err();
    assert!(matches!(err, InitError::Collinear { points: 10 }), "{err}");
    let err = sd_tri(&bad_measurements(), &cam).unwrap_err();
    assert!(matches!(err, InitError::TooFewPoints { distinct: 0 }), "{err}");
}

#[test]
fn option_names_parse_and_print_back() {
    use terramesh_init::{DataLoss, DataUnits, SmoothnessNorm};
    for loss in [DataLoss::Squared, DataLoss::L1, DataLoss::Huber { k: 2.5 }, DataLoss::SkewedHuber { k: 0.5, k_behind: 0.35 }] {
        assert_eq!(loss.to_string().parse::<DataLoss>().unwrap(), loss);
    }
    assert_eq!("huber".parse::<DataLoss>().unwrap(), DataLoss::Huber { k: 1.345 });
    assert_eq!("skewed-huber".parse::<DataLoss>().unwrap(), InitConfig::default().data_loss);
    assert_eq!("skewed-huber:1".parse::<DataLoss>().unwrap(), DataLoss::SkewedHuber { k: 1.0, k_behind: DataLoss::BEHIND_RATIO });
    assert_eq!("Skewed-Huber:0.5, 0.2".parse::<DataLoss>().unwrap(), DataLoss::SkewedHuber { k: 0.5, k_behind: 0.2 });
    assert_eq!("L1".parse::<DataLoss>().unwrap(), DataLoss::L1);
    for norm in [SmoothnessNorm::Squared, SmoothnessNorm::L21] {
        assert_eq!(norm.to_string().parse::<SmoothnessNorm>().unwrap(), norm);
    }
    for units in [DataUnits::Depth, DataUnits::InverseDepth] {
        assert_eq!(units.to_string().parse::<DataUnits>().unwrap(), units);
    }
    for bad in ["", "l3", "huber:", "huber:x", "skewed-huber:", "skewed-huber:0.5,", "skewed-huber:a,b"] {
        let err = bad.parse::<DataLoss>().unwrap_err();
        assert!(matches!(err, InitError::UnknownName { what: "data loss", .. }), "{bad}: {err}");
    }
    assert!("tv".parse::<SmoothnessNorm>().is_err());
    assert!("metres".parse::<DataUnits>().is_err());
}

#[test]
fn a_numerically_failing_solve_is_a_typed_error() {
    // 1 / 1e-320 overflows to infinity: the depth is valid (finite, > 0) but the system is not.
    let sparse = [DepthMeasurement::at_pixel(100, 100, 1e-320), DepthMeasurement::at_pixel(300, 300, 50.0)];
    for config in [InitConfig::default(), InitConfig::least_squares(), InitConfig::original()] {
        let err = initializer().initialize(&sparse, &config).unwrap_err();
        assert!(matches!(err, InitError::Factorization { .. } | InitError::NonFiniteSolution { .. }), "{err}");
    }
}

#[test]
fn a_grid_beyond_the_solver_limit_is_refused_before_it_is_built() {
    use terramesh_init::{MAX_GRID_SIDE, check_grid_side};
    assert_eq!(MAX_GRID_SIDE, 2876);
    check_grid_side(MAX_GRID_SIDE).unwrap();
    let e = check_grid_side(3000).unwrap_err();
    assert!(matches!(e, InitError::GridTooLarge { n: 3000, max_n: 2876 }), "{e:?}");
    assert_eq!(
        e.to_string(),
        "a 3000 x 3000 grid is too large for the initialiser: its sparse Cholesky factor would need more entries \
         than 32-bit indices address; the largest grid is 2876 x 2876 vertices"
    );
}

/// The limit is the solver's own: the largest grid's system builds (about 10 GB and a minute or more on two
/// cores, so only with TERRAMESH_SLOW_TESTS=1); 2877 is where faer's symbolic analysis overflows.
#[test]
fn the_largest_grid_builds() {
    if std::env::var("TERRAMESH_SLOW_TESTS").is_err() {
        println!("skipped: set TERRAMESH_SLOW_TESTS=1 to build the 2876 x 2876 system (about 10 GB)");
        return;
    }
    let camera = Camera::new(256.0, 256.0, 128.0, 128.0, 256, 256).unwrap();
    let grid = GridMesh::new(terramesh_init::MAX_GRID_SIDE, 256, 256).unwrap();
    Initializer::new(grid, camera).unwrap();
}
