//! In-memory images of the dataset (RGB, dense depth, sparse depth) and their PNG/JPEG files.
//!
//! Depth files are 16-bit grey PNGs holding `round(depth_m * scale)`, 0 = no data; the scale (64 for WHU,
//! 100 for SensatUrban) is always a parameter. With scale 64 the largest storable depth is
//! 65535 / 64 = 1023.98 m and the resolution 1/64 m.

use std::io::Cursor;
use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ImageEncoder};
use terramesh_mesh::Camera;
use terramesh_mesh::glam::DVec2;

use crate::{DataError, Result};

/// An 8-bit sRGB image, row-major, pixel = row * width + col.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major RGB triplets.
    pub pixels: Vec<[u8; 3]>,
}

impl RgbImage {
    /// An image from its pixels, checked for length.
    pub fn new(width: u32, height: u32, pixels: Vec<[u8; 3]>) -> Result<Self> {
        check_len("rgb pixels", width, height, pixels.len())?;
        Ok(Self { width, height, pixels })
    }

    /// The pixel values as f32 in [0, 1], channel-interleaved.
    pub fn to_f32(&self) -> Vec<[f32; 3]> {
        self.pixels.iter().map(|p| p.map(|c| c as f32 / 255.0)).collect()
    }
}

/// A dense depth image in metres (camera z), 0.0 where there is no depth.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major depths in metres; 0 = no data.
    pub depth_m: Vec<f64>,
}

impl DepthImage {
    /// A depth image from its values, checked for length.
    pub fn new(width: u32, height: u32, depth_m: Vec<f64>) -> Result<Self> {
        check_len("depth values", width, height, depth_m.len())?;
        Ok(Self { width, height, depth_m })
    }

    /// Depth at (row, col) in metres (0 = none).
    pub fn get(&self, row: u32, col: u32) -> f64 {
        self.depth_m[row as usize * self.width as usize + col as usize]
    }

    /// Number of pixels with a depth.
    pub fn valid_count(&self) -> usize {
        self.depth_m.iter().filter(|&&d| d > 0.0).count()
    }

    /// The image as its file would store it at `scale` (each depth rounded to 1/scale m), which is what
    /// a reader gets back. Fails where a depth cannot be stored.
    pub fn quantized(&self, scale: f64) -> Result<Self> {
        let values = quantize(&self.depth_m, scale, Path::new("<memory>"))?;
        Ok(Self { width: self.width, height: self.height, depth_m: dequantize(&values, scale) })
    }
}

/// One sparse depth measurement: the pixel it falls in and its depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SparsePoint {
    /// Pixel row.
    pub row: u32,
    /// Pixel column.
    pub col: u32,
    /// Depth in metres (camera z), > 0.
    pub depth_m: f64,
}

impl SparsePoint {
    /// Continuous image coordinates of the pixel centre (DESIGN.md convention).
    pub fn uv(&self) -> DVec2 {
        Camera::pixel_center(self.row as usize, self.col as usize)
    }
}

/// A sparse depth image: at most one measurement per pixel, listed in row-major pixel order.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseDepthImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The measurements, sorted by pixel index.
    pub points: Vec<SparsePoint>,
}

impl SparseDepthImage {
    /// The non-zero pixels of a depth image.
    pub fn from_image(image: &DepthImage) -> Self {
        Self::from_depths(image.width, image.height, image.depth_m.iter().copied())
    }

    /// The pixels holding a depth (a value > 0; zero, negative and NaN are none) among `depths`, a
    /// `width` x `height` image's values in row-major order, read without a copy of the image.
    pub fn from_depths(width: u32, height: u32, depths: impl IntoIterator<Item = f64>) -> Self {
        let points = depths
            .into_iter()
            .enumerate()
            .filter(|&(_, d)| d > 0.0)
            .map(|(i, d)| SparsePoint { row: i as u32 / width, col: i as u32 % width, depth_m: d })
            .collect();
        Self { width, height, points }
    }

