//! The streaming map: keyframe meshes moved to the world frame, rasterised into a tiled height grid and
//! fused cell by cell; the merged mesh kept beside it.

use std::collections::{BTreeMap, HashMap};
use std::sync::OnceLock;

use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::io::RgbTexture;
use terramesh_mesh::{Camera, Pose, TriMesh};

use crate::fusion::{CellViews, Fusion, FusionParams, Update, View, frame_factor, kalman_update};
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
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Tile {
    /// [`Fusion::Kalman`]: the running estimate.
    Kalman(Estimates),
    /// [`Fusion::Robust`]: the kept views; estimates are made when the map is read.
    Robust(Vec<CellViews>),
}

/// Per cell of a tile: height, variance and colour.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Estimates {
    /// Height estimate, metres (NaN = no data).
    pub height: Vec<f32>,
    /// Its variance, m^2.
    pub variance: Vec<f32>,
    /// Colour of the best view so far.
    pub color: Vec<[u8; 3]>,
    /// Weight of that view (0 = no colour).
    pub color_weight: Vec<f32>,
}

impl Estimates {
    fn new() -> Self {
        Self { height: vec![f32::NAN; TILE_LEN], variance: vec![f32::NAN; TILE_LEN], color: vec![[0; 3]; TILE_LEN], color_weight: vec![0.0; TILE_LEN] }
    }
}

impl Tile {
    fn new(fusion: Fusion) -> Self {
        match fusion {
            Fusion::Kalman => Tile::Kalman(Estimates::new()),
            Fusion::Robust => Tile::Robust(vec![CellViews::default(); TILE_LEN]),
        }
    }
}

/// The robust map as read: every keyframe's frame-gate factor and every tile's estimates.
#[derive(Debug)]
struct Finalised {
    factors: BTreeMap<u32, f64>,
    tiles: HashMap<(i64, i64), Estimates>,
}

/// What one [`Map::insert`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct InsertStats {
    /// Cells the keyframe's top surface covered.
    pub cells_measured: usize,
    /// Cells whose estimate took the measurement ([`Fusion::Robust`]: cells that kept the view among
    /// their best).
    pub cells_accepted: usize,
    /// Cells that rejected it as an outlier ([`Fusion::Robust`]: cells whose best views were all better).
    pub cells_rejected: usize,
    /// Tiles allocated by this keyframe.
    pub new_tiles: usize,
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
///
/// A [`Fusion::Robust`] map is a function of the *set* of keyframes it saw (each with its key), not of
/// their order: maps of any partition of the keyframes, [`Map::merge`]d in any order, equal the map of
/// all of them inserted one by one, down to the bytes of [`Map::to_bytes`] and of every export. A
/// [`Fusion::Kalman`] map is sequential by definition and does not merge.
pub struct Map {
    config: MapConfig,
    tiles: HashMap<(i64, i64), Tile>,
    merged: TriMesh,
    frames: usize,
    scratch: FrameRaster,
    finalised: OnceLock<Finalised>,
    pinned_factors: Option<BTreeMap<u32, f64>>,
}

