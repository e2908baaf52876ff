//! The model's configuration (config-then-module: a [`ModelConfig`] fixes every shape, then
//! [`crate::RefinerNet::new`] builds the module), stored as JSON beside every checkpoint.

use serde::{Deserialize, Serialize};
use terramesh_init::InitConfig;

use crate::{RefineError, Result};

/// Which images the backbone sees (paper Table I: RGB, RGB+RD, RGB+RD+EDT).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Channels {
    /// RGB only (3 channels).
    Rgb,
    /// RGB and the rendered depth of the initial mesh (4 channels).
    RgbRd,
    /// RGB, rendered depth and the distance transform of the sparse-depth mask (5 channels).
    RgbRdEdt,
}

impl Channels {
    /// Number of input channels.
    pub fn count(self) -> i64 {
        match self {
            Channels::Rgb => 3,
            Channels::RgbRd => 4,
            Channels::RgbRdEdt => 5,
        }
    }

    /// The paper's name of the variant.
    pub fn name(self) -> &'static str {
        match self {
            Channels::Rgb => "RGB",
            Channels::RgbRd => "RGB+RD",
            Channels::RgbRdEdt => "RGB+RD+EDT",
        }
    }
}

impl std::str::FromStr for Channels {
    type Err = RefineError;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "rgb" => Ok(Channels::Rgb),
            "rgb-rd" | "rgb+rd" => Ok(Channels::RgbRd),
            "rgb-rd-edt" | "rgb+rd+edt" => Ok(Channels::RgbRdEdt),
            _ => Err(RefineError::bad("channels", s, "one of rgb, rgb-rd, rgb-rd-edt")),
        }
    }
}

/// How a stage moves the vertices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Offsets {
    /// The paper's free 3-D offsets, v' = v + delta (normalised units).
    #[default]
    Free3d,
    /// Along each vertex's camera ray, v' = v (1 + delta): the grid keeps its image-plane layout (no
    /// folds, no lateral sliding that trades l3 for l2), as the initialiser's vertices do.
    AlongRay,
}

impl Offsets {
    /// Outputs of the offset head per vertex.
    pub fn dims(self) -> i64 {
        match self {
            Offsets::Free3d => 3,
            Offsets::AlongRay => 1,
        }
    }
}

/// Which initialiser builds the mesh a model starts from (and was trained on).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Initialiser {
    /// TerraMesh's default robust initialiser ([`InitConfig::default`]: a Huber in inverse depth with a
    /// smaller threshold behind the mesh, and the l2,1 Laplacian), chosen on data with real SfM error
    /// statistics. A checkpoint records only this name: models trained before the skewed Huber became the
    /// default (the bundled one among them) were trained on the symmetric Huber's meshes.
    #[default]
    Robust,
    /// The original code's linear solver ([`InitConfig::original`]: squared inverse-depth residuals and a
    /// squared Laplacian), the initial mesh the paper's refiners start from.
    Original,
}

impl Initialiser {
    /// The initialiser's options.
    pub fn config(self) -> InitConfig {
        match self {
            Initialiser::Robust => InitConfig::default(),
            Initialiser::Original => InitConfig::original(),
        }
    }

    /// Short name (`robust`, `original`).
    pub fn name(self) -> &'static str {
        match self {
            Initialiser::Robust => "robust",
            Initialiser::Original => "original",
        }
    }
}

impl std::str::FromStr for Initialiser {
    type Err = RefineError;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "robust" => Ok(Initialiser::Robust),
            "original" => Ok(Initialiser::Original),
            _ => Err(RefineError::bad("initialiser", s, "one of robust, original")),
        }
    }
}

/// How the inputs are normalised so that one model serves any altitude and image size.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Rendered depth channel = `rd_gain` * (rho / d - 1), d = the initial mesh's mean vertex depth;
    /// 0 where the initial mesh covers no pixel. Relative depth, so altitude drops out.
    pub rd_gain: f64,
    /// EDT channel = min(EDT_px * (edt_reference_px / image width) / edt_divisor, edt_clamp): the
    /// original code's EDT / 20 clamped to [0, 2] at 512 px, scaled with the image width.
    pub edt_divisor: f64,
    /// Image width at which `edt_divisor` holds.
    pub edt_reference_px: f64,
    /// Upper clamp of the EDT channel.
    pub edt_clamp: f64,
    /// Gain of the sparse residuals ([`ExtraInputs::sparse_residual`], [`ExtraInputs::vertex_residuals`]):
    /// 20, so a mesh 5 % off a measurement reads 1.
    #[serde(default = "default_residual_gain")]
    pub residual_gain: f64,
    /// Clamp of the scaled residuals (outliers read as at most this far).
    #[serde(default = "default_residual_clamp")]
    pub residual_clamp: f64,
    /// Gain of the luminance gradients ([`ExtraInputs::image_gradients`]).
    #[serde(default = "default_gradient_gain")]
    pub gradient_gain: f64,
}

fn default_residual_gain() -> f64 {
    20.0
}

