//! A reconstruction turned into the keyframes the mapping path consumes: per registered image an
//! undistorted RGB image at a chosen working size, its pinhole camera (square pixels, aspect ratio of
//! the original kept), its `world_from_camera` pose and the sparse depths of the 3-D points it observes
//! (filtered by track length and reprojection error), written, if asked, in the TerrainMesh layout
//! (`Cams/`, `Images/`, `Pcds_N/`).

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use terramesh_data::image_io::{RgbImage, SparseDepthImage, SparsePoint};
use terramesh_data::layout::Sequence;
use terramesh_mesh::glam::DVec2;
use terramesh_mesh::{Camera, CamsFile, Pose};

use crate::reconstruction::{ModelCamera, Reconstruction};
use crate::{CameraModel, IngestError, Result};

/// How keyframes are made from a reconstruction.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct KeyframeOptions {
    /// Width of the working images, pixels; the height follows the aspect ratio. `None` keeps the
    /// original size.
    pub width: Option<u32>,
    /// Fewest images a 3-D point must be seen in to give a depth (COLMAP's track length).
    pub min_track_length: usize,
    /// Largest mean reprojection error of a point that gives a depth, pixels of the original image.
    pub max_error_px: f64,
    /// Which registered images become keyframes.
    pub selection: Selection,
}

impl Default for KeyframeOptions {
    fn default() -> Self {
        Self { width: Some(512), min_track_length: 3, max_error_px: 2.0, selection: Selection::All }
    }
}

/// Which registered images of a flight become keyframes.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub enum Selection {
    /// Every registered image.
    All,
    /// By baseline and overlap, in name (capture) order: the first image is a keyframe, and a later
    /// image becomes the next one when its baseline to the last keyframe reaches
    /// `min_baseline_ratio` x that keyframe's median depth, or when it shares fewer than
    /// `max_overlap` of the last keyframe's 3-D points. Dense flights (a photo every metre or two)
    /// then give keyframes that each add new ground.
    Auto {
        /// Baseline that makes a keyframe, as a fraction of the last keyframe's median depth.
        min_baseline_ratio: f64,
        /// Shared fraction of the last keyframe's points below which an image is a keyframe.
        max_overlap: f64,
    },
}

impl Selection {
    /// `auto` with its defaults: a keyframe every 20 % of the flying height, or where fewer than 60 %
    /// of the last keyframe's points are still seen.
    pub fn auto() -> Self {
        Self::Auto { min_baseline_ratio: 0.2, max_overlap: 0.6 }
    }
}

/// The registered images of `rec` that `selection` keeps as keyframes, in name order.
pub fn select_keyframes(rec: &Reconstruction, selection: Selection) -> Result<Vec<u32>> {
    let ids = rec.registered();
    let Selection::Auto { min_baseline_ratio, max_overlap } = selection else { return Ok(ids) };
    if !(min_baseline_ratio > 0.0 && min_baseline_ratio.is_finite()) {
        return Err(IngestError::bad_parameter("keyframe baseline ratio", min_baseline_ratio, "must be finite and > 0"));
    }
    if !(0.0..=1.0).contains(&max_overlap) {
        return Err(IngestError::bad_parameter("keyframe overlap", max_overlap, "must be in [0, 1]"));
    }
    let observed = |id: u32| -> std::collections::BTreeSet<u64> { rec.images[&id].points2d.iter().filter_map(|p| p.point3d_id).collect() };
    let median_depth = |id: u32, points: &std::collections::BTreeSet<u64>| -> Option<f64> {
        let pose = rec.images[&id].world_from_camera?;
        let camera_from_world = pose.inverse();
        let mut z: Vec<f64> = points.iter().filter_map(|p| rec.points.get(p)).map(|p| camera_from_world.transform_point(p.xyz).z).filter(|z| *z > 0.0).collect();
        if z.is_empty() {
            return None;
        }
        z.sort_by(f64::total_cmp);
        Some(z[z.len() / 2])
    };
    let mut out = Vec::new();
    let mut last: Option<(u32, std::collections::BTreeSet<u64>, Option<f64>)> = None;
    for id in ids {
        let points = observed(id);
        let keep = match &last {
            None => true,
            Some((k, kp, depth)) => {
                let baseline = (rec.images[&id].centre().unwrap_or_default() - rec.images[k].centre().unwrap_or_default()).length();
                let far = depth.is_some_and(|d| baseline >= min_baseline_ratio * d);
                let shared = if kp.is_empty() { 0.0 } else { kp.intersection(&points).count() as f64 / kp.len() as f64 };
                far || shared < max_overlap
            }
        };
        if keep {
            let depth = median_depth(id, &points);
            out.push(id);
            last = Some((id, points, depth));
        }
    }
    Ok(out)
}

