//! OpenSfM / OpenDroneMap reconstructions: `reconstruction.json` (cameras, shots, points) and
//! `tracks.csv` (the observations), from an ODM project (`DIR/opensfm/`) or an OpenSfM dataset folder,
//! read into the same [`Reconstruction`] as a COLMAP model.
//!
//! Format (OpenSfM `docs/source/dataset.rst`, `opensfm/io.py`):
//! - `reconstruction.json` is a list of reconstructions; each has `cameras` (by id: `projection_type`,
//!   `width`, `height` and the model's parameters), `shots` (by image name: `camera`, `rotation` as an
//!   angle-axis vector and `translation`, with x_camera = R x_world + t) and `points` (by track id:
//!   `coordinates`, `color`). The largest reconstruction (most shots) is read.
//! - Camera parameters are normalised by size = max(width, height): pixel u = w / 2 + size * x_n
//!   (pixel centres at +0.5, as in COLMAP). `perspective` (`focal`, `k1`, `k2`) is COLMAP's RADIAL;
//!   `simple_radial` / `radial` / `brown` (`focal_x`, `focal_y`, `c_x`, `c_y`, `k1`[, `k2`][, `p1`,
//!   `p2`, `k3`]) map onto OPENCV or FULL_OPENCV. Fisheye and spherical cameras are not supported.
//! - `tracks.csv`: an optional `OPENSFM_TRACKS_VERSION_v1`/`_v2` header, then tab-separated
//!   `image track_id feature_id x y scale r g b [segmentation instance]`, x and y normalised as above.
//!
//! The per-point reprojection error COLMAP stores is computed here: the mean over the point's
//! observations in registered shots, in pixels.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use terramesh_mesh::Pose;
use terramesh_mesh::glam::{DMat3, DQuat, DVec2, DVec3};

use crate::reconstruction::{ModelCamera, ModelImage, Point2D, Point3D, Reconstruction};
use crate::{CameraModel, IngestError, Result};

/// Where the OpenSfM files of a project folder are: `DIR/opensfm/` (OpenDroneMap) or `DIR/` itself.
pub fn opensfm_dir(dir: &Path) -> Result<PathBuf> {
    for d in [dir.join("opensfm"), dir.to_path_buf()] {
        if d.join("reconstruction.json").is_file() {
            return Ok(d);
        }
    }
    if !dir.is_dir() {
        return Err(IngestError::io(dir, std::io::Error::new(std::io::ErrorKind::NotFound, "no such OpenSfM project folder")));
    }
    Err(IngestError::io(&dir.join("opensfm/reconstruction.json"), std::io::Error::new(std::io::ErrorKind::NotFound, "not an OpenSfM / OpenDroneMap project: no reconstruction.json")))
}

/// Reads an OpenSfM project (see the module documentation for the folders it looks in).
pub fn read_opensfm(dir: &Path) -> Result<Reconstruction> {
    let d = opensfm_dir(dir)?;
    let rec_path = d.join("reconstruction.json");
    let tracks_path = d.join("tracks.csv");
    let text = std::fs::read_to_string(&rec_path).map_err(|e| IngestError::io(&rec_path, e))?;
    let json: Value = serde_json::from_str(&text).map_err(|e| IngestError::parse(&rec_path, e.line(), e.to_string()))?;
    let list = json.as_array().ok_or_else(|| IngestError::parse(&rec_path, 1, "expected a list of reconstructions"))?;
    let shots_of = |r: &Value| r.get("shots").and_then(Value::as_object).map_or(0, |s| s.len());
    let Some(r) = list.iter().max_by_key(|r| shots_of(r)).filter(|r| shots_of(r) > 0) else {
        return Err(IngestError::NoRegisteredImages { path: rec_path });
    };
    if !tracks_path.is_file() {
        return Err(IngestError::io(&tracks_path, std::io::Error::new(std::io::ErrorKind::NotFound, "the observations (tracks.csv) are missing")));
    }
    let tracks = std::fs::read_to_string(&tracks_path).map_err(|e| IngestError::io(&tracks_path, e))?;
    let rec = convert(r, &tracks, &rec_path, &tracks_path)?;
    rec.validate(&d)?;
    Ok(rec)
}

