//! The fast initialiser: eq. (8) as a sparse linear least-squares problem in the vertex inverse depths,
//! solved with a sparse Cholesky factorisation whose symbolic part is computed once per grid, and
//! iteratively reweighted for the robust losses.

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::prelude::Reborrow;
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, SymbolicCholesky, SymmetricOrdering, factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMat, SparseColMatRef, SymbolicSparseColMat, Triplet};
use faer::{Conj, MatMut, Par, Side};
use terramesh_mesh::{Camera, CsrMatrix, GridMesh, TriMesh};

use crate::{DataLoss, DataUnits, InitConfig, InitError, Rejection, Rejections, Result, SmoothnessNorm, DepthMeasurement};

/// Consistency factor that turns a median absolute deviation into a Gaussian standard deviation.
const MAD_TO_SIGMA: f64 = 1.4826;
/// Lower bound of the robust residual scale, relative to the reference depth (keeps IRLS weights finite on
/// exact data).
const MIN_SCALE_REL: f64 = 1e-6;
/// Solved depths are kept within [min / CLAMP, max * CLAMP] of the measured depths.
const DEPTH_CLAMP_FACTOR: f64 = 4.0;
/// A measurement counts as an outlier when its residual exceeds this many robust scales.
const OUTLIER_SCALES: f64 = 3.0;

/// Which sparse Cholesky variant the initialiser uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Factorization {
    /// Blocked (supernodal) factorisation: the fastest on grid systems (benches/init.rs).
    #[default]
    Supernodal,
    /// Column-by-column (simplicial) factorisation.
    Simplicial,
    /// Let faer choose from the estimated flop count.
    Auto,
}

impl Factorization {
    fn threshold(self) -> SupernodalThreshold {
        match self {
            Self::Supernodal => SupernodalThreshold::FORCE_SUPERNODAL,
            Self::Simplicial => SupernodalThreshold::FORCE_SIMPLICIAL,
            Self::Auto => SupernodalThreshold::AUTO,
        }
    }
}

/// What the initialiser did with a frame's measurements, and how well the result fits them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct InitDiagnostics {
    /// Measurements passed in.
    pub measurements_given: usize,
    /// Measurements that entered the solve.
    pub measurements_used: usize,
    /// Measurements skipped before the solve, by reason.
    pub rejected: Rejections,
    /// Used measurements whose final residual e_k exceeds 3 robust scales (what a robust loss discounts).
    pub outliers: usize,
    /// IRLS reweighting iterations run after the first solve (0 for a purely squared objective).
    pub iterations: usize,
    /// The objective F (see [`InitConfig`]) after each solve, the first solve first; never increases.
    pub objective_history: Vec<f64>,
    /// The linearised eq. (8) objective sum |e_k| + lambda sum |q_i| after each solve.
    pub l1_history: Vec<f64>,
    /// Mean |rendered depth - measured depth| at the used measurements, metres.
    pub mean_abs_residual_m: f64,
    /// Median of the same, metres.
    pub median_abs_residual_m: f64,
    /// Largest of the same, metres.
    pub max_abs_residual_m: f64,
    /// Robust residual scale sigma, metres: 1.4826 x the median |e| of the first solve, or with a robust
    /// start of the measurements' disagreements with their neighbours.
    pub residual_scale_m: f64,
    /// The Laplacian weight lambda = (w_v / w2) m / n.
    pub laplacian_weight: f64,
    /// Reference depth z0 (median measured depth), metres.
    pub reference_depth_m: f64,
    /// Vertices whose solved depth left [min / 4, 4 max] of the measured depths and was clamped to it.
    pub clamped_vertices: usize,
    /// The fit's effective number of parameters, when asked for ([`Initializer::initialize_with_dof`]):
    /// the trace of the final solve's hat matrix, which maps the measured inverse depths to the fitted ones
    /// (the IRLS weights of that solve held fixed). A least-squares fit with p effective parameters to n
    /// measurements leaves residuals whose mean square is about (1 - p / n) times the noise's, so the fit
    /// looks closer to its own measurements than the true surface does, by more the fewer the measurements.
    pub effective_dof: Option<f64>,
}

/// An initialised mesh with its vertex depths and diagnostics.
#[derive(Clone, Debug, PartialEq)]
pub struct InitResult {
    /// The grid lifted to the solved depths, in the camera frame.
    pub mesh: TriMesh,
    /// Depth (camera z, metres) of every grid vertex.
    pub depths_m: Vec<f64>,
    /// What happened.
    pub diagnostics: InitDiagnostics,
}

/// Fill-reducing ordering of the grid unknowns, computed once per grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FillOrdering {
    /// Nested dissection by two-line separators (the regulariser couples vertices up to two grid steps
    /// apart): the fastest on grids (benches/init.rs; AMD leaves slightly less fill but in smaller, slower
    /// supernodes).
    #[default]
    NestedDissection,
    /// faer's approximate minimum degree.
    Amd,
}

/// The largest grid side (vertices per side) the initialiser solves: with the default solver options
/// (nested dissection, supernodal) the Cholesky factor of a 2876 x 2876 grid (8.3 million unknowns) has
/// just under 2^31 stored entries, and a 2877 x 2877 grid's overflows faer's 32-bit indices. Found by
/// bisection (`symbolic analysis: IndexOverflow` from 2877 on); building the 2876 system takes about
/// 10 GB and tens of seconds, so a grid anywhere near the limit is impractical well before it.
pub const MAX_GRID_SIDE: usize = 2876;