fn default_residual_clamp() -> f64 {
    2.0
}

fn default_gradient_gain() -> f64 {
    4.0
}

impl Default for Normalisation {
    fn default() -> Self {
        Self {
            rd_gain: 10.0,
            edt_divisor: 20.0,
            edt_reference_px: 512.0,
            edt_clamp: 2.0,
            residual_gain: default_residual_gain(),
            residual_clamp: default_residual_clamp(),
            gradient_gain: default_gradient_gain(),
        }
    }
}

/// Inputs beyond the paper's three variants, each one that a model trained on generated keyframes can
/// still read on a real one (all off in older checkpoints: their output does not change).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtraInputs {
    /// A backbone channel of the sparse residuals: at each backbone cell holding sparse depths, the mean of
    /// `residual_gain * (d / z_s - d / rho)` (rho = the initial mesh's depth at the point's pixel, d the
    /// keyframe's scale: how far the mesh is from the measurement, in relative inverse depth), clamped to
    /// [-`residual_clamp`, `residual_clamp`]; 0 where a cell has none.
    #[serde(default)]
    pub sparse_residual: bool,
    /// Per-vertex features appended to every graph convolution's input: the median and the mean absolute
    /// sparse residual (scaled and clamped as the channel) over the sparse depths within two grid cells of
    /// the vertex, and log(1 + their count) / log(11): where the mesh disagrees with the measurements and
    /// how much evidence there is.
    #[serde(default)]
    pub vertex_residuals: bool,
    /// Two backbone channels: the horizontal and vertical Sobel gradients of the image's luminance (in
    /// [0, 1] units, times `gradient_gain`): edges that survive changes of colour and exposure.
    #[serde(default)]
    pub image_gradients: bool,
}

impl ExtraInputs {
    /// Backbone channels they add.
    pub fn image_channels(&self) -> i64 {
        i64::from(self.sparse_residual) + 2 * i64::from(self.image_gradients)
    }

    /// Per-vertex features they add.
    pub fn vertex_features(&self) -> i64 {
        if self.vertex_residuals { VERTEX_RESIDUAL_FEATURES } else { 0 }
    }

    /// All of them.
    pub fn all() -> Self {
        Self { sparse_residual: true, vertex_residuals: true, image_gradients: true }
    }

    /// A short name for run folders and tables (`none`, or the parts joined by `+`).
    pub fn name(&self) -> String {
        let parts: Vec<&str> = [(self.sparse_residual, "residual"), (self.vertex_residuals, "vertex-residuals"), (self.image_gradients, "gradients")]
            .iter()
            .filter(|p| p.0)
            .map(|p| p.1)
            .collect();
        if parts.is_empty() { "none".into() } else { parts.join("+") }
    }
}

impl std::str::FromStr for ExtraInputs {
    type Err = RefineError;
    /// `none`, `all`, or a comma- or plus-separated list of `residual`, `vertex-residuals`, `gradients`.
    fn from_str(s: &str) -> Result<Self> {
        let mut x = Self::default();
        for part in s.split([',', '+']).map(str::trim).filter(|p| !p.is_empty()) {
            match part.to_ascii_lowercase().as_str() {
                "none" => {}
                "all" => x = Self::all(),
                "residual" | "sparse-residual" => x.sparse_residual = true,
                "vertex-residuals" | "vertex" => x.vertex_residuals = true,
                "gradients" | "image-gradients" => x.image_gradients = true,
                _ => return Err(RefineError::bad("inputs", part, "none, all, or residual, vertex-residuals, gradients")),
            }
        }
        Ok(x)
    }
}

/// Features per vertex of [`ExtraInputs::vertex_residuals`].
pub const VERTEX_RESIDUAL_FEATURES: i64 = 3;

/// Every shape of the refiner.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Input images.
    pub channels: Channels,
    /// Grid vertices per side (32 = the paper's 1024 vertices).
    pub grid: usize,
    /// Side of the square image the backbone sees (the keyframe is resampled to it); 512 is the paper's,
    /// smaller sides trade detail for speed on a CPU.
    pub backbone_px: i64,
    /// Hidden width of the graph convolutions (paper: 64).
    pub hidden: i64,
    /// Refinement stages (paper: 3).
    pub stages: usize,
    /// Graph convolutions per stage (paper: 3).
    pub gconvs_per_stage: usize,

    /// Input normalisation.
    pub normalisation: Normalisation,
    /// How a stage moves the vertices (absent in older checkpoints: the paper's 3-D offsets).
    #[serde(default)]
    pub offsets: Offsets,
    /// The initialiser of the meshes it refines (absent in older checkpoints: the robust default).
    #[serde(default)]
    pub initialiser: Initialiser,
    /// Inputs beyond the paper's (absent in older checkpoints: none).
    #[serde(default)]
    pub extra: ExtraInputs,
}

