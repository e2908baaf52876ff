//! Do no harm: an inference-time gate that keeps the refiner's offsets only where the refined mesh agrees
//! with the keyframe's sparse depths at least as well as the initial mesh does.
//!
//! The refiner has never seen a real image; where it moves a vertex the sparse depths around that vertex
//! are the only evidence on the keyframe itself. Every sparse depth z_s at pixel p gives each mesh a
//! residual in inverse depth, relative to the measurement, r = z_s / z_mesh(p) - 1 (= z_s (1 / z_mesh -
//! 1 / z_s): altitude drops out). The residuals are divided by the keyframe's noise scale sigma, a robust
//! estimate from the lower quartile of the smaller of the two meshes' |r| over the points (divided by
//! 0.3186, the lower quartile of |N(0, 1)|), floored: where one mesh or both are systematically off over a
//! large part of the image, as a sagging roof is, their residuals must not pass for noise (a median would
//! take them for it once they cover half the points), and scored with a capped Huber cost
//! rho(a) = huber_k(min(a, cap)) + s max(a - cap, 0), a = |r| / sigma: inliers count quadratically; past
//! `cap` noise units only the small slope s remains, so that an outlier (a point far from both meshes)
//! barely decides anything, while a mesh that moves far from many points (both meshes past the cap, one
//! much further) is still seen to. A pixel a mesh does not cover counts as a residual of 100 %.
//!
//! Per vertex, the mean cost difference dC = mean(rho_refined) - mean(rho_initial) over the sparse depths
//! within `radius_cells` grid cells of it gives a weight w: 1 for dC <= t, 0 for dC >= 2 t, linear
//! between (t = `tolerance`); vertices with fewer than `min_points` sparse depths around them take the
//! same rule over all the keyframe's sparse depths. Every weight is then multiplied by the keyframe's own
//! decision, the same rule over all its sparse depths at the stricter tolerance `keyframe_share` x t, and
//! the gated mesh is v = v_init + w (v_refined - v_init) (along the same ray when the model moves vertices
//! along rays). In `Global` mode the keyframe's decision is the only one. The tolerance is in units of the
//! noise (a mean cost increase of 0.5 is a mesh about one sigma further from the points).
//!
//! The defaults, t = 1 per vertex and 0.35 t = 0.35 for the keyframe, were chosen with an earlier bundled
//! model (docs/MODEL.md has the current one's checks behind them) and the probes of `checks::probes` on the
//! cross-domain validation splits (xd 512 and seed-4 val-xd: campus worlds under appearance families training
//! never saw, 512 and 256 px) by one rule: keep at least the protection of the earlier default (per vertex
//! alone at t = 0.5) against offsets that do not fit the keyframe (another keyframe's, transplanted: mean l2
//! and keyframes harmed), and within that keep the most of the refiner's gain. The keyframe's decision is
//! what stops transplanted offsets; the per-vertex one is looser than before because its rejections of the
//! refiner's own moves were no better than chance (next paragraph). On the test splits the refiner keeps
//! 5-15 % more of its gain than under the earlier default while transplanted offsets harm fewer keyframes
//! (`examples/gate_sweep.rs`; the numbers are in docs/MODEL.md).
//!
//! The fit's advantage. The initial mesh is a fit to these same sparse depths: with p effective parameters
//! over n depths (the trace of its hat matrix, [`terramesh_init::InitDiagnostics::effective_dof`]) its
//! residuals there have about (1 - p / n) times the noise's mean square, so the true surface costs about a =
//! 0.5 (p / n) / (1 - p / n) (s / sigma)² more per sparse depth than the fit (s the initial mesh's own noise
//! scale). On the model's 32 x 32 grid p is 140-250 whatever n, so p / n is about 0.16 at 1000 depths and
//! 0.33 at 500, and the grid at the ground truth costs about 0.45 more than the initial mesh at 1000 and 0.80
//! at 500 (xd 512 val-xd): at 500 depths the gate without this kept 11 % of the truth's offsets (the
//! ground-truth grid's) and 31 % of the refiner's. Both decisions therefore accept max(a - a_0, 0) more
//! (`fit_allowance` = 1 times a, less `fit_advantage_included` = a_0 = 0.2): the tolerances were chosen at
//! 1000 depths, where a is 0.16-0.39, so only the advantage beyond that is new: the gate at 1000 depths is
//! nearly what it was, at 2000 unchanged. Less a, the cost increase of transplanted offsets is about 0.5 at
//! 500, 1000 and 2000 depths alike, which is why the protection holds at fewer depths. a_0 was chosen on the
//! two validation splits with the keyframe tolerance (0.3 or 0.35) by the earlier rule, protection at 1000
//! depths as before, the most gain at 500 and 1000 without losing any at 2000 (`examples/gate_dof.rs`). The
//! refiner computes p with [`terramesh_init::Initializer::initialize_with_dof`] (32 probes, 0.7 ms on 1000
//! depths), from the caller's fit ([`crate::Refiner::refine_gated_fitted`], as the pipeline does) or a refit.
//!
//! What it cannot do: tell a right move from a wrong one where the sparse depths are. The initial mesh is
//! a robust fit to those same depths, so a vertex moved either way from it looks further from them; the
//! gate limits how far the refiner moves near sparse depths rather than judging the direction (the refiner's
//! offsets negated pass as often as its own). It does stop offsets that do not fit the keyframe at all
//! (another keyframe's, transplanted). `checks::probes` and the second table of `gate_sweep` measure both.