/// A project from the text of its `reconstruction.json` and `tracks.csv` (the fuzzable entry point of
/// [`read_opensfm`]); `dir` names the files in errors.
pub fn parse_opensfm(reconstruction_json: &str, tracks_csv: &str, dir: &Path) -> Result<Reconstruction> {
    let rec_path = dir.join("reconstruction.json");
    let json: Value = serde_json::from_str(reconstruction_json).map_err(|e| IngestError::parse(&rec_path, e.line(), e.to_string()))?;
    let list = json.as_array().ok_or_else(|| IngestError::parse(&rec_path, 1, "expected a list of reconstructions"))?;
    let shots_of = |r: &Value| r.get("shots").and_then(Value::as_object).map_or(0, |s| s.len());
    let Some(r) = list.iter().max_by_key(|r| shots_of(r)).filter(|r| shots_of(r) > 0) else {
        return Err(IngestError::NoRegisteredImages { path: rec_path });
    };
    let rec = convert(r, tracks_csv, &rec_path, &dir.join("tracks.csv"))?;
    rec.validate(dir)?;
    Ok(rec)
}

fn num(v: &Value, key: &str, path: &Path, what: &str) -> Result<f64> {
    v.get(key).and_then(Value::as_f64).filter(|x| x.is_finite()).ok_or_else(|| IngestError::parse(path, 0, format!("{what}: `{key}` is missing or not a finite number")))
}

fn opt(v: &Value, key: &str) -> f64 {
    v.get(key).and_then(Value::as_f64).unwrap_or(0.0)
}

fn vec3(v: &Value, key: &str, path: &Path, what: &str) -> Result<DVec3> {
    let a = v.get(key).and_then(Value::as_array).filter(|a| a.len() == 3);
    let xs: Option<Vec<f64>> = a.map(|a| a.iter().filter_map(Value::as_f64).filter(|x| x.is_finite()).collect());
    match xs {
        Some(x) if x.len() == 3 => Ok(DVec3::new(x[0], x[1], x[2])),
        _ => Err(IngestError::parse(path, 0, format!("{what}: `{key}` must be three finite numbers"))),
    }
}

/// An OpenSfM camera as a COLMAP camera model in pixels.
fn camera(id: &str, c: &Value, path: &Path) -> Result<ModelCamera> {
    let what = format!("camera `{id}`");
    let kind = c.get("projection_type").and_then(Value::as_str).unwrap_or("perspective");
    let dim = |k: &str| -> Result<u32> {
        c.get(k).and_then(Value::as_u64).and_then(|v| u32::try_from(v).ok()).filter(|&v| v > 0).ok_or_else(|| IngestError::parse(path, 0, format!("{what}: `{k}` must be a positive integer")))
    };
    let (w, h) = (dim("width")?, dim("height")?);
    let size = w.max(h) as f64;
    let (cx0, cy0) = (w as f64 / 2.0, h as f64 / 2.0);
    let model = match kind {
        "perspective" => {
            let f = num(c, "focal", path, &what)? * size;
            CameraModel::from_name("RADIAL", &[f, cx0, cy0, opt(c, "k1"), opt(c, "k2")])?
        }
        "simple_radial" | "radial" | "brown" => {
            let fx = num(c, "focal_x", path, &what)? * size;
            let fy = num(c, "focal_y", path, &what)? * size;
            let cx = cx0 + opt(c, "c_x") * size;
            let cy = cy0 + opt(c, "c_y") * size;
            let (k1, k2, k3, p1, p2) = (opt(c, "k1"), opt(c, "k2"), opt(c, "k3"), opt(c, "p1"), opt(c, "p2"));
            if k3 == 0.0 {
                CameraModel::from_name("OPENCV", &[fx, fy, cx, cy, k1, k2, p1, p2])?
            } else {
                CameraModel::from_name("FULL_OPENCV", &[fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0])?
            }
        }
        other => return Err(IngestError::UnsupportedCameraModel { model: format!("`{other}` (OpenSfM camera `{id}`)") }),
    };
    Ok(ModelCamera { model, width: w, height: h })
}

