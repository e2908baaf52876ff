//! Contact sheets of a generated dataset: one PNG per sequence so a person can judge the data at a
//! glance. Each row is one keyframe: its RGB image, its depth colour-mapped over the sequence's depth
//! range (colour bar with the range in metres beside it), and its noisy sparse depth (the largest N
//! up to 1000) drawn over a dimmed copy of the image, each point coloured by its relative error
//! (green 0 %, yellow 2.5 %, red 5 % and more; colour bar beside it). Holes (no data) are magenta in
//! the depth panel.

use std::path::{Path, PathBuf};

use crate::generate::Manifest;
use terramesh_data::image_io::RgbImage;
use terramesh_data::layout::Sequence;
use crate::{SynthError, Result};

/// Keyframes per contact sheet at most (spread evenly over the sequence).
pub const PREVIEW_FRAMES: usize = 4;

const BAR_W: usize = 14;
const LABEL_W: usize = 46;
const GAP: usize = 6;

/// Where the contact sheet of sequence `name` of `split` goes: `preview/<split>_<name>.png`.
pub fn sheet_path(dataset_dir: &Path, split: &str, name: &str) -> PathBuf {
    dataset_dir.join("preview").join(format!("{split}_{name}.png"))
}

/// Writes `preview/<split>_<sequence>.png` under `dataset_dir` for every sequence of `manifest`
/// and returns their paths.
pub fn write_previews(dataset_dir: &Path, manifest: &Manifest) -> Result<Vec<PathBuf>> {
    let dir = dataset_dir.join("preview");
    std::fs::create_dir_all(&dir).map_err(|e| SynthError::io(&dir, e))?;
    let mut out = Vec::new();
    for s in &manifest.sequences {
        let seq = Sequence::open(dataset_dir.join(&s.plan.split).join(&s.plan.name), manifest.dataset_depth_scale())?;
        let sheet = contact_sheet(&seq)?;
        let path = sheet_path(dataset_dir, &s.plan.split, &s.plan.name);
        terramesh_data::image_io::write_rgb_png(&path, &sheet)?;
        out.push(path);
    }
    Ok(out)
}