    /// Builds a sparse depth from points in any order. Fails on a point outside the image, a depth that
    /// is not finite and positive, or two points in one pixel.
    pub fn from_points(width: u32, height: u32, mut points: Vec<SparsePoint>) -> Result<Self> {
        for p in &points {
            if p.row >= height || p.col >= width || !(p.depth_m > 0.0 && p.depth_m.is_finite()) {
                return Err(DataError::bad_parameter(
                    "sparse point",
                    format!("row {} col {} depth {} m in {width} x {height}", p.row, p.col, p.depth_m),
                    "points must lie inside the image with a finite depth > 0",
                ));
            }
        }
        points.sort_by_key(|p| (p.row, p.col));
        if let Some(w) = points.windows(2).find(|w| (w[0].row, w[0].col) == (w[1].row, w[1].col)) {
            return Err(DataError::bad_parameter(
                "sparse point",
                format!("row {} col {}", w[0].row, w[0].col),
                "at most one measurement per pixel",
            ));
        }
        Ok(Self { width, height, points })
    }

    /// The dense image with zeros off the measurements.
    pub fn to_image(&self) -> DepthImage {
        // In usize: width * height of a valid image may exceed u32 (from_points accepts any size).
        let w = self.width as usize;
        let mut depth_m = vec![0.0; w * self.height as usize];
        for p in &self.points {
            depth_m[p.row as usize * w + p.col as usize] = p.depth_m;
        }
        DepthImage { width: self.width, height: self.height, depth_m }
    }

    /// The measurement mask (true where a depth exists), row-major.
    pub fn mask(&self) -> Vec<bool> {
        let w = self.width as usize;
        let mut m = vec![false; w * self.height as usize];
        for p in &self.points {
            m[p.row as usize * w + p.col as usize] = true;
        }
        m
    }

    /// Number of measurements.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no measurements.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

fn check_len(what: &'static str, width: u32, height: u32, got: usize) -> Result<()> {
    let expected = width as usize * height as usize;
    if width == 0 || height == 0 || got != expected {
        return Err(DataError::BufferSize { what, width, height, expected, got });
    }
    Ok(())
}

/// Checks a depth scale (values per metre).
pub fn check_scale(scale: f64) -> Result<()> {
    if scale.is_finite() && scale > 0.0 { Ok(()) } else { Err(DataError::BadDepthScale(scale)) }
}

/// The 16-bit value that stores `depth_m` at `scale`; `None` if it cannot be stored (0 is "no data").
pub fn depth_to_u16(depth_m: f64, scale: f64) -> Option<u16> {
    if depth_m == 0.0 {
        return Some(0);
    }
    let v = (depth_m * scale).round();
    (depth_m > 0.0 && (1.0..=65535.0).contains(&v)).then_some(v as u16)
}

fn quantize(depth_m: &[f64], scale: f64, path: &Path) -> Result<Vec<u16>> {
    check_scale(scale)?;
    depth_m
        .iter()
        .enumerate()
        .map(|(pixel, &d)| {
            depth_to_u16(d, scale).ok_or_else(|| DataError::DepthOutOfRange {
                path: path.to_path_buf(),
                depth_m: d,
                pixel,
                scale,
            })
        })
        .collect()
}

fn dequantize(values: &[u16], scale: f64) -> Vec<f64> {
    values.iter().map(|&v| v as f64 / scale).collect()
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| DataError::io(path, e))
}

/// The most pixels an image file may declare (8192 x 8192): the readers refuse larger headers before
/// allocating, so a corrupt or hostile size never asks for gigabytes. A 16-bit depth image of this size
/// takes 128 MiB as stored and 512 MiB in metres.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// Decodes an image file held in memory; `path` names it in errors.
fn decode(bytes: &[u8], path: &Path) -> Result<DynamicImage> {
    DynamicImage::from_decoder(checked_decoder(bytes, path)?).map_err(|error| DataError::Image { path: path.to_path_buf(), error })
}

/// The decoder of a file's bytes, its header's size checked against [`MAX_IMAGE_PIXELS`]; nothing decoded yet.
fn checked_decoder<'a>(bytes: &'a [u8], path: &Path) -> Result<impl image::ImageDecoder + 'a> {
    let decoder = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .into_decoder()
        .map_err(|error| DataError::Image { path: path.to_path_buf(), error })?;
    let (width, height) = image::ImageDecoder::dimensions(&decoder);
    let pixels = u64::from(width) * u64::from(height);
    if pixels == 0 || pixels > MAX_IMAGE_PIXELS {
        return Err(bad_size(path, width, height));
    }
    Ok(decoder)
}

fn bad_size(path: &Path, width: u32, height: u32) -> DataError {
    DataError::BadImageSize { path: path.to_path_buf(), width, height, max_pixels: MAX_IMAGE_PIXELS }
}

