//! Renders a keyframe of a world through `terramesh-render`: the dense depth at pixel centres, and an
//! RGB image shaded from the world's procedural materials under its sun, with cast shadows from a
//! shadow map, ambient occlusion, the camera response of the world's appearance and supersampling for
//! anti-aliasing.
//!
//! Colour is evaluated at the exact surface point of every (sub)pixel — the renderer interpolates the
//! world position and normal as vertex attributes — instead of from a texture image, so the texture
//! detail that feature matching needs never runs out, whatever the ground sampling distance.

use rayon::prelude::*;
use terramesh_mesh::glam::{DMat3, DVec2, DVec3};
use terramesh_mesh::{Camera, Pose, TriMesh};
use terramesh_render::{Fragments, RasterOptions};

use terramesh_data::image_io::{DepthImage, RgbImage};
use crate::trajectory::footprint;
use crate::world::{Rect, Surface, World};
use crate::{SynthError, Result};

/// How to render a keyframe.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RenderSettings {
    /// RGB is shaded on a grid `supersample` times finer in each direction and box-filtered (1-4).
    pub supersample: u32,
    /// Side of the square shadow map, pixels (0 = no cast shadows).
    pub shadow_map_px: u32,
    /// Rasterize and shade with rayon.
    pub parallel: bool,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self { supersample: 2, shadow_map_px: 2048, parallel: true }
    }
}

impl RenderSettings {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if !(1..=4).contains(&self.supersample) {
            return Err(SynthError::bad_parameter("supersample", self.supersample, "must be 1, 2, 3 or 4"));
        }
        if self.shadow_map_px > 8192 {
            return Err(SynthError::bad_parameter("shadow_map_px", self.shadow_map_px, "must be at most 8192"));
        }
        Ok(())
    }
}

/// A rendered keyframe.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedFrame {
    /// sRGB image.
    pub rgb: RgbImage,
    /// Camera z of the visible surface at each pixel centre, metres (0 = nothing hit).
    pub depth: DepthImage,
    /// What each pixel centre hits (`None`: nothing).
    pub surfaces: Vec<Option<Surface>>,
    /// The ground-truth surface the keyframe sees, in its camera frame: every world face that some
    /// pixel centre hits, with its vertices (unused ones dropped).
    pub visible_mesh: TriMesh,
}

fn render_error(what: &str, e: terramesh_render::RenderError) -> SynthError {
    SynthError::Render { what: what.to_string(), message: e.to_string() }
}

/// The part of the world a camera can see (with a margin), checked to lie inside the world.
pub fn view_rect(world: &World, camera: &Camera, world_from_camera: &Pose) -> Result<Rect> {
    let (z_lo, z_hi) = world.z_range();
    let r = footprint(camera, world_from_camera, z_lo - 0.5, z_hi + 0.5)?.expand(3.0);
    if !world.terrain.extent().contains_rect(&r) {
        return Err(SynthError::bad_parameter(
            "world extent",
            format!("{:?} does not hold the view {:?}", world.terrain.extent(), r),
            "the world must cover everything every keyframe sees",
        ));
    }
    Ok(r)
}

/// What moves in the world between exposures (a keyframe's own draw of it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneMotion {
    /// Seed of this exposure's draw.
    pub seed: u64,
    /// Standard deviation of each tree's horizontal foliage displacement (wind), metres: the canopy's
    /// texture moves, its shape (and so the ground-truth depth) does not.
    pub canopy_sway_m: f64,
}

