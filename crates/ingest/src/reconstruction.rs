//! A sparse reconstruction as every reader delivers it (COLMAP binary or text, OpenSfM JSON): cameras,
//! images with their poses and 2-D observations, and 3-D points with their tracks, in COLMAP's
//! vocabulary. Readers check the cross references before they hand one out, so every id in it resolves.

use std::collections::BTreeMap;
use std::path::Path;

use terramesh_mesh::Pose;
use terramesh_mesh::glam::{DVec2, DVec3};

use crate::{CameraModel, IngestError, Result};

/// One camera (intrinsics shared by the images that name it).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ModelCamera {
    /// Model and parameters.
    pub model: CameraModel,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// One 2-D observation of an image.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Point2D {
    /// Distorted pixel position (COLMAP convention: pixel centres at +0.5).
    pub xy: DVec2,
    /// The 3-D point it observes, if triangulated.
    pub point3d_id: Option<u64>,
}

/// One image of the model.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ModelImage {
    /// File name relative to the images folder (COLMAP's `NAME`).
    pub name: String,
    /// The camera it was taken with.
    pub camera_id: u32,
    /// The pose (`cam_from_world` inverted) when the image is registered.
    pub world_from_camera: Option<Pose>,
    /// Its observations, in COLMAP's `POINT2D_IDX` order.
    pub points2d: Vec<Point2D>,
}

impl ModelImage {
    /// The camera centre in the world, for a registered image.
    pub fn centre(&self) -> Option<DVec3> {
        self.world_from_camera.map(|p| p.translation)
    }
}

/// One 3-D point.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Point3D {
    /// Position in the model's world frame.
    pub xyz: DVec3,
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error over the track, pixels (COLMAP's `ERROR`).
    pub error_px: f64,
    /// (image id, point2D index) of every observation.
    pub track: Vec<(u32, u32)>,
}

/// A checked sparse reconstruction.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Reconstruction {
    /// Cameras by id.
    pub cameras: BTreeMap<u32, ModelCamera>,
    /// Images by id.
    pub images: BTreeMap<u32, ModelImage>,
    /// Points by id.
    pub points: BTreeMap<u64, Point3D>,
}

impl Reconstruction {
    /// Checks that every camera, image and point id the records name exists and every observation
    /// index is in range; `path` names the model in the error.
    pub fn validate(&self, path: &Path) -> Result<()> {
        for (&id, image) in &self.images {
            if !self.cameras.contains_key(&image.camera_id) {
                return Err(dangling(path, "image", id as u64, "camera", image.camera_id as u64));
            }
            for p in &image.points2d {
                if let Some(pid) = p.point3d_id.filter(|pid| !self.points.contains_key(pid)) {
                    return Err(dangling(path, "image", id as u64, "point", pid));
                }
            }
        }
        for (&id, point) in &self.points {
            for &(image_id, idx) in &point.track {
                let Some(image) = self.images.get(&image_id) else {
                    return Err(dangling(path, "point", id, "image", image_id as u64));
                };
                if idx as usize >= image.points2d.len() {
                    return Err(dangling(path, "point", id, "observation index", idx as u64));
                }
            }
        }
        Ok(())
    }

    /// Ids of the images with a pose, ascending by name (the order a flight was taken in, for the
    /// usual DJI_0001.JPG names), then id.
    pub fn registered(&self) -> Vec<u32> {
        let mut ids: Vec<u32> = self.images.iter().filter(|(_, i)| i.world_from_camera.is_some()).map(|(&id, _)| id).collect();
        ids.sort_by(|a, b| self.images[a].name.cmp(&self.images[b].name).then(a.cmp(b)));
        ids
    }

    /// Mean reprojection error over all points, pixels.
    pub fn mean_error_px(&self) -> f64 {
        self.points.values().map(|p| p.error_px).sum::<f64>() / self.points.len().max(1) as f64
    }

    /// The model moved by a similarity `dst = scale * R * src + t` (poses and points; errors in pixels
    /// do not change).
    pub fn transformed(&self, scale: f64, rotation: terramesh_mesh::glam::DMat3, translation: DVec3) -> Self {
        let mut out = self.clone();
        for image in out.images.values_mut() {
            if let Some(p) = image.world_from_camera.as_mut() {
                *p = Pose { rotation: rotation * p.rotation, translation: scale * (rotation * p.translation) + translation };
            }
        }
        for point in out.points.values_mut() {
            point.xyz = scale * (rotation * point.xyz) + translation;
        }
        out
    }
}

fn dangling(path: &Path, what: &'static str, id: u64, target: &'static str, target_id: u64) -> IngestError {
    IngestError::DanglingReference { path: path.to_path_buf(), what, id, target, target_id }
}