/// One keyframe: what `terramesh map` needs of an image.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// The image's file name in the model.
    pub name: String,
    /// The pinhole camera of the working image.
    pub camera: Camera,
    /// Pose of the camera in the reconstruction's world.
    pub world_from_camera: Pose,
    /// Depths (camera z, the model's units) at the undistorted feature positions in the working image.
    pub sparse: SparseDepthImage,
    /// The undistorted working image, when the images folder was given.
    pub rgb: Option<RgbImage>,
}

/// Largest side of a working image, pixels.
pub const MAX_WORKING_SIDE: u32 = 16_384;

/// The pinhole camera of the working image for an original camera: width `width` (or the original),
/// height `round(width * H / W)`, square pixels with the geometric mean of the scaled focal lengths,
/// and the scaled principal point.
pub fn working_camera(camera: &ModelCamera, width: Option<u32>) -> Result<Camera> {
    let w = width.unwrap_or(camera.width);
    if w == 0 {
        return Err(IngestError::bad_parameter("working width", w, "must be at least 1 pixel"));
    }
    let h = ((w as f64 * camera.height as f64 / camera.width as f64).round() as u32).max(1);
    if w > MAX_WORKING_SIDE || h > MAX_WORKING_SIDE {
        return Err(IngestError::bad_parameter("working image size", format!("{w} x {h}"), "each side must be at most 16384 pixels (an aspect ratio that extreme is a corrupt camera)"));
    }
    let (sx, sy) = (w as f64 / camera.width as f64, h as f64 / camera.height as f64);
    let (fx, fy) = camera.model.focal();
    let (cx, cy) = camera.model.principal_point();
    let f = (fx * sx * fy * sy).sqrt();
    Ok(Camera::new(f, f, cx * sx, cy * sy, w, h)?)
}

/// The sparse depths of one registered image in the working camera `camera`: every observation of a
/// 3-D point with at least `min_track_length` views and at most `max_error_px` error, undistorted to
/// the working image; of two in one pixel the one with the smaller error stays.
// `!(x <= limit)` on purpose: a NaN error or limit fails the comparison and is rejected.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn sparse_depths(rec: &Reconstruction, image_id: u32, camera: &Camera, options: &KeyframeOptions) -> Result<SparseDepthImage> {
    let image = &rec.images[&image_id];
    let model = rec.cameras[&image.camera_id].model;
    let Some(world_from_camera) = image.world_from_camera else {
        return Ok(SparseDepthImage { width: camera.width, height: camera.height, points: Vec::new() });
    };
    let camera_from_world = world_from_camera.inverse();
    let mut best: std::collections::BTreeMap<(u32, u32), (f64, f64)> = Default::default();
    for p in &image.points2d {
        let Some(point) = p.point3d_id.map(|id| &rec.points[&id]) else { continue };
        if point.track.len() < options.min_track_length || !(point.error_px <= options.max_error_px) {
            continue;
        }
        let depth = camera_from_world.transform_point(point.xyz).z;
        let Some(n) = model.undistort(p.xy) else { continue };
        let uv = DVec2::new(camera.cx + camera.fx * n.x, camera.cy + camera.fy * n.y);
        if !(depth > 0.0 && depth.is_finite() && camera.contains(uv)) {
            continue;
        }
        let key = (uv.y as u32, uv.x as u32);
        let e = best.entry(key).or_insert((point.error_px, depth));
        if point.error_px < e.0 {
            *e = (point.error_px, depth);
        }
    }
    let points = best.into_iter().map(|((row, col), (_, depth_m))| SparsePoint { row, col, depth_m }).collect();
    Ok(SparseDepthImage::from_points(camera.width, camera.height, points)?)
}

