//! The published TerrainMesh_Data layout: `split/seq/{Cams,Images,Depths,Pcds_N,Pcds_N_gt,Meshes}/NNNN.*`.
//!
//! `Cams/NNNN.txt` holds the intrinsics and the `world_from_camera` pose, `Images/NNNN.png` (or `.jpg`)
//! the RGB keyframe, `Depths/NNNN.png` the dense ground-truth depth, `Pcds_N/NNNN.png` the noisy sparse
//! depth from structure from motion (about N points) and `Pcds_N_gt/NNNN.png` the ground-truth depth at
//! the same pixels. Depth PNGs are 16-bit grey at a per-dataset scale (see [`crate::image_io`]).

use std::path::{Path, PathBuf};

use terramesh_mesh::{Camera, CamsFile, Pose};

use crate::image_io::{self, DepthImage, RgbImage, SparseDepthImage};
use crate::{DataError, Result};

/// The sparse-depth sizes the published data provides (`Pcds_500`, `Pcds_1000`, `Pcds_2000`).
pub const SPARSE_COUNTS: [usize; 3] = [500, 1000, 2000];
/// Depth scale (16-bit values per metre) of the WHU-derived data.
pub const WHU_DEPTH_SCALE: f64 = 64.0;
/// Depth scale of the SensatUrban-derived data.
pub const SENSAT_DEPTH_SCALE: f64 = 100.0;

/// Folder names inside a sequence.
pub mod dirs {
    /// Camera files.
    pub const CAMS: &str = "Cams";
    /// RGB keyframes.
    pub const IMAGES: &str = "Images";
    /// Dense ground-truth depth.
    pub const DEPTHS: &str = "Depths";
    /// Per-keyframe ground-truth meshes.
    pub const MESHES: &str = "Meshes";
}

/// The frame id of the `index`-th keyframe: four digits, `0000`, `0001`, ...
pub fn frame_id(index: usize) -> String {
    format!("{index:04}")
}

/// Folder of the sparse depths with `n` points: `Pcds_n` (noisy) or `Pcds_n_gt` (noiseless).
pub fn sparse_dir_name(n: usize, noisy: bool) -> String {
    if noisy { format!("Pcds_{n}") } else { format!("Pcds_{n}_gt") }
}

fn read_dir_sorted(dir: &Path) -> Result<Vec<std::fs::DirEntry>> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .collect::<std::io::Result<_>>()
        .map_err(|e| DataError::io(dir, e))?;
    entries.sort_by_key(|e| e.file_name());
    Ok(entries)
}

/// A dataset root: one folder per split (`train`, `val`, `test`), one folder per sequence inside.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    root: PathBuf,
    depth_scale: f64,
}

impl Dataset {
    /// Opens a dataset folder; `depth_scale` is its 16-bit values per metre (64 WHU, 100 SensatUrban).
    pub fn open(root: impl AsRef<Path>, depth_scale: f64) -> Result<Self> {
        image_io::check_scale(depth_scale)?;
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(DataError::Missing { path: root });
        }
        Ok(Self { root, depth_scale })
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Its depth scale (values per metre).
    pub fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    /// The splits: sub-folders that hold at least one sequence, `train`, `val`, `test` first, then the
    /// rest by name.
    pub fn splits(&self) -> Result<Vec<String>> {
        let mut names = Vec::new();
        for e in read_dir_sorted(&self.root)? {
            let path = e.path();
            let hidden = e.file_name().to_string_lossy().starts_with('.');
            if !hidden && path.is_dir() && !self.sequences_in(&path)?.is_empty() {
                names.push(e.file_name().to_string_lossy().into_owned());
            }
        }
        let rank = |s: &str| ["train", "val", "test"].iter().position(|&k| k == s).unwrap_or(3);
        names.sort_by(|a, b| rank(a).cmp(&rank(b)).then_with(|| a.cmp(b)));
        Ok(names)
    }

    fn sequences_in(&self, split_dir: &Path) -> Result<Vec<PathBuf>> {
        Ok(read_dir_sorted(split_dir)?
            .into_iter()
            .map(|e| e.path())
            .filter(|p| p.join(dirs::IMAGES).is_dir())
            .collect())
    }

    /// The sequences of one split, sorted by name.
    pub fn sequences(&self, split: &str) -> Result<Vec<Sequence>> {
        let dir = self.root.join(split);
        if !dir.is_dir() {
            return Err(DataError::Missing { path: dir });
        }
        self.sequences_in(&dir)?
            .into_iter()
            .map(|p| Sequence::open_in_split(&p, split, self.depth_scale))
            .collect()
    }

