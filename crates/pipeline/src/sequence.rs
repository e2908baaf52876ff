//! A sequence mapped: every keyframe reconstructed, moved to the world frame with its pose and fused into
//! the global map in delivery order, as a drone would feed it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use terramesh_data::{RgbImage, Sequence};
use terramesh_init::DepthMeasurement;
use terramesh_map::{Fusion, InsertStats, Map, MapConfig};
use terramesh_mesh::io::RgbTexture;
use terramesh_mesh::{Camera, Pose};

use crate::{InitOptions, Method, PipelineError, Reconstructor, RefinerDecision, Result, SharedRefiner, measurements};

/// Everything that decides a map besides its keyframes.
#[derive(Clone, Debug, PartialEq)]
pub struct MapOptions {
    /// Reconstruction method per keyframe.
    pub method: Method,
    /// The initialiser's options.
    pub init: InitOptions,
    /// Cell size, metres; `None`: [`default_resolution`] of the first keyframe's ground sampling distance
    /// (median sparse depth / fx).
    pub resolution_m: Option<f64>,
    /// Per-cell fusion rule.
    pub fusion: Fusion,
    /// EPSG code of the world frame, when the poses are in a known projected CRS.
    pub epsg: Option<u16>,
    /// The world frame's origin in the CRS (easting, northing), metres: added to the rasters'
    /// tiepoint so a georeferenced world stays small (see `MapConfig::crs_origin_m`).
    pub crs_origin_m: [f64; 2],
    /// RMS residual of the alignment to GPS that put the poses in the CRS, metres, when there was one.
    pub alignment_rms_m: Option<f64>,
    /// Keep the merged keyframe meshes (memory grows with the number of keyframes).
    pub keep_merged_mesh: bool,
}

/// 2 x the ground sampling distance, rounded down to 1, 2 or 5 x 10^k metres.
pub fn default_resolution(gsd_m: f64) -> f64 {
    let target = 2.0 * gsd_m;
    let decade = 10f64.powf(target.log10().floor());
    [5.0, 2.0, 1.0].iter().map(|m| m * decade).find(|&r| r <= target * (1.0 + 1e-9)).unwrap_or(decade)
}

/// One keyframe as the mapper takes it.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// Its id in its sequence (`NNNN`).
    pub id: String,
    /// Intrinsics.
    pub camera: Camera,
    /// Pose of the camera in the world.
    pub world_from_camera: Pose,
    /// The RGB image, the camera's size.
    pub rgb: RgbImage,
    /// The sparse depths, at their pixel centres.
    pub measurements: Vec<DepthMeasurement>,
    /// Where the sparse depths came from (named in messages).
    pub sparse_path: PathBuf,
    /// Where the camera came from (named in messages).
    pub cams_path: PathBuf,
}

/// A sequence folder in the TerrainMesh layout, opened and checked for mapping.
#[derive(Clone, Debug)]
pub struct OpenedSequence {
    seq: Sequence,
    ids: Vec<String>,
    points: usize,
    noisy: bool,
}

impl OpenedSequence {
    /// Opens `dir` (depth PNG `depth_scale`) to map it with the sparse depths of `Pcds_{points}` (noisy)
    /// or `Pcds_{points}_gt`; fails on an empty sequence or a missing sparse-depth folder.
    pub fn open(dir: &Path, depth_scale: f64, points: usize, noisy: bool) -> Result<Self> {
        let seq = Sequence::open(dir, depth_scale)?;
        let ids = seq.frame_ids()?;
        if ids.is_empty() {
            return Err(PipelineError::EmptySequence { images: seq.dir().join("Images") });
        }
        let opened = Self { seq, ids, points, noisy };
        let dir = opened.sparse_dir();
        if !dir.is_dir() {
            return Err(PipelineError::NoSparseFolder { dir, points });
        }
        Ok(opened)
    }

    /// The sequence.
    pub fn sequence(&self) -> &Sequence {
        &self.seq
    }

    /// Its keyframe ids, in delivery order.
    pub fn ids(&self) -> &[String] {
        &self.ids
    }

    /// The sparse-depth folder used.
    pub fn sparse_dir(&self) -> PathBuf {
        self.seq.dir().join(terramesh_data::layout::sparse_dir_name(self.points, self.noisy))
    }

