//! COLMAP sparse models (`sparse/0/`): `cameras`, `images` and `points3D`, each as `.bin` or `.txt`, in
//! the layout of COLMAP's `src/colmap/scene/reconstruction_io_{binary,text}.cc` (COLMAP 3.x and 4.x).
//! COLMAP 4 also writes `rigs` and `frames`; the image records already hold each image's composed
//! `cam_from_world`, so those two files are not needed here.
//!
//! Binary layout, little-endian (`u64` counts first):
//! - `cameras.bin`: per camera `CAMERA_ID u32, MODEL_ID i32, WIDTH u64, HEIGHT u64, PARAMS f64[n(model)]`;
//! - `images.bin`: per image `IMAGE_ID u32, QW QX QY QZ f64, TX TY TZ f64, CAMERA_ID u32, NAME (NUL-ended),
//!   NUM_POINTS2D u64, then (X f64, Y f64, POINT3D_ID u64) each` (`u64::MAX` = not triangulated);
//! - `points3D.bin`: per point `POINT3D_ID u64, X Y Z f64, R G B u8, ERROR f64, TRACK_LENGTH u64, then
//!   (IMAGE_ID u32, POINT2D_IDX u32) each`.
//!
//! The text files hold the same fields, one record per line (`images.txt`: two lines per image, the
//! second `POINTS2D[] as (X, Y, POINT3D_ID)`, -1 = none); `#` starts a comment. `QW..TZ` is
//! `cam_from_world`; an image without a pose (non-finite quaternion) is not registered.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use terramesh_mesh::Pose;
use terramesh_mesh::glam::{DMat3, DQuat, DVec2, DVec3};

use crate::reconstruction::{ModelCamera, ModelImage, Point2D, Point3D, Reconstruction};
use crate::{CameraModel, IngestError, Result};

/// Which form a model folder holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    /// `cameras.bin`, `images.bin`, `points3D.bin`.
    Binary,
    /// `cameras.txt`, `images.txt`, `points3D.txt`.
    Text,
}

const FILES: [&str; 3] = ["cameras", "images", "points3D"];

/// Reads a model folder: the binary files when `cameras.bin` is there, else the text files.
pub fn read_model(dir: &Path) -> Result<Reconstruction> {
    if !dir.is_dir() {
        return Err(IngestError::io(dir, std::io::Error::new(std::io::ErrorKind::NotFound, "no such model folder")));
    }
    let format = if dir.join("cameras.bin").is_file() {
        ModelFormat::Binary
    } else if dir.join("cameras.txt").is_file() {
        ModelFormat::Text
    } else {
        return Err(IngestError::MissingModelFile { dir: dir.to_path_buf(), file: "cameras" });
    };
    read_model_as(dir, format)
}

/// Reads a model folder in the given form.
pub fn read_model_as(dir: &Path, format: ModelFormat) -> Result<Reconstruction> {
    let ext = match format {
        ModelFormat::Binary => "bin",
        ModelFormat::Text => "txt",
    };
    let mut paths = Vec::new();
    for f in FILES {
        let p = dir.join(format!("{f}.{ext}"));
        if !p.is_file() {
            return Err(IngestError::MissingModelFile { dir: dir.to_path_buf(), file: f });
        }
        paths.push(p);
    }
    let read = |p: &PathBuf| std::fs::read(p).map_err(|e| IngestError::io(p, e));
    match format {
        ModelFormat::Binary => parse_binary(&read(&paths[0])?, &read(&paths[1])?, &read(&paths[2])?, dir),
        ModelFormat::Text => {
            let text = |p: &PathBuf| String::from_utf8(read(p)?).map_err(|_| IngestError::parse(p, 0, "not UTF-8 text"));
            parse_text(&text(&paths[0])?, &text(&paths[1])?, &text(&paths[2])?, dir)
        }
    }
}

/// A binary model from the bytes of its three files (the fuzzable entry point of [`read_model`]);
/// `dir` names the model in errors.
pub fn parse_binary(cameras: &[u8], images: &[u8], points: &[u8], dir: &Path) -> Result<Reconstruction> {
    let rec = Reconstruction {
        cameras: cameras_bin(cameras, &dir.join("cameras.bin"))?,
        images: images_bin(images, &dir.join("images.bin"))?,
        points: points_bin(points, &dir.join("points3D.bin"))?,
    };
    rec.validate(dir)?;
    Ok(rec)
}

