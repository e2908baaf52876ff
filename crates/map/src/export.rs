//! Writing a map to disk: the DSM and variance GeoTIFFs with their JSON sidecar, the DSM as one coloured
//! GLB terrain mesh, the merged keyframe meshes as GLB, the orthophoto and (for previews) a hillshade PNG.
//! Every file goes through [`write_atomic`]: a reader never sees half of one.

use std::path::{Path, PathBuf};

use terramesh_mesh::io::{GlbFrame, GlbOptions, glb_to_bytes, write_atomic};

use crate::geotiff::{GeoReference, NODATA, cog_bytes, geotiff_bytes};
use crate::{DsmRaster, Map, MapError, Result};

/// The sidecar's description of how to read the rasters.
pub const CONVENTION: &str = "single-band float32, row 0 north; cell (row, col) centre at (origin_x + (col + 0.5) * \
resolution_m, origin_y - (row + 0.5) * resolution_m); value = height (world z, metres), nodata -9999";

/// What [`write_outputs`] writes besides the DSM itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExportOptions {
    /// Also write `hillshade.png`.
    pub preview: bool,
    /// Write `merged.glb` (needs `keep_merged_mesh`; skipped when the merged mesh is empty).
    pub merged_mesh: bool,
    /// Write the DSM and variance as cloud-optimised GeoTIFFs with internal overviews.
    pub cog: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self { preview: false, merged_mesh: true, cog: false }
    }
}

/// Told about each file as it is written.
pub trait Progress {
    /// `done` of `total` files written, the latest being `name`.
    fn file_written(&self, _name: &str, _done: usize, _total: usize) {}
}

/// A [`Progress`] that ignores everything.
pub struct NoProgress;
impl Progress for NoProgress {}

/// `dsm.json`: where the rasters lie and how to read them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DsmSidecar {
    /// How to read the rasters.
    pub convention: String,
    /// West edge of the raster (world x), metres.
    pub origin_x: f64,
    /// North edge of the raster (world y), metres.
    pub origin_y: f64,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// The frame the coordinates are in.
    pub frame: String,
    /// `EPSG:<code>` when the world frame is a known CRS, else `None` (a local metric frame).
    pub crs: Option<String>,
    /// CRS coordinates of the world frame's origin, metres (the rasters' GeoTIFF tiepoint is
    /// `origin_x + crs_origin_m[0]`, `origin_y + crs_origin_m[1]`).
    #[serde(default)]
    pub crs_origin_m: [f64; 2],
    /// RMS residual of the alignment into the CRS (camera centres to GPS), metres, when there was one.
    #[serde(default)]
    pub alignment_rms_m: Option<f64>,
    /// Whether the GeoTIFFs are cloud-optimised (internal overviews).
    #[serde(default)]
    pub cog: bool,
    /// Nodata value.
    pub nodata: f32,
    /// The per-cell fusion rule.
    pub fusion: String,
    /// Keyframes fused.
    pub frames: usize,
    /// Cells with data.
    pub valid_cells: usize,
    /// File names beside this one.
    pub files: Vec<String>,
}

/// What [`write_outputs`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportReport {
    /// The files, in the order written.
    pub files: Vec<PathBuf>,
    /// The raster they were made from.
    pub sidecar: DsmSidecar,
}

/// Writes the map's products into `dir` (which must exist): `dsm.tif`, `variance.tif`, `dsm.json`,
/// `dsm.glb` (terrain, coloured, glTF y-up), `orthophoto.png`, `merged.glb` and, with `preview`,
/// `hillshade.png`.
pub fn write_outputs(map: &Map, dir: &Path, options: &ExportOptions, progress: &dyn Progress) -> Result<ExportReport> {
    let raster = map.dsm()?;
    let write_merged = options.merged_mesh && !map.merged_mesh().faces.is_empty();
    let mut names = vec!["dsm.tif", "variance.tif", "dsm.glb", "orthophoto.png"];
    if write_merged {
        names.push("merged.glb");
    }
    if options.preview {
        names.push("hillshade.png");
    }
    names.push("dsm.json");
    let total = names.len();
    let mut files = Vec::new();
    let mut put = |name: &str, bytes: &[u8]| -> Result<()> {
        let path = dir.join(name);
        write_atomic(&path, bytes)?;
        files.push(path);
        progress.file_written(name, files.len(), total);
        Ok(())
    };
    let [ox, oy] = map.config().crs_origin_m;
    let geo = GeoReference { min_x: raster.min_x + ox, max_y: raster.max_y + oy, resolution_m: raster.resolution_m, epsg: map.config().epsg };
    let tiff = if options.cog { cog_bytes } else { geotiff_bytes };
    put("dsm.tif", &tiff(raster.width, raster.height, &raster.heights, &geo))?;
    put("variance.tif", &tiff(raster.width, raster.height, &raster.variance, &geo))?;
    let zup = GlbOptions { texture: None, normals: true, frame: GlbFrame::ZUp };
    put("dsm.glb", &glb_to_bytes(&raster.terrain_mesh()?, &zup)?)?;
    put("orthophoto.png", &raster.orthophoto()?.to_png()?)?;
    if write_merged {
        put("merged.glb", &glb_to_bytes(map.merged_mesh(), &zup)?)?;
    }
    if options.preview {
        put("hillshade.png", &raster.hillshade()?.to_png()?)?;
    }
    let sidecar = sidecar(map, &raster, options.cog, names.iter().filter(|n| **n != "dsm.json").map(|n| n.to_string()).collect());
    let json_path = dir.join("dsm.json");
    let text = serde_json::to_string_pretty(&sidecar).map_err(|error| MapError::Json { path: json_path.clone(), error })?;
    put("dsm.json", text.as_bytes())?;
    Ok(ExportReport { files, sidecar })
}

fn sidecar(map: &Map, raster: &DsmRaster, cog: bool, files: Vec<String>) -> DsmSidecar {
    DsmSidecar {
        convention: CONVENTION.to_string(),
        origin_x: raster.min_x,
        origin_y: raster.max_y,
        resolution_m: raster.resolution_m,
        width: raster.width,
        height: raster.height,
        frame: "world frame of the keyframe poses (x east, y north, z up), metres".to_string(),
        crs: map.config().epsg.map(|e| format!("EPSG:{e}")),
        crs_origin_m: map.config().crs_origin_m,
        alignment_rms_m: map.config().alignment_rms_m,
        cog,
        nodata: NODATA,
        fusion: map.config().fusion.to_string(),
        frames: map.frames(),
        valid_cells: raster.valid_cells(),
        files,
    }
}
