//! The command line's names for the reconstruction methods and their options (clap), turned into the
//! pipeline's plain types; the methods themselves live in `terramesh-pipeline`.

use std::path::PathBuf;

use anyhow::Result;
use terramesh_init::{DataUnits, SmoothnessNorm};
use terramesh_pipeline::{DataLossKind, DeviceChoice, InitOptions, ModelSource, SharedRefiner};
use terramesh_refine::tch::Device;

pub use terramesh_pipeline::{Reconstructor, check_model_file, measurement_mask, measurements};

/// A reconstruction method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The paper's baseline: Delaunay triangulation of the sparse pixels, lifted with their depths.
    Sdtri,
    /// The fast initialiser with the options given (default: the initialiser's, a Huber data term with
    /// k = 0.5 in front of the mesh and 0.35 behind it and the l2,1 Laplacian, chosen on generated data
    /// with real SfM error statistics).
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
        terramesh_pipeline::Method::from(self).needs_image()
    }
}

impl From<Method> for terramesh_pipeline::Method {
    fn from(m: Method) -> Self {
        match m {
            Method::Sdtri => Self::Sdtri,
            Method::Init => Self::Init,
            Method::InitLs => Self::InitLs,
            Method::InitOriginal => Self::InitOriginal,
            Method::InitHuber => Self::InitHuber,
            Method::Refine => Self::Refine,
        }
    }
}

