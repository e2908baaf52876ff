//! The reconstruction methods the tool offers, behind one interface.

use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::{Context, Result, bail};
use terramesh_data::SparseDepthImage;
use terramesh_init::{DataLoss, DataUnits, DepthMeasurement, InitConfig, Initializer, SmoothnessNorm, sd_tri};
use terramesh_mesh::{Camera, GridMesh, TriMesh};
use terramesh_refine::tch::Device;
use terramesh_refine::{RefineInput, Refiner};

/// A reconstruction method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The paper's baseline: Delaunay triangulation of the sparse pixels, lifted with their depths.
    Sdtri,
    /// The fast initialiser with the options given (default: the initialiser's, Huber k = 0.5 with the
    /// l2,1 Laplacian, chosen on generated data with real SfM noise statistics).
    Init,
    /// The fast initialiser, plain least squares in depth units (one Cholesky solve).
    InitLs,
    /// The original linear solver: least squares in inverse depth.
    InitOriginal,
    /// The fast initialiser with a Huber data term and a squared Laplacian.
    InitHuber,
    /// The learned refiner (paper Sec. V-B) on top of the default initialiser; needs the RGB image.
    Refine,
}

impl Method {
    /// Whether the method needs the keyframe's RGB image.
    pub fn needs_image(self) -> bool {
        self == Method::Refine
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self {
            Method::Sdtri => "sdtri",
            Method::Init => "init",
            Method::InitLs => "init-ls",
            Method::InitOriginal => "init-original",
            Method::InitHuber => "init-huber",
            Method::Refine => "refine",
        };
        f.write_str(name)
    }
}

/// Options of the fast initialiser (used by `--method init`; the `init-*` presets fix their own).
#[derive(clap::Args, Debug, Clone)]
pub struct InitArgs {
    /// Grid vertices per side (24, 32, 45 give the paper's 576, 1024, 2025 vertices).
    #[arg(long, default_value_t = 32)]
    pub grid: usize,
    /// Penalty on the depth residuals: `l1` (the paper's mean absolute error, by IRLS), `huber`, `squared`
    /// [default: the initialiser's benchmark-chosen default, huber with k = 0.5].
    #[arg(long)]
    pub data_loss: Option<DataLossArg>,
    /// Norm of the Laplacian term: `squared` or `l21` (eq. (5), tolerates steps) [default: the initialiser's].
    #[arg(long)]
    pub smoothness: Option<SmoothnessArg>,
    /// Weight of the Laplacian term l_V in eq. (7), scaled by measurements / vertices as in the original
    /// code [default: 0.5, the paper's].
    #[arg(long)]
    pub w_laplacian: Option<f64>,
    /// IRLS reweighting iterations after the first solve (robust losses only) [default: the initialiser's].
    #[arg(long)]
    pub irls_iterations: Option<usize>,
    /// Huber threshold in robust residual scales [default: 1.345 with `--data-loss huber`, else the
    /// default loss's own 0.5].
    #[arg(long)]
    pub huber_k: Option<f64>,
    /// Units of the data residual: `inverse-depth` or `depth` [default: the initialiser's].
    #[arg(long)]
    pub units: Option<UnitsArg>,
}

/// `--units` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum UnitsArg {
    /// Inverse-depth residuals scaled by one reference depth squared.
    InverseDepth,
    /// First-order depth residuals.
    Depth,
}

/// `--data-loss` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DataLossArg {
    /// |e|.
    L1,
    /// Huber with threshold 1.345 robust scales.
    Huber,
    /// e².
    Squared,
}

/// `--smoothness` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SmoothnessArg {
    /// Sum of squared Laplacian rows.
    Squared,
    /// Sum of Laplacian row norms.
    L21,
}

impl InitArgs {
    /// [`InitConfig::default`] with the options that were given.
    fn config(&self) -> InitConfig {
        let mut c = InitConfig::default();
        if let Some(d) = self.data_loss {
            c.data_loss = match d {
                DataLossArg::L1 => DataLoss::L1,
                DataLossArg::Huber => DataLoss::Huber { k: self.huber_k.unwrap_or(1.345) },
                DataLossArg::Squared => DataLoss::Squared,
            };
        }
        if let (None, Some(k), DataLoss::Huber { .. }) = (self.data_loss, self.huber_k, c.data_loss) {
            c.data_loss = DataLoss::Huber { k };
        }
        if let Some(n) = self.smoothness {
            c.smoothness = match n {
                SmoothnessArg::Squared => SmoothnessNorm::Squared,
                SmoothnessArg::L21 => SmoothnessNorm::L21,
            };
        }
        if let Some(u) = self.units {
            c.units = match u {
                UnitsArg::InverseDepth => DataUnits::InverseDepth,
                UnitsArg::Depth => DataUnits::Depth,
            };
        }
        if let Some(w) = self.w_laplacian {
            c.w_v = w;
        }
        if let Some(i) = self.irls_iterations {
            c.max_iterations = i;
        }
        c
    }
}