    /// Every sequence of every split.
    pub fn all_sequences(&self) -> Result<Vec<Sequence>> {
        let mut all = Vec::new();
        for s in self.splits()? {
            all.extend(self.sequences(&s)?);
        }
        Ok(all)
    }
}

/// One sequence folder (`split/seq`) and the frames in it.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    dir: PathBuf,
    split: String,
    name: String,
    depth_scale: f64,
}

/// Checks that `dir` is a sequence folder of the layout (it exists and has `Images/`).
pub fn check_sequence_dir(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Err(DataError::NoSequence { path: dir.to_path_buf() });
    }
    if !dir.join(dirs::IMAGES).is_dir() {
        return Err(DataError::NotASequence { path: dir.to_path_buf() });
    }
    Ok(())
}

impl Sequence {
    /// Opens an existing sequence folder (it must contain `Images/`).
    pub fn open(dir: impl AsRef<Path>, depth_scale: f64) -> Result<Self> {
        let dir = dir.as_ref();
        let split = dir
            .parent()
            .and_then(|p| p.file_name())
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self::open_in_split(dir, &split, depth_scale)
    }

    fn open_in_split(dir: &Path, split: &str, depth_scale: f64) -> Result<Self> {
        image_io::check_scale(depth_scale)?;
        check_sequence_dir(dir)?;
        Ok(Self::at(dir, split, depth_scale))
    }