/// A text model from the text of its three files; `dir` names the model in errors.
pub fn parse_text(cameras: &str, images: &str, points: &str, dir: &Path) -> Result<Reconstruction> {
    let rec = Reconstruction {
        cameras: cameras_txt(cameras, &dir.join("cameras.txt"))?,
        images: images_txt(images, &dir.join("images.txt"))?,
        points: points_txt(points, &dir.join("points3D.txt"))?,
    };
    rec.validate(dir)?;
    Ok(rec)
}

/// A little-endian cursor that names the file and offset when it runs out.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.bytes.len() - self.at < n {
            return Err(IngestError::Truncated { path: self.path.to_path_buf(), offset: self.bytes.len(), what: what.to_string() });
        }
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// A count whose records of `record_bytes` each must still fit in the file (so a corrupt count
    /// fails here rather than reserving memory for it).
    fn count(&mut self, record_bytes: usize, what: &str) -> Result<usize> {
        let n = self.u64(what)?;
        let left = (self.bytes.len() - self.at) as u64;
        if n.saturating_mul(record_bytes as u64) > left {
            return Err(IngestError::Truncated { path: self.path.to_path_buf(), offset: self.bytes.len(), what: format!("{n} {what}") });
        }
        Ok(n as usize)
    }
    fn end(&self) -> Result<()> {
        if self.at != self.bytes.len() {
            return Err(IngestError::parse(self.path, 0, format!("{} bytes after the last record", self.bytes.len() - self.at)));
        }
        Ok(())
    }
}

fn dimension(v: u64, path: &Path, id: u32) -> Result<u32> {
    u32::try_from(v).ok().filter(|&v| v > 0).ok_or_else(|| IngestError::parse(path, 0, format!("camera {id}: image size {v} is not a positive 32-bit number")))
}

fn param_count(model_id: i32) -> Option<usize> {
    // COLMAP's ids for the models read here; others are reported by `CameraModel::from_colmap`.
    Some(match model_id {
        0 => 3,
        1 | 2 => 4,
        3 => 5,
        4 => 8,
        6 => 12,
        _ => return None,
    })
}

fn cameras_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u32, ModelCamera>> {
    let mut r = Reader { bytes, at: 0, path };
    let n = r.count(24, "cameras")?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32("CAMERA_ID")?;
        let model_id = r.i32("MODEL_ID")?;
        let width = r.u64("WIDTH")?;
        let height = r.u64("HEIGHT")?;
        let count = param_count(model_id).ok_or(IngestError::UnsupportedCameraModel { model: format!("id {model_id}") })?;
        let params = (0..count).map(|_| r.f64("PARAMS")).collect::<Result<Vec<_>>>()?;
        let model = CameraModel::from_colmap(model_id, &params)?;
        out.insert(id, ModelCamera { model, width: dimension(width, path, id)?, height: dimension(height, path, id)? });
    }
    r.end()?;
    Ok(out)
}

/// `world_from_camera` from COLMAP's `cam_from_world` (unit quaternion w, x, y, z and translation);
/// `None` for an image without a pose.
fn pose_from_colmap(q: [f64; 4], t: [f64; 3]) -> Option<Pose> {
    let quat = DQuat::from_xyzw(q[1], q[2], q[3], q[0]);
    if !quat.is_finite() || !t.iter().all(|v| v.is_finite()) || quat.length() < 1e-9 {
        return None;
    }
    let cam_from_world = Pose { rotation: DMat3::from_quat(quat.normalize()), translation: DVec3::from_array(t) };
    Some(cam_from_world.inverse())
}