/// Where the refiner's model comes from and where it runs.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// Refiner checkpoint (`NAME.safetensors` beside `NAME.json`) [default: $TERRAMESH_MODEL, else the
    /// model bundled with TerraMesh].
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// Device of the refiner: `cpu`, `cuda` or `auto` (CUDA when available).
    #[arg(long, default_value = "auto")]
    pub device: DeviceArg,
    /// Do-no-harm gate on the refiner's output: `per-vertex` keeps each vertex's refined offset only
    /// where the refined mesh agrees with the sparse depths around it at least as well as the initial
    /// mesh; `global` decides once per keyframe; `off` takes the refiner's mesh as it comes (`bench`
    /// gates every refiner column alike: `off` gives the paper's Table I).
    #[arg(long, default_value = "per-vertex", value_name = "MODE")]
    pub gate: terramesh_refine::GateMode,
}

/// `--device` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceArg {
    /// CUDA when libtorch sees a GPU, else the CPU.
    Auto,
    /// The CPU.
    Cpu,
    /// The first CUDA GPU.
    Cuda,
}

impl DeviceArg {
    /// The libtorch device.
    pub fn device(self) -> Result<Device> {
        Ok(match self {
            DeviceArg::Cpu => Device::Cpu,
            DeviceArg::Auto => Device::cuda_if_available(),
            DeviceArg::Cuda => {
                if !terramesh_refine::tch::Cuda::is_available() {
                    bail!("--device cuda: libtorch sees no CUDA device");
                }
                Device::Cuda(0)
            }
        })
    }
}

impl ModelArgs {
    /// The checkpoint path this resolves to.
    pub fn path(&self) -> PathBuf {
        self.model
            .clone()
            .or_else(|| std::env::var_os("TERRAMESH_MODEL").map(PathBuf::from))
            .unwrap_or_else(terramesh_refine::bundled_model)
    }

    /// Whether a checkpoint exists there.
    pub fn available(&self) -> bool {
        let (weights, json) = terramesh_refine::checkpoint::checkpoint_paths(&self.path());
        weights.exists() && json.exists()
    }

    /// Loads the model.
    pub fn load(&self) -> Result<Rc<Refiner>> {
        terramesh_refine::set_threads_from_cores();
        let path = self.path();
        let refiner = Refiner::load(&path, self.device()?)
            .with_context(|| format!("loading the refiner model {}", path.display()))?
            .with_gate(terramesh_refine::GateConfig { mode: self.gate, ..Default::default() })?;
        Ok(Rc::new(refiner))
    }

    /// The device.
    pub fn device(&self) -> Result<Device> {
        self.device.device()
    }
}

/// Loads the refiner once when any of `methods` needs it.
pub fn load_refiner(methods: &[Method], model: &ModelArgs) -> Result<Option<Rc<Refiner>>> {
    if methods.contains(&Method::Refine) { model.load().map(Some) } else { Ok(None) }
}

/// The method a command uses when none is named: the refiner when the keyframe's image and a model
/// are there, else the fast initialiser.
pub fn default_method(have_image: bool, model: &ModelArgs) -> Method {
    if have_image && model.available() { Method::Refine } else { Method::Init }
}

/// The pixel mask of the measurements (for the refiner's distance transform).
pub fn measurement_mask(measurements: &[DepthMeasurement], camera: &Camera) -> Vec<bool> {
    let mut mask = vec![false; camera.width as usize * camera.height as usize];
    for m in measurements {
        let (col, row) = (m.uv().x.floor(), m.uv().y.floor());
        if col >= 0.0 && row >= 0.0 && (col as u32) < camera.width && (row as u32) < camera.height {
            mask[row as usize * camera.width as usize + col as usize] = true;
        }
    }
    mask
}

/// Checks that a model file given on the command line exists before any work is done.
pub fn check_model_file(path: &Path) -> Result<()> {
    let (weights, json) = terramesh_refine::checkpoint::checkpoint_paths(path);
    for p in [&weights, &json] {
        if !p.exists() {
            bail!("{}: no such refiner checkpoint file", p.display());
        }
    }
    Ok(())
}