/// Resamples a distorted image to the pinhole camera `out`: the image is first reduced with an
/// area filter to about the working size (the camera model scaled with it, exactly, since distortion
/// acts on normalised coordinates), then every output pixel centre is undistorted-to-distorted and
/// sampled bilinearly. Pixels that fall outside the original stay black.
pub fn undistort_image(src: &RgbImage, model: &CameraModel, out: &Camera) -> Result<RgbImage> {
    let (w2, h2) = (out.width.min(src.width), out.height.min(src.height));
    let (work, model) = if (w2, h2) != (src.width, src.height) {
        let raw: Vec<u8> = src.pixels.iter().flatten().copied().collect();
        let img = image::RgbImage::from_raw(src.width, src.height, raw).expect("length checked by RgbImage");
        let small = image::imageops::resize(&img, w2, h2, FilterType::Triangle);
        let pixels = small.into_raw().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let sx = w2 as f64 / src.width as f64;
        let sy = h2 as f64 / src.height as f64;
        (RgbImage::new(w2, h2, pixels)?, model.scaled(sx, sy))
    } else {
        (src.clone(), *model)
    };
    let (w, h) = (work.width as usize, work.height as usize);
    let mut pixels = vec![[0u8; 3]; out.width as usize * out.height as usize];
    for row in 0..out.height as usize {
        for col in 0..out.width as usize {
            let uv = Camera::pixel_center(row, col);
            let ray = out.ray(uv);
            let d = model.distort_normalised(DVec2::new(ray.x, ray.y));
            // Bilinear between the four pixel centres around d.
            let (x, y) = (d.x - 0.5, d.y - 0.5);
            if !(x >= -0.5 && y >= -0.5 && x <= w as f64 - 0.5 && y <= h as f64 - 0.5) {
                continue;
            }
            let (x0, y0) = (x.floor(), y.floor());
            let (ax, ay) = (x - x0, y - y0);
            let clamp = |v: f64, n: usize| (v.max(0.0) as usize).min(n - 1);
            let (xa, xb, ya, yb) = (clamp(x0, w), clamp(x0 + 1.0, w), clamp(y0, h), clamp(y0 + 1.0, h));
            let at = |r: usize, c: usize| work.pixels[r * w + c];
            let mut v = [0u8; 3];
            for (k, o) in v.iter_mut().enumerate() {
                let top = at(ya, xa)[k] as f64 * (1.0 - ax) + at(ya, xb)[k] as f64 * ax;
                let bottom = at(yb, xa)[k] as f64 * (1.0 - ax) + at(yb, xb)[k] as f64 * ax;
                *o = (top * (1.0 - ay) + bottom * ay).round().clamp(0.0, 255.0) as u8;
            }
            pixels[row * out.width as usize + col] = v;
        }
    }
    Ok(RgbImage::new(out.width, out.height, pixels)?)
}

/// Every registered image of `rec` as a keyframe, in name order. With `images_dir` each image is read
/// (its size must be its camera's) and undistorted. Fails, before anything is made, on a model without
/// registered images or with registered images of different sizes.
// `!(x >= 0)` on purpose: a NaN limit fails the comparison and is rejected.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn keyframes(rec: &Reconstruction, model_path: &Path, images_dir: Option<&Path>, options: &KeyframeOptions) -> Result<Vec<Keyframe>> {
    if !(options.max_error_px >= 0.0) {
        return Err(IngestError::bad_parameter("max reprojection error", options.max_error_px, "must be >= 0 px"));
    }
    let Some(&first) = rec.registered().first() else {
        return Err(IngestError::NoRegisteredImages { path: model_path.to_path_buf() });
    };
    // Sizes are checked over every registered image, so the answer does not depend on the selection.
    let all = rec.registered();
    let cam0 = rec.cameras[&rec.images[&first].camera_id];
    for &id in &all {
        let c = rec.cameras[&rec.images[&id].camera_id];
        if (c.width, c.height) != (cam0.width, cam0.height) {
            return Err(IngestError::MixedImageSizes {
                first: rec.images[&first].name.clone(),
                first_w: cam0.width,
                first_h: cam0.height,
                other: rec.images[&id].name.clone(),
                other_w: c.width,
                other_h: c.height,
            });
        }
    }
    let ids = select_keyframes(rec, options.selection)?;
    let mut out = Vec::with_capacity(ids.len());
    for id in ids {
        let image = &rec.images[&id];
        let model_camera = rec.cameras[&image.camera_id];
        let camera = working_camera(&model_camera, options.width)?;
        let rgb = match images_dir {
            Some(dir) => {
                let path = dir.join(&image.name);
                let src = read_image(&path)?;
                if (src.width, src.height) != (model_camera.width, model_camera.height) {
                    return Err(IngestError::ImageSize {
                        path,
                        got_w: src.width,
                        got_h: src.height,
                        want_w: model_camera.width,
                        want_h: model_camera.height,
                    });
                }
                Some(undistort_image(&src, &model_camera.model, &camera)?)
            }
            None => None,
        };
        out.push(Keyframe {
            name: image.name.clone(),
            camera,
            world_from_camera: image.world_from_camera.expect("registered"),
            sparse: sparse_depths(rec, id, &camera, options)?,
            rgb,
        });
    }
    Ok(out)
}

