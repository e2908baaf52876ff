//! Appearance families: how a capture looks, apart from what the world is. A family fixes the ranges of
//! the sun (elevation), the share of skylight (how dark cast shadows are), the season of the vegetation,
//! haze, ambient occlusion and the camera's colour response; a sequence draws its own [`Appearance`]
//! from its family with its world seed.
//!
//! Families exist so that a dataset can hold some of them out of training entirely (the cross-domain
//! split): a refiner validated on families and a world kind it never saw is judged the way real images
//! will judge it. Real aerial images (DESIGN.md "Real data") have 7-15 % dark pixels (cast shadows,
//! dark roofs), widely varying saturation (mean 0.20-0.41) and seasonally varying vegetation.

use terramesh_mesh::glam::DVec3;

use super::Lighting;
use crate::noise::{self, unit};

/// A family of capture conditions (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AppearanceFamily {
    /// Midsummer midday: high sun, short dark shadows, lush green, clear air, neutral camera.
    Summer,
    /// Spring morning: fresh yellow-green foliage, mid sun, light haze, slightly cool camera.
    Spring,
    /// Autumn: low sun and long shadows, orange-brown crowns, warm camera.
    Autumn,
    /// Dry Mediterranean summer: bleached grass, olive crowns, very high sun, high contrast.
    Dry,
    /// Overcast day: no direct sun to speak of (soft shadows), muted greens, low saturation.
    Overcast,
    /// Late winter: bare, grey-brown crowns, straw grass, low sun, hazy, cold camera.
    Winter,
}

impl AppearanceFamily {
    /// Every family, in a fixed order.
    pub const ALL: [AppearanceFamily; 6] = [
        AppearanceFamily::Summer,
        AppearanceFamily::Spring,
        AppearanceFamily::Autumn,
        AppearanceFamily::Dry,
        AppearanceFamily::Overcast,
        AppearanceFamily::Winter,
    ];

    /// Lower-case name.
    pub fn name(&self) -> &'static str {
        match self {
            AppearanceFamily::Summer => "summer",
            AppearanceFamily::Spring => "spring",
            AppearanceFamily::Autumn => "autumn",
            AppearanceFamily::Dry => "dry",
            AppearanceFamily::Overcast => "overcast",
            AppearanceFamily::Winter => "winter",
        }
    }

    /// Ranges a sequence of this family draws from.
    fn ranges(&self) -> FamilyRanges {
        use AppearanceFamily::*;
        // (sun elevation deg, skylight share, vegetation tint, vegetation saturation, haze, saturation,
        //  gamma, white balance (r, b) gains)
        match self {
            Summer => FamilyRanges { elevation: [50.0, 70.0], sky: [0.07, 0.12], tint: [1.0, 1.0, 1.0], veg_sat: [1.0, 1.15], haze: [0.0, 0.02], saturation: [1.1, 1.5], gamma: [0.95, 1.05], wb: [[0.98, 1.04], [0.96, 1.02]] },
            Spring => FamilyRanges { elevation: [35.0, 55.0], sky: [0.09, 0.15], tint: [1.12, 1.08, 0.7], veg_sat: [1.0, 1.25], haze: [0.01, 0.04], saturation: [1.0, 1.3], gamma: [0.95, 1.08], wb: [[0.94, 1.0], [1.0, 1.08]] },
            Autumn => FamilyRanges { elevation: [20.0, 35.0], sky: [0.08, 0.13], tint: [1.55, 0.95, 0.55], veg_sat: [0.9, 1.2], haze: [0.0, 0.03], saturation: [1.0, 1.3], gamma: [0.9, 1.05], wb: [[1.02, 1.1], [0.88, 0.96]] },
            Dry => FamilyRanges { elevation: [55.0, 70.0], sky: [0.06, 0.1], tint: [1.45, 1.2, 0.75], veg_sat: [0.55, 0.8], haze: [0.01, 0.04], saturation: [0.8, 1.1], gamma: [0.88, 1.0], wb: [[1.0, 1.06], [0.92, 0.98]] },
            Overcast => FamilyRanges { elevation: [30.0, 60.0], sky: [0.5, 0.8], tint: [0.95, 1.0, 0.95], veg_sat: [0.7, 0.9], haze: [0.02, 0.06], saturation: [0.7, 0.95], gamma: [1.0, 1.12], wb: [[0.95, 1.0], [1.0, 1.06]] },
            Winter => FamilyRanges { elevation: [20.0, 32.0], sky: [0.1, 0.16], tint: [1.35, 1.05, 0.85], veg_sat: [0.3, 0.5], haze: [0.02, 0.06], saturation: [0.6, 0.85], gamma: [0.95, 1.1], wb: [[0.92, 0.98], [1.04, 1.12]] },
        }
    }
}