use serde::{Deserialize, Serialize};
use terramesh_init::DepthMeasurement;
use terramesh_mesh::{Camera, GridMesh, TriMesh};


use crate::{RefineError, Result};

/// Where the gate decides.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GateMode {
    /// No gate: the refiner's mesh as it comes.
    Off,
    /// One weight for the whole keyframe (all or nothing, with the linear ramp between).
    Global,
    /// A weight per vertex from the sparse depths around it; the global weight where there are too few.
    #[default]
    PerVertex,
}

impl GateMode {
    /// Every name a mode parses from (lower case), with the mode.
    pub const NAMES: [(&'static str, GateMode); 5] =
        [("off", GateMode::Off), ("none", GateMode::Off), ("global", GateMode::Global), ("per-vertex", GateMode::PerVertex), ("vertex", GateMode::PerVertex)];

    /// The CLI name (`off`, `global`, `per-vertex`).
    pub fn name(self) -> &'static str {
        match self {
            GateMode::Off => "off",
            GateMode::Global => "global",
            GateMode::PerVertex => "per-vertex",
        }
    }
}

named_mode!(GateMode, "gate", "one of off, global, per-vertex");

/// The gate's parameters (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GateConfig {
    /// Where it decides.
    pub mode: GateMode,
    /// Half-width of a vertex's neighbourhood, in grid cells (a box of side 2 r cells).
    pub radius_cells: f64,
    /// Fewest sparse depths a vertex needs to decide on its own.
    pub min_points: usize,
    /// t: the mean cost increase per sparse depth (noise units) still accepted in full around a vertex; 2 t
    /// rejects.
    pub tolerance: f64,
    /// The keyframe's own decision, over all its sparse depths, at tolerance `keyframe_share` x t: every
    /// vertex's weight is multiplied by it (in [`GateMode::Global`] it is the only decision).
    #[serde(default = "default_keyframe_share")]
    pub keyframe_share: f64,
    /// Huber threshold k, in noise units.
    pub huber_k: f64,
    /// Past this many noise units a residual only adds `tail_slope` per unit (outliers).
    pub cap: f64,
    /// Cost per noise unit past `cap`.
    pub tail_slope: f64,
    /// Smallest noise scale sigma, relative inverse depth (a noiseless keyframe would otherwise make
    /// rounding decide).
    pub sigma_floor: f64,
    /// How much of the initial mesh's advantage at its own sparse depths to allow for (0: none). The
    /// initial mesh is fitted to these same sparse depths: with p effective parameters over n of them (the
    /// trace of its hat matrix, [`terramesh_init::InitDiagnostics::effective_dof`]) its residuals have about
    /// (1 - p / n) times the noise's mean square, so the true surface costs about
    /// a = 0.5 (p / n) / (1 - p / n) (s / sigma)² more per sparse depth than the fit does (s the initial
    /// mesh's own noise scale). Both decisions accept max(`fit_allowance` x a - `fit_advantage_included`, 0)
    /// on top of their tolerance. Used only where the fit's p is given ([`gate_fitted`]).
    #[serde(default = "default_fit_allowance")]
    pub fit_allowance: f64,
    /// The part of the fit's advantage the tolerances already allow for: they were chosen at 1000 sparse
    /// depths, where a is 0.16-0.39 (module docs).
    #[serde(default = "default_fit_advantage_included")]
    pub fit_advantage_included: f64,
}

