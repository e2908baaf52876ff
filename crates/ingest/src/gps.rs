//! GPS positions from the EXIF of drone images (through `kamadak-exif`). The GPS IFD tags read
//! (EXIF 2.3, CIPA DC-008): `GPSLatitudeRef` ("N" / "S") and `GPSLatitude` (degrees, minutes, seconds as
//! three rationals), `GPSLongitudeRef` ("E" / "W") and `GPSLongitude`, `GPSAltitudeRef` (0 above, 1
//! below the reference) and `GPSAltitude` (metres, one rational). Drones write the altitude above mean
//! sea level or the ellipsoid depending on the maker; it is taken as it is.

use std::path::Path;

use exif::{In, Tag, Value};

use crate::{IngestError, Result};

/// One image's GPS fix.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct GpsFix {
    /// Latitude, degrees north.
    pub lat_deg: f64,
    /// Longitude, degrees east.
    pub lon_deg: f64,
    /// Altitude, metres (0 when the image has none).
    pub alt_m: f64,
}

/// The GPS fix of an image file; `Ok(None)` when the file has no EXIF or no GPS latitude and longitude.
pub fn read_gps(path: &Path) -> Result<Option<GpsFix>> {
    let file = std::fs::File::open(path).map_err(|e| IngestError::io(path, e))?;
    let exif = match exif::Reader::new().read_from_container(&mut std::io::BufReader::new(file)) {
        Ok(e) => e,
        Err(exif::Error::NotFound(_)) => return Ok(None),
        Err(exif::Error::Io(e)) => return Err(IngestError::io(path, e)),
        Err(e) => return Err(IngestError::Image { path: path.to_path_buf(), message: format!("unreadable EXIF: {e}") }),
    };
    let rationals = |tag: Tag| -> Option<Vec<f64>> {
        match &exif.get_field(tag, In::PRIMARY)?.value {
            Value::Rational(v) => Some(v.iter().map(|r| r.to_f64()).collect()),
            _ => None,
        }
    };
    let reference = |tag: Tag| -> Option<u8> {
        match &exif.get_field(tag, In::PRIMARY)?.value {
            Value::Ascii(v) => v.first().and_then(|s| s.first()).copied(),
            _ => None,
        }
    };
    let dms = |v: Vec<f64>| -> Option<f64> {
        let d = v.first().copied()? + v.get(1).copied().unwrap_or(0.0) / 60.0 + v.get(2).copied().unwrap_or(0.0) / 3600.0;
        d.is_finite().then_some(d)
    };
    let (Some(lat), Some(lon)) = (rationals(Tag::GPSLatitude).and_then(dms), rationals(Tag::GPSLongitude).and_then(dms)) else {
        return Ok(None);
    };
    let lat_deg = if reference(Tag::GPSLatitudeRef) == Some(b'S') { -lat } else { lat };
    let lon_deg = if reference(Tag::GPSLongitudeRef) == Some(b'W') { -lon } else { lon };
    if !(-90.0..=90.0).contains(&lat_deg) || !(-180.0..=180.0).contains(&lon_deg) {
        return Err(IngestError::BadCoordinate { lat_deg, lon_deg, rule: "EXIF GPS position outside the globe" });
    }
    let below = match exif.get_field(Tag::GPSAltitudeRef, In::PRIMARY).map(|f| &f.value) {
        Some(Value::Byte(v)) => v.first() == Some(&1),
        _ => false,
    };
    let alt = rationals(Tag::GPSAltitude).and_then(|v| v.first().copied()).filter(|a| a.is_finite()).unwrap_or(0.0);
    Ok(Some(GpsFix { lat_deg, lon_deg, alt_m: if below { -alt } else { alt } }))
}