fn encode_png(path: &Path, bytes: &[u8], width: u32, height: u32, color: image::ExtendedColorType) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Default, FilterType::Adaptive)
        .write_image(bytes, width, height, color)
        .map_err(|error| DataError::Image { path: path.to_path_buf(), error })?;
    Ok(out)
}

/// Writes `bytes` to `path` atomically (written aside, then renamed into place), creating its folder.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    terramesh_mesh::io::write_atomic(path, bytes).map_err(|e| DataError::mesh(path, e))
}

/// Reads an RGB image (PNG or JPEG; grey, alpha and 16-bit files are converted to 8-bit RGB).
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    parse_rgb(&read_bytes(path)?, path)
}

/// The width and height of an image file (PNG or JPEG) from its header, the pixels not decoded; the
/// same size checks as [`read_rgb`].
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    Ok(image::ImageDecoder::dimensions(&checked_decoder(&read_bytes(path)?, path)?))
}

/// [`read_rgb`] of a file's bytes; `path` only names it in errors.
pub fn parse_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage> {
    let img = decode(bytes, path)?.to_rgb8();
    let (width, height) = img.dimensions();
    let pixels = img.into_raw().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    RgbImage::new(width, height, pixels)
}

/// Writes an RGB image as PNG (atomically: temporary file, then rename).
pub fn write_rgb_png(path: &Path, image: &RgbImage) -> Result<()> {
    check_len("rgb pixels", image.width, image.height, image.pixels.len())?;
    let raw: Vec<u8> = image.pixels.iter().flatten().copied().collect();
    let bytes = encode_png(path, &raw, image.width, image.height, image::ExtendedColorType::Rgb8)?;
    write_file(path, &bytes)
}

/// Reads the raw 16-bit values of a depth PNG. Anything but 16-bit grey is an error naming the file.
pub fn read_u16_png(path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    parse_u16_png(&read_bytes(path)?, path)
}

/// [`read_u16_png`] of a file's bytes; `path` only names it in errors.
pub fn parse_u16_png(bytes: &[u8], path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    match decode(bytes, path)? {
        DynamicImage::ImageLuma16(img) => {
            let (w, h) = img.dimensions();
            Ok((w, h, img.into_raw()))
        }
        other => Err(DataError::NotSixteenBitGrey { path: path.to_path_buf(), found: format!("{:?}", other.color()) }),
    }
}

/// Writes raw 16-bit grey values as PNG (atomically).
pub fn write_u16_png(path: &Path, width: u32, height: u32, values: &[u16]) -> Result<()> {
    check_len("16-bit values", width, height, values.len())?;
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let bytes = encode_png(path, &raw, width, height, image::ExtendedColorType::L16)?;
    write_file(path, &bytes)
}

/// Reads a dense depth PNG at `scale` (values per metre).
pub fn read_depth_png(path: &Path, scale: f64) -> Result<DepthImage> {
    check_scale(scale)?;
    parse_depth_png(&read_bytes(path)?, path, scale)
}

/// [`read_depth_png`] of a file's bytes; `path` only names it in errors.
pub fn parse_depth_png(bytes: &[u8], path: &Path, scale: f64) -> Result<DepthImage> {
    check_scale(scale)?;
    let (width, height, values) = parse_u16_png(bytes, path)?;
    DepthImage::new(width, height, dequantize(&values, scale))
}

/// Writes a dense depth PNG at `scale`. A depth that cannot be stored is an error, never clamped.
pub fn write_depth_png(path: &Path, image: &DepthImage, scale: f64) -> Result<()> {
    let values = quantize(&image.depth_m, scale, path)?;
    write_u16_png(path, image.width, image.height, &values)
}

/// Reads a sparse depth PNG (0 = no measurement) at `scale`.
pub fn read_sparse_png(path: &Path, scale: f64) -> Result<SparseDepthImage> {
    Ok(SparseDepthImage::from_image(&read_depth_png(path, scale)?))
}

/// [`read_sparse_png`] of a file's bytes; `path` only names it in errors.
pub fn parse_sparse_png(bytes: &[u8], path: &Path, scale: f64) -> Result<SparseDepthImage> {
    Ok(SparseDepthImage::from_image(&parse_depth_png(bytes, path, scale)?))
}

/// Writes a sparse depth PNG at `scale`.
pub fn write_sparse_png(path: &Path, sparse: &SparseDepthImage, scale: f64) -> Result<()> {
    write_depth_png(path, &sparse.to_image(), scale)
}