    /// Creates (or reuses) the folder `root/split/name` for writing a sequence.
    pub fn create(root: impl AsRef<Path>, split: &str, name: &str, depth_scale: f64) -> Result<Self> {
        image_io::check_scale(depth_scale)?;
        let dir = root.as_ref().join(split).join(name);
        for sub in [dirs::CAMS, dirs::IMAGES, dirs::DEPTHS] {
            let d = dir.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| DataError::io(&d, e))?;
        }
        Ok(Self::at(&dir, split, depth_scale))
    }

    fn at(dir: &Path, split: &str, depth_scale: f64) -> Self {
        let name = dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        Self { dir: dir.to_path_buf(), split: split.to_string(), name, depth_scale }
    }

    /// The sequence folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Its split (the parent folder's name).
    pub fn split(&self) -> &str {
        &self.split
    }

    /// Its name (the folder's name).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Depth scale (values per metre).
    pub fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    /// Frame ids (file stems of `Images/*.png|jpg|jpeg`), sorted.
    pub fn frame_ids(&self) -> Result<Vec<String>> {
        let mut ids = Vec::new();
        for e in read_dir_sorted(&self.dir.join(dirs::IMAGES))? {
            let p = e.path();
            let ext = p.extension().map(|x| x.to_string_lossy().to_ascii_lowercase());
            let hidden = e.file_name().to_string_lossy().starts_with('.');
            if let (Some("png" | "jpg" | "jpeg"), false, Some(stem)) = (ext.as_deref(), hidden, p.file_stem()) {
                ids.push(stem.to_string_lossy().into_owned());
            }
        }
        ids.sort();
        ids.dedup();
        Ok(ids)
    }

    /// The values of N for which `Pcds_N` (noisy) or `Pcds_N_gt` folders exist, ascending.
    pub fn sparse_counts(&self, noisy: bool) -> Result<Vec<usize>> {
        let mut ns = Vec::new();
        for e in read_dir_sorted(&self.dir)? {
            let name = e.file_name().to_string_lossy().into_owned();
            let rest = name.strip_prefix("Pcds_");
            let n = match (rest, noisy) {
                (Some(r), true) => r.parse::<usize>().ok(),
                (Some(r), false) => r.strip_suffix("_gt").and_then(|r| r.parse::<usize>().ok()),
                _ => None,
            };
            if let Some(n) = n.filter(|_| e.path().is_dir()) {
                ns.push(n);
            }
        }
        ns.sort_unstable();
        Ok(ns)
    }

    /// `Cams/<id>.txt`.
    pub fn cams_path(&self, id: &str) -> PathBuf {
        self.dir.join(dirs::CAMS).join(format!("{id}.txt"))
    }

    /// `Images/<id>.png`, or the `.jpg` / `.jpeg` file when that is the one that exists.
    pub fn image_path(&self, id: &str) -> PathBuf {
        let dir = self.dir.join(dirs::IMAGES);
        ["png", "jpg", "jpeg"]
            .iter()
            .map(|ext| dir.join(format!("{id}.{ext}")))
            .find(|p| p.is_file())
            .unwrap_or_else(|| dir.join(format!("{id}.png")))
    }

    /// `Depths/<id>.png`.
    pub fn depth_path(&self, id: &str) -> PathBuf {
        self.dir.join(dirs::DEPTHS).join(format!("{id}.png"))
    }

    /// `Pcds_<n>/<id>.png` (noisy) or `Pcds_<n>_gt/<id>.png`.
    pub fn sparse_path(&self, id: &str, n: usize, noisy: bool) -> PathBuf {
        self.dir.join(sparse_dir_name(n, noisy)).join(format!("{id}.png"))
    }

    /// `Meshes/<id>.<ext>`.
    pub fn mesh_path(&self, id: &str, ext: &str) -> PathBuf {
        self.dir.join(dirs::MESHES).join(format!("{id}.{ext}"))
    }

    /// Reads `Cams/<id>.txt`.
    pub fn read_cams(&self, id: &str) -> Result<CamsFile> {
        let path = self.cams_path(id);
        CamsFile::read(&path).map_err(|e| DataError::mesh(&path, e))
    }

    /// Reads the RGB keyframe.
    pub fn read_image(&self, id: &str) -> Result<RgbImage> {
        image_io::read_rgb(&self.image_path(id))
    }

    /// Reads the dense ground-truth depth.
    pub fn read_depth(&self, id: &str) -> Result<DepthImage> {
        image_io::read_depth_png(&self.depth_path(id), self.depth_scale)
    }

    /// Reads the sparse depth with `n` points, noisy (SfM) or noiseless.
    pub fn read_sparse(&self, id: &str, n: usize, noisy: bool) -> Result<SparseDepthImage> {
        image_io::read_sparse_png(&self.sparse_path(id, n, noisy), self.depth_scale)
    }

    /// Writes `Cams/<id>.txt`.
    pub fn write_cams(&self, id: &str, cams: &CamsFile) -> Result<()> {
        let path = self.cams_path(id);
        ensure_parent(&path)?;
        cams.write(&path).map_err(|e| DataError::mesh(&path, e))
    }

    /// Writes `Images/<id>.png`.
    pub fn write_image(&self, id: &str, image: &RgbImage) -> Result<()> {
        image_io::write_rgb_png(&self.dir.join(dirs::IMAGES).join(format!("{id}.png")), image)
    }

    /// Writes `Depths/<id>.png` at the sequence's scale.
    pub fn write_depth(&self, id: &str, depth: &DepthImage) -> Result<()> {
        image_io::write_depth_png(&self.depth_path(id), depth, self.depth_scale)
    }

    /// Writes `Pcds_<n>[_gt]/<id>.png` at the sequence's scale.
    pub fn write_sparse(&self, id: &str, n: usize, noisy: bool, sparse: &SparseDepthImage) -> Result<()> {
        image_io::write_sparse_png(&self.sparse_path(id, n, noisy), sparse, self.depth_scale)
    }

    /// Reads one keyframe with the sparse depth of size `n` (noisy or noiseless), checking that every
    /// image has the camera's size.
    pub fn sample(&self, id: &str, n: usize, noisy: bool) -> Result<Sample> {
        let cams = self.read_cams(id)?;
        let camera = cams.camera;
        let check = |path: PathBuf, w: u32, h: u32| -> Result<()> {
            if (w, h) != (camera.width, camera.height) {
                return Err(DataError::SizeMismatch {
                    path,
                    got_w: w,
                    got_h: h,
                    want_w: camera.width,
                    want_h: camera.height,
                });
            }
            Ok(())
        };
        let rgb = self.read_image(id)?;
        check(self.image_path(id), rgb.width, rgb.height)?;
        let depth = self.read_depth(id)?;
        check(self.depth_path(id), depth.width, depth.height)?;
        let sparse = self.read_sparse(id, n, noisy)?;
        check(self.sparse_path(id, n, noisy), sparse.width, sparse.height)?;
        Ok(Sample {
            split: self.split.clone(),
            sequence: self.name.clone(),
            frame_id: id.to_string(),
            rgb,
            camera,
            world_from_camera: cams.world_from_camera,
            depth,
            sparse,
            n_requested: n,
            noisy,
        })
    }
}

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    Ok(())
}

/// One keyframe as a model sees it: RGB, camera, pose, dense depth and one sparse depth.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Split name.
    pub split: String,
    /// Sequence name.
    pub sequence: String,
    /// Frame id (`NNNN`).
    pub frame_id: String,
    /// The RGB image.
    pub rgb: RgbImage,
    /// Intrinsics.
    pub camera: Camera,
    /// Pose of the camera in the world.
    pub world_from_camera: Pose,
    /// Dense ground-truth depth in metres (0 = none).
    pub depth: DepthImage,
    /// Sparse depth (noisy or noiseless); may hold fewer than `n_requested` points.
    pub sparse: SparseDepthImage,
    /// The N of the `Pcds_N` folder it came from.
    pub n_requested: usize,
    /// Whether it is the noisy (SfM) sparse depth.
    pub noisy: bool,
}