/// Checks a grid side against [`MAX_GRID_SIDE`] before anything of that size is allocated.
pub fn check_grid_side(n: usize) -> Result<()> {
    if n > MAX_GRID_SIDE {
        return Err(InitError::GridTooLarge { n, max_n: MAX_GRID_SIDE });
    }
    Ok(())
}

/// How the initialiser's sparse Cholesky factorisation is set up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SolverOptions {
    /// Supernodal or simplicial numeric factorisation.
    pub factorization: Factorization,
    /// Fill-reducing ordering.
    pub ordering: FillOrdering,
}

/// Everything that depends only on the grid and the camera: the sparsity pattern of the normal matrix,
/// the Laplacian's contribution to it, and the symbolic Cholesky factorisation.
///
/// Unknowns are stored in the fill-reducing order (slot `slot_of[vertex]`), so that faer factorises the
/// assembled matrix as is, without permuting it every frame.
#[derive(Debug)]
struct GridSystem {
    grid: GridMesh,
    camera: Camera,
    /// `slot_of[vertex]` = position of the vertex's unknown in the factorised order.
    slot_of: Vec<u32>,
    /// Lower triangle of the normal matrix in slot order, compressed by column (the pattern of (G⁻¹L)ᵀ G⁻¹L).
    pattern: SymbolicSparseColMat<u32>,
    /// The degree-normalised Laplacian G⁻¹ L, rows and columns in slot order.
    laplacian: CsrMatrix,
    /// Values of (G⁻¹L)ᵀ G⁻¹L on `pattern`.
    laplacian_gram: Vec<f64>,
    /// For Laplacian row i (slot order), entries `scatter_ptr[i]..scatter_ptr[i + 1]` of `scatter` give the
    /// (position in `pattern`, coefficient) of its outer product l_i l_iᵀ.
    scatter_ptr: Vec<usize>,
    scatter: Vec<(u32, f64)>,
    /// For each face with slots [a, b, c]: pattern positions of (a,a), (b,b), (c,c), (a,b), (a,c), (b,c).
    face_positions: Vec<[u32; 6]>,
    symbolic: SymbolicCholesky<u32>,
    scratch: StackReq,
}

impl GridSystem {
    fn new(grid: GridMesh, camera: Camera, options: SolverOptions) -> Result<Self> {
        check_grid_side(grid.n())?;
        crate::error::check_grid_camera(&grid, &camera)?;
        let natural = grid.normalized_laplacian();
        let n = natural.nrows;
        let order: Vec<u32> = match options.ordering {
            FillOrdering::NestedDissection => nested_dissection(grid.n()),
            FillOrdering::Amd => {
                let (pattern, _) = laplacian_square_pattern(&natural);
                let symbolic = factorize_symbolic_cholesky(
                    pattern.rb(),
                    Side::Lower,
                    SymmetricOrdering::Amd,
                    CholeskySymbolicParams::default(),
                )
                .map_err(|e| InitError::Factorization { iteration: 0, reason: format!("AMD ordering: {e:?}") })?;
                match symbolic.perm() {
                    Some(perm) => perm.arrays().0.to_vec(),
                    None => (0..n as u32).collect(),
                }
            }
        };
        let mut slot_of = vec![0u32; n];
        for (slot, &vertex) in order.iter().enumerate() {
            slot_of[vertex as usize] = slot as u32;
        }
        let laplacian = CsrMatrix::from_triplets(
            n,
            n,
            (0..n)
                .flat_map(|i| natural.row(i).map(move |(j, v)| (i, j, v)))
                .map(|(i, j, v)| (slot_of[i], slot_of[j], v))
                .collect(),
        );
        let (pattern, position) = laplacian_square_pattern(&laplacian);
        let lower = |a: usize, b: usize| if a >= b { position(a, b) } else { position(b, a) };

        let mut scatter_ptr = Vec::with_capacity(n + 1);
        let mut scatter = Vec::new();
        let mut laplacian_gram = vec![0.0; pattern.row_idx().len()];
        scatter_ptr.push(0);
        for i in 0..n {
            for (a, va) in laplacian.row(i) {
                for (b, vb) in laplacian.row(i).filter(|&(b, _)| b <= a) {
                    let p = position(a, b);
                    scatter.push((p, va * vb));
                    laplacian_gram[p as usize] += va * vb;
                }
            }
            scatter_ptr.push(scatter.len());
        }
        let face_positions = grid
            .faces()
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|v| slot_of[v as usize] as usize);
                [lower(a, a), lower(b, b), lower(c, c), lower(a, b), lower(a, c), lower(b, c)]
            })
            .collect();
        let symbolic = symbolic_factor(&pattern, options.factorization)?;
        let scratch = factor_scratch(&symbolic);
        Ok(Self {
            grid,
            camera,
            slot_of,
            pattern,
            laplacian,
            laplacian_gram,
            scatter_ptr,
            scatter,
            face_positions,
            symbolic,
            scratch,
        })
    }

    fn n(&self) -> usize {
        self.laplacian.nrows
    }
}

/// The lower-triangle pattern of (G⁻¹L)ᵀ G⁻¹L (every pair of unknowns that share a Laplacian row) and a
/// lookup from (row, col), row >= col, to the entry's position.
fn laplacian_square_pattern(
    laplacian: &CsrMatrix,
) -> (SymbolicSparseColMat<u32>, impl Fn(usize, usize) -> u32 + use<>) {
    let n = laplacian.nrows;
    let mut columns: Vec<Vec<u32>> = vec![Vec::new(); n];
    for i in 0..n {
        for (a, _) in laplacian.row(i) {
            for (b, _) in laplacian.row(i).filter(|&(b, _)| b <= a) {
                columns[b].push(a as u32);
            }
        }
    }
    let mut col_ptr = Vec::with_capacity(n + 1);
    let mut row_idx = Vec::new();
    col_ptr.push(0u32);
    for mut col in columns {
        col.sort_unstable();
        col.dedup();
        row_idx.extend_from_slice(&col);
        col_ptr.push(row_idx.len() as u32);
    }
    let (ptr, idx) = (col_ptr.clone(), row_idx.clone());
    let position = move |r: usize, c: usize| -> u32 {
        let (lo, hi) = (ptr[c] as usize, ptr[c + 1] as usize);
        let k = idx[lo..hi].binary_search(&(r as u32)).expect("entry lies in the Laplacian-square pattern");
        (lo + k) as u32
    };
    (SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx), position)
}

