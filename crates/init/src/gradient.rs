//! The paper's original initialiser, kept as the reference: Adam on eq. (8) (w2 l2 at the sparse pixels
//! plus wV l_V) through the renderer and the losses, moving every grid vertex along its ray.

use terramesh_loss::{L3Options, LossWeights, Objective};
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, GridMesh, TriMesh};

use crate::{InitError, Rejections, Result, DepthMeasurement, depth_image_from_sparse};

/// Settings of the gradient-descent reference (paper Sec. VI-B: 100 Adam iterations, weights [1, 0, 0.5, 0]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GradientDescentConfig {
    /// Adam steps.
    pub iterations: usize,
    /// Adam step size, metres of depth (the original code's 0.5 on vertex offsets).
    pub learning_rate_m: f64,
    /// Weight of l2 (eq. (7)).
    pub w2: f64,
    /// Weight of l_V (eq. (7)).
    pub w_v: f64,
    /// Adam's first-moment decay.
    pub beta1: f64,
    /// Adam's second-moment decay.
    pub beta2: f64,
    /// Adam's denominator guard.
    pub epsilon: f64,
}

impl Default for GradientDescentConfig {
    fn default() -> Self {
        Self { iterations: 100, learning_rate_m: 0.5, w2: 1.0, w_v: 0.5, beta1: 0.9, beta2: 0.999, epsilon: 1e-8 }
    }
}

impl GradientDescentConfig {
    /// Checks every value against its rule.
    pub fn validate(&self) -> Result<()> {
        let check = |field: &'static str, value: f64, ok: bool, rule: &'static str| {
            if ok { Ok(()) } else { Err(InitError::BadConfig { field, value, rule }) }
        };
        let lr = self.learning_rate_m;
        check("learning_rate_m", lr, lr.is_finite() && lr > 0.0, "finite and > 0")?;
        check("w2", self.w2, self.w2.is_finite() && self.w2 >= 0.0, "finite and >= 0")?;
        check("w_v", self.w_v, self.w_v.is_finite() && self.w_v >= 0.0, "finite and >= 0")?;
        check("beta1", self.beta1, (0.0..1.0).contains(&self.beta1), "in [0, 1)")?;
        check("beta2", self.beta2, (0.0..1.0).contains(&self.beta2), "in [0, 1)")?;
        check("epsilon", self.epsilon, self.epsilon.is_finite() && self.epsilon > 0.0, "finite and > 0")
    }
}

/// The reference initialiser's mesh and its optimisation history.
#[derive(Clone, Debug, PartialEq)]
pub struct GradientDescentResult {
    /// The grid lifted to the final depths, in the camera frame.
    pub mesh: TriMesh,
    /// Final depth of every grid vertex, metres.
    pub depths_m: Vec<f64>,
    /// The eq. (8) objective before every step and after the last (iterations + 1 values).
    pub objective_history: Vec<f64>,
    /// Pixels that carried a measurement (several measurements in one pixel count once: the last wins).
    pub measurements_used: usize,
    /// Measurements skipped, by reason.
    pub rejected: Rejections,
}

/// The paper's initialisation objective, eq. (8) (eq. (7) with w3 = wE = 0), of the grid lifted to
/// `depths_m`: w2 l2 + wV l_V with l2 the mean |rendered depth - measured depth| over the measurements'
/// pixels (rendered by `terramesh-render`, eq. (2)) and l_V = (1/n) sum_i |(G⁻¹ L V)_i| over the 3-D
/// vertices (eq. (5)), both computed by `terramesh-loss`. Each measurement is scored at the centre of the
/// pixel that contains it. This is the one objective on which the linear solver and the reference are
/// compared.
pub fn paper_objective(
    grid: &GridMesh,
    camera: &Camera,
    depths_m: &[f64],
    sparse: &[DepthMeasurement],
    w2: f64,
    w_v: f64,
) -> Result<f64> {
    Ok(paper_objective_and_gradient(grid, camera, depths_m, sparse, w2, w_v)?.0)
}

