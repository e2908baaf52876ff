//! WGS 84 latitude / longitude to UTM and back: the transverse Mercator projection by Krüger's series
//! in the third flattening n to sixth order (Karney 2011, "Transverse Mercator with an accuracy of a few
//! nanometers", eqs. 7-11 and 35-36), which is accurate to well under a millimetre within the UTM
//! zones; zone rules with the Norway and Svalbard exceptions; the EPSG code of a zone (326zz north,
//! 327zz south).

use crate::{IngestError, Result};

/// WGS 84 semi-major axis, metres.
const A: f64 = 6_378_137.0;
/// WGS 84 flattening.
const F: f64 = 1.0 / 298.257_223_563;
/// UTM scale on the central meridian.
const K0: f64 = 0.9996;
/// UTM false easting, metres.
const FALSE_EASTING: f64 = 500_000.0;
/// UTM false northing of the southern hemisphere, metres.
const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;

/// A UTM zone: number 1-60 and hemisphere.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct UtmZone {
    /// Zone number, 1-60.
    pub number: u8,
    /// Northern hemisphere (false northing 0) or southern (10 000 km).
    pub north: bool,
}

impl UtmZone {
    /// The zone that contains (lat, lon), with the Norway (32V) and Svalbard (31X-37X) exceptions.
    /// UTM covers latitudes -80 to 84 degrees.
    pub fn of(lat_deg: f64, lon_deg: f64) -> Result<Self> {
        check(lat_deg, lon_deg)?;
        let lon = (lon_deg + 180.0).rem_euclid(360.0) - 180.0;
        let mut number = (((lon + 180.0) / 6.0).floor() as i32 + 1).clamp(1, 60) as u8;
        if (56.0..64.0).contains(&lat_deg) && (3.0..12.0).contains(&lon) {
            number = 32;
        }
        if (72.0..=84.0).contains(&lat_deg) && (0.0..42.0).contains(&lon) {
            number = match lon {
                l if l < 9.0 => 31,
                l if l < 21.0 => 33,
                l if l < 33.0 => 35,
                _ => 37,
            };
        }
        Ok(Self { number, north: lat_deg >= 0.0 })
    }

    /// The zone's EPSG code: 32600 + zone north, 32700 + zone south (WGS 84 / UTM).
    pub fn epsg(&self) -> u16 {
        if self.north { 32600 + self.number as u16 } else { 32700 + self.number as u16 }
    }

    /// The zone of a UTM / WGS 84 EPSG code (326zz north, 327zz south), `None` for any other code.
    pub fn from_epsg(code: u16) -> Option<Self> {
        let (north, number) = match code {
            32601..=32660 => (true, code - 32600),
            32701..=32760 => (false, code - 32700),
            _ => return None,
        };
        Some(Self { number: number as u8, north })
    }

    /// The zone's central meridian, degrees.
    pub fn central_meridian_deg(&self) -> f64 {
        6.0 * self.number as f64 - 183.0
    }
}

fn check(lat_deg: f64, lon_deg: f64) -> Result<()> {
    if !(lat_deg.is_finite() && lon_deg.is_finite()) {
        return Err(IngestError::BadCoordinate { lat_deg, lon_deg, rule: "must be finite numbers" });
    }
    if !(-80.0..=84.0).contains(&lat_deg) {
        return Err(IngestError::BadCoordinate { lat_deg, lon_deg, rule: "UTM covers latitudes -80 to 84 degrees (polar regions use UPS)" });
    }
    Ok(())
}

struct Series {
    /// Rectifying radius A = a / (1 + n) (1 + n^2/4 + n^4/64 + n^6/256).
    rect: f64,
    alpha: [f64; 6],
    beta: [f64; 6],
    e: f64,
}

fn series() -> Series {
    let n = F / (2.0 - F);
    let (n2, n3, n4, n5, n6) = (n * n, n.powi(3), n.powi(4), n.powi(5), n.powi(6));
    Series {
        rect: A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0),
        alpha: [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0 + 7891.0 * n6 / 37800.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0 - 1983433.0 * n6 / 1935360.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0 + 15061.0 * n5 / 26880.0 + 167603.0 * n6 / 181440.0,
            49561.0 * n4 / 161280.0 - 179.0 * n5 / 168.0 + 6601661.0 * n6 / 7257600.0,
            34729.0 * n5 / 80640.0 - 3418889.0 * n6 / 1995840.0,
            212378941.0 * n6 / 319334400.0,
        ],
        beta: [
            n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0 + 96199.0 * n6 / 604800.0,
            n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0 - 1118711.0 * n6 / 3870720.0,
            17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
            4397.0 * n4 / 161280.0 - 11.0 * n5 / 504.0 - 830251.0 * n6 / 7257600.0,
            4583.0 * n5 / 161280.0 - 108847.0 * n6 / 3991680.0,
            20648693.0 * n6 / 638668800.0,
        ],
        e: (F * (2.0 - F)).sqrt(),
    }
}