/// Nested-dissection order of an n x n grid's vertices for a matrix that couples vertices up to two grid
/// steps apart: each region is split by a two-line separator across its longer side, both halves are
/// ordered first (recursively) and the separator last.
fn nested_dissection(n: usize) -> Vec<u32> {
    fn recurse(n: usize, rows: (usize, usize), cols: (usize, usize), out: &mut Vec<u32>) {
        let (h, w) = (rows.1 - rows.0, cols.1 - cols.0);
        if h == 0 || w == 0 {
            return;
        }
        if h * w <= 16 || h.max(w) < 5 {
            for r in rows.0..rows.1 {
                out.extend((cols.0..cols.1).map(|c| (r * n + c) as u32));
            }
            return;
        }
        if w >= h {
            let mid = cols.0 + (w - 2) / 2;
            recurse(n, rows, (cols.0, mid), out);
            recurse(n, rows, (mid + 2, cols.1), out);
            recurse(n, rows, (mid, mid + 2), out);
        } else {
            let mid = rows.0 + (h - 2) / 2;
            recurse(n, (rows.0, mid), cols, out);
            recurse(n, (mid + 2, rows.1), cols, out);
            recurse(n, (mid, mid + 2), cols, out);
        }
    }
    let mut out = Vec::with_capacity(n * n);
    recurse(n, (0, n), (0, n), &mut out);
    out
}

/// Symbolic factorisation of a lower-triangle pattern in its given order.
fn symbolic_factor(pattern: &SymbolicSparseColMat<u32>, factorization: Factorization) -> Result<SymbolicCholesky<u32>> {
    // With the identity ordering faer reads the pattern as an upper triangle whatever side it is told, so
    // hand it the transpose (the same symmetric structure).
    let n = pattern.ncols();
    let mut upper: Vec<Vec<u32>> = vec![Vec::new(); n];
    for c in 0..n {
        for &r in pattern.row_idx_of_col_raw(c) {
            upper[r as usize].push(c as u32);
        }
    }
    let mut col_ptr = Vec::with_capacity(n + 1);
    let mut row_idx = Vec::with_capacity(pattern.row_idx().len());
    col_ptr.push(0u32);
    for col in upper {
        row_idx.extend_from_slice(&col);
        col_ptr.push(row_idx.len() as u32);
    }
    let upper = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
    let params =
        CholeskySymbolicParams { supernodal_flop_ratio_threshold: factorization.threshold(), ..Default::default() };
    factorize_symbolic_cholesky(upper.rb(), Side::Upper, SymmetricOrdering::Identity, params).map_err(|e| {
        // Below MAX_GRID_SIDE only other orderings or factorisations than the default can get here.
        let reason = match e {
            faer::sparse::FaerError::IndexOverflow => {
                "symbolic analysis: the factor needs more entries than 32-bit indices address".to_string()
            }
            e => format!("symbolic analysis: {e:?}"),
        };
        InitError::Factorization { iteration: 0, reason }
    })
}

fn factor_scratch(symbolic: &SymbolicCholesky<u32>) -> StackReq {
    symbolic
        .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default())
        .or(symbolic.solve_in_place_scratch::<f64>(1, Par::Seq))
}

/// One usable measurement, located in the flat grid.
#[derive(Clone, Copy, Debug)]
struct DataRow {
    face: u32,
    vertices: [u32; 3],
    barycentric: [f64; 3],
    /// Measured inverse depth 1/d.
    inv_depth: f64,
    depth_m: f64,
    /// Residual scale relative to z0²: e = z0² * scale * (b · w - 1/d).
    scale: f64,
}

impl DataRow {
    #[inline]
    fn predicted_inv_depth(&self, w: &[f64]) -> f64 {
        let [a, b, c] = self.vertices.map(|v| w[v as usize]);
        self.barycentric[0] * a + self.barycentric[1] * b + self.barycentric[2] * c
    }
}

/// Per-frame buffers, reused across frames so that steady-state assembly does not allocate.
struct Workspace {
    rows: Vec<DataRow>,
    values: Vec<f64>,
    l_values: Vec<f64>,
    mem: MemBuffer,
    rhs: Vec<f64>,
    w: Vec<f64>,
    data_weight: Vec<f64>,
    smooth_weight: Vec<f64>,
    e: Vec<f64>,
    q: Vec<f64>,
    sort: Vec<f64>,
    bucket_ptr: Vec<u32>,
    bucket: Vec<u32>,
}

impl Workspace {
    fn new(system: &GridSystem) -> Self {
        let n = system.n();
        Self {
            rows: Vec::new(),
            values: vec![0.0; system.laplacian_gram.len()],
            l_values: vec![0.0; system.symbolic.len_val()],
            mem: MemBuffer::new(system.scratch),
            rhs: vec![0.0; n],
            w: vec![0.0; n],
            data_weight: Vec::new(),
            smooth_weight: vec![1.0; n],
            e: Vec::new(),
            q: vec![0.0; n],
            sort: Vec::new(),
            bucket_ptr: Vec::new(),
            bucket: Vec::new(),
        }
    }
}

