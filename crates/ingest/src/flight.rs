//! One call from a reconstruction (COLMAP or OpenSfM) and its image folder to a sequence in the
//! TerrainMesh layout that `terramesh map` reads: georeferenced by the images' EXIF GPS when they have
//! it (UTM zone, EPSG code, local frame at a round UTM origin), else levelled in the reconstruction's own
//! frame; `georef.json` beside the frames says which and how well.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use terramesh_data::image_io::DepthImage;
use terramesh_data::layout::{Sequence, frame_id};
use terramesh_mesh::glam::{DMat3, DQuat, DVec3};

use crate::align::RobustOptions;
use crate::georef::{Georeference, UtmFrame, georeference_in};
use crate::gps::{GpsFix, read_gps};
use crate::keyframes::{KeyframeOptions, depth_scale_for, keyframes, write_sequence};
use crate::{IngestError, Reconstruction, Result};

/// The name of the sidecar that records how a sequence's world frame was made.
pub const GEOREF_FILE: &str = "georef.json";

/// Where the reconstruction comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    /// A COLMAP model folder (`cameras`, `images`, `points3D`).
    Colmap(PathBuf),
    /// An OpenSfM / OpenDroneMap project folder.
    OpenSfm(PathBuf),
}

impl Source {
    /// Reads the reconstruction.
    pub fn read(&self) -> Result<Reconstruction> {
        match self {
            Self::Colmap(d) => crate::colmap::read_model(d),
            Self::OpenSfm(d) => crate::opensfm::read_opensfm(d),
        }
    }

    /// The folder named.
    pub fn path(&self) -> &Path {
        match self {
            Self::Colmap(d) | Self::OpenSfm(d) => d,
        }
    }
}

/// Which world frame the sequence gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CrsChoice {
    /// UTM from the images' GPS when at least three registered images have a fix, else local.
    Auto,
    /// The reconstruction's own frame, levelled (mean viewing direction straight down), in its units.
    Local,
}

/// Everything [`ingest_flight`] needs besides the paths.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightOptions {
    /// Keyframe making.
    pub keyframes: KeyframeOptions,
    /// World frame.
    pub crs: CrsChoice,
    /// Robust alignment.
    pub robust: RobustOptions,
    /// N of the `Pcds_N` folder the sparse depths go to.
    pub points: usize,
    /// The UTM frame to put the flight in (another flight's, to fuse both into one map); `None`: the
    /// zone of the flight's mean fix and a round origin near it. A flight that cannot be georeferenced
    /// is then an error instead of a local frame.
    pub frame: Option<UtmFrame>,
}

impl Default for FlightOptions {
    fn default() -> Self {
        Self { keyframes: KeyframeOptions::default(), crs: CrsChoice::Auto, robust: RobustOptions::default(), points: 1000, frame: None }
    }
}

/// `georef.json`: how the sequence's world frame relates to the Earth.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GeorefSidecar {
    /// `utm` (GPS-aligned, metres) or `local` (levelled reconstruction frame, its units).
    pub frame: String,
    /// EPSG code of the UTM zone, for `utm`.
    pub epsg: Option<u16>,
    /// UTM coordinates of the world origin, for `utm`.
    pub crs_origin_m: [f64; 2],
    /// RMS of the inlier camera centres' distances to their GPS fixes after alignment, metres.
    pub alignment_rms_m: Option<f64>,
    /// Largest inlier distance, metres.
    pub alignment_max_m: Option<f64>,
    /// Scale of the alignment (metres per model unit).
    pub alignment_scale: Option<f64>,
    /// Images whose fix the robust fit rejected.
    pub rejected_fixes: Vec<String>,
    /// Registered images with a GPS fix.
    pub images_with_gps: usize,
    /// Registered images.
    pub images: usize,
    /// Why the frame is local, when it is.
    pub note: Option<String>,
}

impl GeorefSidecar {
    /// Reads `dir/georef.json`; `Ok(None)` when there is none.
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(GEOREF_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| IngestError::io(&path, e))?;
        serde_json::from_str(&text).map(Some).map_err(|e| IngestError::parse(&path, e.line(), e.to_string()))
    }
}

/// What [`ingest_flight`] made.
#[derive(Clone, Debug, PartialEq)]
pub struct FlightReport {
    /// The sequence folder.
    pub sequence_dir: PathBuf,
    /// Its depth scale (also in `manifest.json` of the root).
    pub depth_scale: f64,
    /// Keyframes written.
    pub frames: usize,
    /// The georeferencing sidecar written.
    pub georef: GeorefSidecar,
}

/// The reconstruction turned so that its mean viewing direction points straight down (-z) and its
/// points' centroid is the origin: a nadir flight's DSM then has height along z, in the model's units.
pub fn level_local(rec: &Reconstruction) -> Reconstruction {
    let views: Vec<DVec3> = rec.images.values().filter_map(|i| i.world_from_camera).map(|p| p.rotation * DVec3::Z).collect();
    let mean = views.iter().copied().sum::<DVec3>();
    let rotation = if mean.length() > 1e-9 { DMat3::from_quat(DQuat::from_rotation_arc(mean.normalize(), -DVec3::Z)) } else { DMat3::IDENTITY };
    let centroid = if rec.points.is_empty() {
        DVec3::ZERO
    } else {
        rec.points.values().map(|p| rotation * p.xyz).sum::<DVec3>() / rec.points.len() as f64
    };
    rec.transformed(1.0, rotation, -centroid)
}