impl AppearanceFamily {
    /// The family of data written before families existed (serde default).
    pub fn default_family() -> Self {
        AppearanceFamily::Summer
    }
}

impl std::str::FromStr for AppearanceFamily {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| format!("unknown appearance family {s:?} (one of {})", Self::ALL.map(|f| f.name()).join(", ")))
    }
}

struct FamilyRanges {
    elevation: [f64; 2],
    sky: [f64; 2],
    tint: [f64; 3],
    veg_sat: [f64; 2],
    haze: [f64; 2],
    saturation: [f64; 2],
    gamma: [f64; 2],
    wb: [[f64; 2]; 2],
}

/// One sequence's capture conditions, drawn from its family.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Appearance {
    /// The family it was drawn from.
    pub family: AppearanceFamily,
    /// Sun elevation above the horizon, degrees (20-70 over all families).
    pub sun_elevation_deg: f64,
    /// Sun azimuth, degrees counter-clockwise from world +x (any).
    pub sun_azimuth_deg: f64,
    /// Skylight irradiance as a share of the direct sun's: what a surface in cast shadow still gets
    /// (clear days 0.1-0.3, overcast well above).
    pub sky_share: f64,
    /// Per-channel multiplier applied to vegetation (green-dominant albedo), the season's colour.
    pub vegetation_tint: [f64; 3],
    /// Saturation multiplier of vegetation albedo.
    pub vegetation_saturation: f64,
    /// Share of aerial perspective: the image blends toward the haze colour by this much.
    pub haze: f64,
    /// Strength of ambient occlusion (skylight lost at wall bases and under crowns, 0-1).
    pub ambient_occlusion: f64,
    /// Camera response: saturation multiplier of the encoded image.
    pub saturation: f64,
    /// Camera response: tone-curve exponent applied before sRGB encoding (> 1 darkens mid-tones).
    pub gamma: f64,
    /// Camera response: white-balance gains of red and blue (green is 1).
    pub white_balance: [f64; 2],
}

impl Appearance {
    /// Draws a sequence's conditions from `family` with `seed`.
    pub fn draw(family: AppearanceFamily, seed: u64) -> Self {
        let r = family.ranges();
        let h = |k: u64| unit(noise::derive_seed(seed, 0xA99 + k));
        let lerp = |range: [f64; 2], t: f64| range[0] + (range[1] - range[0]) * t;
        Self {
            family,
            sun_elevation_deg: lerp(r.elevation, h(0)),
            sun_azimuth_deg: 360.0 * h(1),
            sky_share: lerp(r.sky, h(2)),
            vegetation_tint: r.tint.map(|c| c * (1.0 + 0.06 * (h(3) - 0.5))),
            vegetation_saturation: lerp(r.veg_sat, h(4)),
            haze: lerp(r.haze, h(5)),
            ambient_occlusion: 0.55 + 0.35 * h(6),
            saturation: lerp(r.saturation, h(7)),
            gamma: lerp(r.gamma, h(8)),
            white_balance: [lerp(r.wb[0], h(9)), lerp(r.wb[1], h(10))],
        }
    }

    /// The sun and sky these conditions give. The sum of direct and sky irradiance on a level surface
    /// is kept near one so that exposure stays comparable between families.
    pub fn lighting(&self) -> Lighting {
        let (el, az) = (self.sun_elevation_deg.to_radians(), self.sun_azimuth_deg.to_radians());
        let to_sun = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        // Direct irradiance on level ground is sun * sin(elevation); normalise it with the sky to ~1.1.
        let direct = 1.1 / (el.sin() + self.sky_share);
        let sky = direct * self.sky_share;
        Lighting { to_sun, sun: [1.04 * direct, 1.0 * direct, 0.93 * direct], sky: [0.86 * sky, 0.95 * sky, 1.15 * sky] }
    }