/// How the normal matrix is factorised at each solve.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Assembly {
    /// Into the grid's fixed pattern, numeric factorisation with the cached symbolic factorisation.
    Cached,
    /// From triplets of this frame's own nonzeros, with a fresh symbolic factorisation (the reference path).
    Fresh,
    /// The original code's solver: the stacked system [B; lambda G⁻¹L] as a dense matrix, solved by QR.
    Dense,
}

/// The fast initialiser for one grid and camera (eq. (8) as one sparse linear solve, or a few with IRLS).
///
/// Building it computes the sparsity pattern of the normal matrix and its symbolic Cholesky factorisation
/// once; every frame then only assembles values into that pattern, factorises numerically and solves.
/// `initialize` takes `&mut self` because it reuses internal buffers; clone the initialiser (cheap: the
/// grid system is shared) to use it from several threads.
///
/// The unknowns are the vertex inverse depths w: the perspective-correct rendered depth at a pixel inside
/// face f is 1 / (b · w) for the pixel's barycentric weights b in the flat grid (DESIGN.md), so both
/// eq. (8) terms are linear in w after the linearisation described in [`InitConfig`].
pub struct Initializer {
    system: Arc<GridSystem>,
    ws: Workspace,
}

impl Clone for Initializer {
    fn clone(&self) -> Self {
        Self { system: Arc::clone(&self.system), ws: Workspace::new(&self.system) }
    }
}

impl std::fmt::Debug for Initializer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Initializer")
            .field("n", &self.system.grid.n())
            .field("camera", &self.system.camera)
            .field("pattern_nnz", &self.system.laplacian_gram.len())
            .field("factor_nnz", &self.system.symbolic.len_val())
            .finish()
    }
}

impl Initializer {
    /// An initialiser for `grid` seen by `camera` (same image size), with the default (fastest) solver options.
    pub fn new(grid: GridMesh, camera: Camera) -> Result<Self> {
        Self::with_options(grid, camera, SolverOptions::default())
    }

    /// An initialiser with chosen factorisation options.
    pub fn with_options(grid: GridMesh, camera: Camera, options: SolverOptions) -> Result<Self> {
        let system = Arc::new(GridSystem::new(grid, camera, options)?);
        let ws = Workspace::new(&system);
        Ok(Self { system, ws })
    }

    /// The grid this initialiser solves for.
    pub fn grid(&self) -> &GridMesh {
        &self.system.grid
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.system.camera
    }

    /// Initialises the mesh from sparse depths (eq. (8)); invalid measurements are skipped and counted.
    pub fn initialize(&mut self, sparse: &[DepthMeasurement], config: &InitConfig) -> Result<InitResult> {
        self.run(sparse, config, Assembly::Cached, 0)
    }

    /// [`Initializer::initialize`], and the fit's effective number of parameters
    /// ([`InitDiagnostics::effective_dof`]): the trace of the hat matrix, estimated from `probes` random
    /// sign vectors (Hutchinson's estimator, fixed seed: the same input gives the same estimate; each probe
    /// is one more solve with the final factorisation, all of them in one blocked solve), or computed
    /// exactly, one unit vector per measurement, when `probes` is at least the number of measurements used.
    /// The relative standard deviation of the estimate is at most sqrt(2 / (probes p)): 2 % for 16 probes
    /// and p = 300.
    pub fn initialize_with_dof(&mut self, sparse: &[DepthMeasurement], config: &InitConfig, probes: usize) -> Result<InitResult> {
        if probes == 0 {
            return Err(InitError::BadConfig { field: "probes", value: 0.0, rule: ">= 1" });
        }
        self.run(sparse, config, Assembly::Cached, probes)
    }

    /// The same computation the way the original code solved it: the stacked least-squares system
    /// [B; lambda G⁻¹L] w = [1/d; 0] (one row per measurement, one per vertex) as a dense matrix, solved by
    /// Householder QR. Gives the same mesh as [`Initializer::initialize`] to rounding; it exists as the
    /// timing reference of `terramesh bench` (O(rows x vertices²) instead of a sparse factorisation).
    pub fn initialize_dense_reference(&mut self, sparse: &[DepthMeasurement], config: &InitConfig) -> Result<InitResult> {
        self.run(sparse, config, Assembly::Dense, 0)
    }

    /// The same computation with a fresh symbolic factorisation of each frame's own normal matrix, assembled
    /// independently from triplets: the slow reference that the cached path is checked against.
    pub fn initialize_uncached(&mut self, sparse: &[DepthMeasurement], config: &InitConfig) -> Result<InitResult> {
        self.run(sparse, config, Assembly::Fresh, 0)
    }

    fn run(&mut self, sparse: &[DepthMeasurement], config: &InitConfig, assembly: Assembly, dof_probes: usize) -> Result<InitResult> {
        config.validate()?;
        let system = &*self.system;
        let ws = &mut self.ws;
        let n = system.n();

        let mut rejected = Rejections::default();
        ws.rows.clear();
        for s in sparse {
            let location = match s.check(&system.camera) {
                Some(why) => {
                    rejected.count(why);
                    continue;
                }
                None => system.grid.locate(s.uv()),
            };
            let Some(loc) = location else {
                // The grid covers the image with a margin, so this only happens for positions the camera
                // accepts but the grid does not (never for a consistent grid and camera).
                rejected.count(Rejection::OutsideImage);
                continue;
            };
            ws.rows.push(DataRow {
                face: loc.face as u32,
                vertices: loc.vertices.map(|v| system.slot_of[v as usize]),
                barycentric: loc.barycentric,
                inv_depth: 1.0 / s.depth_m,
                depth_m: s.depth_m,
                scale: 1.0,
            });
        }
        let m = ws.rows.len();
        if m == 0 {
            return Err(InitError::NoValidMeasurement { given: sparse.len(), rejected });
        }

        ws.sort.clear();
        ws.sort.extend(ws.rows.iter().map(|r| r.depth_m));
        let z0 = median(&mut ws.sort);
        let (d_min, d_max) =
            ws.rows.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| (lo.min(r.depth_m), hi.max(r.depth_m)));
        for r in &mut ws.rows {
            r.scale = match config.units {
                DataUnits::Depth => (r.depth_m / z0).powi(2),
                DataUnits::InverseDepth => 1.0,
            };
        }
        let lambda = (config.w_v / config.w2) * m as f64 / n as f64;
        let z0_sq = z0 * z0;