/// The GPS fixes of the registered images that have one, by image name.
pub fn read_fixes(rec: &Reconstruction, images_dir: &Path) -> Result<BTreeMap<String, GpsFix>> {
    let mut fixes = BTreeMap::new();
    for id in rec.registered() {
        let name = &rec.images[&id].name;
        if let Some(f) = read_gps(&images_dir.join(name))? {
            fixes.insert(name.clone(), f);
        }
    }
    Ok(fixes)
}

/// Reads `source`, georeferences it (see [`CrsChoice`]), makes its keyframes (undistorted images from
/// `images_dir`) and writes them as `root/flights/<name>/` with `georef.json`, empty dense depths
/// (`Depths/` all 0 = no data: a real flight has no ground truth) and `root/manifest.json`.
pub fn ingest_flight(source: &Source, images_dir: Option<&Path>, root: &Path, name: &str, options: &FlightOptions) -> Result<FlightReport> {
    let rec = source.read()?;
    let registered = rec.registered().len();
    let fixes = match (options.crs, images_dir) {
        (CrsChoice::Auto, Some(dir)) => read_fixes(&rec, dir)?,
        _ => BTreeMap::new(),
    };
    // A flight along one line leaves the roll about it free: no alignment, said in the note.
    let aligned = match (options.crs, fixes.len() >= 3) {
        (CrsChoice::Auto, true) => match georeference_in(&rec, &fixes, &options.robust, options.frame) {
            Ok(a) => Ok(a),
            Err(IngestError::Alignment { reason }) => Err(Some(reason)),
            Err(e) => return Err(e),
        },
        _ => Err(None),
    };
    let (world, georef) = if let Ok((moved, g)) = aligned {
        let g: Georeference = g;
        let moved: Reconstruction = moved;
        let rejected = rec
            .registered()
            .iter()
            .map(|id| rec.images[id].name.clone())
            .filter(|n| fixes.contains_key(n))
            .zip(&g.alignment.inliers)
            .filter(|(_, k)| !**k)
            .map(|(n, _)| n)
            .collect();
        let sidecar = GeorefSidecar {
            frame: "utm".into(),
            epsg: Some(g.epsg),
            crs_origin_m: g.origin_m,
            alignment_rms_m: Some(g.alignment.rms_m),
            alignment_max_m: Some(g.alignment.max_m),
            alignment_scale: Some(g.alignment.similarity.scale),
            rejected_fixes: rejected,
            images_with_gps: g.images_with_gps,
            images: g.images,
            note: None,
        };
        (moved, sidecar)
    } else {
        let failed = aligned.err().flatten();
        if options.frame.is_some() {
            let why = match (&failed, options.crs) {
                (Some(reason), _) => format!("its GPS alignment failed ({reason})"),
                (None, CrsChoice::Local) => "--crs local asks for its own frame".to_string(),
                (None, CrsChoice::Auto) => format!("{} of its {registered} registered images have EXIF GPS (3 needed)", fixes.len()),
            };
            return Err(IngestError::Alignment { reason: format!("{}: cannot be put into the other flights' UTM frame: {why}", source.path().display()) });
        }
        let note = match (options.crs, images_dir) {
            (CrsChoice::Local, _) => "local frame asked for (--crs local)".to_string(),
            _ if failed.is_some() => format!("GPS alignment failed ({}): mapped in the reconstruction's local frame", failed.unwrap_or_default()),
            (_, None) => "no images folder given, so no EXIF GPS: mapped in the reconstruction's local frame".to_string(),
            (_, Some(d)) => format!("{} of {registered} registered images in {} have EXIF GPS (3 needed): mapped in the reconstruction's local frame", fixes.len(), d.display()),
        };
        let sidecar = GeorefSidecar {
            frame: "local".into(),
            epsg: None,
            crs_origin_m: [0.0, 0.0],
            alignment_rms_m: None,
            alignment_max_m: None,
            alignment_scale: None,
            rejected_fixes: Vec::new(),
            images_with_gps: fixes.len(),
            images: registered,
            note: Some(note),
        };
        (level_local(&rec), sidecar)
    };
    let frames = keyframes(&world, source.path(), images_dir, &options.keyframes)?;
    let max_depth = frames.iter().flat_map(|k| k.sparse.points.iter().map(|p| p.depth_m)).fold(0.0, f64::max);
    if max_depth <= 0.0 {
        return Err(IngestError::Alignment { reason: format!("{}: no registered image observes a point that passes the filters (track >= {}, error <= {} px)", source.path().display(), options.keyframes.min_track_length, options.keyframes.max_error_px) });
    }
    let depth_scale = depth_scale_for(max_depth)?;
    let dir = write_sequence(&frames, root, "flights", name, options.points, depth_scale)?;
    let seq = Sequence::open(&dir, depth_scale)?;
    let finish = || -> Result<()> {
        for (i, k) in frames.iter().enumerate() {
            let zeros = DepthImage::new(k.camera.width, k.camera.height, vec![0.0; k.camera.width as usize * k.camera.height as usize])?;
            seq.write_depth(&frame_id(i), &zeros)?;
        }
        let path = dir.join(GEOREF_FILE);
        let text = serde_json::to_string_pretty(&georef).map_err(|e| IngestError::parse(&path, 0, e.to_string()))?;
        terramesh_data::image_io::write_file(&path, text.as_bytes())?;
        Ok(())
    };
    if let Err(e) = finish() {
        let _ = std::fs::remove_dir_all(&dir);
        return Err(e);
    }
    Ok(FlightReport { sequence_dir: dir, depth_scale, frames: frames.len(), georef })
}