impl Map {
    /// An empty map.
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config, tiles: HashMap::new(), merged: TriMesh::default(), frames: 0, scratch: FrameRaster::default(), finalised: OnceLock::new(), pinned_factors: None })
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
    /// maps it to the world, with key [`Map::frames`] (its place in delivery order). Without the camera,
    /// "where in the image" is the angle off the optical axis, normalised by the largest one among the
    /// mesh's vertices.
    pub fn insert(&mut self, mesh_in_camera: &TriMesh, world_from_camera: &Pose) -> Result<InsertStats> {
        let key = self.next_key()?;
        self.insert_keyed(key, mesh_in_camera, world_from_camera, None)
    }

    /// [`Map::insert`] with the keyframe's camera and image: the image position is the pixel's distance
    /// from the principal point over the half diagonal, and cells (and the merged mesh) get colours.
    pub fn insert_with_image(&mut self, mesh_in_camera: &TriMesh, world_from_camera: &Pose, camera: &Camera, image: &RgbTexture) -> Result<InsertStats> {
        let key = self.next_key()?;
        self.insert_keyed(key, mesh_in_camera, world_from_camera, Some((camera, image)))
    }

    fn next_key(&self) -> Result<u32> {
        u32::try_from(self.frames).map_err(|_| MapError::TooManyKeyframes { frames: self.frames })
    }

    /// Fuses one keyframe with an explicit `key` (unique per map: its place in the delivery order of all
    /// keyframes, so that maps of parts of a flight built apart [`Map::merge`] into the map of the whole),
    /// and with its camera and image when given (see [`Map::insert_with_image`]).
    pub fn insert_keyed(&mut self, key: u32, mesh_in_camera: &TriMesh, world_from_camera: &Pose, view: Option<(&Camera, &RgbTexture)>) -> Result<InsertStats> {
        if let Some((camera, image)) = view
            && (image.width, image.height) != (camera.width, camera.height)
        {
            return Err(MapError::ImageSize { got_w: image.width, got_h: image.height, want_w: camera.width, want_h: camera.height });
        }
        self.finalised = OnceLock::new();
        let mesh = mesh_in_camera;
        mesh.validate()?;
        let corners = corners(mesh, world_from_camera, view.map(|v| v.0));
        let mut stats = InsertStats::default();
        let Some(bounds) = self.footprint(mesh, &corners)? else {
            self.frames += 1;
            return Ok(stats);
        };
        self.rasterise(mesh, &corners, bounds, view);
        stats.cells_measured = self.scratch.z.iter().filter(|z| z.is_finite()).count();
        stats.new_tiles = self.fuse(key, &mut stats);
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
    fn fuse(&mut self, key: u32, stats: &mut InsertStats) -> usize {
        let params = self.config.params;
        let fusion = self.config.fusion;
        let use_image = fusion == Fusion::Robust;
        let s = &self.scratch;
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
                        let rgb = (!s.color.is_empty()).then(|| s.color[k]);
                        let update = match tile {
                            Tile::Kalman(t) => {
                                let update = kalman_update(&mut t.height[c], &mut t.variance[c], z, var, params.gate_sigmas);
                                // The orthophoto keeps the colour of the most nadir, closest view.
                                let view_weight = (1.0 / params.measurement_variance(f64::from(s.range[k]), f64::from(s.radius[k]), true)) as f32;
                                if let Some(rgb) = rgb
                                    && update == Update::Accepted
                                    && view_weight > t.color_weight[c]
                                {
                                    t.color[c] = rgb;
                                    t.color_weight[c] = view_weight;
                                }
                                update
                            }
                            Tile::Robust(views) => {
                                let view = View { key, height: z as f32, weight: (1.0 / var) as f32, rgb };
                                if views[c].push(view) { Update::Accepted } else { Update::Rejected }
                            }
                        };
                        match update {
                            Update::Accepted => stats.cells_accepted += 1,
                            Update::Rejected => stats.cells_rejected += 1,
                        }
                    }
                }
            }
        }
        new_tiles
    }

    /// The robust map's estimates (made once after each change).
    fn finalised(&self) -> &Finalised {
        self.finalised.get_or_init(|| {
            let factors = self.pinned_factors.clone().unwrap_or_else(|| self.gate_samples().factors(&self.config.params));
            let gate = self.config.params.gate_sigmas;
            let factor = |k: u32| factors.get(&k).copied().unwrap_or(1.0);
            let tiles = self
                .tiles
                .iter()
                .filter_map(|(&at, tile)| match tile {
                    Tile::Kalman(_) => None,
                    Tile::Robust(views) => {
                        let mut e = Estimates::new();
                        for (c, cell) in views.iter().enumerate() {
                            if let Some(est) = cell.estimate(gate, factor) {
                                e.height[c] = est.height as f32;
                                e.variance[c] = est.variance as f32;
                                if let Some(rgb) = est.rgb {
                                    e.color[c] = rgb;
                                    e.color_weight[c] = 1.0;
                                }
                            }
                        }
                        Some((at, e))
                    }
                })
                .collect();
            Finalised { factors, tiles }
        })
    }

    /// The frame gate of [`Fusion::Robust`], decided on the whole map: per keyframe key, the factor its
    /// weights are multiplied by, for the keyframes it judged wrong (the others keep 1). A keyframe is
    /// judged on the cells where two or more other keyframes' views are kept, by the median of
    /// |its height - the cell's ungated weighted median| against the median standard deviation of its
    /// views there ([`frame_factor`]). Empty for [`Fusion::Kalman`] (its gate is per cell).
    ///
    /// A map holding only some tile blocks of a larger map gives the factors of the larger map once they
    /// are pinned ([`Map::pin_frame_factors`]); they are computed from every block's [`Map::gate_samples`].
    pub fn frame_factors(&self) -> BTreeMap<u32, f64> {
        if let Some(f) = self.finalised.get() {
            return f.factors.clone();
        }
        if let Some(f) = &self.pinned_factors {
            return f.clone();
        }
        self.gate_samples().factors(&self.config.params)
    }

    /// The frame gate's evidence in this map: per keyframe key, the residual and standard deviation of
    /// each of its views in a cell where three or more views are kept. Each cell's samples depend on that
    /// cell alone, so the samples of disjoint tile blocks, [`GateSamples::merge`]d, are the samples of
    /// the whole map, and [`GateSamples::factors`] of them its [`Map::frame_factors`]. Empty for
    /// [`Fusion::Kalman`].
    pub fn gate_samples(&self) -> GateSamples {
        let params = self.config.params;
        let mut per_key: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
        for tile in self.tiles.values() {
            let Tile::Robust(views) = tile else { continue };
            for cell in views.iter().filter(|c| c.n >= 3) {
                let consensus = cell.estimate(params.gate_sigmas, |_| 1.0).expect("three views").height;
                for v in cell.as_slice() {
                    per_key.entry(v.key).or_default().push(((f64::from(v.height) - consensus).abs(), (1.0 / f64::from(v.weight)).sqrt()));
                }
            }
        }
        let mut samples = GateSamples { per_key };
        samples.canonicalise();
        samples
    }

    /// Uses `factors` (the [`Map::frame_factors`] of the whole map, from the merged
    /// [`Map::gate_samples`] of all its blocks) for this map's estimates instead of the factors of the
    /// tiles it holds, so that a map holding some tile blocks estimates them as the whole map does. The
    /// pin stays through inserts, merges and [`Map::retain_tiles`]; it is not part of [`Map::to_bytes`].
    pub fn pin_frame_factors(&mut self, factors: BTreeMap<u32, f64>) {
        self.finalised = OnceLock::new();
        self.pinned_factors = Some(factors);
    }

    /// Sets the keyframe count the exports report (`dsm.json`'s `frames`): a map assembled from tile
    /// blocks counts a keyframe once per block it touched, and is told the true count this way.
    pub fn set_frames(&mut self, frames: usize) {
        self.frames = frames;
    }

    /// The estimates of tile `at`, if allocated.
    fn estimates(&self, at: (i64, i64)) -> Option<&Estimates> {
        match self.tiles.get(&at)? {
            Tile::Kalman(e) => Some(e),
            Tile::Robust(_) => self.finalised().tiles.get(&at),
        }
    }

    /// Adds the keyframes of `other` (a map with the same configuration, built from other keyframes with
    /// other keys) to this one. For [`Fusion::Robust`] the result does not depend on how the keyframes
    /// were split or in which order maps are merged: merging is associative and commutative, and a map
    /// merged from parts equals the map of all keyframes inserted one by one. The merged meshes (when
    /// kept) are concatenated in merge order. [`Fusion::Kalman`] maps do not merge.
    pub fn merge(&mut self, other: &Map) -> Result<()> {
        if self.config.fusion != Fusion::Robust {
            return Err(MapError::NotMergeable { fusion: self.config.fusion.to_string() });
        }
        let strip = |c: &MapConfig| MapConfig { keep_merged_mesh: false, ..c.clone() };
        if strip(&self.config) != strip(&other.config) {
            return Err(MapError::ConfigMismatch { ours: format!("{:?}", strip(&self.config)), theirs: format!("{:?}", strip(&other.config)) });
        }
        self.finalised = OnceLock::new();
        for (&at, tile) in &other.tiles {
            let Tile::Robust(theirs) = tile else { unreachable!("a robust map holds robust tiles") };
            match self.tiles.entry(at) {
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(tile.clone());
                }
                std::collections::hash_map::Entry::Occupied(mut e) => {
                    let Tile::Robust(ours) = e.get_mut() else { unreachable!("a robust map holds robust tiles") };
                    for (a, b) in ours.iter_mut().zip(theirs) {
                        a.merge(b);
                    }
                }
            }
        }
        self.frames += other.frames;
        if self.config.keep_merged_mesh {
            self.merged.merge(&other.merged);
        }
        Ok(())
    }

    /// Keeps only the tiles for which `keep((tx, ty))` holds (tile (tx, ty) holds cells ix in
    /// [tx, tx + 1) * [`TILE_CELLS`], iy likewise): a keyframe's map split by the tile blocks that reduce it.
    pub fn retain_tiles(&mut self, mut keep: impl FnMut((i64, i64)) -> bool) {
        self.finalised = OnceLock::new();
        self.tiles.retain(|&at, _| keep(at));
    }

    /// The allocated tiles, sorted.
    pub fn tiles(&self) -> Vec<(i64, i64)> {
        let mut t: Vec<_> = self.tiles.keys().copied().collect();
        t.sort_unstable();
        t
    }

    /// The fused height at world (x, y) (the cell containing it); `None` where nothing was seen.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let (ix, iy) = self.cell_of(x, y);
        let tile = self.estimates((ix.div_euclid(TILE_CELLS), iy.div_euclid(TILE_CELLS)))?;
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
        let tiles: Vec<((i64, i64), &Estimates)> = self.tiles.keys().filter_map(|&at| Some((at, self.estimates(at)?))).collect();
        for &((tx, ty), tile) in &tiles {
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
        for &((tx, ty), tile) in &tiles {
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

/// The first bytes of [`Map::to_bytes`].
const STATE_MAGIC: &[u8; 8] = b"TMMAPST1";

impl Map {
    /// The fusion state of a [`Fusion::Robust`] map as bytes: its configuration, keyframe count and every
    /// tile's kept views, in a canonical order, so two equal maps give equal bytes (the merged mesh is
    /// not included). Layout, little-endian: `TMMAPST1`, u32 length + JSON of the [`MapConfig`], u64
    /// keyframes, u64 tiles, then per tile (sorted) i64 tx, i64 ty and per cell (row-major in the tile)
    /// u8 view count and per view u32 key, f32 height, f32 weight, u8 has-colour, 3 x u8 colour.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        if self.config.fusion != Fusion::Robust {
            return Err(MapError::NotMergeable { fusion: self.config.fusion.to_string() });
        }
        let config = serde_json::to_vec(&self.config).expect("a map config encodes as JSON");
        let mut out = Vec::with_capacity(32 + config.len() + self.tiles.len() * TILE_LEN * 2);
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&(config.len() as u32).to_le_bytes());
        out.extend_from_slice(&config);
        out.extend_from_slice(&(self.frames as u64).to_le_bytes());
        out.extend_from_slice(&(self.tiles.len() as u64).to_le_bytes());
        for at in self.tiles() {
            let Tile::Robust(cells) = &self.tiles[&at] else { unreachable!("a robust map holds robust tiles") };
            out.extend_from_slice(&at.0.to_le_bytes());
            out.extend_from_slice(&at.1.to_le_bytes());
            for cell in cells {
                out.push(cell.n);
                for v in cell.as_slice() {
                    out.extend_from_slice(&v.key.to_le_bytes());
                    out.extend_from_slice(&v.height.to_le_bytes());
                    out.extend_from_slice(&v.weight.to_le_bytes());
                    out.push(u8::from(v.rgb.is_some()));
                    out.extend_from_slice(&v.rgb.unwrap_or_default());
                }
            }
        }
        Ok(out)
    }

    /// Reads [`Map::to_bytes`] back (without a merged mesh); refuses anything that is not a canonical
    /// state, so that equal maps keep equal bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Map> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(8)? != STATE_MAGIC {
            return Err(MapError::bad_state(0, "does not start with TMMAPST1"));
        }
        let len = r.u32()? as usize;
        let config: MapConfig = serde_json::from_slice(r.take(len)?).map_err(|e| MapError::bad_state(12, format!("map config: {e}")))?;
        if config.fusion != Fusion::Robust {
            return Err(MapError::NotMergeable { fusion: config.fusion.to_string() });
        }
        let mut map = Map::new(config)?;
        map.frames = usize::try_from(r.u64()?).map_err(|_| MapError::bad_state(r.at, "keyframe count too large"))?;
        let tiles = r.u64()?;
        let mut last = None;
        for _ in 0..tiles {
            let at = (r.u64()? as i64, r.u64()? as i64);
            if last.is_some_and(|l| l >= at) {
                return Err(MapError::bad_state(r.at, "tiles out of order"));
            }
            last = Some(at);
            let mut cells = vec![CellViews::default(); TILE_LEN];
            for cell in &mut cells {
                let n = r.take(1)?[0] as usize;
                if n > crate::fusion::MAX_SAMPLES {
                    return Err(MapError::bad_state(r.at, format!("{n} views in a cell, at most {}", crate::fusion::MAX_SAMPLES)));
                }
                for i in 0..n {
                    let key = r.u32()?;
                    let height = f32::from_bits(r.u32()?);
                    let weight = f32::from_bits(r.u32()?);
                    let b = r.take(4)?;
                    let rgb = match b[0] {
                        0 if b[1..] == [0, 0, 0] => None,
                        1 => Some([b[1], b[2], b[3]]),
                        _ => return Err(MapError::bad_state(r.at, "bad colour flag")),
                    };
                    if !(height.is_finite() && weight.is_finite() && weight > 0.0) {
                        return Err(MapError::bad_state(r.at, format!("view height {height} / weight {weight}: need finite and weight > 0")));
                    }
                    let view = View { key, height, weight, rgb };
                    if i > 0 && !cell.views[i - 1].better(&view).is_lt() {
                        return Err(MapError::bad_state(r.at, "views out of order"));
                    }
                    cell.views[i] = view;
                    cell.n += 1;
                }
            }
            map.tiles.insert(at, Tile::Robust(cells));
        }
        if r.at != bytes.len() {
            return Err(MapError::bad_state(r.at, "trailing bytes"));
        }
        Ok(map)
    }
}

