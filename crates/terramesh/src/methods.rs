//! The reconstruction methods the tool offers, behind one interface.

use anyhow::{Result, bail};
use terramesh_data::SparseDepthImage;
use terramesh_init::{DataLoss, DataUnits, InitConfig, Initializer, SmoothnessNorm, DepthMeasurement, sd_tri};
use terramesh_mesh::{Camera, GridMesh, TriMesh};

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
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self {
            Method::Sdtri => "sdtri",
            Method::Init => "init",
            Method::InitLs => "init-ls",
            Method::InitOriginal => "init-original",
            Method::InitHuber => "init-huber",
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
}

impl Reconstructor {
    /// Prepares `method` for images of `camera`.
    pub fn new(method: Method, args: &InitArgs, camera: Camera) -> Result<Self> {
        let config = match method {
            Method::Sdtri | Method::Init => args.config(),
            Method::InitLs => InitConfig::least_squares(),
            Method::InitOriginal => InitConfig::original(),
            Method::InitHuber => InitConfig::huber(),
        };
        config.validate()?;
        let initializer = match method {
            Method::Sdtri => None,
            _ => {
                if args.grid < 2 {
                    bail!("--grid must be at least 2, got {}", args.grid);
                }
                Some(Initializer::new(GridMesh::new(args.grid, camera.width, camera.height)?, camera)?)
            }
        };
        Ok(Self { method, camera, config, initializer })
    }

    /// The camera this reconstructor was built for.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Builds the mesh from one keyframe's measurements.
    pub fn reconstruct(&mut self, measurements: &[DepthMeasurement]) -> Result<Reconstruction> {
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