/// (easting, northing) in metres of (lat, lon) in the given zone (any zone may be asked for, so a
/// flight that crosses a zone border stays in one frame).
pub fn to_utm(lat_deg: f64, lon_deg: f64, zone: UtmZone) -> Result<(f64, f64)> {
    check(lat_deg, lon_deg)?;
    let s = series();
    let phi = lat_deg.to_radians();
    let lambda = ((lon_deg - zone.central_meridian_deg() + 180.0).rem_euclid(360.0) - 180.0).to_radians();
    if lambda.abs() > 40f64.to_radians() {
        return Err(IngestError::BadCoordinate { lat_deg, lon_deg, rule: "more than 40 degrees of longitude from the zone's central meridian" });
    }
    // Conformal latitude: t = sinh(atanh(sin phi) - e atanh(e sin phi)).
    let sp = phi.sin();
    let t = (sp.atanh() - s.e * (s.e * sp).atanh()).sinh();
    let xi_p = t.atan2(lambda.cos());
    let eta_p = (lambda.sin() / (1.0 + t * t).sqrt()).atanh();
    let (mut xi, mut eta) = (xi_p, eta_p);
    for (j, a) in s.alpha.iter().enumerate() {
        let k = 2.0 * (j + 1) as f64;
        xi += a * (k * xi_p).sin() * (k * eta_p).cosh();
        eta += a * (k * xi_p).cos() * (k * eta_p).sinh();
    }
    let easting = FALSE_EASTING + K0 * s.rect * eta;
    let northing = K0 * s.rect * xi + if zone.north { 0.0 } else { FALSE_NORTHING_SOUTH };
    Ok((easting, northing))
}

/// (lat, lon) in degrees of a UTM position in `zone` (the inverse of [`to_utm`]).
pub fn from_utm(easting: f64, northing: f64, zone: UtmZone) -> (f64, f64) {
    let s = series();
    let xi = (northing - if zone.north { 0.0 } else { FALSE_NORTHING_SOUTH }) / (K0 * s.rect);
    let eta = (easting - FALSE_EASTING) / (K0 * s.rect);
    let (mut xi_p, mut eta_p) = (xi, eta);
    for (j, b) in s.beta.iter().enumerate() {
        let k = 2.0 * (j + 1) as f64;
        xi_p -= b * (k * xi).sin() * (k * eta).cosh();
        eta_p -= b * (k * xi).cos() * (k * eta).sinh();
    }
    let tau_p = xi_p.sin() / (eta_p.sinh().powi(2) + xi_p.cos().powi(2)).sqrt();
    let lambda = eta_p.sinh().atan2(xi_p.cos());
    // tan(phi) from the conformal tan(phi') by Newton's method (Karney 2011, eqs. 19-21).
    let e2 = s.e * s.e;
    let mut tau = tau_p;
    for _ in 0..8 {
        let sigma = (s.e * (s.e * tau / (1.0 + tau * tau).sqrt()).atanh()).sinh();
        let tau_i = tau * (1.0 + sigma * sigma).sqrt() - sigma * (1.0 + tau * tau).sqrt();
        let d = (tau_p - tau_i) * (1.0 + (1.0 - e2) * tau * tau) / ((1.0 - e2) * (1.0 + tau_i * tau_i).sqrt() * (1.0 + tau * tau).sqrt());
        tau += d;
        if d.abs() < 1e-15 {
            break;
        }
    }
    (tau.atan().to_degrees(), zone.central_meridian_deg() + lambda.to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zones_and_epsg_codes() {
        assert_eq!(UtmZone::of(48.0, 11.5).unwrap().epsg(), 32632); // Munich
        assert_eq!(UtmZone::of(-33.9, 18.4).unwrap().epsg(), 32734); // Cape Town
        assert_eq!(UtmZone::of(60.4, 5.3).unwrap().number, 32); // Bergen, the Norway exception
        assert_eq!(UtmZone::of(78.2, 15.6).unwrap().number, 33); // Longyearbyen, Svalbard
        assert_eq!(UtmZone::of(0.0, 179.99).unwrap().number, 60);
        assert_eq!(UtmZone::of(0.0, -180.0).unwrap().number, 1);
        assert!(UtmZone::of(85.0, 0.0).unwrap_err().to_string().contains("UPS"));
        // The codes read back as their zones, and only UTM / WGS 84 codes do.
        for number in 1..=60u8 {
            for north in [true, false] {
                let z = UtmZone { number, north };
                assert_eq!(UtmZone::from_epsg(z.epsg()), Some(z));
            }
        }
        for code in [4326, 32600, 32661, 32700, 32761, 25832] {
            assert_eq!(UtmZone::from_epsg(code), None, "{code}");
        }
    }

    #[test]
    fn central_meridian_and_equator_are_exact() {
        let z = UtmZone { number: 31, north: true };
        let (e, n) = to_utm(0.0, 3.0, z).unwrap();
        assert!((e - 500_000.0).abs() < 1e-9 && n.abs() < 1e-9);
        // On the central meridian the northing is k0 times the meridian arc: 0.9996 * 10 001 965.729 m
        // to the pole; at 45 degrees the arc is 4 984 944.378 m (WGS 84).
        let (e, n) = to_utm(45.0, 3.0, z).unwrap();
        assert!((e - 500_000.0).abs() < 1e-9);
        assert!((n - 0.9996 * 4_984_944.378).abs() < 0.01, "{n}");
    }

    #[test]
    fn inverse_returns_the_coordinates() {
        for &(lat, lon) in &[(48.137, 11.575), (-33.92, 18.42), (60.39, 5.32), (1.29, 103.85), (-54.8, -68.3), (70.0, 25.0)] {
            let z = UtmZone::of(lat, lon).unwrap();
            let (e, n) = to_utm(lat, lon, z).unwrap();
            let (la, lo) = from_utm(e, n, z);
            assert!((la - lat).abs() < 1e-10 && (lo - lon).abs() < 1e-10, "{lat} {lon} -> {e} {n} -> {la} {lo}");
        }
    }
}
