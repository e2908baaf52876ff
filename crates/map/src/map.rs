//! The streaming map: keyframe meshes moved to the world frame, rasterised into a tiled height grid and
//! fused cell by cell; the merged mesh kept beside it.

use std::collections::HashMap;

use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::io::RgbTexture;
use terramesh_mesh::{Camera, Pose, TriMesh};

use crate::fusion::{Fusion, FusionParams, Samples, Update, frame_factor, kalman_update};
use crate::{MapError, Result};

/// Cells per tile side.
pub const TILE_CELLS: i64 = 64;
const TILE_LEN: usize = (TILE_CELLS * TILE_CELLS) as usize;

/// Everything that determines a map.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapConfig {
    /// Cell size, metres. Cell (ix, iy) covers x in [ix, ix + 1) * resolution_m, y likewise (world frame,
    /// z up); its centre is at ((ix + 0.5), (iy + 0.5)) * resolution_m.
    pub resolution_m: f64,
    /// The per-cell rule.
    pub fusion: Fusion,
    /// Its parameters.
    pub params: FusionParams,
    /// Keep the concatenation of the world-frame keyframe meshes (the paper's Fig. 6). Memory then grows
    /// with the number of keyframes; turn it off for long streams.
    pub keep_merged_mesh: bool,
    /// Refuse a keyframe whose footprint's bounding box spans more cells than this.
    pub max_cells_per_frame: u64,
    /// EPSG code of the world frame when it is a known projected CRS (`None`: a local metric frame).
    pub epsg: Option<u16>,
    /// CRS coordinates (x, y) of the world frame's origin, metres: world (x, y) lies at
    /// (x + crs_origin_m[0], y + crs_origin_m[1]) in the CRS. A georeferenced flight keeps its world
    /// near the origin (a round UTM position), so `f32` meshes keep their precision, and the rasters
    /// carry the full CRS coordinates.
    #[serde(default)]
    pub crs_origin_m: [f64; 2],
    /// RMS residual, metres, of the alignment that put the poses into the CRS (camera centres to GPS),
    /// when there was one; recorded in `dsm.json`.
    #[serde(default)]
    pub alignment_rms_m: Option<f64>,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.5,
            fusion: Fusion::Robust,
            params: FusionParams::default(),
            keep_merged_mesh: true,
            max_cells_per_frame: 4_000_000,
            epsg: None,
            crs_origin_m: [0.0, 0.0],
            alignment_rms_m: None,
        }
    }
}

impl MapConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        let p = &self.params;
        if !self.crs_origin_m.iter().all(|v| v.is_finite()) {
            return Err(MapError::bad_config("crs_origin_m", format!("{:?}", self.crs_origin_m), "must be finite"));
        }
        if !(self.resolution_m.is_finite() && self.resolution_m >= 1e-3 && self.resolution_m <= 1e3) {
            return Err(MapError::bad_config("resolution_m", self.resolution_m, "must be in [0.001, 1000] m"));
        }
        if !(p.sigma_rel.is_finite() && p.sigma_rel >= 0.0 && p.sigma_floor_m.is_finite() && p.sigma_floor_m > 0.0) {
            return Err(MapError::bad_config("sigma_rel / sigma_floor_m", format!("{} / {}", p.sigma_rel, p.sigma_floor_m), "need sigma_rel >= 0 and sigma_floor_m > 0"));
        }
        if !(p.gate_sigmas > 0.0 && p.frame_gate_sigmas > 0.0 && p.image_weight >= 0.0) {
            return Err(MapError::bad_config("gate_sigmas / frame_gate_sigmas / image_weight", format!("{} / {} / {}", p.gate_sigmas, p.frame_gate_sigmas, p.image_weight), "gates must be > 0, image_weight >= 0"));
        }
        if !(p.frame_outlier_factor > 0.0 && p.frame_outlier_factor <= 1.0) {
            return Err(MapError::bad_config("frame_outlier_factor", p.frame_outlier_factor, "must be in (0, 1]"));
        }
        if self.max_cells_per_frame == 0 {
            return Err(MapError::bad_config("max_cells_per_frame", 0, "must be >= 1"));
        }
        Ok(())
    }
}