    /// Reads keyframe `id` (every image checked against the camera's size).
    pub fn keyframe(&self, id: &str) -> Result<Keyframe> {
        let sample = self.seq.sample(id, self.points, self.noisy)?;
        Ok(Keyframe {
            id: id.to_string(),
            camera: sample.camera,
            world_from_camera: sample.world_from_camera,
            measurements: measurements(&sample.sparse),
            rgb: sample.rgb,
            sparse_path: self.seq.sparse_path(id, self.points, self.noisy),
            cams_path: self.seq.cams_path(id),
        })
    }
}

/// The map resolution a [`Mapper`] with `options` takes when `keyframe` is the first one it fuses: the
/// given one, else [`default_resolution`] of the keyframe's median sparse depth over fx; `None` when the
/// keyframe would be skipped (fewer than 3 sparse depths). The first keyframe, in delivery order, with
/// `Some` decides the map's resolution, so a distributed run decides it before fusing anything.
pub fn resolution_for(options: &MapOptions, keyframe: &Keyframe) -> Option<f64> {
    let meas = &keyframe.measurements;
    if meas.len() < 3 {
        return None;
    }
    Some(match options.resolution_m {
        Some(r) => r,
        None => {
            let mut depths: Vec<f64> = meas.iter().map(|m| m.depth_m).collect();
            let mid = depths.len() / 2;
            let median = *depths.select_nth_unstable_by(mid, f64::total_cmp).1;
            default_resolution(median / keyframe.camera.fx)
        }
    })
}

/// What [`Mapper::add`] did with a keyframe.
#[derive(Clone, Debug, PartialEq)]
pub enum KeyframeOutcome {
    /// Reconstructed and fused.
    Fused(InsertStats),
    /// Too few sparse depths (fewer than 3); the message says so.
    Skipped(String),
}

/// Reconstructs keyframes and fuses them into one map, in the order they are added. The map is created
/// by the first keyframe that is not skipped (its median depth sets the default resolution).
pub struct Mapper {
    options: MapOptions,
    refiner: Option<SharedRefiner>,
    map: Option<Map>,
    reconstructor: Option<Reconstructor>,
    update_s: f64,
    next_key: u32,
    last_decision: Option<RefinerDecision>,
}

impl Mapper {
    /// A mapper with no map yet; `refiner` is needed by [`Method::Refine`].
    pub fn new(options: MapOptions, refiner: Option<SharedRefiner>) -> Self {
        Self { options, refiner, map: None, reconstructor: None, update_s: 0.0, next_key: 0, last_decision: None }
    }

    /// Reconstructs `keyframe` and fuses it with the next key (0, 1, 2 ... in the order keyframes are
    /// added, skipped ones included).
    pub fn add(&mut self, keyframe: &Keyframe) -> Result<KeyframeOutcome> {
        let key = self.next_key;
        self.next_key = self.next_key.checked_add(1).ok_or(PipelineError::Map(terramesh_map::MapError::TooManyKeyframes { frames: key as usize + 1 }))?;
        self.add_keyed(key, keyframe)
    }

    /// Reconstructs `keyframe` and fuses it with `key`, its place in the delivery order of every
    /// keyframe of the map (so that maps of parts of the keyframes merge into the map of all of them).
    pub fn add_keyed(&mut self, key: u32, keyframe: &Keyframe) -> Result<KeyframeOutcome> {
        self.last_decision = None;
        let camera = keyframe.camera;
        if self.reconstructor.as_ref().is_none_or(|r| *r.camera() != camera) {
            self.reconstructor = Some(Reconstructor::new(self.options.method, &self.options.init, camera, self.refiner.clone())?);
        }
        let meas = &keyframe.measurements;
        if meas.len() < 3 {
            return Ok(KeyframeOutcome::Skipped(format!("{}: {} sparse depths, keyframe skipped", keyframe.sparse_path.display(), meas.len())));
        }
        let map = match &mut self.map {
            Some(m) => m,
            None => {
                let resolution_m = resolution_for(&self.options, keyframe).expect("three or more sparse depths");
                let o = &self.options;
                let config = MapConfig {
                    resolution_m,
                    fusion: o.fusion,
                    keep_merged_mesh: o.keep_merged_mesh,
                    epsg: o.epsg,
                    crs_origin_m: o.crs_origin_m,
                    alignment_rms_m: o.alignment_rms_m,
                    ..MapConfig::default()
                };
                self.map.insert(Map::new(config)?)
            }
        };
        let rec = self
            .reconstructor
            .as_mut()
            .expect("set above")
            .reconstruct_keyframe(meas, Some(&keyframe.rgb.pixels))
            .map_err(|e| PipelineError::Reconstructing { path: keyframe.sparse_path.clone(), error: Box::new(e) })?;
        let rgb = &keyframe.rgb;
        let image = RgbTexture::new(rgb.width, rgb.height, rgb.pixels.iter().flatten().copied().collect())?;
        let t = Instant::now();
        let stats = map
            .insert_keyed(key, &rec.mesh, &keyframe.world_from_camera, Some((&camera, &image)))
            .map_err(|error| PipelineError::Fusing { path: keyframe.cams_path.clone(), error })?;
        self.update_s += t.elapsed().as_secs_f64();
        self.last_decision = rec.refiner;
        Ok(KeyframeOutcome::Fused(stats))
    }