fn convert(r: &Value, tracks: &str, rec_path: &Path, tracks_path: &Path) -> Result<Reconstruction> {
    let empty = serde_json::Map::new();
    let cams_json = r.get("cameras").and_then(Value::as_object).unwrap_or(&empty);
    let mut cameras = BTreeMap::new();
    let mut camera_ids = BTreeMap::new();
    for (i, (id, c)) in cams_json.iter().enumerate() {
        let cid = i as u32 + 1;
        cameras.insert(cid, camera(id, c, rec_path)?);
        camera_ids.insert(id.as_str(), cid);
    }
    let mut images = BTreeMap::new();
    let mut image_ids = BTreeMap::new();
    let shots = r.get("shots").and_then(Value::as_object).unwrap_or(&empty);
    for (i, (name, s)) in shots.iter().enumerate() {
        let what = format!("shot `{name}`");
        let cam_name = s.get("camera").and_then(Value::as_str).ok_or_else(|| IngestError::parse(rec_path, 0, format!("{what}: no `camera`")))?;
        let &camera_id = camera_ids.get(cam_name).ok_or_else(|| IngestError::parse(rec_path, 0, format!("{what} refers to camera `{cam_name}`, which the reconstruction does not have")))?;
        let axis_angle = vec3(s, "rotation", rec_path, &what)?;
        let t = vec3(s, "translation", rec_path, &what)?;
        let angle = axis_angle.length();
        let q = if angle > 0.0 { DQuat::from_axis_angle(axis_angle / angle, angle) } else { DQuat::IDENTITY };
        let cam_from_world = Pose { rotation: DMat3::from_quat(q), translation: t };
        let id = i as u32 + 1;
        image_ids.insert(name.as_str(), id);
        images.insert(id, ModelImage { name: name.clone(), camera_id, world_from_camera: Some(cam_from_world.inverse()), points2d: Vec::new() });
    }
    let mut points = BTreeMap::new();
    let pts = r.get("points").and_then(Value::as_object).unwrap_or(&empty);
    for (id, p) in pts {
        let what = format!("point `{id}`");
        let pid: u64 = id.parse().map_err(|_| IngestError::parse(rec_path, 0, format!("{what}: track ids must be integers")))?;
        let xyz = vec3(p, "coordinates", rec_path, &what)?;
        let c = p.get("color").and_then(Value::as_array);
        let ch = |k: usize| c.and_then(|c| c.get(k)).and_then(Value::as_f64).unwrap_or(0.0).clamp(0.0, 255.0) as u8;
        points.insert(pid, Point3D { xyz, rgb: [ch(0), ch(1), ch(2)], error_px: 0.0, track: Vec::new() });
    }
    // The observations.
    let mut errors: BTreeMap<u64, (f64, usize)> = BTreeMap::new();
    for (n, line) in tracks.lines().enumerate().map(|(i, l)| (i + 1, l)) {
        let line = line.trim_end_matches('\r');
        if line.trim().is_empty() || line.starts_with("OPENSFM_TRACKS_VERSION") {
            continue;
        }
        let f: Vec<&str> = line.split('\t').collect();
        if f.len() < 5 {
            return Err(IngestError::parse(tracks_path, n, format!("expected `image track_id feature_id x y ...`, found {} fields", f.len())));
        }
        let Some(&image_id) = image_ids.get(f[0]) else { continue };
        let track: u64 = f[1].parse().map_err(|_| IngestError::parse(tracks_path, n, format!("track id `{}` is not an integer", f[1])))?;
        let coord = |s: &str| s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| IngestError::parse(tracks_path, n, format!("`{s}` is not a finite number")));
        let (x, y) = (coord(f[3])?, coord(f[4])?);
        let image = images.get_mut(&image_id).expect("id from the map");
        let cam = cameras[&image.camera_id];
        let size = cam.width.max(cam.height) as f64;
        let xy = DVec2::new(cam.width as f64 / 2.0 + x * size, cam.height as f64 / 2.0 + y * size);
        let point = points.get_mut(&track);
        let idx = image.points2d.len() as u32;
        image.points2d.push(Point2D { xy, point3d_id: point.as_ref().map(|_| track) });
        if let Some(point) = point {
            point.track.push((image_id, idx));
            let pose = image.world_from_camera.expect("every shot has a pose").inverse();
            let err = cam.model.project(pose.transform_point(point.xyz)).map_or(f64::INFINITY, |uv| (uv - xy).length());
            let e = errors.entry(track).or_insert((0.0, 0));
            *e = (e.0 + err, e.1 + 1);
        }
    }
    for (id, p) in points.iter_mut() {
        p.error_px = errors.get(id).map_or(f64::INFINITY, |(s, k)| s / *k as f64);
    }
    Ok(Reconstruction { cameras, images, points })
}