/// The contact sheet of one sequence.
pub fn contact_sheet(seq: &Sequence) -> Result<RgbImage> {
    let ids = seq.frame_ids()?;
    if ids.is_empty() {
        return Err(SynthError::bad_parameter("sequence", seq.dir().display(), "has no keyframes to preview"));
    }
    let picks: Vec<&String> = if ids.len() <= PREVIEW_FRAMES {
        ids.iter().collect()
    } else {
        (0..PREVIEW_FRAMES).map(|k| &ids[k * (ids.len() - 1) / (PREVIEW_FRAMES - 1)]).collect()
    };
    let n_sparse = seq.sparse_counts(true)?.into_iter().filter(|&n| n <= 1000).max();
    let first = seq.read_image(picks[0])?;
    let t = first.width.max(first.height).min(256) as usize;
    let depths: Vec<_> = picks.iter().map(|id| seq.read_depth(id)).collect::<std::result::Result<_, _>>()?;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for d in &depths {
        for &v in d.depth_m.iter().filter(|&&v| v > 0.0) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    let hi = hi.max(lo + 1e-3);
    let panel_w = t + GAP;
    let width = GAP + panel_w + (t + BAR_W + LABEL_W + GAP) * 2;
    let height = GAP + picks.len() * (t + GAP);
    let mut sheet = Canvas::new(width, height, [32, 32, 32]);
    for (row, (id, depth)) in picks.iter().zip(&depths).enumerate() {
        let y0 = GAP + row * (t + GAP);
        let rgb = seq.read_image(id)?;
        let (w, h) = (rgb.width as usize, rgb.height as usize);
        let x_rgb = GAP;
        let x_depth = x_rgb + panel_w;
        let x_sparse = x_depth + t + BAR_W + LABEL_W + GAP;
        for y in 0..t {
            for x in 0..t {
                let (r, c) = (y * h / t, x * w / t);
                let i = r * w + c;
                sheet.set(x_rgb + x, y0 + y, rgb.pixels[i]);
                let d = depth.depth_m[i];
                sheet.set(x_depth + x, y0 + y, if d > 0.0 { turbo((d - lo) / (hi - lo)) } else { [255, 0, 255] });
                let p = rgb.pixels[i];
                sheet.set(x_sparse + x, y0 + y, p.map(|v| (v as f64 * 0.35) as u8));
            }
        }
        // Depth colour bar, near at the top.
        let bx = x_depth + t + 2;
        for y in 0..t {
            let c = turbo(y as f64 / (t - 1) as f64);
            for x in 0..BAR_W - 4 {
                sheet.set(bx + x, y0 + y, c);
            }
        }
        sheet.text(bx + BAR_W - 2, y0 + 1, &format!("{lo:.1}M"), [230, 230, 230]);
        sheet.text(bx + BAR_W - 2, y0 + t - 7, &format!("{hi:.1}M"), [230, 230, 230]);
        if let Some(n) = n_sparse {
            let noisy = seq.read_sparse(id, n, true)?;
            let gt = seq.read_sparse(id, n, false)?;
            for (a, b) in noisy.points.iter().zip(&gt.points) {
                let rel = (a.depth_m - b.depth_m).abs() / b.depth_m.max(1e-9);
                let c = error_colour(rel / 0.05);
                let (x, y) = (a.col as usize * t / w, a.row as usize * t / h);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    sheet.set(x_sparse + (x + dx).min(t - 1), y0 + (y + dy).min(t - 1), c);
                }
            }
            let ex = x_sparse + t + 2;
            for y in 0..t {
                let c = error_colour(1.0 - y as f64 / (t - 1) as f64);
                for x in 0..BAR_W - 4 {
                    sheet.set(ex + x, y0 + y, c);
                }
            }
            sheet.text(ex + BAR_W - 2, y0 + 1, ">5%", [230, 230, 230]);
            sheet.text(ex + BAR_W - 2, y0 + t - 7, "0%", [230, 230, 230]);
            sheet.text(ex + BAR_W - 2, y0 + t / 2 - 3, &format!("N{}", noisy.len()), [230, 230, 230]);
        }
        sheet.text(x_rgb + 2, y0 + 2, id, [255, 255, 255]);
    }
    Ok(RgbImage::new(width as u32, height as u32, sheet.pixels)?)
}

/// Green (0) through yellow (0.5) to red (1 and above).
fn error_colour(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    if t < 0.5 { [(510.0 * t) as u8, 230, 40] } else { [255, (230.0 * (2.0 - 2.0 * t)) as u8, 40] }
}

/// A turbo-like colour map: blue (0) to red (1).
fn turbo(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let stops: [[f64; 3]; 6] = [[48., 18., 59.], [40., 140., 250.], [30., 230., 180.], [160., 250., 60.], [250., 180., 40.], [200., 30., 10.]];
    let x = t * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    [0, 1, 2].map(|c| (stops[i][c] * (1.0 - f) + stops[i + 1][c] * f) as u8)
}

struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<[u8; 3]>,
}

impl Canvas {
    fn new(width: usize, height: usize, fill: [u8; 3]) -> Self {
        Self { width, height, pixels: vec![fill; width * height] }
    }

    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            self.pixels[y * self.width + x] = c;
        }
    }

    /// Draws `s` in a 3 x 5 pixel font (digits, '.', '%', '>', '-', 'M', 'N'; other characters are
    /// blank).
    fn text(&mut self, x: usize, y: usize, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (0b100 >> col) != 0 {
                        self.set(x + k * 4 + col, y + row, c);
                    }
                }
            }
        }
    }
}

fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '%' => [5, 1, 2, 4, 5],
        '>' => [4, 2, 1, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        'M' => [5, 7, 7, 5, 5],
        'N' => [5, 7, 7, 7, 5],
        _ => [0; 5],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_maps_span_their_ends() {
        assert_eq!(turbo(0.0), [48, 18, 59]);
        assert_eq!(turbo(1.0), [200, 30, 10]);
        assert_eq!(error_colour(0.0), [0, 230, 40]);
        assert_eq!(error_colour(3.0), [255, 0, 40]);
    }
}