    /// What the refiner's consensus and gate decided for the keyframe the last `add` fused (`None`
    /// after a skipped keyframe, and unless the method is [`Method::Refine`]).
    pub fn last_refiner_decision(&self) -> Option<RefinerDecision> {
        self.last_decision
    }

    /// The map so far (`None` until a keyframe was fused).
    pub fn map(&self) -> Option<&Map> {
        self.map.as_ref()
    }

    /// Seconds spent fusing (map updates alone, not reconstruction).
    pub fn update_seconds(&self) -> f64 {
        self.update_s
    }

    /// The map, `None` when no keyframe was fused.
    pub fn into_map(self) -> Option<Map> {
        self.map
    }
}

/// What a caller hears while a sequence is mapped (libraries report progress, binaries draw it).
pub trait MapProgress {
    /// Keyframe `id` was skipped, for the reason `message` gives.
    fn skipped(&self, id: &str, message: &str);
    /// One more keyframe is done (fused or skipped).
    fn keyframe_done(&self);
}

/// A [`MapProgress`] that ignores everything.
pub struct NoMapProgress;

impl MapProgress for NoMapProgress {
    fn skipped(&self, _: &str, _: &str) {}
    fn keyframe_done(&self) {}
}

/// A mapped sequence.
pub struct Mapped {
    /// The map.
    pub map: Map,
    /// Ids of the keyframes that were skipped.
    pub skipped: Vec<String>,
    /// Seconds spent in map updates.
    pub update_s: f64,
    /// The refiner's decision for each fused keyframe ([`Mapper::last_refiner_decision`]; ids named as
    /// `skipped` names them).
    pub refiner: Vec<(String, RefinerDecision)>,
}

/// Maps every keyframe of `seq` in order; fails when none could be fused.
pub fn map_sequence(seq: &OpenedSequence, options: &MapOptions, refiner: Option<SharedRefiner>, progress: &dyn MapProgress) -> Result<Mapped> {
    map_sequences(std::slice::from_ref(seq), options, refiner, progress)
}

/// Maps every keyframe of `seqs` into one map, sequence after sequence, each in order (keys 0, 1, 2 ...
/// over all of them); fails when none could be fused. Skipped ids are named `SEQ/ID` when there are
/// several sequences.
pub fn map_sequences(seqs: &[OpenedSequence], options: &MapOptions, refiner: Option<SharedRefiner>, progress: &dyn MapProgress) -> Result<Mapped> {
    let mut mapper = Mapper::new(options.clone(), refiner);
    let mut skipped = Vec::new();
    let mut decided = Vec::new();
    for seq in seqs {
        for id in seq.ids() {
            let keyframe = seq.keyframe(id)?;
            let name = if seqs.len() > 1 { format!("{}/{id}", seq.sequence().name()) } else { id.clone() };
            if let KeyframeOutcome::Skipped(message) = mapper.add(&keyframe)? {
                progress.skipped(id, &message);
                skipped.push(name);
            } else if let Some(d) = mapper.last_refiner_decision() {
                decided.push((name, d));
            }
            progress.keyframe_done();
        }
    }
    let update_s = mapper.update_seconds();
    let dir = seqs.first().map(OpenedSequence::sparse_dir).unwrap_or_default();
    let map = mapper.into_map().ok_or(PipelineError::NothingToMap { dir })?;
    Ok(Mapped { map, skipped, update_s, refiner: decided })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_resolution_rounds_down_to_a_round_number() {
        assert_eq!(default_resolution(500.0 / 1280.0), 0.5);
        assert_eq!(default_resolution(0.2), 0.2);
        assert_eq!(default_resolution(65.0 / 512.0), 0.2);
        assert_eq!(default_resolution(3.0), 5.0);
    }

    #[test]
    fn pipeline_types_are_send() {
        fn send<T: Send>() {}
        send::<Mapper>();
        send::<Reconstructor>();
        send::<SharedRefiner>();
        send::<Keyframe>();
        send::<PipelineError>();
    }
}