fn default_keyframe_share() -> f64 {
    0.35
}

fn default_fit_allowance() -> f64 {
    1.0
}

fn default_fit_advantage_included() -> f64 {
    0.2
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            mode: GateMode::PerVertex,
            radius_cells: 2.0,
            min_points: 4,
            tolerance: 1.0,
            keyframe_share: default_keyframe_share(),
            huber_k: 1.345,
            cap: 4.0,
            tail_slope: 0.1,
            sigma_floor: 1e-3,
            fit_allowance: default_fit_allowance(),
            fit_advantage_included: default_fit_advantage_included(),
        }
    }
}

impl GateConfig {
    /// The gate switched off.
    pub fn off() -> Self {
        Self { mode: GateMode::Off, ..Self::default() }
    }

    /// Whether gating with this configuration reads the initial fit's effective number of parameters
    /// (an allowance for it, and a gate that is on).
    pub fn needs_fit_dof(&self) -> bool {
        self.mode != GateMode::Off && self.fit_allowance > 0.0
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("gate radius_cells", self.radius_cells),
            ("gate tolerance", self.tolerance),
            ("gate keyframe_share", self.keyframe_share),
            ("gate huber_k", self.huber_k),
            ("gate cap", self.cap),
            ("gate tail_slope", self.tail_slope),
            ("gate sigma_floor", self.sigma_floor),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RefineError::bad(name, v, "must be finite and > 0"));
            }
        }
        for (name, v) in [("gate fit_allowance", self.fit_allowance), ("gate fit_advantage_included", self.fit_advantage_included)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(RefineError::bad(name, v, "must be finite and >= 0"));
            }
        }
        if self.min_points == 0 {
            return Err(RefineError::bad("gate min_points", 0, "must be >= 1"));
        }
        Ok(())
    }
}

/// What the gate did to one keyframe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GateReport {
    /// The mode it ran in.
    pub mode: GateMode,
    /// Sparse depths inside the image that it scored.
    pub points: usize,
    /// The noise scale sigma (relative inverse depth).
    pub sigma: f64,
    /// Mean capped Huber cost per sparse depth of the initial and of the refined mesh.
    pub cost_initial: f64,
    /// See `cost_initial`.
    pub cost_refined: f64,
    /// The keyframe's global weight.
    pub global_weight: f64,
    /// Per vertex: the weight of its refined offset (1 = kept, 0 = the initial vertex).
    pub weights: Vec<f64>,
    /// Vertices that decided on their own sparse depths (the others took the global weight).
    pub local_vertices: usize,
    /// The initial fit's effective number of parameters, when given.
    #[serde(default)]
    pub fit_dof: Option<f64>,
    /// The cost increase per sparse depth allowed for the fit's advantage (max(`fit_allowance` x a -
    /// `fit_advantage_included`, 0); 0 without the fit's p).
    #[serde(default)]
    pub allowance: f64,
}

impl GateReport {
    /// Mean vertex weight.
    pub fn mean_weight(&self) -> f64 {
        self.weights.iter().sum::<f64>() / self.weights.len().max(1) as f64
    }

    /// One line for the CLI.
    pub fn summary(&self) -> String {
        format!(
            "gate {}: kept {:.0} % of the offsets (global weight {:.2}, {} of {} vertices decided locally, {} sparse depths, sigma {:.2} %, cost {:.3} -> {:.3}, allowance {:.3})",
            self.mode,
            100.0 * self.mean_weight(),
            self.global_weight,
            self.local_vertices,
            self.weights.len(),
            self.points,
            100.0 * self.sigma,
            self.cost_initial,
            self.cost_refined,
            self.allowance
        )
    }
}

/// Which vertices of an `n x n` grid mesh over an image lie within a box of +- r grid cells of a pixel
/// position, in the flat grid's layout ([`GridMesh`]).
#[derive(Clone, Copy, Debug)]
pub struct NearVertices {
    grid: usize,
    origin: (f64, f64),
    cells_per_px: (f64, f64),
}

impl NearVertices {
    /// For the `grid x grid` mesh over `camera`'s image.
    pub fn new(grid: usize, camera: &Camera) -> Result<Self> {
        let layout = GridMesh::new(grid, camera.width, camera.height)?;
        let (a, b) = (layout.vertex_uv(0), layout.vertex_uv(grid * grid - 1));
        let cells = (grid - 1) as f64;
        Ok(Self { grid, origin: (a.x, a.y), cells_per_px: (cells / (b.x - a.x), cells / (b.y - a.y)) })
    }