/// One tile of [`TILE_CELLS`]^2 cells, allocated when a keyframe first touches it.
#[derive(Clone, Debug)]
pub(crate) struct Tile {
    /// Height estimate, metres (NaN = no data).
    pub height: Vec<f32>,
    /// Its variance, m^2.
    pub variance: Vec<f32>,
    /// Keyframes whose measurement was accepted.
    pub count: Vec<u16>,
    /// Colour of the best view so far.
    pub color: Vec<[u8; 3]>,
    /// Weight of that view (0 = no colour).
    pub color_weight: Vec<f32>,
    /// [`Fusion::Robust`] only: the kept measurements.
    pub samples: Vec<Samples>,
}

impl Tile {
    fn new(fusion: Fusion) -> Self {
        Self {
            height: vec![f32::NAN; TILE_LEN],
            variance: vec![f32::NAN; TILE_LEN],
            count: vec![0; TILE_LEN],
            color: vec![[0; 3]; TILE_LEN],
            color_weight: vec![0.0; TILE_LEN],
            samples: if fusion == Fusion::Robust { vec![Samples::default(); TILE_LEN] } else { Vec::new() },
        }
    }
}

/// What one [`Map::insert`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct InsertStats {
    /// Cells the keyframe's top surface covered.
    pub cells_measured: usize,
    /// Cells whose estimate took the measurement.
    pub cells_accepted: usize,
    /// Cells that rejected it as an outlier.
    pub cells_rejected: usize,
    /// Tiles allocated by this keyframe.
    pub new_tiles: usize,
    /// The keyframe's weight factor from the frame gate (1 unless [`Fusion::Robust`] judged it wrong).
    pub frame_factor: f64,
}

/// One keyframe's top surface on the grid: per cell the highest point of its mesh and what goes with it.
#[derive(Default)]
struct FrameRaster {
    ix0: i64,
    iy0: i64,
    w: usize,
    h: usize,
    z: Vec<f64>,
    range: Vec<f32>,
    radius: Vec<f32>,
    color: Vec<[u8; 3]>,
}

/// A vertex with what the rasteriser interpolates.
#[derive(Clone, Copy)]
struct Corner {
    p: DVec3,
    range: f64,
    radius: f64,
    uv: DVec2,
}

/// The global map. Feed it keyframes in delivery order with [`Map::insert`] or
/// [`Map::insert_with_image`]; read it with [`Map::dsm`] / [`Map::height_at`]; export with
/// [`crate::export`].
pub struct Map {
    config: MapConfig,
    tiles: HashMap<(i64, i64), Tile>,
    merged: TriMesh,
    frames: usize,
    scratch: FrameRaster,
    residuals: Vec<f64>,
}

