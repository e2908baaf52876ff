//! Mesh file IO: OBJ, PLY (ASCII and binary little-endian) and binary glTF (`.glb`), written atomically.
//!
//! Every writer validates the mesh first ([`TriMesh::validate`]) and writes through [`write_atomic`], so a
//! reader never sees a half-written file. Every reader returns a validated mesh.
//!
//! What each format keeps:
//!
//! | | positions | faces | colours | texture coordinates |
//! |---|---|---|---|---|
//! | OBJ | exact (shortest round-trip decimal of the f64) | exact | exact (`v x y z r g b`, f32 decimals) | `vt`, v flipped to OBJ's v-up |
//! | PLY | exact (`double`) | exact (`uchar` count + `int`) | quantised to `uchar` (exact for k / 255) | `s t` as `double`, v flipped |
//! | GLB | f32 (exact for f32-representable coordinates) | exact (`u32`) | exact (f32 `COLOR_0`) | exact (f32 `TEXCOORD_0`, glTF is v-down like us) |
//!
//! Texture coordinates in a [`TriMesh`] have v pointing down the image (row 0 at v = 0), which is also
//! glTF's convention. OBJ and PLY tools (Blender, MeshLab, trimesh) put v = 0 at the bottom row, so those
//! two formats store t = 1 - v and the readers undo it. Computed in f64, the flip is exact for every f32
//! v with 2^-29 <= |v| < 2^52 (and v = 0), so round trips of ordinary texture coordinates are exact.
//!
//! Colours are written as they are stored, without any transfer-curve conversion.

mod glb;
mod obj;
mod ply;

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

pub use glb::{GlbContents, GlbFrame, GlbOptions, glb_to_bytes, parse_glb, read_glb, write_glb};
pub use obj::{obj_to_string, parse_obj, read_obj, write_obj};
pub use ply::{PlyFormat, parse_ply, ply_to_bytes, read_ply, write_ply};

use crate::{MeshError, Result, TriMesh};

/// The mesh file formats this crate reads and writes, chosen by file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ (`.obj`), text.
    Obj,
    /// Stanford PLY (`.ply`); written as binary little-endian by [`write_mesh`].
    Ply,
    /// Binary glTF 2.0 (`.glb`).
    Glb,
}

impl MeshFormat {
    /// The format named by the extension of `path` (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        match ext.as_str() {
            "obj" => Ok(Self::Obj),
            "ply" => Ok(Self::Ply),
            "glb" => Ok(Self::Glb),
            _ => Err(MeshError::UnsupportedExtension(ext)),
        }
    }
}

/// Writes `mesh` in the format named by the extension of `path` (`.obj`, `.ply` binary, `.glb` with
/// [`GlbOptions::default`]).
pub fn write_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Obj => write_obj(path, mesh),
        MeshFormat::Ply => write_ply(path, mesh, PlyFormat::BinaryLittleEndian),
        MeshFormat::Glb => write_glb(path, mesh, &GlbOptions::default()),
    }
}

/// Reads a mesh in the format named by the extension of `path`; for `.glb` any texture is ignored
/// (use [`read_glb`] to get it).
pub fn read_mesh(path: &Path) -> Result<TriMesh> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Obj => read_obj(path),
        MeshFormat::Ply => read_ply(path),
        MeshFormat::Glb => glb::parse_glb_mesh(&read_file(path)?, path),
    }
}

/// An 8-bit RGB image, row-major with the top row first, 3 bytes per pixel (e.g. the keyframe photo
/// used as a mesh texture).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbTexture {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes: R, G, B of pixel (row, col) at `3 * (row * width + col)`.
    pub rgb: Vec<u8>,
}

impl RgbTexture {
    /// A checked texture: positive size and `width * height * 3` bytes.
    pub fn new(width: u32, height: u32, rgb: Vec<u8>) -> Result<Self> {
        let texture = Self { width, height, rgb };
        texture.validate()?;
        Ok(texture)
    }

    /// Checks the invariants that [`RgbTexture::new`] enforces.
    pub fn validate(&self) -> Result<()> {
        let (width, height) = (self.width, self.height);
        if width == 0 || height == 0 {
            return Err(MeshError::EmptyImage { width, height });
        }
        let expected = width as usize * height as usize * 3;
        if self.rgb.len() != expected {
            return Err(MeshError::TextureSize { width, height, expected, got: self.rgb.len() });
        }
        Ok(())
    }

    /// The colour of pixel (row, col); `None` outside the image.
    pub fn pixel(&self, row: u32, col: u32) -> Option<[u8; 3]> {
        if row >= self.height || col >= self.width {
            return None;
        }
        let i = 3 * (row as usize * self.width as usize + col as usize);
        self.rgb.get(i..i + 3).map(|p| [p[0], p[1], p[2]])
    }

    /// The image as an 8-bit RGB PNG file.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        self.validate()?;
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(|e| MeshError::Png(e.to_string()))?;
        writer.write_image_data(&self.rgb).map_err(|e| MeshError::Png(e.to_string()))?;
        writer.finish().map_err(|e| MeshError::Png(e.to_string()))?;
        Ok(out)
    }

    /// Decodes a PNG file of any colour type and bit depth into 8-bit RGB (alpha dropped, grey
    /// replicated, 16-bit samples reduced to their high byte, palettes expanded).
    pub fn from_png(bytes: &[u8]) -> Result<Self> {
        let png_err = |e: png::DecodingError| MeshError::Png(e.to_string());
        let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::normalize_to_color8());
        let mut reader = decoder.read_info().map_err(png_err)?;
        let size =
            reader.output_buffer_size().ok_or_else(|| MeshError::Png("image is too large to decode".to_string()))?;
        let mut buf = vec![0u8; size];
        let frame = reader.next_frame(&mut buf).map_err(png_err)?;
        let (width, height) = (frame.width, frame.height);
        let channels = match frame.color_type {
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Indexed => {
                return Err(MeshError::Png("palette image was not expanded".to_string()));
            }
        };
        let mut rgb = Vec::with_capacity(width as usize * height as usize * 3);
        for row in buf.chunks(frame.line_size).take(height as usize) {
            for px in row.chunks_exact(channels).take(width as usize) {
                match channels {
                    1 | 2 => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
                    _ => rgb.extend_from_slice(&px[..3]),
                }
            }
        }
        Self::new(width, height, rgb)
    }
}

/// Distinguishes temporary files of concurrent writers inside one process.
static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, fsync, then rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| {
        MeshError::io(path, std::io::Error::new(std::io::ErrorKind::InvalidInput, "path has no file name"))
    })?;
    let unique = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{}.tmp{}-{unique}", name.to_string_lossy(), std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(MeshError::io(path, e));
    }
    // Persist the rename itself; file systems that cannot sync a folder still hold the file.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The stored t of a v-down texture coordinate in the v-up OBJ / PLY convention.
fn v_down_to_up(v: f32) -> f64 {
    1.0 - f64::from(v)
}

/// Inverse of [`v_down_to_up`].
fn v_up_to_down(t: f64) -> f32 {
    (1.0 - t) as f32
}

/// Reads a whole file, naming it in the error.
fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| MeshError::io(path, e))
}