        ws.data_weight.clear();
        ws.data_weight.resize(m, 1.0);
        ws.smooth_weight.iter_mut().for_each(|x| *x = 1.0);
        ws.e.resize(m, 0.0);

        let (w_lo, w_hi) = (1.0 / (DEPTH_CLAMP_FACTOR * d_max), DEPTH_CLAMP_FACTOR / d_min);
        let robust_start = config.robust_start && config.data_loss != DataLoss::Squared;
        let sigma = if robust_start {
            // Weight the first solve by each measurement's disagreement with its neighbours, so that gross
            // outliers are discounted from the start instead of first pulling a least-squares fit toward them.
            local_disagreement(system, ws, z0_sq);
            let sigma = robust_scale(&ws.e, &mut ws.sort, z0);
            let penalty = Penalties::new(config, sigma);
            for (a, &e) in ws.data_weight.iter_mut().zip(&ws.e) {
                *a = penalty.data_weight(e);
            }
            sigma
        } else {
            0.0
        };
        solve(system, ws, lambda, true, assembly, 0)?;
        residuals(system, ws, z0_sq);
        let sigma = if robust_start { sigma } else { robust_scale(&ws.e, &mut ws.sort, z0) };
        let penalty = Penalties::new(config, sigma);

        let mut objective_history = vec![penalty.objective(&ws.e, &ws.q, lambda)];
        let mut l1_history = vec![l1_objective(&ws.e, &ws.q, lambda)];
        let mut iterations = 0;
        if config.is_robust() {
            for it in 1..=config.max_iterations {
                for (a, &e) in ws.data_weight.iter_mut().zip(&ws.e) {
                    *a = penalty.data_weight(e);
                }
                for (nu, &q) in ws.smooth_weight.iter_mut().zip(&ws.q) {
                    *nu = penalty.smooth_weight(lambda * q);
                }
                let uniform = config.smoothness == SmoothnessNorm::Squared;
                solve(system, ws, lambda, uniform, assembly, it)?;
                residuals(system, ws, z0_sq);
                iterations = it;
                let previous = *objective_history.last().expect("history holds the first solve");
                let f = penalty.objective(&ws.e, &ws.q, lambda);
                objective_history.push(f);
                l1_history.push(l1_objective(&ws.e, &ws.q, lambda));
                if previous - f <= config.tolerance * previous.abs() {
                    break;
                }
            }
        }

        // The hat matrix of the final solve, in its symmetric form S = C^(1/2) B M⁻¹ Bᵀ C^(1/2) (C the data
        // rows' weights a_k s_k², B their barycentric rows, M the factorised normal matrix): trace(S) is the
        // fit's effective number of parameters.
        let effective_dof = (dof_probes > 0 && assembly == Assembly::Cached).then(|| hat_trace(system, ws, dof_probes));

        let mut clamped_vertices = 0;
        let depths_m: Vec<f64> = system
            .slot_of
            .iter()
            .map(|&slot| {
                let w = ws.w[slot as usize];
                if w < w_lo || w > w_hi {
                    clamped_vertices += 1;
                }
                1.0 / w.clamp(w_lo, w_hi)
            })
            .collect();

        ws.sort.clear();
        let mut sum = 0.0;
        let mut max = 0.0f64;
        let mut outliers = 0;
        for (r, &e) in ws.rows.iter().zip(&ws.e) {
            let inv =
                r.vertices.iter().zip(r.barycentric).map(|(&v, b)| b * ws.w[v as usize].clamp(w_lo, w_hi)).sum::<f64>();
            let rendered = 1.0 / inv;
            let abs = (rendered - r.depth_m).abs();
            sum += abs;
            max = max.max(abs);
            ws.sort.push(abs);
            if e.abs() > OUTLIER_SCALES * sigma {
                outliers += 1;
            }
        }
        let median_abs = median(&mut ws.sort);
        let mesh = system.grid.lift(&system.camera, &depths_m)?;
        Ok(InitResult {
            mesh,
            depths_m,
            diagnostics: InitDiagnostics {
                measurements_given: sparse.len(),
                measurements_used: m,
                rejected,
                outliers,
                iterations,
                objective_history,
                l1_history,
                mean_abs_residual_m: sum / m as f64,
                median_abs_residual_m: median_abs,
                max_abs_residual_m: max,
                residual_scale_m: sigma,
                laplacian_weight: lambda,
                reference_depth_m: z0,
                clamped_vertices,
                effective_dof,
            },
        })
    }
}

