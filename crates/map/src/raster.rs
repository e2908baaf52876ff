//! The dense, north-up view of the map that every export reads: heights, variances, colours.

use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::io::RgbTexture;

use crate::Result;

/// A north-up raster of the fused map. Cell (row, col) has its centre at
/// x = min_x + (col + 0.5) * resolution_m, y = max_y - (row + 0.5) * resolution_m (row 0 is the northern
/// edge), the same convention as the generator's ground-truth DSM.
#[derive(Clone, Debug, PartialEq)]
pub struct DsmRaster {
    /// West edge, metres (world x).
    pub min_x: f64,
    /// North edge, metres (world y).
    pub max_y: f64,
    /// Cell size, metres.
    pub resolution_m: f64,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Row-major heights (world z, metres), NaN = no data.
    pub heights: Vec<f32>,
    /// Row-major variances of the heights, m^2, NaN = no data.
    pub variance: Vec<f32>,
    /// Row-major colours of the best view (black where none).
    pub colors: Vec<[u8; 3]>,
    /// Whether a cell has a colour.
    pub has_color: Vec<bool>,
}

impl DsmRaster {
    /// World (x, y) of the centre of cell (row, col).
    pub fn cell_centre(&self, row: u32, col: u32) -> (f64, f64) {
        (self.min_x + (f64::from(col) + 0.5) * self.resolution_m, self.max_y - (f64::from(row) + 0.5) * self.resolution_m)
    }