/// A cursor over [`Map::to_bytes`].
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or_else(|| MapError::bad_state(self.at, "truncated"))?;
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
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

/// The frame gate's evidence of a map or of some of its tile blocks ([`Map::gate_samples`]): per
/// keyframe key, the (residual, standard deviation) pairs of its views, in metres, sorted.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GateSamples {
    per_key: BTreeMap<u32, Vec<(f64, f64)>>,
}

/// The first bytes of [`GateSamples::to_bytes`].
const GATE_MAGIC: &[u8; 8] = b"TMGATES1";

impl GateSamples {
    fn canonicalise(&mut self) {
        for v in self.per_key.values_mut() {
            v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
        }
    }

    /// Adds the samples of `other` (other tile blocks of the same map). Associative and commutative.
    pub fn merge(&mut self, other: &GateSamples) {
        for (&k, v) in &other.per_key {
            self.per_key.entry(k).or_default().extend_from_slice(v);
        }
        self.canonicalise();
    }

    /// Keyframes with samples.
    pub fn keys(&self) -> usize {
        self.per_key.len()
    }

    /// The frame factors these samples decide (as [`Map::frame_factors`]: only the keyframes judged
    /// wrong, with `params.frame_outlier_factor`).
    pub fn factors(&self, params: &FusionParams) -> BTreeMap<u32, f64> {
        self.per_key
            .iter()
            .filter_map(|(&key, pairs)| {
                let mut residuals: Vec<f64> = pairs.iter().map(|p| p.0).collect();
                let mut sigmas: Vec<f64> = pairs.iter().map(|p| p.1).collect();
                let mid = sigmas.len() / 2;
                let median_sigma = *sigmas.select_nth_unstable_by(mid, f64::total_cmp).1;
                let f = frame_factor(&mut residuals, median_sigma, params);
                (f != 1.0).then_some((key, f))
            })
            .collect()
    }