/// The trace of the final solve's hat matrix (see [`InitDiagnostics::effective_dof`]), from the factor left in
/// `ws.l_values` by the last cached solve and the data weights it was assembled with: exactly, from one unit
/// vector per data row, when `probes` >= the number of rows, else Hutchinson's estimate from `probes`
/// Rademacher vectors z (E[zᵀ S z] = trace S; zᵀ S z = vᵀ M⁻¹ v for v = Bᵀ C^(1/2) z).
fn hat_trace(system: &GridSystem, ws: &mut Workspace, probes: usize) -> f64 {
    let (n, m) = (system.n(), ws.rows.len());
    let exact = probes >= m;
    let k = if exact { m } else { probes };
    let root_c: Vec<f64> = ws.rows.iter().zip(&ws.data_weight).map(|(r, &a)| (a.max(0.0)).sqrt() * r.scale).collect();
    // Deterministic signs: splitmix64 from a fixed seed.
    let mut state = 0x7e44_a3d1_5b2c_9f01u64;
    let mut sign = move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut x = state;
        x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        if (x ^ (x >> 31)) & 1 == 0 { 1.0 } else { -1.0 }
    };
    let mut v = faer::Mat::<f64>::zeros(n, k);
    for (row, (r, &c)) in ws.rows.iter().zip(&root_c).enumerate() {
        let mut add = |j: usize, z: f64| {
            for (&vertex, &b) in r.vertices.iter().zip(&r.barycentric) {
                v[(vertex as usize, j)] += z * c * b;
            }
        };
        if exact {
            add(row, 1.0);
        } else {
            for j in 0..k {
                add(j, sign());
            }
        }
    }
    // vᵀ M⁻¹ v = ||L⁻¹ P v||² for the factorisation M = Pᵀ L Lᵀ P: the forward solve alone, half of a
    // full solve.
    let mut x = faer::Mat::<f64>::zeros(n, k);
    match system.symbolic.perm() {
        Some(perm) => {
            let forward = perm.arrays().0;
            for j in 0..k {
                for (i, &from) in forward.iter().enumerate() {
                    x[(i, j)] = v[(from as usize, j)];
                }
            }
        }
        None => x.copy_from(&v),
    }
    match system.symbolic.raw() {
        faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Simplicial(symbolic) => {
            let l = SparseColMatRef::new(symbolic.factor(), &ws.l_values);
            faer::sparse::linalg::triangular_solve::solve_lower_triangular_in_place(l, Conj::No, x.as_mut(), Par::Seq);
        }
        faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(symbolic) => {
            let mut mem = MemBuffer::new(system.symbolic.solve_in_place_scratch::<f64>(k, Par::Seq));
            faer::sparse::linalg::cholesky::supernodal::SupernodalLltRef::new(symbolic, &ws.l_values).l_solve_with_conj(
                Conj::No,
                x.as_mut(),
                Par::Seq,
                MemStack::new(&mut mem),
            );
        }
    }
    let sum = x.squared_norm_l2();
    if exact { sum } else { sum / k as f64 }
}

/// The robust penalties of one frame, in squared-equivalent form, and their IRLS weights.
struct Penalties {
    data: DataLoss,
    smooth: SmoothnessNorm,
    sigma: f64,
    epsilon: f64,
}

impl Penalties {
    fn new(config: &InitConfig, sigma: f64) -> Self {
        Self { data: config.data_loss, smooth: config.smoothness, sigma, epsilon: config.epsilon }
    }

    /// Smoothed L1: 2 sigma |x| beyond t = epsilon sigma, sigma (x² / t + t) inside.
    #[inline]
    fn l1(&self, x: f64) -> f64 {
        let t = self.epsilon * self.sigma;
        let a = x.abs();
        if a >= t { 2.0 * self.sigma * a } else { self.sigma * (a * a / t + t) }
    }

    #[inline]
    fn l1_weight(&self, x: f64) -> f64 {
        self.sigma / x.abs().max(self.epsilon * self.sigma)
    }

    #[inline]
    fn data_penalty(&self, e: f64) -> f64 {
        match self.data {
            DataLoss::Squared => e * e,
            DataLoss::L1 => self.l1(e),
            DataLoss::Huber { .. } | DataLoss::SkewedHuber { .. } => {
                let delta = self.huber_threshold(e);
                let a = e.abs();
                if a <= delta { e * e } else { 2.0 * delta * a - delta * delta }
            }
        }
    }

    /// The Huber threshold (metres) for residual e: e > 0 is a measurement behind the mesh (its inverse
    /// depth below the mesh's).
    #[inline]
    fn huber_threshold(&self, e: f64) -> f64 {
        match self.data {
            DataLoss::Huber { k } => k * self.sigma,
            DataLoss::SkewedHuber { k, k_behind } => (if e > 0.0 { k_behind } else { k }) * self.sigma,
            DataLoss::Squared | DataLoss::L1 => f64::INFINITY,
        }
    }

    /// IRLS weight: the penalty's slope over 2x, so that weight * x² majorises the penalty at x.
    #[inline]
    fn data_weight(&self, e: f64) -> f64 {
        match self.data {
            DataLoss::Squared => 1.0,
            DataLoss::L1 => self.l1_weight(e),
            DataLoss::Huber { .. } | DataLoss::SkewedHuber { .. } => (self.huber_threshold(e) / e.abs()).min(1.0),
        }
    }

    #[inline]
    fn smooth_penalty(&self, x: f64) -> f64 {
        match self.smooth {
            SmoothnessNorm::Squared => x * x,
            SmoothnessNorm::L21 => self.l1(x),
        }
    }

    #[inline]
    fn smooth_weight(&self, x: f64) -> f64 {
        match self.smooth {
            SmoothnessNorm::Squared => 1.0,
            SmoothnessNorm::L21 => self.l1_weight(x),
        }
    }

    fn objective(&self, e: &[f64], q: &[f64], lambda: f64) -> f64 {
        e.iter().map(|&x| self.data_penalty(x)).sum::<f64>()
            + q.iter().map(|&x| self.smooth_penalty(lambda * x)).sum::<f64>()
    }
}

