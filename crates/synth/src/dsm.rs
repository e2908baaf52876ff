//! The ground-truth digital surface model of a sequence: the highest surface of the world mesh at the
//! centre of every cell of a north-up height grid, computed exactly by rasterizing the mesh's triangles
//! orthographically from above (vertical walls cover no cell centre; their tops are roof edges).
//!
//! Stored next to the sequence as `dsm.png` (16-bit grey) and `dsm.json`:
//! cell (row, col) has its centre at x = min_x + (col + 0.5) * resolution_m,
//! y = max_y - (row + 0.5) * resolution_m (row 0 is the northern edge), and
//! height_m = height_offset_m + value / height_scale, value 0 = no surface.

use std::path::Path;

use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::DVec2;

use terramesh_data::DataError;
use terramesh_data::image_io::{read_u16_png, write_u16_png};
use crate::world::Rect;
use crate::{SynthError, Result};

/// A north-up height grid, heights in metres (`NaN` = no surface).
#[derive(Clone, Debug, PartialEq)]
pub struct Dsm {
    /// West edge (world x of the grid's left border), metres.
    pub min_x: f64,
    /// North edge (world y of the grid's top border), metres.
    pub max_y: f64,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Row-major heights (world z), `NaN` where no triangle covers the cell centre.
    pub heights: Vec<f64>,
}

/// The metadata file of a stored DSM.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DsmMeta {
    /// How to read the grid.
    pub convention: String,
    /// West edge, metres.
    pub min_x: f64,
    /// North edge, metres.
    pub max_y: f64,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Height of the stored value 0 (metres); value v means height_offset_m + v / height_scale.
    pub height_offset_m: f64,
    /// Stored values per metre.
    pub height_scale: f64,
    /// Name of the PNG file beside this one.
    pub png: String,
}

const CONVENTION: &str = "row 0 is north; cell (row, col) centre at (min_x + (col + 0.5) * resolution_m, \
max_y - (row + 0.5) * resolution_m); height_m = height_offset_m + value / height_scale; value 0 = no surface";

impl Dsm {
    /// The grid covering `area` at `resolution_m`, filled from the top surface of `mesh`.
    pub fn from_mesh(mesh: &TriMesh, area: Rect, resolution_m: f64) -> Result<Self> {
        let size = (area.max - area.min) / resolution_m;
        let valid = resolution_m > 0.0 && resolution_m.is_finite() && size.x >= 1.0 && size.y >= 1.0;
        if !valid || size.x * size.y > 1e9 {
            return Err(SynthError::bad_parameter(
                "dsm resolution_m",
                resolution_m,
                "must be > 0 and give between 1 and 1e9 cells over the area",
            ));
        }
        let (width, height) = (size.x.ceil() as u32, size.y.ceil() as u32);
        let mut dsm = Self {
            min_x: area.min.x,
            max_y: area.min.y + height as f64 * resolution_m,
            resolution_m,
            width,
            height,
            heights: vec![f64::NEG_INFINITY; width as usize * height as usize],
        };
        for f in 0..mesh.faces.len() {
            dsm.splat(mesh.face_vertices(f));
        }
        dsm.heights.iter_mut().filter(|h| h.is_infinite()).for_each(|h| *h = f64::NAN);
        Ok(dsm)
    }

    /// World (x, y) of the centre of cell (row, col).
    pub fn cell_centre(&self, row: u32, col: u32) -> DVec2 {
        DVec2::new(self.min_x + (col as f64 + 0.5) * self.resolution_m, self.max_y - (row as f64 + 0.5) * self.resolution_m)
    }

    /// Height of the cell containing (x, y); `None` outside the grid or where there is no surface.
    pub fn height_at(&self, p: DVec2) -> Option<f64> {
        let col = ((p.x - self.min_x) / self.resolution_m).floor();
        let row = ((self.max_y - p.y) / self.resolution_m).floor();
        if col < 0.0 || row < 0.0 || col >= self.width as f64 || row >= self.height as f64 {
            return None;
        }
        let h = self.heights[row as usize * self.width as usize + col as usize];
        (!h.is_nan()).then_some(h)
    }