fn read_image(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        return Err(IngestError::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "image named by the model is missing")));
    }
    let bad = |e: &dyn std::fmt::Display| IngestError::Image { path: path.to_path_buf(), message: e.to_string() };
    // The format from the bytes, not the name: drone folders hold `.JPG`, `.jpeg` and renamed files.
    let reader = image::ImageReader::open(path).map_err(|e| IngestError::io(path, e))?.with_guessed_format().map_err(|e| IngestError::io(path, e))?;
    let img = reader.decode().map_err(|e| bad(&e))?.to_rgb8();
    let (width, height) = img.dimensions();
    let pixels = img.into_raw().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Ok(RgbImage::new(width, height, pixels)?)
}

/// The depth scale (16-bit values per metre) for depths up to `max_depth`: the largest 1, 2 or 5 x
/// 10^k whose range holds 1.25 x the deepest point, so a model in arbitrary units keeps its precision.
pub fn depth_scale_for(max_depth: f64) -> Result<f64> {
    if !(max_depth > 0.0 && max_depth.is_finite()) {
        return Err(IngestError::bad_parameter("deepest sparse depth", max_depth, "must be finite and > 0"));
    }
    let limit = 65535.0 / (1.25 * max_depth);
    let decade = 10f64.powf(limit.log10().floor());
    Ok([5.0, 2.0, 1.0].iter().map(|m| m * decade).find(|&s| s <= limit).unwrap_or(decade))
}

