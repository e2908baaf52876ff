//! The reconstruction methods and the initialiser's options, as plain data.

use terramesh_data::SparseDepthImage;
use terramesh_init::{DataLoss, DataUnits, DepthMeasurement, InitConfig, SmoothnessNorm};
use terramesh_mesh::Camera;

/// A reconstruction method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Method {
    /// The paper's baseline: Delaunay triangulation of the sparse pixels, lifted with their depths.
    Sdtri,
    /// The fast initialiser with the [`InitOptions`] given.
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
    /// Every method, in the order the CLI lists them.
    pub const ALL: [Method; 6] = [Method::Sdtri, Method::Init, Method::InitLs, Method::InitOriginal, Method::InitHuber, Method::Refine];

    /// Whether the method needs the keyframe's RGB image.
    pub fn needs_image(self) -> bool {
        self == Method::Refine
    }

    /// The method's name (`sdtri`, `init`, `init-ls`, `init-original`, `init-huber`, `refine`).
    pub fn name(self) -> &'static str {
        match self {
            Method::Sdtri => "sdtri",
            Method::Init => "init",
            Method::InitLs => "init-ls",
            Method::InitOriginal => "init-original",
            Method::InitHuber => "init-huber",
            Method::Refine => "refine",
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<_> = Method::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method `{s}`: expected one of {}", names.join(", "))
        })
    }
}

/// The penalty on the initialiser's depth residuals, without its threshold (see [`InitOptions::huber_k`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataLossKind {
    /// |e| (the paper's mean absolute error, by IRLS).
    L1,
    /// Huber, threshold [`InitOptions::huber_k`] or 1.345 robust scales.
    Huber,
    /// The default's skewed Huber: threshold [`InitOptions::huber_k`] (or 0.5) robust scales for depths
    /// nearer than the mesh, [`InitOptions::huber_k_behind`] (or 0.7 times the first) for depths behind it.
    SkewedHuber,
    /// e².
    Squared,
}

/// Options of the fast initialiser used by [`Method::Init`] (and [`Method::Sdtri`] / [`Method::Refine`]
/// where they apply; the `init-*` presets fix their own). `None` keeps [`InitConfig::default`]'s value.
#[derive(Clone, Debug, PartialEq)]
pub struct InitOptions {
    /// Grid vertices per side (24, 32, 45 give the paper's 576, 1024, 2025 vertices).
    pub grid: usize,
    /// Penalty on the depth residuals.
    pub data_loss: Option<DataLossKind>,
    /// Norm of the Laplacian term.
    pub smoothness: Option<SmoothnessNorm>,
    /// Weight of the Laplacian term l_V in eq. (7).
    pub w_laplacian: Option<f64>,
    /// IRLS reweighting iterations after the first solve.
    pub irls_iterations: Option<usize>,
    /// Huber threshold in robust residual scales (1.345 with `data_loss = Huber`, 0.5 with the skewed
    /// Huber, the default loss, when `None`); with the skewed Huber it is the threshold in front of the mesh.
    pub huber_k: Option<f64>,
    /// The skewed Huber's threshold for depths behind the mesh [default: 0.7 times `huber_k`'s, so 0.35].
    pub huber_k_behind: Option<f64>,
    /// Units of the data residual.
    pub units: Option<DataUnits>,
}

impl Default for InitOptions {
    fn default() -> Self {
        Self { grid: 32, data_loss: None, smoothness: None, w_laplacian: None, irls_iterations: None, huber_k: None, huber_k_behind: None, units: None }
    }
}

impl InitOptions {
    /// [`InitConfig::default`] with the options that were given.
    pub fn config(&self) -> InitConfig {
        let mut c = InitConfig::default();
        c.data_loss = match (self.data_loss, c.data_loss) {
            (Some(DataLossKind::L1), _) => DataLoss::L1,
            (Some(DataLossKind::Huber), _) => DataLoss::Huber { k: self.huber_k.unwrap_or(1.345) },
            (Some(DataLossKind::SkewedHuber), _) => self.skewed(DataLoss::SKEWED_K),
            (Some(DataLossKind::Squared), _) => DataLoss::Squared,
            // No loss given: the default's own, with the thresholds that were given.
            (None, DataLoss::Huber { k }) => DataLoss::Huber { k: self.huber_k.unwrap_or(k) },
            (None, DataLoss::SkewedHuber { k, .. }) => self.skewed(k),
            (None, other) => other,
        };
        if let Some(n) = self.smoothness {
            c.smoothness = n;
        }
        if let Some(u) = self.units {
            c.units = u;
        }
        if let Some(w) = self.w_laplacian {
            c.w_v = w;
        }
        if let Some(i) = self.irls_iterations {
            c.max_iterations = i;
        }
        c
    }