    /// Raises every cell whose centre lies in the triangle's vertical projection to the triangle's
    /// height there. Edges count as inside: a maximum does not care which of two faces owns an edge.
    fn splat(&mut self, [a, b, c]: [terramesh_mesh::glam::DVec3; 3]) {
        let area2 = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area2.abs() < 1e-12 {
            return;
        }
        let res = self.resolution_m;
        let (lo_x, hi_x) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
        let (lo_y, hi_y) = (a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y));
        let col0 = (((lo_x - self.min_x) / res - 0.5).ceil().max(0.0)) as i64;
        let col1 = (((hi_x - self.min_x) / res - 0.5).floor()).min(self.width as f64 - 1.0) as i64;
        let row0 = (((self.max_y - hi_y) / res - 0.5).ceil().max(0.0)) as i64;
        let row1 = (((self.max_y - lo_y) / res - 0.5).floor()).min(self.height as f64 - 1.0) as i64;
        let eps = 1e-9 * area2.abs();
        for row in row0..=row1 {
            for col in col0..=col1 {
                let p = self.cell_centre(row as u32, col as u32);
                let w0 = (b.x - p.x) * (c.y - p.y) - (b.y - p.y) * (c.x - p.x);
                let w1 = (c.x - p.x) * (a.y - p.y) - (c.y - p.y) * (a.x - p.x);
                let w2 = area2 - w0 - w1;
                let inside = if area2 > 0.0 { w0 >= -eps && w1 >= -eps && w2 >= -eps } else { w0 <= eps && w1 <= eps && w2 <= eps };
                if inside {
                    let z = (w0 * a.z + w1 * b.z + w2 * c.z) / area2;
                    let cell = &mut self.heights[row as usize * self.width as usize + col as usize];
                    *cell = cell.max(z);
                }
            }
        }
    }

    /// Writes `dir/<stem>.png` and `dir/<stem>.json` (heights stored at `height_scale` values per
    /// metre above an offset 1 m below the lowest surface).
    pub fn write(&self, dir: &Path, stem: &str, height_scale: f64) -> Result<DsmMeta> {
        terramesh_data::image_io::check_scale(height_scale)?;
        let lowest = self.heights.iter().copied().filter(|h| !h.is_nan()).fold(f64::INFINITY, f64::min);
        let offset = if lowest.is_finite() { lowest.floor() - 1.0 } else { 0.0 };
        let png = dir.join(format!("{stem}.png"));
        let values: Vec<u16> = self
            .heights
            .iter()
            .enumerate()
            .map(|(pixel, &h)| {
                if h.is_nan() {
                    return Ok(0);
                }
                let v = ((h - offset) * height_scale).round();
                if (1.0..=65535.0).contains(&v) {
                    Ok(v as u16)
                } else {
                    Err(SynthError::Data(DataError::DepthOutOfRange { path: png.clone(), depth_m: h - offset, pixel, scale: height_scale }))
                }
            })
            .collect::<Result<_>>()?;
        write_u16_png(&png, self.width, self.height, &values)?;
        let meta = DsmMeta {
            convention: CONVENTION.to_string(),
            min_x: self.min_x,
            max_y: self.max_y,
            resolution_m: self.resolution_m,
            width: self.width,
            height: self.height,
            height_offset_m: offset,
            height_scale,
            png: format!("{stem}.png"),
        };
        let json_path = dir.join(format!("{stem}.json"));
        let text = serde_json::to_string_pretty(&meta).map_err(|e| SynthError::json(&json_path, e))?;
        terramesh_mesh::io::write_atomic(&json_path, text.as_bytes()).map_err(|e| SynthError::mesh(&json_path, e))?;
        Ok(meta)
    }

    /// Reads `dir/<stem>.json` and the PNG it names.
    pub fn read(dir: &Path, stem: &str) -> Result<Self> {
        let json_path = dir.join(format!("{stem}.json"));
        let text = std::fs::read_to_string(&json_path).map_err(|e| SynthError::io(&json_path, e))?;
        let meta: DsmMeta = serde_json::from_str(&text).map_err(|e| SynthError::json(&json_path, e))?;
        terramesh_data::image_io::check_scale(meta.height_scale)?;
        let png = dir.join(&meta.png);
        let (w, h, values) = read_u16_png(&png)?;
        if (w, h) != (meta.width, meta.height) {
            return Err(SynthError::Data(DataError::SizeMismatch { path: png, got_w: w, got_h: h, want_w: meta.width, want_h: meta.height }));
        }
        let heights = values
            .iter()
            .map(|&v| if v == 0 { f64::NAN } else { meta.height_offset_m + v as f64 / meta.height_scale })
            .collect();
        Ok(Self { min_x: meta.min_x, max_y: meta.max_y, resolution_m: meta.resolution_m, width: w, height: h, heights })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terramesh_mesh::glam::DVec3;

    #[test]
    fn a_sloped_square_and_a_box_top() {
        // Ground plane z = 0.1 x + 2 over [0, 10]^2 (two triangles), and a 2 x 2 box top at z = 7.
        let v = vec![
            DVec3::new(0.0, 0.0, 2.0),
            DVec3::new(10.0, 0.0, 3.0),
            DVec3::new(10.0, 10.0, 3.0),
            DVec3::new(0.0, 10.0, 2.0),
            DVec3::new(4.0, 4.0, 7.0),
            DVec3::new(6.0, 4.0, 7.0),
            DVec3::new(6.0, 6.0, 7.0),
            DVec3::new(4.0, 6.0, 7.0),
        ];
        let f = vec![[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
        let mesh = TriMesh::new(v, f).unwrap();
        let dsm = Dsm::from_mesh(&mesh, Rect::new(DVec2::ZERO, DVec2::splat(10.0)), 0.5).unwrap();
        assert_eq!((dsm.width, dsm.height), (20, 20));
        for row in 0..20 {
            for col in 0..20 {
                let p = dsm.cell_centre(row, col);
                let on_box = (4.0..=6.0).contains(&p.x) && (4.0..=6.0).contains(&p.y);
                let expect = if on_box { 7.0 } else { 0.1 * p.x + 2.0 };
                let got = dsm.heights[(row * 20 + col) as usize];
                assert!((got - expect).abs() < 1e-12, "cell ({row}, {col}) at {p}: {got} vs {expect}");
            }
        }
        // Row 0 is north.
        assert!(dsm.cell_centre(0, 0).y > dsm.cell_centre(1, 0).y);
        let dir = tempfile::tempdir().unwrap();
        let meta = dsm.write(dir.path(), "dsm", 64.0).unwrap();
        assert_eq!(meta.height_offset_m, 1.0);
        let back = Dsm::read(dir.path(), "dsm").unwrap();
        for (a, b) in back.heights.iter().zip(&dsm.heights) {
            assert!((a - b).abs() <= 0.5 / 64.0 + 1e-12);
        }
        assert_eq!(back.height_at(DVec2::new(5.0, 5.0)), Some(7.0));
        assert_eq!(back.height_at(DVec2::new(-1.0, 5.0)), None);
    }
}