/// Writes keyframes as the sequence `root/split/name` in the TerrainMesh layout, frames `0000`, `0001`,
/// ... in order, sparse depths in `Pcds_<points>` (each frame's `points` smallest-depth-error ones are
/// all it has; `points` only names the folder), and `root/manifest.json` with the depth scale and the
/// image names. The sequence is written aside and renamed into place, so a failure leaves none.
pub fn write_sequence(keyframes: &[Keyframe], root: &Path, split: &str, name: &str, points: usize, depth_scale: f64) -> Result<PathBuf> {
    let tmp_name = format!(".{name}.partial-{}", std::process::id());
    let seq = Sequence::create(root, split, &tmp_name, depth_scale)?;
    let write = || -> Result<()> {
        for (i, k) in keyframes.iter().enumerate() {
            let id = terramesh_data::layout::frame_id(i);
            seq.write_cams(&id, &CamsFile { camera: k.camera, world_from_camera: k.world_from_camera })?;
            if let Some(rgb) = &k.rgb {
                seq.write_image(&id, rgb)?;
            }
            seq.write_sparse(&id, points, true, &k.sparse)?;
        }
        let names: Vec<&str> = keyframes.iter().map(|k| k.name.as_str()).collect();
        let manifest = serde_json::json!({ "depth_scale": depth_scale, "frames": names });
        let path = root.join("manifest.json");
        let text = serde_json::to_string_pretty(&manifest).map_err(|e| IngestError::parse(&path, 0, e.to_string()))?;
        terramesh_data::image_io::write_file(&path, text.as_bytes())?;
        Ok(())
    };
    let final_dir = root.join(split).join(name);
    let result = write().and_then(|()| {
        if final_dir.exists() {
            std::fs::remove_dir_all(&final_dir).map_err(|e| IngestError::io(&final_dir, e))?;
        }
        std::fs::rename(seq.dir(), &final_dir).map_err(|e| IngestError::io(&final_dir, e))
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(seq.dir());
    }
    result.map(|()| final_dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 20 nadir images 1 m apart along x at 50 m over a ground grid, each seeing the points within
    /// 25 m of its centre in x (51 columns of points).
    fn dense_flight() -> Reconstruction {
        use crate::{ModelImage, Point2D, Point3D};
        use terramesh_mesh::glam::{DMat3, DVec2, DVec3};
        let mut rec = Reconstruction::default();
        let mut pid = 0u64;
        let mut ground = Vec::new();
        for gx in -30..=50 {
            for gy in -10..=10 {
                pid += 1;
                ground.push((pid, DVec3::new(gx as f64, 2.0 * gy as f64, 0.0)));
                rec.points.insert(pid, Point3D { xyz: DVec3::new(gx as f64, 2.0 * gy as f64, 0.0), rgb: [0; 3], error_px: 0.5, track: Vec::new() });
            }
        }
        for i in 0..20u32 {
            let x = i as f64;
            let pose = Pose::new(DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0)), DVec3::new(x, 0.0, 50.0)).unwrap();
            let points2d = ground.iter().filter(|(_, p)| (p.x - x).abs() <= 25.0).map(|(id, _)| Point2D { xy: DVec2::ZERO, point3d_id: Some(*id) }).collect();
            rec.images.insert(i + 1, ModelImage { name: format!("DJI_{i:04}.JPG"), camera_id: 1, world_from_camera: Some(pose), points2d });
        }
        rec
    }

    #[test]
    fn auto_keyframes_follow_the_baseline_and_the_overlap() {
        let rec = dense_flight();
        assert_eq!(select_keyframes(&rec, Selection::All).unwrap(), (1..=20).collect::<Vec<u32>>());
        // Baseline: 0.25 x 50 m = 12.5 m, so x = 0 and 13 (the overlap, 38 / 51, stays above 0.6).
        let by_baseline = Selection::Auto { min_baseline_ratio: 0.25, max_overlap: 0.6 };
        assert_eq!(select_keyframes(&rec, by_baseline).unwrap(), vec![1, 14]);
        // Overlap: (51 - s) / 51 < 0.9 first at s = 6 m: x = 0, 6, 12, 18.
        let by_overlap = Selection::Auto { min_baseline_ratio: 10.0, max_overlap: 0.9 };
        assert_eq!(select_keyframes(&rec, by_overlap).unwrap(), vec![1, 7, 13, 19]);
        // The defaults on this flight: 10 m baseline.
        assert_eq!(select_keyframes(&rec, Selection::auto()).unwrap(), vec![1, 11]);
        assert!(select_keyframes(&rec, Selection::Auto { min_baseline_ratio: 0.0, max_overlap: 0.6 }).unwrap_err().to_string().contains("must be finite and > 0"));
        assert!(select_keyframes(&rec, Selection::Auto { min_baseline_ratio: 0.2, max_overlap: 1.5 }).unwrap_err().to_string().contains("[0, 1]"));
    }

    /// A smooth pattern on the normalised image plane (a scene seen by every camera the same way).
    fn pattern(n: DVec2) -> f64 {
        127.5 + 100.0 * (9.0 * n.x).sin() * (7.0 * n.y).cos()
    }

    #[test]
    fn undistorted_image_matches_the_pinhole_view_of_the_scene() {
        let model = CameraModel::OpenCv { fx: 820.0, fy: 830.0, cx: 641.0, cy: 479.0, k1: -0.12, k2: 0.03, p1: 0.001, p2: -0.0015 };
        let (w, h) = (1280u32, 960u32);
        // The distorted photograph: each pixel shows the scene at its undistorted ray.
        let mut pixels = Vec::with_capacity((w * h) as usize);
        for row in 0..h as usize {
            for col in 0..w as usize {
                let n = model.undistort(Camera::pixel_center(row, col)).unwrap();
                pixels.push([pattern(n).round() as u8; 3]);
            }
        }
        let src = RgbImage::new(w, h, pixels).unwrap();
        let cam = ModelCamera { model, width: w, height: h };
        let out = working_camera(&cam, Some(320)).unwrap();
        assert_eq!((out.width, out.height), (320, 240));
        assert!((out.fx - (820.0f64 * 830.0).sqrt() / 4.0).abs() < 1e-12);
        let img = undistort_image(&src, &model, &out).unwrap();
        let (mut sum, mut n, mut black) = (0.0, 0, 0);
        for row in 0..240 {
            for col in 0..320 {
                let got = img.pixels[row * 320 + col][0] as f64;
                let ray = out.ray(Camera::pixel_center(row, col));
                let d = model.distort_normalised(DVec2::new(ray.x, ray.y));
                if d.x < 2.0 || d.y < 2.0 || d.x > w as f64 - 2.0 || d.y > h as f64 - 2.0 {
                    black += (got == 0.0) as usize;
                    continue;
                }
                sum += (got - pattern(DVec2::new(ray.x, ray.y))).abs();
                n += 1;
            }
        }
        let mae = sum / n as f64;
        // The pattern's period is ~25 working pixels; area filtering and bilinear sampling blur it by
        // a few grey levels, a wrong direction of the mapping would give tens.
        assert!(mae < 3.0, "mean abs error {mae} grey levels over {n} pixels");
        assert!(n > 60_000, "{n}");
        let _ = black;
    }

    #[test]
    fn depth_scale_keeps_the_deepest_point_in_range() {
        assert_eq!(depth_scale_for(80.0).unwrap(), 500.0);
        assert_eq!(depth_scale_for(500.0).unwrap(), 100.0);
        assert_eq!(depth_scale_for(3.2).unwrap(), 10000.0);
        assert!(depth_scale_for(0.0).is_err());
    }
}