fn images_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u32, ModelImage>> {
    let mut r = Reader { bytes, at: 0, path };
    let n = r.count(73, "images")?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32("IMAGE_ID")?;
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = r.f64("QW QX QY QZ")?;
        }
        let mut t = [0.0; 3];
        for v in &mut t {
            *v = r.f64("TX TY TZ")?;
        }
        let camera_id = r.u32("CAMERA_ID")?;
        let mut name = Vec::new();
        loop {
            match r.u8("NAME")? {
                0 => break,
                c => name.push(c),
            }
        }
        let name = String::from_utf8(name).map_err(|_| IngestError::parse(path, 0, format!("image {id}: name is not UTF-8")))?;
        let np = r.count(24, "POINTS2D")?;
        let mut points2d = Vec::with_capacity(np);
        for _ in 0..np {
            let x = r.f64("POINTS2D X")?;
            let y = r.f64("POINTS2D Y")?;
            let pid = r.u64("POINT3D_ID")?;
            points2d.push(Point2D { xy: DVec2::new(x, y), point3d_id: (pid != u64::MAX).then_some(pid) });
        }
        out.insert(id, ModelImage { name, camera_id, world_from_camera: pose_from_colmap(q, t), points2d });
    }
    r.end()?;
    Ok(out)
}

fn points_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    let mut r = Reader { bytes, at: 0, path };
    let n = r.count(51, "points")?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u64("POINT3D_ID")?;
        let xyz = DVec3::new(r.f64("X")?, r.f64("Y")?, r.f64("Z")?);
        let rgb = [r.u8("R")?, r.u8("G")?, r.u8("B")?];
        let error_px = r.f64("ERROR")?;
        let len = r.count(8, "TRACK")?;
        let track = (0..len).map(|_| Ok((r.u32("IMAGE_ID")?, r.u32("POINT2D_IDX")?))).collect::<Result<Vec<_>>>()?;
        out.insert(id, Point3D { xyz, rgb, error_px, track });
    }
    r.end()?;
    Ok(out)
}

/// Data lines (1-based number, trimmed text) without comments and blank lines.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Whitespace-separated fields of one line, parsed on demand with the line named in errors.
struct Fields<'a> {
    it: std::str::SplitWhitespace<'a>,
    path: &'a Path,
    line: usize,
}

impl<'a> Fields<'a> {
    fn new(text: &'a str, path: &'a Path, line: usize) -> Self {
        Self { it: text.split_whitespace(), path, line }
    }
    fn next<T: std::str::FromStr>(&mut self, what: &str) -> Result<T> {
        let tok = self.it.next().ok_or_else(|| IngestError::parse(self.path, self.line, format!("missing {what}")))?;
        tok.parse().map_err(|_| IngestError::parse(self.path, self.line, format!("{what} `{tok}` is not a valid number")))
    }
    fn word(&mut self, what: &str) -> Result<&'a str> {
        self.it.next().ok_or_else(|| IngestError::parse(self.path, self.line, format!("missing {what}")))
    }
    fn rest(self) -> Vec<&'a str> {
        self.it.collect()
    }
}

fn cameras_txt(text: &str, path: &Path) -> Result<BTreeMap<u32, ModelCamera>> {
    let mut out = BTreeMap::new();
    // CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
    for (n, line) in data_lines(text) {
        let mut f = Fields::new(line, path, n);
        let id: u32 = f.next("CAMERA_ID")?;
        let model = f.word("MODEL")?;
        let width: u64 = f.next("WIDTH")?;
        let height: u64 = f.next("HEIGHT")?;
        let params = f
            .rest()
            .iter()
            .map(|t| t.parse::<f64>().map_err(|_| IngestError::parse(path, n, format!("parameter `{t}` is not a number"))))
            .collect::<Result<Vec<_>>>()?;
        let model = CameraModel::from_name(model, &params).map_err(|e| IngestError::parse(path, n, e.to_string()))?;
        out.insert(id, ModelCamera { model, width: dimension(width, path, id)?, height: dimension(height, path, id)? });
    }
    Ok(out)
}