impl SceneMotion {
    /// The foliage displacement of tree `tree` in this exposure.
    fn sway(&self, tree: u32) -> DVec3 {
        let g = |axis: i64| {
            let u = crate::noise::unit(crate::noise::hash3(self.seed, tree as i64, axis, 0)).max(1e-12);
            let v = crate::noise::unit(crate::noise::hash3(self.seed, tree as i64, axis, 1));
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        DVec3::new(g(0), g(1), 0.0) * self.canopy_sway_m
    }
}

/// Renders the keyframe seen by `camera` at `world_from_camera` (a still world).
pub fn render_frame(world: &World, camera: &Camera, world_from_camera: &Pose, settings: &RenderSettings) -> Result<RenderedFrame> {
    render_frame_moving(world, camera, world_from_camera, settings, None)
}

/// [`render_frame`] with the world's moving parts drawn by `motion`.
pub fn render_frame_moving(
    world: &World,
    camera: &Camera,
    world_from_camera: &Pose,
    settings: &RenderSettings,
    motion: Option<SceneMotion>,
) -> Result<RenderedFrame> {
    settings.validate()?;
    let rect = view_rect(world, camera, world_from_camera)?;
    let view = world.mesh_in(rect);
    let camera_from_world = world_from_camera.inverse();
    let mut mesh_cam = view.mesh.transformed(&camera_from_world);
    let opts = RasterOptions { near_m: 1e-3, parallel: settings.parallel };

    let coarse = terramesh_render::rasterize_with(&mesh_cam, camera, &opts).map_err(|e| render_error("keyframe depth", e))?;
    let depth_m = coarse.depth().to_vec();
    let visible_mesh = compact(&mesh_cam, coarse.face_ids());
    let surfaces = coarse.face_ids().iter().map(|&f| (f != terramesh_render::NO_FACE).then(|| view.surfaces[f as usize])).collect();

    let ss = settings.supersample;
    let fine = camera.scaled(ss as f64).map_err(|e| SynthError::mesh("<camera>", e))?;
    let frags = terramesh_render::rasterize_with(&mesh_cam, &fine, &opts).map_err(|e| render_error("keyframe colour", e))?;
    // World position (relative to the view centre, for f32 precision) and normal at every subpixel.
    let origin = rect.centre().extend(0.0);
    mesh_cam.colors = Some(view.mesh.vertices.iter().map(|v| (*v - origin).as_vec3().to_array()).collect());
    let positions = frags.shade_vertex_colors_f64(&mesh_cam, &fine).map_err(|e| render_error("positions", e))?;
    mesh_cam.colors = Some(view.normals.iter().map(|n| n.as_vec3().to_array()).collect());
    let normals = frags.shade_vertex_colors_f64(&mesh_cam, &fine).map_err(|e| render_error("normals", e))?;

    let shadow = if settings.shadow_map_px > 0 { Some(ShadowMap::new(world, rect, settings)?) } else { None };
    let view_dir_world = |pixel: usize| {
        let (w, _) = (fine.width as usize, fine.height);
        let uv = Camera::pixel_center(pixel / w, pixel % w);
        world_from_camera.transform_vector(fine.ray(uv)).normalize()
    };
    let shade_px = |pixel: usize| -> [f64; 3] {
        let Some(f) = frags.face(pixel) else { return [0.0; 3] };
        let p = DVec3::from_array(positions[pixel]) + origin;
        let mut n = DVec3::from_array(normals[pixel]).normalize_or_zero();
        // Shade the side that faces the camera (thin or open geometry can be seen from behind).
        if n.dot(view_dir_world(pixel)) > 0.0 {
            n = -n;
        }
        let surface = view.surfaces[f as usize];
        let p_texture = match (surface, &motion) {
            (Surface::Canopy(t), Some(m)) if m.canopy_sway_m > 0.0 => p + m.sway(t),
            _ => p,
        };
        let albedo = world.albedo(surface, p_texture, n);
        let lit = shadow.as_ref().map_or(1.0, |s| s.sunlit(p, n));
        world.shade(albedo, n, lit, world.sky_visibility(p))
    };
    let n_fine = (fine.width * fine.height) as usize;
    let radiance: Vec<[f64; 3]> =
        if settings.parallel { (0..n_fine).into_par_iter().map(shade_px).collect() } else { (0..n_fine).map(shade_px).collect() };

    let (w, h) = (camera.width as usize, camera.height as usize);
    let fw = fine.width as usize;
    let k = ss as usize;
    let inv = 1.0 / (k * k) as f64;
    let pixels: Vec<[u8; 3]> = (0..w * h)
        .map(|i| {
            let (r, c) = (i / w, i % w);
            let mut acc = [0.0f64; 3];
            for dr in 0..k {
                for dc in 0..k {
                    let s = radiance[(r * k + dr) * fw + c * k + dc];
                    acc = [acc[0] + s[0], acc[1] + s[1], acc[2] + s[2]];
                }
            }
            world.appearance.respond(acc.map(|v| v * inv)).map(encode_srgb)
        })
        .collect();
    Ok(RenderedFrame {
        rgb: RgbImage::new(camera.width, camera.height, pixels)?,
        depth: DepthImage::new(camera.width, camera.height, depth_m)?,
        surfaces,
        visible_mesh,
    })
}

/// What every pixel centre of the keyframe seen by `camera` at `world_from_camera` hits (`None`:
/// nothing), without shading: the surface map the sparse-depth top-ups look up.
pub fn surface_map(world: &World, camera: &Camera, world_from_camera: &Pose) -> Result<Vec<Option<Surface>>> {
    let rect = view_rect(world, camera, world_from_camera)?;
    let view = world.mesh_in(rect);
    let mesh_cam = view.mesh.transformed(&world_from_camera.inverse());
    let opts = RasterOptions { near_m: 1e-3, parallel: true };
    let frags = terramesh_render::rasterize_with(&mesh_cam, camera, &opts).map_err(|e| render_error("surface map", e))?;
    Ok(frags.face_ids().iter().map(|&f| (f != terramesh_render::NO_FACE).then(|| view.surfaces[f as usize])).collect())
}

/// The faces of `mesh` listed in `face_ids` (each once, in face order; [`terramesh_render::NO_FACE`]
/// ignored) with only the vertices they use.
fn compact(mesh: &TriMesh, face_ids: &[u32]) -> TriMesh {
    let mut used = vec![false; mesh.faces.len()];
    for &f in face_ids {
        if f != terramesh_render::NO_FACE {
            used[f as usize] = true;
        }
    }
    let mut remap = vec![u32::MAX; mesh.vertices.len()];
    let (mut vertices, mut faces) = (Vec::new(), Vec::new());
    for (_, face) in mesh.faces.iter().enumerate().filter(|(f, _)| used[*f]) {
        faces.push(face.map(|v| {
            if remap[v as usize] == u32::MAX {
                remap[v as usize] = vertices.len() as u32;
                vertices.push(mesh.vertices[v as usize]);
            }
            remap[v as usize]
        }));
    }
    TriMesh { vertices, faces, colors: None, uvs: None }
}

/// Linear value to 8-bit sRGB, with a soft shoulder above 0.8 so bright roofs keep their texture
/// instead of clipping.
fn encode_srgb(v: f64) -> u8 {
    let v = if v > 0.8 { 0.8 + 0.2 * (1.0 - (-(v - 0.8) / 0.2).exp()) } else { v.max(0.0) };
    let s = if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

/// A depth map seen from the sun (a distant, nearly orthographic camera) over the view and everything
/// that can cast a shadow into it.
struct ShadowMap {
    camera: Camera,
    sun_from_world: Pose,
    fragments: Fragments,
    texel_m: f64,
}

impl ShadowMap {
    fn new(world: &World, view: Rect, settings: &RenderSettings) -> Result<Self> {
        let to_sun = world.light.to_sun;
        let (z_lo, z_hi) = world.z_range();
        // Anything up to z_hi within this horizontal reach toward the sun can shade the view.
        let horizontal = to_sun.truncate();
        let reach = if to_sun.z > 1e-3 { (z_hi - z_lo) / to_sun.z } else { 0.0 };
        let shifted = Rect { min: view.min + horizontal * reach, max: view.max + horizontal * reach };
        let region = view.union(shifted).expand(2.0);
        let region = Rect {
            min: region.min.max(world.terrain.extent().min),
            max: region.max.min(world.terrain.extent().max),
        };
        let mesh = world.mesh_in(region);
        let centre = region.centre().extend(0.5 * (z_lo + z_hi));
        let radius = 0.5 * (region.max - region.min).length() + (z_hi - z_lo);
        let distance = 100.0 * radius;
        let z_axis = -to_sun;
        let x_axis = z_axis.cross(DVec3::Z).normalize_or(DVec3::X);
        let y_axis = z_axis.cross(x_axis);
        let world_from_sun = Pose::new(DMat3::from_cols(x_axis, y_axis, z_axis), centre + to_sun * distance)
            .map_err(|e| SynthError::mesh("<sun camera>", e))?;
        let size = settings.shadow_map_px;
        let f = 0.5 * size as f64 * distance / radius;
        let camera = Camera::new(f, f, 0.5 * size as f64, 0.5 * size as f64, size, size)
            .map_err(|e| SynthError::mesh("<sun camera>", e))?;
        let sun_from_world = world_from_sun.inverse();
        let opts = RasterOptions { near_m: 1e-3, parallel: settings.parallel };
        let fragments = terramesh_render::rasterize_with(&mesh.mesh.transformed(&sun_from_world), &camera, &opts)
            .map_err(|e| render_error("shadow map", e))?;
        Ok(Self { camera, sun_from_world, fragments, texel_m: distance / f })
    }

    /// Fraction of the sun that reaches `p` (normal `n`), from a 2 x 2 bilinear percentage-closer test.
    fn sunlit(&self, p: DVec3, n: DVec3) -> f64 {
        // Normal offset against self-shadowing of surfaces seen at a grazing sun.
        let q = self.sun_from_world.transform_point(p + n * (1.5 * self.texel_m));
        let Some(uv) = self.camera.project(q) else { return 1.0 };
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        let g = uv - DVec2::splat(0.5);
        let (x0, y0) = (g.x.floor() as i64, g.y.floor() as i64);
        let (tx, ty) = (g.x - x0 as f64, g.y - y0 as f64);
        let depth = self.fragments.depth();
        let bias = 0.05 + self.texel_m;
        let test = |x: i64, y: i64| -> f64 {
            if x < 0 || y < 0 || x >= w || y >= h {
                return 1.0;
            }
            let d = depth[(y * w + x) as usize];
            if d == 0.0 || q.z <= d + bias { 1.0 } else { 0.0 }
        };
        let top = test(x0, y0) * (1.0 - tx) + test(x0 + 1, y0) * tx;
        let bottom = test(x0, y0 + 1) * (1.0 - tx) + test(x0 + 1, y0 + 1) * tx;
        top * (1.0 - ty) + bottom * ty
    }
}
