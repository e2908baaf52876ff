//! Configuration of the fast initialiser: weights of eq. (8), the robust loss, and the IRLS schedule.

use crate::{InitError, Result};

/// Penalty on the data residuals e_k (metres; see [`DataUnits`]).
///
/// All penalties are written in "squared-equivalent" form so that they can share one objective with a
/// squared term: with a residual scale sigma (metres; 1.4826 x the median absolute residual of the first
/// estimate of the same frame), L1 is 2 sigma |e| and Huber is e² inside its threshold and linear
/// beyond. Iteratively reweighted least squares (IRLS) minimises them by majorisation, so the objective
/// never increases from one iteration to the next. When both terms are L1-type (L1 or Huber with
/// [`SmoothnessNorm::L21`]) sigma only scales the objective; mixing one with a squared term makes sigma
/// set their balance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DataLoss {
    /// e²: the original linear solver; one solve, no iterations.
    Squared,
    /// |e| (2 sigma |e|, smoothed below `epsilon * sigma`): the paper's l2 is a mean absolute error (eq. (2)).
    L1,
    /// Huber with threshold `k * sigma`: quadratic for small residuals, linear for outliers.
    Huber {
        /// Threshold in units of the robust residual scale (1.345 is the classic 95%-efficiency choice).
        k: f64,
    },
    /// Huber with one threshold, `k * sigma`, for measurements nearer the camera than the mesh and a
    /// smaller one, `k_behind * sigma`, for measurements behind it. Real SfM puts 91 % of its gross
    /// outliers behind the surface (a point near a roof edge or crown takes the depth of the ground or
    /// wall behind it; DESIGN.md "Real data"), so a depth that says "further" is discounted sooner than
    /// one that says "nearer": roofs are not dragged towards the ground by their edges' points.
    /// Still convex (two quadratics meeting at zero, each continued by its tangent), so IRLS keeps
    /// majorising it.
    SkewedHuber {
        /// Threshold for measurements in front of the mesh (nearer the camera), in robust scales.
        k: f64,
        /// Threshold for measurements behind the mesh, in robust scales.
        k_behind: f64,
    },
}

impl DataLoss {
    /// The default loss's threshold in front of the mesh, also the skewed Huber's where none is given.
    pub const SKEWED_K: f64 = 0.5;
    /// `k_behind / k` of the default loss, also used where only `k` of a skewed Huber is given.
    pub const BEHIND_RATIO: f64 = 0.7;

    /// The skewed Huber with threshold `k` in front and `BEHIND_RATIO * k` behind.
    pub fn skewed_huber(k: f64) -> Self {
        Self::SkewedHuber { k, k_behind: Self::BEHIND_RATIO * k }
    }
}

/// Norm of the Laplacian term.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SmoothnessNorm {
    /// Sum of squared Laplacian rows (the original linear solver).
    Squared,
    /// The l2,1 norm of eq. (5): the sum of the rows' magnitudes, which tolerates creases and steps.
    L21,
}

/// Units of the data residual e_k.
///
/// The unknowns are vertex inverse depths w, and the rendered inverse depth at a measurement is linear
/// in them (b_k · w). A residual in inverse depth, b_k · w - 1/d_k, under-weights far points: the depth
/// error is about d_k² times the inverse-depth error (d(1/z) = -dz / z²).
///
/// Measured against ground truth (`examples/robust_accuracy.rs`): with plain least squares the depth
/// weighting is better (l2 3.19 m vs 3.41 m on the noisy benchmark), with the robust losses the
/// inverse-depth one is (1.83 m vs 1.92 m for L1 / l2,1): a gross outlier's wrong depth also sets its
/// d_k² weight, so depth weighting hands far outliers extra pull. Re-linearising at the first estimate's
/// rendered depth instead of d_k was measured too and did not beat either.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataUnits {
    /// e_k = z0² (b_k · w - 1/d_k) with one reference depth z0 (the median measurement): the original
    /// solver's weighting, expressed in metres.
    InverseDepth,
    /// e_k = d_k² (b_k · w - 1/d_k): the first-order depth error at each measurement, so the objective
    /// approximates eq. (8)'s depth error (exact to first order in the residual).
    Depth,
}

impl std::str::FromStr for DataLoss {
    type Err = InitError;