    /// Calls `f` with every vertex index within `radius` cells of (u, v) (both directions, inclusive).
    pub fn for_each(&self, u: f64, v: f64, radius: f64, mut f: impl FnMut(usize)) {
        let last = (self.grid - 1) as f64;
        let x = (u - self.origin.0) * self.cells_per_px.0;
        let y = (v - self.origin.1) * self.cells_per_px.1;
        let (c_lo, c_hi) = ((x - radius).ceil().max(0.0), (x + radius).floor().min(last));
        let (r_lo, r_hi) = ((y - radius).ceil().max(0.0), (y + radius).floor().min(last));
        if !(c_lo <= c_hi && r_lo <= r_hi) {
            return;
        }
        for row in r_lo as usize..=r_hi as usize {
            for col in c_lo as usize..=c_hi as usize {
                f(row * self.grid + col);
            }
        }
    }
}

/// The weight of a mean cost increase `delta` under tolerance `t`: 1 up to t, 0 from 2 t, linear between.
pub fn weight_of(delta: f64, t: f64) -> f64 {
    if delta.is_nan() {
        return 0.0;
    }
    (2.0 - delta / t).clamp(0.0, 1.0)
}

/// Huber's cost of a residual in noise units (quadratic to k, linear to `cap`), then `slope` per unit.
fn capped_huber(r: f64, k: f64, cap: f64, slope: f64) -> f64 {
    let a = r.abs();
    let c = a.min(cap);
    let core = if c <= k { 0.5 * c * c } else { k * (c - 0.5 * k) };
    core + slope * (a - cap).max(0.0)
}

/// The lower quartile of |N(0, 1)|: the noise scale is this quantile of |r| divided by it.
const LOWER_QUARTILE_OF_ABS_NORMAL: f64 = 0.318_639_363_964_375_4;

fn lower_quartile(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let q = values.len() / 4;
    let (_, m, _) = values.select_nth_unstable_by(q, f64::total_cmp);
    Some(*m)
}

/// A robust noise scale from absolute residuals: their lower quartile over that of |N(0, 1)|, floored.
fn noise_scale(abs: &mut [f64], floor: f64) -> f64 {
    (lower_quartile(abs).unwrap_or(0.0) / LOWER_QUARTILE_OF_ABS_NORMAL).max(floor)
}

/// The relative inverse-depth residual z_s / z_mesh - 1 of every sparse depth against a depth image
/// (`None` where the image is 0: the mesh does not cover that pixel).
fn residuals(depth: &[f64], points: &[(usize, f64)]) -> Vec<Option<f64>> {
    points
        .iter()
        .map(|&(pixel, z)| {
            let m = depth[pixel];
            (m > 0.0 && m.is_finite()).then(|| z / m - 1.0)
        })
        .collect()
}

/// Gates `refined` (same vertex count and order as `initial`, an `n x n` grid mesh over `camera`'s image)
/// against the sparse depths `points`: the gated mesh (the initial mesh's faces) and what was decided. With
/// [`GateMode::Off`] or without a usable sparse depth the refined mesh comes back unchanged, weight 1.
/// Without the initial fit's effective number of parameters: no allowance for it ([`gate_fitted`]).
pub fn gate(
    initial: &TriMesh,
    refined: &TriMesh,
    camera: &Camera,
    grid: usize,
    points: &[DepthMeasurement],
    config: &GateConfig,
) -> Result<(TriMesh, GateReport)> {
    gate_fitted(initial, refined, camera, grid, points, None, config)
}