impl Map {
    /// An empty map.
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config, tiles: HashMap::new(), merged: TriMesh::default(), frames: 0, scratch: FrameRaster::default(), residuals: Vec::new() })
    }

    /// Its configuration.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }

    /// Keyframes fused so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Tiles allocated (memory is proportional to this: it grows with the mapped area, not with time).
    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    /// The concatenation of the world-frame keyframe meshes (empty unless `keep_merged_mesh`).
    pub fn merged_mesh(&self) -> &TriMesh {
        &self.merged
    }

    /// Fuses one keyframe mesh given in its camera frame (x right, y down, z forward) with the pose that
    /// maps it to the world. Without the camera, "where in the image" is the angle off the optical axis,
    /// normalised by the largest one among the mesh's vertices.
    pub fn insert(&mut self, mesh_in_camera: &TriMesh, world_from_camera: &Pose) -> Result<InsertStats> {
        self.insert_impl(mesh_in_camera, world_from_camera, None)
    }

    /// [`Map::insert`] with the keyframe's camera and image: the image position is the pixel's distance
    /// from the principal point over the half diagonal, and cells (and the merged mesh) get colours.
    pub fn insert_with_image(&mut self, mesh_in_camera: &TriMesh, world_from_camera: &Pose, camera: &Camera, image: &RgbTexture) -> Result<InsertStats> {
        if (image.width, image.height) != (camera.width, camera.height) {
            return Err(MapError::ImageSize { got_w: image.width, got_h: image.height, want_w: camera.width, want_h: camera.height });
        }
        self.insert_impl(mesh_in_camera, world_from_camera, Some((camera, image)))
    }

    fn insert_impl(&mut self, mesh: &TriMesh, world_from_camera: &Pose, view: Option<(&Camera, &RgbTexture)>) -> Result<InsertStats> {
        mesh.validate()?;
        let corners = corners(mesh, world_from_camera, view.map(|v| v.0));
        let mut stats = InsertStats { frame_factor: 1.0, ..InsertStats::default() };
        let Some(bounds) = self.footprint(mesh, &corners)? else {
            self.frames += 1;
            return Ok(stats);
        };
        self.rasterise(mesh, &corners, bounds, view);
        stats.cells_measured = self.scratch.z.iter().filter(|z| z.is_finite()).count();
        stats.new_tiles = self.fuse(&mut stats);
        if self.config.keep_merged_mesh {
            let mut world = TriMesh { vertices: corners.iter().map(|c| c.p).collect(), faces: mesh.faces.clone(), colors: None, uvs: None };
            if let Some((_, image)) = view {
                world.colors = Some(corners.iter().map(|c| sample(image, c.uv).map(|v| f32::from(v) / 255.0)).collect());
            }
            self.merged.merge(&world);
        }
        self.frames += 1;
        Ok(stats)
    }

    /// The cell bounding box of the faces in front of the camera, or `None` when there are none.
    fn footprint(&self, mesh: &TriMesh, corners: &[Corner]) -> Result<Option<[i64; 4]>> {
        let res = self.config.resolution_m;
        let (mut lo, mut hi) = (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY));
        for f in &mesh.faces {
            if f.iter().all(|&i| corners[i as usize].range > 0.0) {
                for &i in f {
                    let p = corners[i as usize].p.truncate();
                    lo = lo.min(p);
                    hi = hi.max(p);
                }
            }
        }
        if !lo.x.is_finite() {
            return Ok(None);
        }
        let ix0 = (lo.x / res - 0.5).ceil();
        let ix1 = (hi.x / res - 0.5).floor();
        let iy0 = (lo.y / res - 0.5).ceil();
        let iy1 = (hi.y / res - 0.5).floor();
        let cells = ((ix1 - ix0 + 1.0).max(0.0)) * ((iy1 - iy0 + 1.0).max(0.0));
        if cells > self.config.max_cells_per_frame as f64 {
            return Err(MapError::FrameTooLarge { cells: cells as u64, max: self.config.max_cells_per_frame });
        }
        if cells == 0.0 {
            return Ok(None);
        }
        Ok(Some([ix0 as i64, iy0 as i64, ix1 as i64, iy1 as i64]))
    }

    /// Writes the keyframe's top surface into the scratch raster: every cell centre inside a face's
    /// vertical projection gets that face's height there, the highest face winning (edges count as
    /// inside, as in the ground-truth DSM).
    fn rasterise(&mut self, mesh: &TriMesh, corners: &[Corner], [ix0, iy0, ix1, iy1]: [i64; 4], view: Option<(&Camera, &RgbTexture)>) {
        let res = self.config.resolution_m;
        let s = &mut self.scratch;
        s.ix0 = ix0;
        s.iy0 = iy0;
        s.w = (ix1 - ix0 + 1) as usize;
        s.h = (iy1 - iy0 + 1) as usize;
        let n = s.w * s.h;
        s.z.clear();
        s.z.resize(n, f64::NEG_INFINITY);
        s.range.resize(n, 0.0);
        s.radius.resize(n, 0.0);
        let mut uvs = vec![DVec2::ZERO; if view.is_some() { n } else { 0 }];
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| corners[i as usize]);
            if a.range <= 0.0 || b.range <= 0.0 || c.range <= 0.0 {
                continue;
            }
            let area2 = (b.p.x - a.p.x) * (c.p.y - a.p.y) - (b.p.y - a.p.y) * (c.p.x - a.p.x);
            if area2.abs() < 1e-12 {
                continue;
            }
            let lo = a.p.min(b.p).min(c.p);
            let hi = a.p.max(b.p).max(c.p);
            let cx0 = ((lo.x / res - 0.5).ceil() as i64).max(ix0);
            let cx1 = ((hi.x / res - 0.5).floor() as i64).min(ix1);
            let cy0 = ((lo.y / res - 0.5).ceil() as i64).max(iy0);
            let cy1 = ((hi.y / res - 0.5).floor() as i64).min(iy1);
            let eps = 1e-9 * area2.abs();
            let inv = 1.0 / area2;
            for iy in cy0..=cy1 {
                let py = (iy as f64 + 0.5) * res;
                for ix in cx0..=cx1 {
                    let px = (ix as f64 + 0.5) * res;
                    let w0 = (b.p.x - px) * (c.p.y - py) - (b.p.y - py) * (c.p.x - px);
                    let w1 = (c.p.x - px) * (a.p.y - py) - (c.p.y - py) * (a.p.x - px);
                    let w2 = area2 - w0 - w1;
                    let inside = if area2 > 0.0 { w0 >= -eps && w1 >= -eps && w2 >= -eps } else { w0 <= eps && w1 <= eps && w2 <= eps };
                    if !inside {
                        continue;
                    }
                    let (b0, b1, b2) = (w0 * inv, w1 * inv, w2 * inv);
                    let z = b0 * a.p.z + b1 * b.p.z + b2 * c.p.z;
                    let k = (iy - iy0) as usize * s.w + (ix - ix0) as usize;
                    if z > s.z[k] {
                        s.z[k] = z;
                        s.range[k] = (b0 * a.range + b1 * b.range + b2 * c.range) as f32;
                        s.radius[k] = (b0 * a.radius + b1 * b.radius + b2 * c.radius) as f32;
                        if view.is_some() {
                            uvs[k] = b0 * a.uv + b1 * b.uv + b2 * c.uv;
                        }
                    }
                }
            }
        }
        if let Some((_, image)) = view {
            s.color.clear();
            s.color.extend(uvs.iter().map(|&uv| sample(image, uv)));
        } else {
            s.color.clear();
        }
    }

    /// Fuses the scratch raster into the tiles; returns the number of tiles it allocated.
    fn fuse(&mut self, stats: &mut InsertStats) -> usize {
        let params = self.config.params;
        let fusion = self.config.fusion;
        let use_image = fusion == Fusion::Robust;
        let s = &self.scratch;
        // The frame gate: how far this keyframe is from what two or more others agreed on.
        let mut factor = 1.0;
        if fusion == Fusion::Robust {
            self.residuals.clear();
            let mut sigmas = Vec::new();
            for row in 0..s.h {
                for col in 0..s.w {
                    let k = row * s.w + col;
                    if !s.z[k].is_finite() {
                        continue;
                    }
                    let (ix, iy) = (s.ix0 + col as i64, s.iy0 + row as i64);
                    if let Some(tile) = self.tiles.get(&(ix.div_euclid(TILE_CELLS), iy.div_euclid(TILE_CELLS))) {
                        let c = cell_index(ix, iy);
                        if tile.count[c] >= 2 {
                            self.residuals.push((s.z[k] - f64::from(tile.height[c])).abs());
                            sigmas.push(params.measurement_variance(f64::from(s.range[k]), f64::from(s.radius[k]), true).sqrt());
                        }
                    }
                }
            }
            if !sigmas.is_empty() {
                let mid = sigmas.len() / 2;
                let median_sigma = *sigmas.select_nth_unstable_by(mid, f64::total_cmp).1;
                factor = frame_factor(&mut self.residuals, median_sigma, &params);
            }
        }
        stats.frame_factor = factor;
        let mut new_tiles = 0;
        let (tx0, tx1) = (s.ix0.div_euclid(TILE_CELLS), (s.ix0 + s.w as i64 - 1).div_euclid(TILE_CELLS));
        let (ty0, ty1) = (s.iy0.div_euclid(TILE_CELLS), (s.iy0 + s.h as i64 - 1).div_euclid(TILE_CELLS));
        for ty in ty0..=ty1 {
            for tx in tx0..=tx1 {
                let x0 = (tx * TILE_CELLS).max(s.ix0);
                let x1 = ((tx + 1) * TILE_CELLS - 1).min(s.ix0 + s.w as i64 - 1);
                let y0 = (ty * TILE_CELLS).max(s.iy0);
                let y1 = ((ty + 1) * TILE_CELLS - 1).min(s.iy0 + s.h as i64 - 1);
                let any = (y0..=y1).any(|iy| (x0..=x1).any(|ix| s.z[s.at(ix, iy)].is_finite()));
                if !any {
                    continue;
                }
                let tile = self.tiles.entry((tx, ty)).or_insert_with(|| {
                    new_tiles += 1;
                    Tile::new(fusion)
                });
                for iy in y0..=y1 {
                    for ix in x0..=x1 {
                        let k = s.at(ix, iy);
                        let z = s.z[k];
                        if !z.is_finite() {
                            continue;
                        }
                        let c = cell_index(ix, iy);
                        let var = params.measurement_variance(f64::from(s.range[k]), f64::from(s.radius[k]), use_image);
                        let weight = factor / var;
                        let update = match fusion {
                            Fusion::Kalman => kalman_update(&mut tile.height[c], &mut tile.variance[c], z, var, params.gate_sigmas),
                            Fusion::Robust => {
                                tile.samples[c].push(z, weight);
                                let (h, v) = tile.samples[c].estimate(params.gate_sigmas).expect("a sample was just pushed");
                                tile.height[c] = h as f32;
                                tile.variance[c] = v as f32;
                                if (z - h).powi(2) * weight <= params.gate_sigmas.powi(2) { Update::Accepted } else { Update::Rejected }
                            }
                        };
                        match update {
                            Update::Accepted => {
                                stats.cells_accepted += 1;
                                tile.count[c] = tile.count[c].saturating_add(1);
                            }
                            Update::Rejected => stats.cells_rejected += 1,
                        }
                        // The orthophoto keeps the colour of the most nadir, closest view.
                        let view_weight = (1.0 / params.measurement_variance(f64::from(s.range[k]), f64::from(s.radius[k]), true)) as f32;
                        if !s.color.is_empty() && update == Update::Accepted && view_weight > tile.color_weight[c] {
                            tile.color[c] = s.color[k];
                            tile.color_weight[c] = view_weight;
                        }
                    }
                }
            }
        }
        new_tiles
    }

    /// The fused height at world (x, y) (the cell containing it); `None` where nothing was seen.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let (ix, iy) = self.cell_of(x, y);
        let tile = self.tiles.get(&(ix.div_euclid(TILE_CELLS), iy.div_euclid(TILE_CELLS)))?;
        let h = tile.height[cell_index(ix, iy)];
        (!h.is_nan()).then_some(f64::from(h))
    }

    /// The cell (ix, iy) containing world (x, y).
    pub fn cell_of(&self, x: f64, y: f64) -> (i64, i64) {
        let res = self.config.resolution_m;
        ((x / res).floor() as i64, (y / res).floor() as i64)
    }

    /// The dense raster of the cells seen so far (bounding box of the cells with data, row 0 north).
    pub fn dsm(&self) -> Result<crate::DsmRaster> {
        let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
        for (&(tx, ty), tile) in &self.tiles {
            for (c, h) in tile.height.iter().enumerate() {
                if !h.is_nan() {
                    let ix = tx * TILE_CELLS + (c as i64 % TILE_CELLS);
                    let iy = ty * TILE_CELLS + (c as i64 / TILE_CELLS);
                    lo = (lo.0.min(ix), lo.1.min(iy));
                    hi = (hi.0.max(ix), hi.1.max(iy));
                }
            }
        }
        if lo.0 > hi.0 {
            return Err(MapError::Empty);
        }
        let (w, h) = ((hi.0 - lo.0 + 1) as usize, (hi.1 - lo.1 + 1) as usize);
        let res = self.config.resolution_m;
        let mut out = crate::DsmRaster {
            min_x: lo.0 as f64 * res,
            max_y: (hi.1 + 1) as f64 * res,
            resolution_m: res,
            width: w as u32,
            height: h as u32,
            heights: vec![f32::NAN; w * h],
            variance: vec![f32::NAN; w * h],
            colors: vec![[0; 3]; w * h],
            has_color: vec![false; w * h],
        };
        for (&(tx, ty), tile) in &self.tiles {
            for c in 0..TILE_LEN {
                if tile.height[c].is_nan() {
                    continue;
                }
                let ix = tx * TILE_CELLS + (c as i64 % TILE_CELLS);
                let iy = ty * TILE_CELLS + (c as i64 / TILE_CELLS);
                let k = (hi.1 - iy) as usize * w + (ix - lo.0) as usize;
                out.heights[k] = tile.height[c];
                out.variance[k] = tile.variance[c];
                out.colors[k] = tile.color[c];
                out.has_color[k] = tile.color_weight[c] > 0.0;
            }
        }
        Ok(out)
    }
}