/// The measurements of a sparse depth image, at their pixel centres.
pub fn measurements(sparse: &SparseDepthImage) -> Vec<DepthMeasurement> {
    sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect()
}

/// A reconstructed mesh and what to say about it.
pub struct Reconstruction {
    /// The mesh, camera frame.
    pub mesh: TriMesh,
    /// Measurements that entered the reconstruction.
    pub used: usize,
    /// One line of diagnostics.
    pub note: String,
}

/// One method bound to one camera; the initialiser's symbolic factorisation is reused across calls.
pub struct Reconstructor {
    method: Method,
    camera: Camera,
    config: InitConfig,
    initializer: Option<Initializer>,
    refiner: Option<Rc<Refiner>>,
}

impl Reconstructor {
    /// Prepares `method` for images of `camera`; `refiner` is required by [`Method::Refine`].
    pub fn new(method: Method, args: &InitArgs, camera: Camera, refiner: Option<Rc<Refiner>>) -> Result<Self> {
        let config = match (method, &refiner) {
            // A model refines the meshes of the initialiser it was trained on.
            (Method::Refine, Some(r)) if r.config().initialiser != terramesh_refine::Initialiser::Robust => {
                r.config().initialiser.config()
            }
            (Method::Sdtri | Method::Init | Method::Refine, _) => args.config(),
            (Method::InitLs, _) => InitConfig::least_squares(),
            (Method::InitOriginal, _) => InitConfig::original(),
            (Method::InitHuber, _) => InitConfig::huber(),
        };
        config.validate()?;
        let initializer = match method {
            Method::Sdtri => None,
            _ => {
                let grid = match (&refiner, method) {
                    (Some(r), Method::Refine) => r.config().grid,
                    (None, Method::Refine) => bail!("the refine method needs a loaded model"),
                    _ => args.grid,
                };
                if grid < 2 {
                    bail!("--grid must be at least 2, got {grid}");
                }
                // Before the grid is built: a too large one would take gigabytes first.
                terramesh_init::check_grid_side(grid)?;
                Some(Initializer::new(GridMesh::new(grid, camera.width, camera.height)?, camera)?)
            }
        };
        let refiner = if method == Method::Refine { refiner } else { None };
        Ok(Self { method, camera, config, initializer, refiner })
    }

    /// The camera this reconstructor was built for.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Builds the mesh from one keyframe's measurements and, for the refiner, its RGB pixels
    /// (row-major, the camera's size).
    pub fn reconstruct_keyframe(&mut self, measurements: &[DepthMeasurement], rgb: Option<&[[u8; 3]]>) -> Result<Reconstruction> {
        if let Some(refiner) = &self.refiner {
            let rgb = rgb.context("the refine method needs the keyframe's RGB image (--image)")?;
            let init = self.initializer.as_mut().expect("refine has an initialiser");
            let initial = init.initialize(measurements, &self.config)?;
            let mask = measurement_mask(measurements, &self.camera);
            let input = RefineInput { camera: &self.camera, rgb, initial: &initial.mesh, sparse_mask: &mask, sparse: measurements };
            let gated = refiner.refine_gated(&input)?;
            let moved = gated
                .mesh
                .vertices
                .iter()
                .zip(&initial.mesh.vertices)
                .map(|(a, b)| (*a - *b).length())
                .sum::<f64>()
                / initial.mesh.vertices.len().max(1) as f64;
            let note = format!(
                "{} stages on {:?}, mean vertex offset {moved:.3} m from the initial mesh; {}",
                gated.refined.stages.len(),
                refiner.device(),
                gated.report.summary()
            );
            return Ok(Reconstruction { used: initial.diagnostics.measurements_used, mesh: gated.mesh, note });
        }
        match &mut self.initializer {
            None => {
                let r = sd_tri(measurements, &self.camera)?;
                let d = &r.diagnostics;
                Ok(Reconstruction { used: r.mesh.vertices.len(), mesh: r.mesh, note: format!("{d:?}") })
            }
            Some(init) => {
                let r = init.initialize(measurements, &self.config)?;
                let d = &r.diagnostics;
                let note = format!(
                    "{} rejected, {} IRLS iterations, median |residual| {:.3} m",
                    d.rejected.total(),
                    d.iterations,
                    d.median_abs_residual_m
                );
                Ok(Reconstruction { used: d.measurements_used, mesh: r.mesh, note })
            }
        }
    }

    /// The method.
    pub fn method(&self) -> Method {
        self.method
    }
}
