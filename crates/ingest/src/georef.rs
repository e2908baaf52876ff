//! A reconstruction put where the flight was: the images' GPS fixes projected to the UTM zone of the
//! flight, the robust similarity from camera centres to them, and the reconstruction moved into a
//! local east-north-up frame whose origin is a round UTM position (so world coordinates stay small
//! enough for `f32` meshes while rasters carry the full UTM coordinates through the offset).

use std::collections::BTreeMap;

use terramesh_mesh::glam::DVec3;

use crate::align::{Alignment, RobustOptions, align_robust};
use crate::gps::GpsFix;
use crate::utm::{UtmZone, to_utm};
use crate::{IngestError, Reconstruction, Result};

/// Granularity of the local frame's origin, metres: UTM positions rounded down to whole kilometres.
pub const ORIGIN_GRID_M: f64 = 1000.0;

/// Where a georeferenced reconstruction lies.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Georeference {
    /// The UTM zone of the flight (that of the mean fix).
    pub zone: UtmZone,
    /// Its EPSG code (326zz / 327zz).
    pub epsg: u16,
    /// UTM (easting, northing) of the local frame's origin, metres: a world point (x, y, z) is at
    /// (x + origin[0], y + origin[1]) in the zone, at height z.
    pub origin_m: [f64; 2],
    /// The fitted similarity and its residuals (camera centre to GPS fix, metres).
    pub alignment: Alignment,
    /// Registered images with a fix / all registered images.
    pub images_with_gps: usize,
    /// Registered images.
    pub images: usize,
}

/// A local UTM frame shared by several flights: the zone their fixes are projected into and the
/// origin of the world frame in it, so that the flights' keyframes fuse into one map.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct UtmFrame {
    /// The zone (a flight beyond its boundary is projected into it all the same: transverse Mercator
    /// stays conformal there, its scale error about 0.1 % at the boundary on the equator and less
    /// at higher latitudes, growing slowly beyond it).
    pub zone: UtmZone,
    /// UTM (easting, northing) of the world origin, metres.
    pub origin_m: [f64; 2],
}

/// Aligns `rec` to the GPS fixes of its images (by image name) and returns it in the local UTM frame.
/// Needs fixes for at least three registered images whose centres are not on one line.
pub fn georeference(rec: &Reconstruction, fixes: &BTreeMap<String, GpsFix>, options: &RobustOptions) -> Result<(Reconstruction, Georeference)> {
    georeference_in(rec, fixes, options, None)
}

/// [`georeference`] into a given frame (another flight's, for one map of both) instead of the zone
/// of the mean fix and the round origin near it.
pub fn georeference_in(rec: &Reconstruction, fixes: &BTreeMap<String, GpsFix>, options: &RobustOptions, frame: Option<UtmFrame>) -> Result<(Reconstruction, Georeference)> {
    let registered = rec.registered();
    let pairs: Vec<(DVec3, GpsFix)> = registered
        .iter()
        .filter_map(|id| {
            let image = &rec.images[id];
            Some((image.centre()?, *fixes.get(&image.name)?))
        })
        .collect();
    if pairs.len() < 3 {
        return Err(IngestError::Alignment { reason: format!("{} of {} registered images have a GPS fix, at least 3 are needed", pairs.len(), registered.len()) });
    }
    let n = pairs.len() as f64;
    let lat = pairs.iter().map(|p| p.1.lat_deg).sum::<f64>() / n;
    // Mean longitude on the circle, so a flight across the antimeridian does not average to 0.
    let (s, c) = pairs.iter().fold((0.0, 0.0), |(s, c), p| (s + p.1.lon_deg.to_radians().sin(), c + p.1.lon_deg.to_radians().cos()));
    let lon = s.atan2(c).to_degrees();
    let zone = match frame {
        Some(f) => f.zone,
        None => UtmZone::of(lat, lon)?,
    };
    let mut utm = Vec::with_capacity(pairs.len());
    for (_, f) in &pairs {
        let (e, nn) = to_utm(f.lat_deg, f.lon_deg, zone)?;
        utm.push(DVec3::new(e, nn, f.alt_m));
    }
    let mean = utm.iter().copied().sum::<DVec3>() / n;
    let origin_m = match frame {
        Some(f) => f.origin_m,
        None => [(mean.x / ORIGIN_GRID_M).floor() * ORIGIN_GRID_M, (mean.y / ORIGIN_GRID_M).floor() * ORIGIN_GRID_M],
    };
    let dst: Vec<DVec3> = utm.iter().map(|p| DVec3::new(p.x - origin_m[0], p.y - origin_m[1], p.z)).collect();
    let src: Vec<DVec3> = pairs.iter().map(|p| p.0).collect();
    let alignment = align_robust(&src, &dst, options)?;
    let s = alignment.similarity;
    let moved = rec.transformed(s.scale, s.rotation, s.translation);
    Ok((moved, Georeference { zone, epsg: zone.epsg(), origin_m, alignment, images_with_gps: pairs.len(), images: registered.len() }))
}