fn l1_objective(e: &[f64], q: &[f64], lambda: f64) -> f64 {
    e.iter().map(|x| x.abs()).sum::<f64>() + lambda * q.iter().map(|x| x.abs()).sum::<f64>()
}

/// The robust scale 1.4826 x median |e|, floored so that exact data keeps finite IRLS weights.
fn robust_scale(e: &[f64], sort: &mut Vec<f64>, z0: f64) -> f64 {
    sort.clear();
    sort.extend(e.iter().map(|e| e.abs()));
    (MAD_TO_SIGMA * median(sort)).max(MIN_SCALE_REL * z0)
}

/// Into `ws.e`: each measurement's residual (metres, same units as the data residuals) against the median
/// inverse depth of the other measurements that share a grid vertex with its face (leave-one-out, so that
/// an outlier does not vote for itself). Measurements without such neighbours get 0.
fn local_disagreement(system: &GridSystem, ws: &mut Workspace, z0_sq: f64) {
    let n = system.n();
    ws.bucket_ptr.clear();
    ws.bucket_ptr.resize(n + 2, 0);
    for r in &ws.rows {
        for &v in &r.vertices {
            ws.bucket_ptr[v as usize + 2] += 1;
        }
    }
    for i in 2..n + 2 {
        ws.bucket_ptr[i] += ws.bucket_ptr[i - 1];
    }
    ws.bucket.clear();
    ws.bucket.resize(3 * ws.rows.len(), 0);
    for (k, r) in ws.rows.iter().enumerate() {
        for &v in &r.vertices {
            let slot = &mut ws.bucket_ptr[v as usize + 1];
            ws.bucket[*slot as usize] = k as u32;
            *slot += 1;
        }
    }
    for (k, r) in ws.rows.iter().enumerate() {
        ws.sort.clear();
        for &v in &r.vertices {
            let range = ws.bucket_ptr[v as usize] as usize..ws.bucket_ptr[v as usize + 1] as usize;
            ws.sort
                .extend(ws.bucket[range].iter().filter(|&&j| j as usize != k).map(|&j| ws.rows[j as usize].inv_depth));
        }
        ws.e[k] = if ws.sort.is_empty() { 0.0 } else { z0_sq * r.scale * (median(&mut ws.sort) - r.inv_depth) };
    }
}

/// Data residuals e_k and Laplacian rows q_i (metres) of the current solution `ws.w`.
fn residuals(system: &GridSystem, ws: &mut Workspace, z0_sq: f64) {
    for (e, r) in ws.e.iter_mut().zip(&ws.rows) {
        *e = z0_sq * r.scale * (r.predicted_inv_depth(&ws.w) - r.inv_depth);
    }
    let lap = &system.laplacian;
    for (i, q) in ws.q.iter_mut().enumerate() {
        let range = lap.row_ptr[i]..lap.row_ptr[i + 1];
        let s: f64 =
            lap.col_idx[range.clone()].iter().zip(&lap.values[range]).map(|(&c, &v)| v * ws.w[c as usize]).sum();
        *q = z0_sq * s;
    }
}

/// Solves the weighted normal equations
/// (sum_k a_k s_k² b_k b_kᵀ + lambda² sum_i nu_i l_i l_iᵀ) w = sum_k a_k s_k² b_k / d_k
/// (both sides divided by z0⁴) into `ws.w`.
fn solve(
    system: &GridSystem,
    ws: &mut Workspace,
    lambda: f64,
    uniform_smoothing: bool,
    assembly: Assembly,
    iteration: usize,
) -> Result<()> {
    let lam2 = lambda * lambda;
    ws.rhs.iter_mut().for_each(|x| *x = 0.0);
    for (r, &a) in ws.rows.iter().zip(&ws.data_weight) {
        let c = a * r.scale * r.scale;
        let cy = c * r.inv_depth;
        for (&v, &b) in r.vertices.iter().zip(&r.barycentric) {
            ws.rhs[v as usize] += cy * b;
        }
    }
    match assembly {
        Assembly::Cached => {
            if uniform_smoothing {
                for (v, &g) in ws.values.iter_mut().zip(&system.laplacian_gram) {
                    *v = lam2 * g;
                }
            } else {
                ws.values.iter_mut().for_each(|v| *v = 0.0);
                for (i, &nu) in ws.smooth_weight.iter().enumerate() {
                    let c = lam2 * nu;
                    for &(p, coef) in &system.scatter[system.scatter_ptr[i]..system.scatter_ptr[i + 1]] {
                        ws.values[p as usize] += c * coef;
                    }
                }
            }
            for (r, &a) in ws.rows.iter().zip(&ws.data_weight) {
                let c = a * r.scale * r.scale;
                let p = system.face_positions[r.face as usize];
                let [b0, b1, b2] = r.barycentric;
                ws.values[p[0] as usize] += c * b0 * b0;
                ws.values[p[1] as usize] += c * b1 * b1;
                ws.values[p[2] as usize] += c * b2 * b2;
                ws.values[p[3] as usize] += c * b0 * b1;
                ws.values[p[4] as usize] += c * b0 * b2;
                ws.values[p[5] as usize] += c * b1 * b2;
            }
            let matrix = SparseColMatRef::new(system.pattern.rb(), &ws.values);
            let llt = system
                .symbolic
                .factorize_numeric_llt(
                    &mut ws.l_values,
                    matrix,
                    Side::Lower,
                    Default::default(),
                    Par::Seq,
                    MemStack::new(&mut ws.mem),
                    Default::default(),
                )
                .map_err(|e| InitError::Factorization { iteration, reason: format!("{e:?}") })?;
            ws.w.copy_from_slice(&ws.rhs);
            let n = ws.w.len();
            llt.solve_in_place_with_conj(
                Conj::No,
                MatMut::from_column_major_slice_mut(&mut ws.w, n, 1),
                Par::Seq,
                MemStack::new(&mut ws.mem),
            );
        }
        Assembly::Fresh => solve_fresh(system, ws, lam2, uniform_smoothing, iteration)?,
        Assembly::Dense => solve_dense(system, ws, lambda, uniform_smoothing),
    }
    if let Some(vertex) = ws.w.iter().position(|w| !w.is_finite()) {
        return Err(InitError::NonFiniteSolution { iteration, vertex });
    }
    Ok(())
}