    /// The season applied to an albedo: green-dominant colours (grass, crowns, crops) take the
    /// vegetation tint and saturation in proportion to how green they are; others are unchanged.
    pub fn vegetation(&self, albedo: [f64; 3]) -> [f64; 3] {
        let [r, g, b] = albedo;
        let greenness = ((g - r.max(b)) / (g + 1e-6)).clamp(0.0, 1.0);
        let w = (greenness * 4.0).min(1.0);
        if w <= 0.0 {
            return albedo;
        }
        let grey = (r + g + b) / 3.0;
        let s = self.vegetation_saturation;
        let graded = [0, 1, 2].map(|i| ((grey + (albedo[i] - grey) * s) * self.vegetation_tint[i]).clamp(0.0, 1.0));
        [0, 1, 2].map(|i| albedo[i] + (graded[i] - albedo[i]) * w)
    }

    /// The camera's response applied to linear radiance: white balance, tone exponent, saturation and
    /// haze (toward a pale blue-grey), still linear.
    pub fn respond(&self, radiance: [f64; 3]) -> [f64; 3] {
        let [wr, wb] = self.white_balance;
        let c = [radiance[0] * wr, radiance[1], radiance[2] * wb].map(|v| v.max(0.0).powf(self.gamma));
        let luma = 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
        let c = c.map(|v| (luma + (v - luma) * self.saturation).max(0.0));
        let haze_colour = [0.62, 0.67, 0.74];
        [0, 1, 2].map(|i| c[i] + (haze_colour[i] - c[i]) * self.haze)
    }
}

impl Default for Appearance {
    /// The summer family's draw for seed 0.
    fn default() -> Self {
        Self::draw(AppearanceFamily::Summer, 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_stay_in_their_family_ranges_and_are_seeded() {
        for family in AppearanceFamily::ALL {
            let r = family.ranges();
            for seed in 0..50 {
                let a = Appearance::draw(family, seed);
                assert_eq!(a, Appearance::draw(family, seed));
                assert!((r.elevation[0]..=r.elevation[1]).contains(&a.sun_elevation_deg));
                assert!((20.0..=70.0).contains(&a.sun_elevation_deg));
                assert!((r.sky[0]..=r.sky[1]).contains(&a.sky_share));
                let l = a.lighting();
                assert!((l.to_sun.length() - 1.0).abs() < 1e-12);
                assert!((l.to_sun.z.asin().to_degrees() - a.sun_elevation_deg).abs() < 1e-9);
                // Direct plus sky irradiance on level ground is 1.1 (green channel).
                assert!((l.sun[1] * l.to_sun.z + l.sky[1] / 0.95 - 1.1).abs() < 1e-12);
            }
            assert_ne!(Appearance::draw(family, 1), Appearance::draw(family, 2));
            assert_eq!(family.name().parse::<AppearanceFamily>().unwrap(), family);
        }
        assert!("spring2".parse::<AppearanceFamily>().is_err());
    }

    #[test]
    fn vegetation_grade_changes_greens_only() {
        let a = Appearance::draw(AppearanceFamily::Autumn, 3);
        let grey = [0.3, 0.3, 0.3];
        assert_eq!(a.vegetation(grey), grey);
        let roof_red = [0.5, 0.2, 0.15];
        assert_eq!(a.vegetation(roof_red), roof_red);
        let leaf = [0.08, 0.2, 0.06];
        let autumn = a.vegetation(leaf);
        assert!(autumn[0] > leaf[0] * 1.3, "{autumn:?}");
        assert!(autumn.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn response_keeps_black_and_applies_haze() {
        let mut a = Appearance::draw(AppearanceFamily::Summer, 0);
        a.haze = 0.0;
        assert_eq!(a.respond([0.0; 3]), [0.0; 3]);
        a.haze = 1.0;
        assert_eq!(a.respond([0.2, 0.5, 0.1]), [0.62, 0.67, 0.74]);
    }
}