    /// The skewed Huber with the given thresholds, `k` (else `default_k`) in front and `k_behind` (else
    /// [`DataLoss::BEHIND_RATIO`] times the front's) behind.
    fn skewed(&self, default_k: f64) -> DataLoss {
        let k = self.huber_k.unwrap_or(default_k);
        match self.huber_k_behind {
            Some(k_behind) => DataLoss::SkewedHuber { k, k_behind },
            None => DataLoss::skewed_huber(k),
        }
    }
}

/// The pixel mask of the measurements (for the refiner's distance transform), row-major, the camera's size.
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

/// The measurements of a sparse depth image, at their pixel centres.
pub fn measurements(sparse: &SparseDepthImage) -> Vec<DepthMeasurement> {
    sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for m in Method::ALL {
            assert_eq!(m.to_string().parse::<Method>(), Ok(m));
        }
        assert_eq!("x".parse::<Method>().unwrap_err(), "unknown method `x`: expected one of sdtri, init, init-ls, init-original, init-huber, refine");
    }

    #[test]
    fn huber_k_applies_to_the_default_loss_and_to_huber() {
        let d = InitConfig::default();
        assert_eq!(InitOptions::default().config(), d);
        let k = InitOptions { huber_k: Some(0.7), ..InitOptions::default() }.config();
        assert_eq!(d.data_loss, DataLoss::SkewedHuber { k: 0.5, k_behind: 0.35 });
        assert_eq!(k.data_loss, DataLoss::SkewedHuber { k: 0.7, k_behind: 0.7 * 0.7 });
        let b = InitOptions { huber_k_behind: Some(0.2), ..InitOptions::default() }.config();
        assert_eq!(b.data_loss, DataLoss::SkewedHuber { k: 0.5, k_behind: 0.2 });
        let h = InitOptions { data_loss: Some(DataLossKind::Huber), ..InitOptions::default() }.config();
        assert_eq!(h.data_loss, DataLoss::Huber { k: 1.345 });
        let hk = InitOptions { data_loss: Some(DataLossKind::Huber), huber_k: Some(0.5), huber_k_behind: Some(0.2), ..InitOptions::default() }.config();
        assert_eq!(hk.data_loss, DataLoss::Huber { k: 0.5 });
        let s = InitOptions { data_loss: Some(DataLossKind::SkewedHuber), huber_k: Some(1.0), huber_k_behind: Some(0.4), ..InitOptions::default() }.config();
        assert_eq!(s.data_loss, DataLoss::SkewedHuber { k: 1.0, k_behind: 0.4 });
        let l1 = InitOptions { data_loss: Some(DataLossKind::L1), huber_k: Some(0.7), ..InitOptions::default() }.config();
        assert_eq!(l1.data_loss, DataLoss::L1);
        let o = InitOptions { w_laplacian: Some(2.0), irls_iterations: Some(3), smoothness: Some(SmoothnessNorm::Squared), units: Some(DataUnits::Depth), ..InitOptions::default() }.config();
        assert_eq!((o.w_v, o.max_iterations, o.smoothness, o.units), (2.0, 3, SmoothnessNorm::Squared, DataUnits::Depth));
    }

    #[test]
    fn mask_marks_the_measured_pixels() {
        let cam = Camera::new(4.0, 4.0, 2.0, 2.0, 4, 3).unwrap();
        let m = [DepthMeasurement::new(0.5, 0.5, 1.0), DepthMeasurement::new(3.5, 2.5, 1.0), DepthMeasurement::new(9.5, 0.5, 1.0)];
        let mask = measurement_mask(&m, &cam);
        assert_eq!(mask.iter().filter(|&&b| b).count(), 2);
        assert!(mask[0] && mask[2 * 4 + 3]);
    }
}