impl FrameRaster {
    #[inline]
    fn at(&self, ix: i64, iy: i64) -> usize {
        (iy - self.iy0) as usize * self.w + (ix - self.ix0) as usize
    }
}

/// Index of global cell (ix, iy) inside its tile.
#[inline]
fn cell_index(ix: i64, iy: i64) -> usize {
    (iy.rem_euclid(TILE_CELLS) * TILE_CELLS + ix.rem_euclid(TILE_CELLS)) as usize
}

/// World positions, ranges, image radii and pixel positions of the mesh's vertices. A vertex behind the
/// camera (z <= 0) gets range 0 and its faces are skipped.
fn corners(mesh: &TriMesh, world_from_camera: &Pose, camera: Option<&Camera>) -> Vec<Corner> {
    let tan = |v: &DVec3| (v.x * v.x + v.y * v.y).sqrt() / v.z;
    let max_tan = mesh.vertices.iter().filter(|v| v.z > 0.0).map(tan).fold(0.0f64, f64::max);
    mesh.vertices
        .iter()
        .map(|&v| {
            let p = world_from_camera.transform_point(v);
            if v.z <= 0.0 {
                return Corner { p, range: 0.0, radius: 1.0, uv: DVec2::ZERO };
            }
            let (radius, uv) = match camera {
                Some(cam) => {
                    let uv = cam.project_unchecked(v);
                    let c = DVec2::new(cam.cx, cam.cy);
                    let half_diag = 0.5 * (f64::from(cam.width).hypot(f64::from(cam.height)));
                    ((uv - c).length() / half_diag, uv)
                }
                None => (if max_tan > 0.0 { tan(&v) / max_tan } else { 0.0 }, DVec2::ZERO),
            };
            Corner { p, range: v.length(), radius: radius.min(1.5), uv }
        })
        .collect()
}

/// The colour of the pixel containing image point `uv` (clamped to the image).
fn sample(image: &RgbTexture, uv: DVec2) -> [u8; 3] {
    let col = (uv.x.floor().max(0.0) as u32).min(image.width - 1);
    let row = (uv.y.floor().max(0.0) as u32).min(image.height - 1);
    image.pixel(row, col).unwrap_or([0; 3])
}