/// The reference path: triplets straight from the rows of B and G⁻¹ L, faer's own pattern and a fresh
/// symbolic factorisation.
fn solve_fresh(system: &GridSystem, ws: &mut Workspace, lam2: f64, uniform: bool, iteration: usize) -> Result<()> {
    let n = system.n();
    let fail = |reason: String| InitError::Factorization { iteration, reason };
    let mut triplets = Vec::new();
    let lap = &system.laplacian;
    for i in 0..n {
        let c = lam2 * if uniform { 1.0 } else { ws.smooth_weight[i] };
        for (a, va) in lap.row(i) {
            for (b, vb) in lap.row(i).filter(|&(b, _)| b <= a) {
                triplets.push(Triplet::new(a as u32, b as u32, c * va * vb));
            }
        }
    }
    for (r, &a) in ws.rows.iter().zip(&ws.data_weight) {
        let c = a * r.scale * r.scale;
        for (&vi, &bi) in r.vertices.iter().zip(&r.barycentric) {
            for (&vj, &bj) in r.vertices.iter().zip(&r.barycentric) {
                if vi >= vj {
                    triplets.push(Triplet::new(vi, vj, c * bi * bj));
                }
            }
        }
    }
    let matrix =
        SparseColMat::<u32, f64>::try_new_from_triplets(n, n, &triplets).map_err(|e| fail(format!("{e:?}")))?;
    let symbolic = factorize_symbolic_cholesky(
        matrix.symbolic(),
        Side::Lower,
        SymmetricOrdering::Amd,
        CholeskySymbolicParams::default(),
    )
    .map_err(|e| fail(format!("symbolic analysis: {e:?}")))?;
    let mut l_values = vec![0.0; symbolic.len_val()];
    let mut mem = MemBuffer::new(factor_scratch(&symbolic));
    let llt = symbolic
        .factorize_numeric_llt(
            &mut l_values,
            matrix.rb(),
            Side::Lower,
            Default::default(),
            Par::Seq,
            MemStack::new(&mut mem),
            Default::default(),
        )
        .map_err(|e| fail(format!("{e:?}")))?;
    ws.w.copy_from_slice(&ws.rhs);
    llt.solve_in_place_with_conj(
        Conj::No,
        MatMut::from_column_major_slice_mut(&mut ws.w, n, 1),
        Par::Seq,
        MemStack::new(&mut mem),
    );
    Ok(())
}

/// The stacked system with weights: rows sqrt(a_k) s_k b_k (rhs sqrt(a_k) s_k / d_k) and lambda sqrt(nu_i) l_i
/// (rhs 0), dense, least squares by QR.
fn solve_dense(system: &GridSystem, ws: &mut Workspace, lambda: f64, uniform: bool) {
    use faer::linalg::solvers::SolveLstsq;
    let n = system.n();
    let m = ws.rows.len();
    let mut a = faer::Mat::<f64>::zeros(m + n, n);
    let mut rhs = faer::Mat::<f64>::zeros(m + n, 1);
    for (k, (r, &weight)) in ws.rows.iter().zip(&ws.data_weight).enumerate() {
        let c = weight.sqrt() * r.scale;
        for (&v, &b) in r.vertices.iter().zip(&r.barycentric) {
            a[(k, v as usize)] += c * b;
        }
        rhs[(k, 0)] = c * r.inv_depth;
    }
    for i in 0..n {
        let c = lambda * if uniform { 1.0 } else { ws.smooth_weight[i].sqrt() };
        for (j, v) in system.laplacian.row(i) {
            a[(m + i, j)] = c * v;
        }
    }
    let w = a.qr().solve_lstsq(&rhs);
    for (i, x) in ws.w.iter_mut().enumerate() {
        *x = w[(i, 0)];
    }
}

/// Median of a non-empty buffer (reorders it).
fn median(values: &mut [f64]) -> f64 {
    let k = values.len() / 2;
    let (_, &mut upper, _) = values.select_nth_unstable_by(k, f64::total_cmp);
    if values.len() % 2 == 1 {
        upper
    } else {
        let lower = values[..k].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lower + upper)
    }
}

/// The rendered depth of the grid lifted to `depths_m` at pixel position `uv`: 1 / (b · (1 / depth)) for the
/// barycentric weights b of `uv` in the flat grid, which is exactly what a perspective-correct rasterizer
/// produces for a grid mesh. `None` outside the grid or where the interpolated inverse depth is not positive.
pub fn interpolate_depth(grid: &GridMesh, depths_m: &[f64], uv: terramesh_mesh::glam::DVec2) -> Option<f64> {
    let loc = grid.locate(uv)?;
    let mut inv = 0.0;
    for (&v, b) in loc.vertices.iter().zip(loc.barycentric) {
        inv += b / *depths_m.get(v as usize)?;
    }
    (inv > 0.0 && inv.is_finite()).then(|| 1.0 / inv)
}