/// [`paper_objective`] and its gradient with respect to the vertex depths (vertex i = depth_i * ray_i, so
/// d/d depth_i = (d/d vertex_i) · ray_i), as the reference initialiser follows it.
pub fn paper_objective_and_gradient(
    grid: &GridMesh,
    camera: &Camera,
    depths_m: &[f64],
    sparse: &[DepthMeasurement],
    w2: f64,
    w_v: f64,
) -> Result<(f64, Vec<f64>)> {
    let target = depth_image_from_sparse(sparse, camera);
    let laplacian = grid.normalized_laplacian();
    let rays = vertex_rays(grid, camera);
    evaluate(&objective(camera, &target, &laplacian, grid, w2, w_v), grid, camera, &rays, depths_m)
}

fn vertex_rays(grid: &GridMesh, camera: &Camera) -> Vec<DVec3> {
    (0..grid.num_vertices()).map(|i| camera.ray(grid.vertex_uv(i))).collect()
}

fn evaluate(
    objective: &Objective<'_>,
    grid: &GridMesh,
    camera: &Camera,
    rays: &[DVec3],
    depths_m: &[f64],
) -> Result<(f64, Vec<f64>)> {
    let mesh = grid.lift(camera, depths_m)?;
    let loss = objective.evaluate(&mesh, None)?;
    Ok((loss.total, loss.grad.iter().zip(rays).map(|(g, r)| g.dot(*r)).collect()))
}

fn objective<'a>(
    camera: &'a Camera,
    target: &'a [f64],
    laplacian: &'a terramesh_mesh::CsrMatrix,
    grid: &'a GridMesh,
    w2: f64,
    w_v: f64,
) -> Objective<'a> {
    Objective {
        camera,
        target_depth_m: target,
        target_samples: None,
        normalized_laplacian: laplacian,
        edges: grid.edges(),
        weights: LossWeights { w2, w3: 0.0, w_v, w_e: 0.0 },
        l3: L3Options::default(),
    }
}

/// The paper's initialiser: starting from the flat grid at the mean measured depth, `iterations` Adam
/// steps on eq. (8) (through the renderer's backward pass and the losses' gradients) on the vertex depths,
/// each vertex moving along its own ray. Depths are kept above 1/1000 of the start depth so that the
/// mesh stays in front of the camera.
pub fn gradient_descent_init(
    grid: &GridMesh,
    camera: &Camera,
    sparse: &[DepthMeasurement],
    config: &GradientDescentConfig,
) -> Result<GradientDescentResult> {
    config.validate()?;
    crate::error::check_grid_camera(grid, camera)?;
    let mut rejected = Rejections::default();
    for s in sparse {
        if let Some(why) = s.check(camera) {
            rejected.count(why);
        }
    }
    let target = depth_image_from_sparse(sparse, camera);
    let valid: Vec<f64> = target.iter().copied().filter(|&d| d > 0.0).collect();
    if valid.is_empty() {
        return Err(InitError::NoValidMeasurement { given: sparse.len(), rejected });
    }
    let start_depth = valid.iter().sum::<f64>() / valid.len() as f64;
    let min_depth = 1e-3 * start_depth;

    let laplacian = grid.normalized_laplacian();
    let objective = objective(camera, &target, &laplacian, grid, config.w2, config.w_v);
    let rays = vertex_rays(grid, camera);
    let n = rays.len();
    let mut depths = vec![start_depth; n];
    let (mut m1, mut m2) = (vec![0.0; n], vec![0.0; n]);
    let mut history = Vec::with_capacity(config.iterations + 1);
    let (mut b1t, mut b2t) = (1.0, 1.0);
    for _ in 0..config.iterations {
        let (value, grad) = evaluate(&objective, grid, camera, &rays, &depths)?;
        history.push(value);
        b1t *= config.beta1;
        b2t *= config.beta2;
        for (i, g) in grad.into_iter().enumerate() {
            m1[i] = config.beta1 * m1[i] + (1.0 - config.beta1) * g;
            m2[i] = config.beta2 * m2[i] + (1.0 - config.beta2) * g * g;
            let m_hat = m1[i] / (1.0 - b1t);
            let v_hat = m2[i] / (1.0 - b2t);
            depths[i] = (depths[i] - config.learning_rate_m * m_hat / (v_hat.sqrt() + config.epsilon)).max(min_depth);
        }
    }
    history.push(evaluate(&objective, grid, camera, &rays, &depths)?.0);
    let mesh = grid.lift(camera, &depths)?;
    Ok(GradientDescentResult {
        mesh,
        depths_m: depths,
        objective_history: history,
        measurements_used: valid.len(),
        rejected,
    })
}