/// [`gate`], told the initial mesh's effective number of parameters `fit_dof` as fitted to `points`
/// ([`terramesh_init::Initializer::initialize_with_dof`]), so that both decisions allow for the fit's
/// advantage at its own sparse depths ([`GateConfig::fit_allowance`]).
pub fn gate_fitted(
    initial: &TriMesh,
    refined: &TriMesh,
    camera: &Camera,
    grid: usize,
    points: &[DepthMeasurement],
    fit_dof: Option<f64>,
    config: &GateConfig,
) -> Result<(TriMesh, GateReport)> {
    config.validate()?;
    let nv = initial.vertices.len();
    if refined.vertices.len() != nv || grid * grid != nv {
        return Err(RefineError::BadInput(format!(
            "gate: initial mesh of {nv} vertices, refined of {}, grid {grid} x {grid}",
            refined.vertices.len()
        )));
    }
    let (w, h) = (camera.width as usize, camera.height as usize);
    // Usable sparse depths: finite, positive, inside the image; as (pixel index, depth).
    let usable: Vec<(usize, f64, f64, f64)> = points
        .iter()
        .filter(|m| m.check(camera).is_none())
        .filter_map(|m| {
            let (col, row) = (m.u.floor(), m.v.floor());
            (col >= 0.0 && row >= 0.0 && (col as usize) < w && (row as usize) < h)
                .then(|| (row as usize * w + col as usize, m.depth_m, m.u, m.v))
        })
        .collect();
    let unchanged = |mode| GateReport {
        mode,
        points: usable.len(),
        sigma: f64::NAN,
        cost_initial: f64::NAN,
        cost_refined: f64::NAN,
        global_weight: 1.0,
        weights: vec![1.0; nv],
        local_vertices: 0,
        fit_dof,
        allowance: 0.0,
    };
    if config.mode == GateMode::Off || usable.is_empty() {
        return Ok((refined.clone(), unchanged(config.mode)));
    }
    let pz: Vec<(usize, f64)> = usable.iter().map(|p| (p.0, p.1)).collect();
    let r_init = residuals(&terramesh_render::render_depth(initial, camera)?, &pz);
    let r_ref = residuals(&terramesh_render::render_depth(refined, camera)?, &pz);
    // The noise scale from whichever mesh is nearer each point: a region where one of the two meshes is
    // systematically off (a sagging roof) must not pass for noise.
    let mut abs: Vec<f64> = r_init
        .iter()
        .zip(&r_ref)
        .filter_map(|(a, b)| match (a, b) {
            (Some(a), Some(b)) => Some(a.abs().min(b.abs())),
            (Some(x), None) | (None, Some(x)) => Some(x.abs()),
            (None, None) => None,
        })
        .collect();
    let sigma = noise_scale(&mut abs, config.sigma_floor);
    let cost = |r: &Option<f64>| capped_huber(r.unwrap_or(1.0) / sigma, config.huber_k, config.cap, config.tail_slope);
    let c_init: Vec<f64> = r_init.iter().map(cost).collect();
    let c_ref: Vec<f64> = r_ref.iter().map(cost).collect();
    let n = usable.len() as f64;
    let cost_initial = c_init.iter().sum::<f64>() / n;
    let cost_refined = c_ref.iter().sum::<f64>() / n;
    // The fit's advantage at its own sparse depths: the true surface's expected extra cost per depth.
    let allowance = match fit_dof {
        Some(p) if config.fit_allowance > 0.0 && p.is_finite() && p > 0.0 => {
            let h = (p / n).min(0.9);
            let mut own: Vec<f64> = r_init.iter().flatten().map(|r| r.abs()).collect();
            let s = noise_scale(&mut own, config.sigma_floor);
            (config.fit_allowance * 0.5 * h / (1.0 - h) * (s / sigma).powi(2) - config.fit_advantage_included).max(0.0)
        }
        _ => 0.0,
    };
    let global_weight = weight_of(cost_refined - cost_initial - allowance, config.keyframe_share * config.tolerance);
    // Per vertex: its neighbourhood's decision at t (the keyframe's at t where it has too few points),
    // times the keyframe's decision.
    let fallback = weight_of(cost_refined - cost_initial - allowance, config.tolerance);
    let mut weights = vec![if config.mode == GateMode::PerVertex { fallback * global_weight } else { global_weight }; nv];
    let mut local_vertices = 0;
    if config.mode == GateMode::PerVertex {
        // Sums of the cost difference and counts per vertex, over the box of +- radius cells around it
        // in the flat grid's coordinates.
        let near = NearVertices::new(grid, camera)?;
        let mut sum = vec![0.0; nv];
        let mut count = vec![0usize; nv];
        for (k, p) in usable.iter().enumerate() {
            let d = c_ref[k] - c_init[k];
            near.for_each(p.2, p.3, config.radius_cells, |i| {
                sum[i] += d;
                count[i] += 1;
            });
        }
        for i in 0..nv {
            if count[i] >= config.min_points {
                weights[i] = weight_of(sum[i] / count[i] as f64 - allowance, config.tolerance) * global_weight;
                local_vertices += 1;
            }
        }
    }
    let vertices = initial
        .vertices
        .iter()
        .zip(&refined.vertices)
        .zip(&weights)
        .map(|((a, b), &wt)| *a + (*b - *a) * wt)
        .collect();
    let mesh = TriMesh::new(vertices, refined.faces.clone())?;
    Ok((
        mesh,
        GateReport {
            mode: config.mode,
            points: usable.len(),
            sigma,
            cost_initial,
            cost_refined,
            global_weight,
            weights,
            local_vertices,
            fit_dof,
            allowance,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const N: usize = 16;
    const PX: u32 = 128;

    fn camera() -> Camera {
        Camera::new(128.0, 128.0, 64.0, 64.0, PX, PX).unwrap()
    }

    /// The ground truth: a 60 m plane with a 10 m building (depth 50 m) over the image's left half.
    fn truth_depth(u: f64, _v: f64) -> f64 {
        if u < 64.0 { 50.0 } else { 60.0 }
    }

    fn lifted(depth: impl Fn(usize, f64, f64) -> f64) -> TriMesh {
        let g = GridMesh::new(N, PX, PX).unwrap();
        let d: Vec<f64> = (0..N * N).map(|i| depth(i, g.vertex_uv(i).x, g.vertex_uv(i).y)).collect();
        g.lift(&camera(), &d).unwrap()
    }

    /// 400 sparse depths of the truth with 0.5 % noise and 20 % outliers (off by 5-30 %).
    fn sparse(seed: u64) -> Vec<DepthMeasurement> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..400)
            .map(|_| {
                let (row, col) = (rng.random_range(0..PX as usize), rng.random_range(0..PX as usize));
                let c = Camera::pixel_center(row, col);
                let mut z = truth_depth(c.x, c.y) * (1.0 + 0.005 * (rng.random::<f64>() * 2.0 - 1.0) * 1.7);
                if rng.random::<f64>() < 0.2 {
                    z *= 1.0 + rng.random_range(0.05..0.3) * if rng.random::<bool>() { 1.0 } else { -1.0 };
                }
                DepthMeasurement::new(c.x, c.y, z)
            })
            .collect()
    }

    /// An "initial" mesh that sags the building towards the ground (55 m instead of 50 m).
    fn initial() -> TriMesh {
        lifted(|_, u, v| if truth_depth(u, v) < 55.0 { 55.0 } else { 60.0 })
    }

    #[test]
    fn keeps_a_refinement_that_moves_towards_the_sparse_depths() {
        let init = initial();
        let good = lifted(|_, u, v| truth_depth(u, v));
        let (mesh, report) = gate(&init, &good, &camera(), N, &sparse(1), &GateConfig::default()).unwrap();
        assert!(report.cost_refined < report.cost_initial, "{report:?}");
        assert_eq!(report.global_weight, 1.0);
        assert!(report.mean_weight() > 0.97, "{}", report.summary());
        let moved = mesh.vertices.iter().zip(&good.vertices).map(|(a, b)| (*a - *b).length()).fold(0.0, f64::max);
        assert!(moved < 1.0, "kept vertices stay where the refiner put them, max {moved} m off");
    }

    #[test]
    fn rejects_a_refinement_that_leaves_the_sparse_depths_where_it_does() {
        let init = initial();
        // The right half (the ground, 60 m) pushed 6 % away; the building's half lifted correctly.
        let bad = lifted(|_, u, v| if u > 72.0 { 63.6 } else { truth_depth(u, v) });
        let cfg = GateConfig::default();
        let (mesh, report) = gate(&init, &bad, &camera(), N, &sparse(2), &cfg).unwrap();
        let g = GridMesh::new(N, PX, PX).unwrap();
        let (mut right, mut left) = (vec![], vec![]);
        for i in 0..N * N {
            let u = g.vertex_uv(i).x;
            if u > 90.0 {
                right.push(report.weights[i]);
            } else if u < 50.0 {
                left.push(report.weights[i]);
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(mean(&right) < 0.05, "right half kept {:.2}", mean(&right));
        assert!(mean(&left) > 0.95, "left half kept {:.2}", mean(&left));
        // The gated mesh is the initial mesh where rejected.
        for i in 0..N * N {
            if report.weights[i] == 0.0 {
                assert_eq!(mesh.vertices[i], init.vertices[i]);
            }
        }
        // Globally: one weight for all vertices.
        let (_, global) = gate(&init, &bad, &camera(), N, &sparse(2), &GateConfig { mode: GateMode::Global, ..cfg }).unwrap();
        assert!(global.weights.iter().all(|&w| w == global.global_weight));
        assert_eq!(global.local_vertices, 0);
    }

    #[test]
    fn the_keyframe_decision_scales_down_a_drift_every_neighbourhood_tolerates() {
        // The truth pushed 1 % away everywhere: each neighbourhood's cost rises by less than t = 1, the
        // keyframe's by more than its 0.35 t, so only the keyframe's decision holds it back.
        let init = lifted(|_, u, v| truth_depth(u, v));
        let drift = lifted(|_, u, v| truth_depth(u, v) * 1.01);
        let pts = sparse(6);
        let (_, per_vertex_only) = gate(&init, &drift, &camera(), N, &pts, &GateConfig { keyframe_share: 1e3, ..GateConfig::default() }).unwrap();
        assert!(per_vertex_only.mean_weight() > 0.99, "{}", per_vertex_only.summary());
        let (mesh, both) = gate(&init, &drift, &camera(), N, &pts, &GateConfig::default()).unwrap();
        let d = both.cost_refined - both.cost_initial;
        assert!(d > 0.35 && d < 1.0, "cost increase {d}");
        assert!(both.global_weight < 0.6 && both.global_weight > 0.0, "{}", both.summary());
        // Every vertex carries the keyframe's weight.
        assert!(both.weights.iter().all(|&w| (w - both.global_weight).abs() < 1e-9));
        let moved = |m: &TriMesh| m.vertices.iter().zip(&init.vertices).map(|(a, b)| (*a - *b).length()).sum::<f64>();
        assert!(moved(&mesh) < 0.6 * moved(&drift));
        // In the global mode the keyframe's decision is the only one.
        let (_, global) = gate(&init, &drift, &camera(), N, &pts, &GateConfig { mode: GateMode::Global, ..GateConfig::default() }).unwrap();
        assert_eq!(global.global_weight, both.global_weight);
    }

    #[test]
    fn an_unchanged_mesh_is_never_rejected_whatever_the_outliers() {
        // 20 % scattered outliers plus a cluster of 30 points at 80 % of the true depth.
        let init = lifted(|_, u, v| truth_depth(u, v));
        let mut pts = sparse(3);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..30 {
            let c = Camera::pixel_center(rng.random_range(60..68), rng.random_range(100..108));
            pts.push(DepthMeasurement::new(c.x, c.y, 0.8 * truth_depth(c.x, c.y)));
        }
        let (_, same) = gate(&init, &init, &camera(), N, &pts, &GateConfig::default()).unwrap();
        assert!(same.weights.iter().all(|&w| w == 1.0), "an unchanged mesh is never rejected");
        assert_eq!(same.cost_initial, same.cost_refined);
    }

    #[test]
    fn the_allowance_for_the_fit_keeps_the_truth_that_few_sparse_depths_would_reject() {
        // Smooth hills, 200 sparse depths with 1 % noise on a 16 x 16 grid: the initial mesh, fitted to
        // them, has many parameters per depth (p / n about 0.28, as at 500 depths on the model's grid) and
        // hugs the noise, so the true surface costs more at those depths than the fit does. Without the
        // allowance the keyframe decision scales the truth itself down; with it (the default) the truth is
        // kept whole and a surface 3 % off still rejected.
        let hills = |u: f64, v: f64| 60.0 + 4.0 * (u / 20.0).sin() + 3.0 * (v / 25.0).cos();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pts: Vec<DepthMeasurement> = (0..200)
            .map(|_| {
                let c = Camera::pixel_center(rng.random_range(0..PX as usize), rng.random_range(0..PX as usize));
                DepthMeasurement::new(c.x, c.y, hills(c.x, c.y) * (1.0 + 0.017 * (rng.random::<f64>() * 2.0 - 1.0)))
            })
            .collect();
        let mut init = terramesh_init::Initializer::new(GridMesh::new(N, PX, PX).unwrap(), camera()).unwrap();
        let fit = init.initialize_with_dof(&pts, &terramesh_init::InitConfig::default(), pts.len()).unwrap();
        let p = fit.diagnostics.effective_dof.unwrap();
        let truth = lifted(|_, u, v| hills(u, v));
        let off = lifted(|_, u, v| 1.03 * hills(u, v));
        let judge = |mesh: &TriMesh, fit_dof: Option<f64>, config: GateConfig| {
            gate_fitted(&fit.mesh, mesh, &camera(), N, &pts, fit_dof, &config).unwrap().1
        };
        let default = GateConfig::default();
        let plain = judge(&truth, Some(p), GateConfig { fit_allowance: 0.0, ..default });
        let allowed = judge(&truth, Some(p), default);
        let full = judge(&truth, Some(p), GateConfig { fit_advantage_included: 0.0, ..default });
        let unknown = judge(&truth, None, default);
        let far = judge(&off, Some(p), default);
        assert!(p / pts.len() as f64 > 0.25, "p = {p} for {} depths", pts.len());
        assert_eq!(plain.allowance, 0.0);
        assert!(plain.global_weight < 0.8, "{}", plain.summary());
        // a = 0.5 (p / n) / (1 - p / n) (s / sigma)², less the 0.2 the tolerances include.
        assert!(full.allowance > 0.3, "{}", full.summary());
        assert!((allowed.allowance - (full.allowance - 0.2)).abs() < 1e-12, "{} vs {}", allowed.allowance, full.allowance);
        assert!(allowed.global_weight > 0.95 && allowed.mean_weight() > 0.95, "{}", allowed.summary());
        assert_eq!(allowed.fit_dof, Some(p));
        assert_eq!(unknown.allowance, 0.0, "without the fit's p no allowance");
        assert_eq!(unknown.global_weight, plain.global_weight);
        assert_eq!(far.global_weight, 0.0, "{}", far.summary());
        for bad in [GateConfig { fit_allowance: -1.0, ..default }, GateConfig { fit_advantage_included: f64::NAN, ..default }] {
            assert!(bad.validate().is_err());
        }
        assert!(!GateConfig { fit_allowance: 0.0, ..default }.needs_fit_dof() && !GateConfig::off().needs_fit_dof() && default.needs_fit_dof());
    }

    #[test]
    fn off_and_no_points_return_the_refined_mesh() {
        let init = initial();
        let other = lifted(|_, _, _| 70.0);
        let (m, r) = gate(&init, &other, &camera(), N, &sparse(4), &GateConfig::off()).unwrap();
        assert_eq!(m, other);
        assert_eq!(r.mean_weight(), 1.0);
        let (m, _) = gate(&init, &other, &camera(), N, &[], &GateConfig::default()).unwrap();
        assert_eq!(m, other);
        // ... and a mesh far from every sparse depth is rejected everywhere.
        let (m, r) = gate(&init, &other, &camera(), N, &sparse(4), &GateConfig::default()).unwrap();
        assert_eq!(r.global_weight, 0.0, "{}", r.summary());
        assert_eq!(m.vertices, init.vertices);
    }

    #[test]
    fn weights_ramp_and_modes_parse() {
        assert_eq!(weight_of(0.2, 0.5), 1.0);
        assert_eq!(weight_of(0.75, 0.5), 0.5);
        assert_eq!(weight_of(1.2, 0.5), 0.0);
        assert_eq!(weight_of(f64::NAN, 0.5), 0.0);
        assert_eq!("per-vertex".parse::<GateMode>().unwrap(), GateMode::PerVertex);
        assert_eq!("OFF".parse::<GateMode>().unwrap(), GateMode::Off);
        assert!("maybe".parse::<GateMode>().is_err());
        assert!(GateConfig { tolerance: 0.0, ..GateConfig::default() }.validate().is_err());
        assert_eq!(capped_huber(100.0, 1.345, 4.0, 0.0), capped_huber(4.0, 1.345, 4.0, 0.0));
        assert!((capped_huber(14.0, 1.345, 4.0, 0.1) - capped_huber(4.0, 1.345, 4.0, 0.1) - 1.0).abs() < 1e-12);
        assert!((capped_huber(1.0, 1.345, 4.0, 0.1) - 0.5).abs() < 1e-12);
        assert!((capped_huber(-2.0, 1.345, 4.0, 0.1) - 1.345 * (2.0 - 0.6725)).abs() < 1e-12);
    }

    #[test]
    fn mismatched_meshes_are_an_error() {
        let init = initial();
        let small = GridMesh::new(4, PX, PX).unwrap().flat(&camera(), 60.0).unwrap();
        assert!(gate(&init, &small, &camera(), N, &sparse(5), &GateConfig::default()).is_err());
    }
}