    /// `squared`, `l1`, `huber` (k = 1.345), `huber:K`, `skewed-huber` (the default's k = 0.5 and
    /// k_behind = 0.35), `skewed-huber:K` (k_behind = 0.7 K) or `skewed-huber:K,K_BEHIND`.
    fn from_str(s: &str) -> Result<Self> {
        let unknown = || InitError::UnknownName {
            what: "data loss",
            got: s.to_string(),
            expected: "squared, l1, huber, huber:K, skewed-huber, skewed-huber:K, skewed-huber:K,K_BEHIND",
        };
        let number = |x: &str| x.trim().parse::<f64>().map_err(|_| unknown());
        match s.to_ascii_lowercase().as_str() {
            "squared" | "l2" => Ok(Self::Squared),
            "l1" => Ok(Self::L1),
            "huber" => Ok(Self::Huber { k: 1.345 }),
            "skewed-huber" => Ok(Self::skewed_huber(Self::SKEWED_K)),
            other => {
                if let Some(k) = other.strip_prefix("huber:") {
                    return Ok(Self::Huber { k: number(k)? });
                }
                let rest = other.strip_prefix("skewed-huber:").ok_or_else(unknown)?;
                match rest.split_once(',') {
                    Some((k, behind)) => Ok(Self::SkewedHuber { k: number(k)?, k_behind: number(behind)? }),
                    None => Ok(Self::skewed_huber(number(rest)?)),
                }
            }
        }
    }
}

impl std::fmt::Display for DataLoss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Squared => write!(f, "squared"),
            Self::L1 => write!(f, "l1"),
            Self::Huber { k } => write!(f, "huber:{k}"),
            Self::SkewedHuber { k, k_behind } => write!(f, "skewed-huber:{k},{k_behind}"),
        }
    }
}

impl std::str::FromStr for SmoothnessNorm {
    type Err = InitError;

    /// `squared` or `l21`.
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "squared" | "l2" => Ok(Self::Squared),
            "l21" | "l2,1" => Ok(Self::L21),
            _ => Err(InitError::UnknownName { what: "smoothness norm", got: s.to_string(), expected: "squared, l21" }),
        }
    }
}

impl std::fmt::Display for SmoothnessNorm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Squared => "squared",
            Self::L21 => "l21",
        })
    }
}

impl std::str::FromStr for DataUnits {
    type Err = InitError;

    /// `inverse-depth` or `depth`.
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "inverse-depth" | "inverse_depth" => Ok(Self::InverseDepth),
            "depth" => Ok(Self::Depth),
            _ => {
                Err(InitError::UnknownName { what: "data units", got: s.to_string(), expected: "inverse-depth, depth" })
            }
        }
    }
}

impl std::fmt::Display for DataUnits {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::InverseDepth => "inverse-depth",
            Self::Depth => "depth",
        })
    }
}

/// Everything the fast initialiser needs besides the data: eq. (8)'s weights and the robust options.
///
/// The objective is, with e_k the data residuals (metres, [`DataUnits`]), q_i = z0² (G⁻¹ L w)_i the
/// degree-normalised Laplacian of the inverse depths in metres (the z component of eq. (5)'s
/// G⁻¹ L V, linearised at the reference depth z0), and lambda = (w_v / w2) m / n for m measurements and
/// n vertices (the original code's scaling, which makes sum |e| + lambda sum |q| = m / w2 times
/// w2 l2 + w_v l_V):
///
/// F(w) = sum_k rho(e_k) + sum_i phi(lambda q_i).
///
/// The x and y components of eq. (5)'s Laplacian are left out: they vanish inside a fronto-parallel grid
/// and would only pull the border vertices toward the camera. The inverse-depth Laplacian is zero for any
/// plane in the interior of the grid, so the regulariser prefers planes, not fronto-parallel surfaces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitConfig {
    /// Weight of the rendered-depth term l2 (eq. (8)); the paper uses 1.
    pub w2: f64,
    /// Weight of the Laplacian term l_V (eq. (8)); the paper uses 0.5.
    pub w_v: f64,
    /// Penalty on the data residuals.
    pub data_loss: DataLoss,
    /// Norm of the Laplacian term.
    pub smoothness: SmoothnessNorm,
    /// Units of the data residuals.
    pub units: DataUnits,
    /// IRLS reweighting iterations after the first solve; ignored when both terms are squared.
    pub max_iterations: usize,
    /// IRLS stops once an iteration lowers the objective by less than this fraction.
    pub tolerance: f64,
    /// L1 smoothing: residuals below `epsilon * sigma` are penalised quadratically (keeps the weights finite).
    pub epsilon: f64,
    /// With a robust data loss, weight the first solve by each measurement's disagreement with its
    /// neighbouring measurements instead of starting from the least-squares fit (which outliers distort).
    pub robust_start: bool,
}