    /// The samples as bytes, little-endian: `TMGATES1`, u64 keys, then per key (ascending) u32 key,
    /// u64 count and per sample (sorted) f64 residual, f64 sigma.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = GATE_MAGIC.to_vec();
        out.extend_from_slice(&(self.per_key.len() as u64).to_le_bytes());
        for (&k, v) in &self.per_key {
            out.extend_from_slice(&k.to_le_bytes());
            out.extend_from_slice(&(v.len() as u64).to_le_bytes());
            for &(r, s) in v {
                out.extend_from_slice(&r.to_le_bytes());
                out.extend_from_slice(&s.to_le_bytes());
            }
        }
        out
    }

    /// Reads [`GateSamples::to_bytes`] back; refuses anything not canonical.
    pub fn from_bytes(bytes: &[u8]) -> Result<GateSamples> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(8)? != GATE_MAGIC {
            return Err(MapError::bad_state(0, "does not start with TMGATES1"));
        }
        let keys = r.u64()?;
        let mut per_key = BTreeMap::new();
        let mut last: Option<u32> = None;
        for _ in 0..keys {
            let key = r.u32()?;
            if last.is_some_and(|l| l >= key) {
                return Err(MapError::bad_state(r.at, "keys out of order"));
            }
            last = Some(key);
            let n = r.u64()?;
            if n == 0 || n > (bytes.len() / 16) as u64 {
                return Err(MapError::bad_state(r.at, format!("{n} samples for one key")));
            }
            let mut v = Vec::with_capacity(n as usize);
            for _ in 0..n {
                let a = f64::from_bits(r.u64()?);
                let b = f64::from_bits(r.u64()?);
                if !(a.is_finite() && b.is_finite() && a >= 0.0 && b > 0.0) {
                    return Err(MapError::bad_state(r.at, format!("gate sample ({a}, {b}): need finite, residual >= 0, sigma > 0")));
                }
                if v.last().is_some_and(|&(pa, pb): &(f64, f64)| pa.total_cmp(&a).then(pb.total_cmp(&b)).is_gt()) {
                    return Err(MapError::bad_state(r.at, "samples out of order"));
                }
                v.push((a, b));
            }
            per_key.insert(key, v);
        }
        if r.at != bytes.len() {
            return Err(MapError::bad_state(r.at, "trailing bytes"));
        }
        Ok(GateSamples { per_key })
    }
}