impl From<terramesh_pipeline::Method> for Method {
    fn from(m: terramesh_pipeline::Method) -> Self {
        match m {
            terramesh_pipeline::Method::Sdtri => Self::Sdtri,
            terramesh_pipeline::Method::Init => Self::Init,
            terramesh_pipeline::Method::InitLs => Self::InitLs,
            terramesh_pipeline::Method::InitOriginal => Self::InitOriginal,
            terramesh_pipeline::Method::InitHuber => Self::InitHuber,
            terramesh_pipeline::Method::Refine => Self::Refine,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        terramesh_pipeline::Method::from(*self).fmt(f)
    }
}

/// Options of the fast initialiser (used by `--method init`; the `init-*` presets fix their own).
#[derive(clap::Args, Debug, Clone)]
pub struct InitArgs {
    /// Grid vertices per side (24, 32, 45 give the paper's 576, 1024, 2025 vertices).
    #[arg(long, default_value_t = 32)]
    pub grid: usize,
    /// Penalty on the depth residuals: `l1` (the paper's mean absolute error, by IRLS), `huber`,
    /// `skewed-huber` (a smaller threshold for depths behind the mesh, where SfM's outliers lie), `squared`
    /// [default: the initialiser's benchmark-chosen default, skewed-huber with k = 0.5 and 0.35 behind].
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
    /// Huber threshold in robust residual scales; with the skewed Huber, for depths nearer than the mesh
    /// [default: 1.345 with `--data-loss huber`, else the default loss's own 0.5].
    #[arg(long)]
    pub huber_k: Option<f64>,
    /// The skewed Huber's threshold for depths behind the mesh, in robust residual scales; the other
    /// losses ignore it [default: 0.7 times `--huber-k`'s, so 0.35].
    #[arg(long)]
    pub huber_k_behind: Option<f64>,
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
    /// Huber with threshold 0.5 robust scales for depths nearer than the mesh and 0.35 behind it.
    SkewedHuber,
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
    /// The pipeline's initialiser options.
    pub fn options(&self) -> InitOptions {
        InitOptions {
            grid: self.grid,
            data_loss: self.data_loss.map(|d| match d {
                DataLossArg::L1 => DataLossKind::L1,
                DataLossArg::Huber => DataLossKind::Huber,
                DataLossArg::SkewedHuber => DataLossKind::SkewedHuber,
                DataLossArg::Squared => DataLossKind::Squared,
            }),
            smoothness: self.smoothness.map(|n| match n {
                SmoothnessArg::Squared => SmoothnessNorm::Squared,
                SmoothnessArg::L21 => SmoothnessNorm::L21,
            }),
            w_laplacian: self.w_laplacian,
            irls_iterations: self.irls_iterations,
            huber_k: self.huber_k,
            huber_k_behind: self.huber_k_behind,
            units: self.units.map(|u| match u {
                UnitsArg::InverseDepth => DataUnits::InverseDepth,
                UnitsArg::Depth => DataUnits::Depth,
            }),
        }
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
    /// The gate's tolerance t, in noise units of the keyframe's sparse depths: a vertex keeps its whole
    /// offset while the refined mesh's mean robust cost against the sparse depths around it is at most t
    /// above the initial mesh's, none from 2 t (a cost increase of 0.5 is a mesh about one sigma further
    /// from the points), and every vertex is scaled by the same decision over the whole keyframe at
    /// 0.35 t (`global`: that decision alone). Both allow for the initial mesh being fitted to those same
    /// depths (its advantage there, from the fit's effective number of parameters, beyond what t
    /// includes: most with few sparse depths). Smaller trusts the model less; with exact (noiseless)
    /// sparse depths, whose noise unit is tiny, 2 keeps more of the refiner's gain [default: 1, chosen
    /// with the bundled model on generated cross-domain keyframes at 256 and 512 px; docs/MODEL.md].
    #[arg(long, value_name = "T")]
    pub gate_tolerance: Option<f64>,
    /// Consensus before the gate: `mirror` refines each keyframe a second time mirrored
    /// left-right (in the same batch) and keeps each vertex's averaged offset where the two runs agree,
    /// less of it where they disagree by more than half the move, none from the whole move (a judge of a
    /// move's direction, which the sparse depths cannot give; about twice the refiner's time); `half-turn`
    /// takes the keyframe turned by 180 degrees as the second run instead (measured level with the
    /// mirror, docs/MODEL.md); `off` runs
    /// the refiner once (`bench`: every refiner column alike; `off` with `--gate off` gives the paper's
    /// Table I; docs/MODEL.md).
    #[arg(long, default_value = "mirror", value_name = "MODE")]
    pub consensus: terramesh_refine::ConsensusMode,
    /// Arithmetic of the refiner's ResNet-18 backbone: `auto` runs it in bfloat16 on a CPU with native
    /// bfloat16 dot products (x86 AVX512-BF16: AMD Zen 4 and later, Intel Cooper Lake and Sapphire Rapids
    /// and later; about 1.5x the forward's speed, the meshes within 1 % of the offsets of f32's) and in f32
    /// elsewhere and on CUDA; `f32` always; `bf16` always (slow where the CPU emulates it).
    #[arg(long, default_value = "auto", value_name = "P")]
    pub precision: terramesh_refine::ComputePrecision,
    /// Refinement passes, 1 to 8: after the first, the refiner runs again from the previous pass's gated
    /// mesh (one more forward each; the first pass's mirrored (or half-turned) run judges every pass's
    /// offsets, and each pass's offsets pass the gate against the mesh they started from) [default: 2 with
    /// a consensus, chosen with the bundled model on generated cross-domain keyframes at 256 and 512 px:
    /// 0.3-6.7 % lower l2 than one pass on every test split; 1 with `--consensus off`, where a second pass
    /// had no judge of its moves and lost at 256 px; docs/MODEL.md "Refining twice"].
    #[arg(long, value_name = "N", value_parser = parse_passes)]
    pub passes: Option<usize>,
    /// Refine each keyframe as it is and turned: 1 (as it is), 2 (also turned by 180 degrees) or 4 (by
    /// each quarter turn), each turn through the whole path (its own initial mesh, consensus, gate,
    /// passes), each vertex moved along its ray to the median of the turns' depths. Costs N times one
    /// refinement; 4 gave 3.0-6.4 % lower l2 on every generated split measured (docs/MODEL.md "Turns at
    /// test time"): for mapping not bound to the per-keyframe time budget [default: 1]
    #[arg(long, value_name = "N", value_parser = parse_turns)]
    pub turns: Option<usize>,
}

/// `--turns`: 1, 2 or 4.
fn parse_turns(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if terramesh_refine::turns::TURNS.contains(&n) => Ok(n),
        _ => Err("must be 1, 2 or 4".into()),
    }
}

/// `--passes`: 1 to `terramesh_refine::MAX_PASSES`.
fn parse_passes(s: &str) -> std::result::Result<usize, String> {
    let max = terramesh_refine::MAX_PASSES;
    match s.parse::<usize>() {
        Ok(n) if (1..=max).contains(&n) => Ok(n),
        _ => Err(format!("must be a whole number from 1 to {max}")),
    }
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
    /// The pipeline's device choice.
    pub fn choice(self) -> DeviceChoice {
        match self {
            DeviceArg::Auto => DeviceChoice::Auto,
            DeviceArg::Cpu => DeviceChoice::Cpu,
            DeviceArg::Cuda => DeviceChoice::Cuda,
        }
    }

    /// The libtorch device.
    pub fn device(self) -> Result<Device> {
        Ok(self.choice().device()?)
    }
}

impl ModelArgs {
    /// The pipeline's model source.
    pub fn source(&self) -> ModelSource {
        ModelSource {
            path: self.model.clone(),
            device: self.device.choice(),
            gate: self.gate,
            gate_tolerance: self.gate_tolerance,
            consensus: self.consensus,
            precision: self.precision,
            passes: self.passes,
            turns: self.turns,
        }
    }

    /// The checkpoint path this resolves to.
    pub fn path(&self) -> PathBuf {
        self.source().path()
    }

    /// Whether a checkpoint exists there.
    pub fn available(&self) -> bool {
        self.source().available()
    }

    /// Loads the model.
    pub fn load(&self) -> Result<SharedRefiner> {
        Ok(self.source().load()?)
    }

    /// The device.
    pub fn device(&self) -> Result<Device> {
        self.device.device()
    }
}

/// Loads the refiner once when any of `methods` needs it.
pub fn load_refiner(methods: &[Method], model: &ModelArgs) -> Result<Option<SharedRefiner>> {
    let methods: Vec<terramesh_pipeline::Method> = methods.iter().map(|&m| m.into()).collect();
    Ok(model.source().load_for(&methods)?)
}

/// The method a command uses when none is named: the refiner when the keyframe's image and a model
/// are there, else the fast initialiser.
pub fn default_method(have_image: bool, model: &ModelArgs) -> Method {
    terramesh_pipeline::default_method(have_image, &model.source()).into()
}