impl Default for InitConfig {
    /// The configuration with the lowest l2 within the 2 ms budget (1024 vertices, 1000 points) on
    /// generated data whose SfM depths have the real SensatUrban statistics (docs/BENCHMARKS.md,
    /// "Choosing the initialiser's default" and "A skewed Huber"): a Huber data term with a threshold of
    /// half a robust sigma for depths nearer than the mesh and 0.35 sigma for depths behind it (where
    /// real SfM's outliers lie), the l2,1 Laplacian of eq. (5), inverse-depth units, started from
    /// neighbour-disagreement weights, two IRLS iterations. The symmetric Huber (k = 0.5) beat SD-tri's
    /// l2 by 12 % on the SensatUrban-like camera and 19 % on the WHU-like one; the skewed threshold is
    /// 2-4 % lower again on the cross-domain 512 px keyframes and 10-23 % on the 256 px splits, and the
    /// bundled refiner's meshes from it 0.6-3.5 % lower. A third iteration gains under 1 % and breaks the
    /// budget.
    fn default() -> Self {
        Self {
            w2: 1.0,
            w_v: 0.5,
            data_loss: DataLoss::skewed_huber(DataLoss::SKEWED_K),
            smoothness: SmoothnessNorm::L21,
            units: DataUnits::InverseDepth,
            max_iterations: 2,
            tolerance: 1e-3,
            epsilon: 1e-3,
            robust_start: true,
        }
    }
}

impl InitConfig {
    /// Plain least squares in depth units (the better units for a squared data term): one sparse
    /// Cholesky solve.
    pub fn least_squares() -> Self {
        Self {
            data_loss: DataLoss::Squared,
            smoothness: SmoothnessNorm::Squared,
            units: DataUnits::Depth,
            max_iterations: 0,
            ..Self::default()
        }
    }

    /// The original linear solver's system: squared inverse-depth residuals and a squared Laplacian.
    pub fn original() -> Self {
        Self { units: DataUnits::InverseDepth, ..Self::least_squares() }
    }

    /// Huber data term (threshold 1.345 robust scales) with a squared Laplacian.
    pub fn huber() -> Self {
        Self { data_loss: DataLoss::Huber { k: 1.345 }, smoothness: SmoothnessNorm::Squared, ..Self::default() }
    }

    /// Whether the configuration needs IRLS iterations (any non-squared term).
    pub fn is_robust(&self) -> bool {
        self.data_loss != DataLoss::Squared || self.smoothness != SmoothnessNorm::Squared
    }

    /// Checks every value against its rule.
    pub fn validate(&self) -> Result<()> {
        let positive = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(InitError::BadConfig { field, value, rule: "finite and > 0" })
            }
        };
        positive("w2", self.w2)?;
        if !(self.w_v.is_finite() && self.w_v > 0.0) {
            return Err(InitError::BadConfig {
                field: "w_v",
                value: self.w_v,
                rule: "finite and > 0 (the Laplacian term keeps the system positive definite)",
            });
        }
        match self.data_loss {
            DataLoss::Huber { k } => positive("data_loss.k", k)?,
            DataLoss::SkewedHuber { k, k_behind } => {
                positive("data_loss.k", k)?;
                positive("data_loss.k_behind", k_behind)?;
            }
            DataLoss::Squared | DataLoss::L1 => {}
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return Err(InitError::BadConfig { field: "tolerance", value: self.tolerance, rule: "finite and >= 0" });
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0 && self.epsilon < 1.0) {
            return Err(InitError::BadConfig { field: "epsilon", value: self.epsilon, rule: "in (0, 1)" });
        }
        Ok(())
    }
}