fn images_txt(text: &str, path: &Path) -> Result<BTreeMap<u32, ModelImage>> {
    let mut out = BTreeMap::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((n, line)) = lines.next() {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        // IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
        let mut f = Fields::new(line, path, n);
        let id: u32 = f.next("IMAGE_ID")?;
        let q = [f.next("QW")?, f.next("QX")?, f.next("QY")?, f.next("QZ")?];
        let t = [f.next("TX")?, f.next("TY")?, f.next("TZ")?];
        let camera_id: u32 = f.next("CAMERA_ID")?;
        // A name may hold spaces: it is the rest of the line.
        let name = f.rest().join(" ");
        if name.is_empty() {
            return Err(IngestError::parse(path, n, "missing NAME"));
        }
        // POINTS2D[] as (X, Y, POINT3D_ID): the very next line, possibly empty.
        let (n2, pts) = lines.next().ok_or_else(|| IngestError::parse(path, n + 1, format!("image {id}: missing its POINTS2D line")))?;
        let toks: Vec<&str> = pts.split_whitespace().collect();
        if !toks.len().is_multiple_of(3) {
            return Err(IngestError::parse(path, n2, format!("POINTS2D has {} values, not a multiple of 3", toks.len())));
        }
        let mut points2d = Vec::with_capacity(toks.len() / 3);
        for c in toks.chunks_exact(3) {
            let num = |t: &str| t.parse::<f64>().map_err(|_| IngestError::parse(path, n2, format!("`{t}` is not a number")));
            let pid: i64 = c[2].parse().map_err(|_| IngestError::parse(path, n2, format!("POINT3D_ID `{}` is not an integer", c[2])))?;
            points2d.push(Point2D { xy: DVec2::new(num(c[0])?, num(c[1])?), point3d_id: u64::try_from(pid).ok() });
        }
        out.insert(id, ModelImage { name, camera_id, world_from_camera: pose_from_colmap(q, t), points2d });
    }
    Ok(out)
}

fn points_txt(text: &str, path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    let mut out = BTreeMap::new();
    // POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)
    for (n, line) in data_lines(text) {
        let mut f = Fields::new(line, path, n);
        let id: u64 = f.next("POINT3D_ID")?;
        let xyz = DVec3::new(f.next("X")?, f.next("Y")?, f.next("Z")?);
        let rgb = [f.next("R")?, f.next("G")?, f.next("B")?];
        let error_px: f64 = f.next("ERROR")?;
        let rest = f.rest();
        if !rest.len().is_multiple_of(2) {
            return Err(IngestError::parse(path, n, format!("TRACK has {} values, not pairs", rest.len())));
        }
        let track = rest
            .chunks_exact(2)
            .map(|c| match (c[0].parse(), c[1].parse()) {
                (Ok(a), Ok(b)) => Ok((a, b)),
                _ => Err(IngestError::parse(path, n, format!("TRACK element `{} {}` is not two integers", c[0], c[1]))),
            })
            .collect::<Result<Vec<_>>>()?;
        out.insert(id, Point3D { xyz, rgb, error_px, track });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncated_and_trailing_bytes_are_reported() {
        let path = Path::new("cameras.bin");
        let mut b = 1u64.to_le_bytes().to_vec();
        b.extend(7u32.to_le_bytes());
        b.extend(0i32.to_le_bytes());
        b.extend(640u64.to_le_bytes());
        b.extend(480u64.to_le_bytes());
        for v in [500.0f64, 320.0, 240.0] {
            b.extend(v.to_le_bytes());
        }
        let cams = cameras_bin(&b, path).unwrap();
        assert_eq!(cams[&7].model, CameraModel::SimplePinhole { f: 500.0, cx: 320.0, cy: 240.0 });
        let err = cameras_bin(&b[..b.len() - 3], path).unwrap_err().to_string();
        assert_eq!(err, format!("cameras.bin: truncated at byte {}, expected PARAMS", b.len() - 3));
        let mut extra = b.clone();
        extra.push(0);
        assert!(cameras_bin(&extra, path).unwrap_err().to_string().contains("1 bytes after the last record"));
        // A count far larger than the file fails before allocating.
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend(&b[8..]);
        assert!(cameras_bin(&huge, path).unwrap_err().to_string().contains("truncated"));
    }

    #[test]
    fn text_image_with_no_observations_keeps_its_empty_line() {
        let text = "# c\n1 1 0 0 0 0 0 0 3 a b.jpg\n\n2 1 0 0 0 1 2 3 3 c.jpg\n10.5 20.5 -1 1 2 7\n";
        let images = images_txt(text, Path::new("images.txt")).unwrap();
        assert_eq!(images[&1].name, "a b.jpg");
        assert!(images[&1].points2d.is_empty());
        assert_eq!(images[&2].points2d, vec![
            Point2D { xy: DVec2::new(10.5, 20.5), point3d_id: None },
            Point2D { xy: DVec2::new(1.0, 2.0), point3d_id: Some(7) }
        ]);
        assert_eq!(images[&2].centre().unwrap(), DVec3::new(-1.0, -2.0, -3.0));
    }
}