    /// The height of the cell containing world (x, y); `None` outside or without data.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let col = ((x - self.min_x) / self.resolution_m).floor();
        let row = ((self.max_y - y) / self.resolution_m).floor();
        if col < 0.0 || row < 0.0 || col >= f64::from(self.width) || row >= f64::from(self.height) {
            return None;
        }
        let h = self.heights[row as usize * self.width as usize + col as usize];
        (!h.is_nan()).then_some(f64::from(h))
    }

    /// Cells with data.
    pub fn valid_cells(&self) -> usize {
        self.heights.iter().filter(|h| !h.is_nan()).count()
    }

    /// The DSM as one terrain mesh in the world frame (z up): a vertex at the centre of every cell with
    /// data, two triangles per 2 x 2 block of such cells (one where only three have data), normals up,
    /// vertex colours from the orthophoto where the map has them.
    pub fn terrain_mesh(&self) -> Result<TriMesh> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut index = vec![u32::MAX; w * h];
        let mut vertices = Vec::new();
        let mut colors = Vec::new();
        for row in 0..h {
            for col in 0..w {
                let k = row * w + col;
                if self.heights[k].is_nan() {
                    continue;
                }
                index[k] = vertices.len() as u32;
                let (x, y) = self.cell_centre(row as u32, col as u32);
                vertices.push(DVec3::new(x, y, f64::from(self.heights[k])));
                let c = if self.has_color[k] { self.colors[k] } else { [128; 3] };
                colors.push(c.map(|v| f32::from(v) / 255.0));
            }
        }
        let mut faces = Vec::new();
        for row in 0..h.saturating_sub(1) {
            for col in 0..w.saturating_sub(1) {
                // a b (north row), c d (south row); counter-clockwise seen from above.
                let [a, b, c, d] = [index[row * w + col], index[row * w + col + 1], index[(row + 1) * w + col], index[(row + 1) * w + col + 1]];
                let ok = |v: u32| v != u32::MAX;
                match (ok(a), ok(b), ok(c), ok(d)) {
                    (true, true, true, true) => {
                        faces.push([a, c, d]);
                        faces.push([a, d, b]);
                    }
                    (true, true, true, false) => faces.push([a, c, b]),
                    (true, true, false, true) => faces.push([a, d, b]),
                    (true, false, true, true) => faces.push([a, c, d]),
                    (false, true, true, true) => faces.push([b, c, d]),
                    _ => {}
                }
            }
        }
        let mut mesh = TriMesh::new(vertices, faces)?;
        mesh.colors = Some(colors);
        Ok(mesh)
    }

    /// The orthophoto: each cell's colour from its most nadir view, black where there is none.
    pub fn orthophoto(&self) -> Result<RgbTexture> {
        let rgb = self.colors.iter().zip(&self.has_color).flat_map(|(c, &has)| if has { *c } else { [0; 3] }).collect();
        Ok(RgbTexture::new(self.width, self.height, rgb)?)
    }

    /// A hillshade of the heights (sun from the north-west, 45 degrees up, as GDAL's default), grey
    /// levels 1..255 and 0 where there is no data. Slopes by central differences (one-sided at edges
    /// and next to missing cells).
    pub fn hillshade(&self) -> Result<RgbTexture> {
        let (w, h) = (self.width as usize, self.height as usize);
        let res = self.resolution_m;
        let z = |r: usize, c: usize| f64::from(self.heights[r * w + c]);
        let (azimuth, altitude) = (315f64.to_radians(), 45f64.to_radians());
        // Sun direction, x east, y north, z up.
        let sun = DVec3::new(azimuth.sin() * altitude.cos(), azimuth.cos() * altitude.cos(), altitude.sin());
        let mut rgb = Vec::with_capacity(w * h * 3);
        for row in 0..h {
            for col in 0..w {
                let z0 = z(row, col);
                if z0.is_nan() {
                    rgb.extend_from_slice(&[0; 3]);
                    continue;
                }
                let diff = |lo: Option<f64>, hi: Option<f64>| match (lo.filter(|v| !v.is_nan()), hi.filter(|v| !v.is_nan())) {
                    (Some(a), Some(b)) => (b - a) / (2.0 * res),
                    (Some(a), None) => (z0 - a) / res,
                    (None, Some(b)) => (b - z0) / res,
                    (None, None) => 0.0,
                };
                let west = (col > 0).then(|| z(row, col - 1));
                let east = (col + 1 < w).then(|| z(row, col + 1));
                // Row index grows southwards: north is row - 1.
                let south = (row + 1 < h).then(|| z(row + 1, col));
                let north = (row > 0).then(|| z(row - 1, col));
                let dzdx = diff(west, east);
                let dzdy = diff(south, north);
                let normal = DVec3::new(-dzdx, -dzdy, 1.0).normalize();
                let shade = normal.dot(sun).max(0.0);
                let v = (1.0 + shade * 254.0).round() as u8;
                rgb.extend_from_slice(&[v, v, v]);
            }
        }
        Ok(RgbTexture::new(self.width, self.height, rgb)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raster(heights: Vec<f32>, w: u32, h: u32) -> DsmRaster {
        let n = heights.len();
        DsmRaster { min_x: 10.0, max_y: 20.0, resolution_m: 2.0, width: w, height: h, heights, variance: vec![1.0; n], colors: vec![[10, 20, 30]; n], has_color: vec![true; n] }
    }

    #[test]
    fn terrain_mesh_vertices_sit_at_cell_centres_and_face_up() {
        let r = raster(vec![1.0, 2.0, 3.0, f32::NAN, 5.0, 6.0], 3, 2);
        let m = r.terrain_mesh().unwrap();
        assert_eq!(m.vertices.len(), 5);
        assert_eq!(m.vertices[0], DVec3::new(11.0, 19.0, 1.0));
        assert_eq!(m.vertices[3], DVec3::new(13.0, 17.0, 5.0));
        // Block (0, 0) has three valid cells (one triangle), block (0, 1) four (two).
        assert_eq!(m.faces.len(), 3);
        for n in m.face_normals() {
            assert!(n.z > 0.0, "normal {n} points down");
        }
        assert_eq!(r.height_at(11.5, 18.5), Some(1.0));
        assert_eq!(r.height_at(11.5, 16.5), None);
        assert_eq!(r.height_at(9.0, 18.5), None);
    }

    #[test]
    fn hillshade_of_a_flat_grid_is_the_sun_elevation() {
        let r = raster(vec![5.0; 4], 2, 2);
        let img = r.hillshade().unwrap();
        // Flat: shade = sin(45 deg) -> 1 + 0.7071 * 254 = 180.6 -> 181.
        assert!(img.rgb.iter().all(|&v| v == 181));
        // Rising to the south-east, a slope faces the north-west sun: brighter than the opposite slope.
        let r = raster(vec![0.0, 1.0, 1.0, 2.0], 2, 2);
        let bright = r.hillshade().unwrap().rgb[0];
        let r = raster(vec![2.0, 1.0, 1.0, 0.0], 2, 2);
        let dark = r.hillshade().unwrap().rgb[0];
        assert!(bright > dark, "{bright} vs {dark}");
    }
}