impl ModelConfig {
    /// The paper's model: RGB+RD+EDT, 1024 vertices, 512 px backbone input, 3 stages of 3 graph
    /// convolutions of width 64.
    pub fn paper() -> Self {
        Self {
            channels: Channels::RgbRdEdt,
            grid: 32,
            backbone_px: 512,
            hidden: 64,
            stages: 3,
            gconvs_per_stage: 3,
            normalisation: Normalisation::default(),
            offsets: Offsets::Free3d,
            initialiser: Initialiser::Robust,
            extra: ExtraInputs::default(),
        }
    }

    /// The CPU model: the paper's, with the backbone input reduced to 128 px (a quarter of the
    /// paper's side; at 32 x 32 vertices the first feature map still has one cell per vertex) and the
    /// offsets along the camera rays. On `train-cpu` free 3-D offsets lowered the validation l2 as much
    /// but sent l3 up to 1.7x the initial mesh's (vertices sliding sideways); along the rays both fell
    /// (docs/MODEL.md).
    pub fn cpu() -> Self {
        Self { backbone_px: 128, offsets: Offsets::AlongRay, ..Self::paper() }
    }

    /// The transfer model: the CPU model's along-ray offsets with a 256 px backbone input (the default
    /// for new training presets; 512 px stays the paper's) and every extra input.
    pub fn transfer() -> Self {
        Self { backbone_px: 256, extra: ExtraInputs::all(), ..Self::cpu() }
    }

    /// Backbone input channels: the variant's and the extra inputs'.
    pub fn image_channels(&self) -> i64 {
        self.channels.count() + self.extra.image_channels()
    }

    /// Number of grid vertices.
    pub fn vertices(&self) -> usize {
        self.grid * self.grid
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        if self.grid < 2 || self.grid > 512 {
            return Err(RefineError::bad("grid", self.grid, "must lie in 2..=512"));
        }
        if self.backbone_px < 32 || self.backbone_px > 4096 || self.backbone_px % 32 != 0 {
            return Err(RefineError::bad("backbone_px", self.backbone_px, "must be a multiple of 32 in 32..=4096"));
        }
        if self.hidden < 1 || self.hidden > 4096 {
            return Err(RefineError::bad("hidden", self.hidden, "must lie in 1..=4096"));
        }
        if self.stages < 1 || self.stages > 16 {
            return Err(RefineError::bad("stages", self.stages, "must lie in 1..=16"));
        }
        if self.gconvs_per_stage < 1 || self.gconvs_per_stage > 16 {
            return Err(RefineError::bad("gconvs_per_stage", self.gconvs_per_stage, "must lie in 1..=16"));
        }
        let n = &self.normalisation;
        for (name, v) in [
            ("rd_gain", n.rd_gain),
            ("edt_divisor", n.edt_divisor),
            ("edt_reference_px", n.edt_reference_px),
            ("edt_clamp", n.edt_clamp),
            ("residual_gain", n.residual_gain),
            ("residual_clamp", n.residual_clamp),
            ("gradient_gain", n.gradient_gain),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RefineError::bad(name, v, "must be finite and > 0"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_parse_and_count() {
        assert_eq!("rgb+rd+edt".parse::<Channels>().unwrap(), Channels::RgbRdEdt);
        assert_eq!("RGB-RD".parse::<Channels>().unwrap(), Channels::RgbRd);
        assert_eq!(Channels::Rgb.count(), 3);
        assert!("depth".parse::<Channels>().is_err());
    }

    #[test]
    fn config_round_trips_through_json_and_validates() {
        let c = ModelConfig::cpu();
        let text = serde_json::to_string(&c).unwrap();
        assert!(text.contains("\"channels\":\"rgb-rd-edt\""), "{text}");
        let back: ModelConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, c);
        c.validate().unwrap();
        assert!(ModelConfig { backbone_px: 100, ..c }.validate().is_err());
        assert!(ModelConfig { grid: 1, ..c }.validate().is_err());
    }

    /// A config written before the extra inputs existed reads as none of them, with the default gains.
    #[test]
    fn older_configs_read_without_extra_inputs() {
        let old = r#"{"channels":"rgb-rd-edt","grid":32,"backbone_px":128,"hidden":64,"stages":3,"gconvs_per_stage":3,
            "normalisation":{"rd_gain":10.0,"edt_divisor":20.0,"edt_reference_px":512.0,"edt_clamp":2.0},
            "offsets":"along-ray","initialiser":"robust"}"#;
        let c: ModelConfig = serde_json::from_str(old).unwrap();
        assert_eq!(c, ModelConfig::cpu());
        assert_eq!(c.image_channels(), 5);
        let t = ModelConfig::transfer();
        assert_eq!((t.backbone_px, t.image_channels(), t.extra.vertex_features()), (256, 8, 3));
        assert_eq!("residual+gradients".parse::<ExtraInputs>().unwrap().name(), "residual+gradients");
        assert_eq!("all".parse::<ExtraInputs>().unwrap(), ExtraInputs::all());
        assert_eq!("none".parse::<ExtraInputs>().unwrap(), ExtraInputs::default());
        assert!("depth".parse::<ExtraInputs>().is_err());
    }
}
