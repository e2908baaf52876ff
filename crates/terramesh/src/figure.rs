//! `terramesh figure`: the paper's Fig. 4 as one PNG. One column per keyframe; rows RGB, sparse depth,
//! SD-tri, initialised, refined (when a model is found), ground truth; every depth panel uses one
//! colour map over one shared range, drawn once as a colour bar. Text is drawn with the public-domain
//! 8 x 8 bitmap font of the `font8x8` crate (no font file at run time).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use terramesh_data::Sequence;
use terramesh_mesh::io::{RgbTexture, write_atomic};

use crate::methods::{InitArgs, Method, ModelArgs, Reconstructor, load_refiner, measurements};

/// Options of `terramesh figure`.
#[derive(clap::Args)]
pub struct FigureArgs {
    /// Sequence folder in the TerrainMesh layout.
    #[arg(value_name = "SEQ_DIR")]
    pub seq: PathBuf,
    /// Keyframe numbers (the NNNN of the file names), comma separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub frames: Vec<usize>,
    /// Output PNG.
    #[arg(long, value_name = "sheet.png")]
    pub out: PathBuf,
    /// Depth PNG scale; default: the dataset's manifest.json two folders up.
    #[arg(long, value_name = "S")]
    pub depth_scale: Option<f64>,
    /// Sparse depths: the `Pcds_N` folder's N.
    #[arg(long, default_value_t = 1000)]
    pub points: usize,
    /// Use the noiseless `Pcds_N_gt` sparse depths.
    #[arg(long)]
    pub clean: bool,
    #[command(flatten)]
    pub init: InitArgs,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Leave out the refined row even when a model is found.
    #[arg(long)]
    pub no_refine: bool,
}

const BACKGROUND: [u8; 3] = [255, 255, 255];
const NO_DEPTH: [u8; 3] = [48, 48, 48];
const INK: [u8; 3] = [0, 0, 0];
const GAP: usize = 6;
const LABEL_W: usize = 120;
const HEADER_H: usize = 24;
const TEXT_SCALE: usize = 2;

/// An RGB canvas (also draws the plots of `terramesh bench`).
pub(crate) struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<[u8; 3]>,
}

impl Canvas {
    pub(crate) fn new(w: usize, h: usize) -> Self {
        Self { w, h, rgb: vec![BACKGROUND; w * h] }
    }

    /// The canvas as PNG bytes.
    pub(crate) fn png(self) -> Result<Vec<u8>> {
        Ok(RgbTexture::new(self.w as u32, self.h as u32, self.rgb.into_iter().flatten().collect())?.to_png()?)
    }

    /// Text at one screen pixel per font pixel.
    pub(crate) fn text_small(&mut self, x: usize, y: usize, text: &str) {
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.set(x + i * 8 + col, y + row, INK);
                    }
                }
            }
        }
    }

    /// A filled rectangle.
    pub(crate) fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, c: [u8; 3]) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.set(xx, yy, c);
            }
        }
    }

    /// A horizontal line from x0 to x1 (inclusive) at y.
    pub(crate) fn hline(&mut self, x0: usize, x1: usize, y: usize, c: [u8; 3]) {
        self.fill(x0, y, x1.saturating_sub(x0) + 1, 1, c);
    }

    /// A vertical line from y0 to y1 (inclusive) at x.
    pub(crate) fn vline(&mut self, x: usize, y0: usize, y1: usize, c: [u8; 3]) {
        self.fill(x, y0, 1, y1.saturating_sub(y0) + 1, c);
    }

    /// A rectangle's outline.
    pub(crate) fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, c: [u8; 3]) {
        self.hline(x, x + w, y, c);
        self.hline(x, x + w, y + h, c);
        self.vline(x, y, y + h, c);
        self.vline(x + w, y, y + h, c);
    }

    /// A two-pixel-wide line between two points.
    pub(crate) fn line(&mut self, a: (usize, usize), b: (usize, usize), c: [u8; 3]) {
        let steps = a.0.abs_diff(b.0).max(a.1.abs_diff(b.1)).max(1);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let x = (a.0 as f64 + t * (b.0 as f64 - a.0 as f64)).round() as usize;
            let y = (a.1 as f64 + t * (b.1 as f64 - a.1 as f64)).round() as usize;
            self.fill(x, y, 2, 2, c);
        }
    }

    /// A 5 x 5 marker centred on (x, y).
    pub(crate) fn dot(&mut self, x: usize, y: usize, c: [u8; 3]) {
        self.fill(x.saturating_sub(2), y.saturating_sub(2), 5, 5, c);
    }

    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            self.rgb[y * self.w + x] = c;
        }
    }

    /// Draws `text` with its top-left corner at (x, y), each font pixel `TEXT_SCALE` pixels wide.
    fn text(&mut self, x: usize, y: usize, text: &str) {
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for dy in 0..TEXT_SCALE {
                            for dx in 0..TEXT_SCALE {
                                self.set(x + (i * 8 + col) * TEXT_SCALE + dx, y + row * TEXT_SCALE + dy, INK);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Width of `text` in pixels.
    fn text_w(text: &str) -> usize {
        text.chars().count() * 8 * TEXT_SCALE
    }

    fn blit(&mut self, x0: usize, y0: usize, w: usize, pixels: &[[u8; 3]]) {
        for (k, &c) in pixels.iter().enumerate() {
            self.set(x0 + k % w, y0 + k / w, c);
        }
    }
}

/// The turbo colour map (Google's polynomial fit), t in [0, 1].
fn turbo(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.13572138 + t * (4.61539260 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    [r, g, b].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// Depth (metres, 0 = none) to colour over [lo, hi]: near is red, far is blue.
fn colour_depth(depth_m: &[f64], lo: f64, hi: f64) -> Vec<[u8; 3]> {
    depth_m.iter().map(|&d| if d > 0.0 && d.is_finite() { turbo(1.0 - (d - lo) / (hi - lo)) } else { NO_DEPTH }).collect()
}

/// Runs `terramesh figure`.
pub fn run(a: FigureArgs) -> Result<()> {
    let scale = match a.depth_scale {
        Some(s) => s,
        None => crate::evaluate::manifest_depth_scale(a.seq.parent().and_then(Path::parent).unwrap_or(Path::new(".")))?,
    };
    crate::check_scale(scale)?;
    if a.out.extension().is_none_or(|e| !e.eq_ignore_ascii_case("png")) {
        bail!("--out {} must name a .png file", a.out.display());
    }
    let seq = Sequence::open(&a.seq, scale)?;
    let noisy = !a.clean;
    let mut methods = vec![Method::Sdtri, Method::Init];
    if !a.no_refine && (a.model.model.is_some() || a.model.available()) {
        methods.push(Method::Refine);
    }
    let refiner = load_refiner(&methods, &a.model)?;
    // Per frame: rgb, sparse, one depth per method, ground truth.
    let mut columns = Vec::new();
    let mut size = None;
    for &k in &a.frames {
        let id = terramesh_data::layout::frame_id(k);
        if !seq.cams_path(&id).is_file() {
            bail!("{}: no such file (keyframe {k} of --frames)", seq.cams_path(&id).display());
        }
        let sample = seq.sample(&id, a.points, noisy)?;
        let cam = sample.camera;
        if size.is_some_and(|s| s != (cam.width, cam.height)) {
            bail!("{}: keyframes of one figure must share an image size", seq.cams_path(&id).display());
        }
        size = Some((cam.width, cam.height));
        let meas = measurements(&sample.sparse);
        let mut sparse = vec![0.0; (cam.width * cam.height) as usize];
        for p in &sample.sparse.points {
            sparse[(p.row * cam.width + p.col) as usize] = p.depth_m;
        }
        let mut rendered = Vec::new();
        for &m in &methods {
            let mut r = Reconstructor::new(m.into(), &a.init.options(), cam, refiner.clone())?;
            let rec = r.reconstruct_keyframe(&meas, Some(&sample.rgb.pixels)).with_context(|| format!("reconstructing {}", seq.sparse_path(&id, a.points, noisy).display()))?;
            rendered.push(terramesh_render::render_depth(&rec.mesh, &cam)?);
        }
        columns.push((id, sample.rgb, sparse, rendered, sample.depth.depth_m));
    }
    let (w, h) = size.context("--frames is empty")?;
    let (w, h) = (w as usize, h as usize);
    // One range for every depth panel: the 1st to 99th percentile of the true depths shown.
    let mut all: Vec<f64> = columns.iter().flat_map(|c| c.4.iter().copied().filter(|d| *d > 0.0)).collect();
    if all.is_empty() {
        bail!("{}: the ground-truth depths of these keyframes are all empty", seq.dir().join("Depths").display());
    }
    all.sort_by(f64::total_cmp);
    let lo = all[all.len() / 100];
    let hi = all[(all.len() * 99 / 100).min(all.len() - 1)].max(lo + 1e-3);

    let mut rows = vec!["RGB", "SPARSE", "SD-TRI", "INIT"];
    if methods.contains(&Method::Refine) {
        rows.push("REFINED");
    }
    rows.push("GROUND TRUTH");
    let bar_h = 16;
    let bar_block = GAP + bar_h + 4 + 8 * TEXT_SCALE + GAP + 8 * TEXT_SCALE + GAP;
    let width = LABEL_W + columns.len() * (w + GAP) + GAP;
    let height = HEADER_H + rows.len() * (h + GAP) + bar_block;
    let mut canvas = Canvas::new(width, height);
    for (r, label) in rows.iter().enumerate() {
        // A label wider than its column goes one word per line.
        let lines: Vec<&str> = if Canvas::text_w(label) + GAP > LABEL_W { label.split(' ').collect() } else { vec![label] };
        let line_h = 10 * TEXT_SCALE;
        let top = HEADER_H + r * (h + GAP) + h / 2 - lines.len() * line_h / 2;
        for (i, line) in lines.iter().enumerate() {
            canvas.text(GAP, top + i * line_h, line);
        }
    }
    for (c, (id, rgb, sparse, rendered, gt)) in columns.iter().enumerate() {
        let x0 = LABEL_W + c * (w + GAP);
        let title = format!("FRAME {id}");
        canvas.text(x0 + w.saturating_sub(Canvas::text_w(&title)) / 2, 4, &title);
        let y = |r: usize| HEADER_H + r * (h + GAP);
        canvas.blit(x0, y(0), w, &rgb.pixels);
        // Sparse points as 3 x 3 dots on the no-depth grey.
        let mut dots = vec![NO_DEPTH; w * h];
        for (k, &d) in sparse.iter().enumerate() {
            if d > 0.0 {
                let (pr, pc) = ((k / w) as i64, (k % w) as i64);
                for dr in -1..=1 {
                    for dc in -1..=1 {
                        let (rr, cc) = (pr + dr, pc + dc);
                        if rr >= 0 && cc >= 0 && (rr as usize) < h && (cc as usize) < w {
                            dots[rr as usize * w + cc as usize] = turbo(1.0 - (d - lo) / (hi - lo));
                        }
                    }
                }
            }
        }
        canvas.blit(x0, y(1), w, &dots);
        for (m, depth) in rendered.iter().enumerate() {
            canvas.blit(x0, y(2 + m), w, &colour_depth(depth, lo, hi));
        }
        canvas.blit(x0, y(2 + rendered.len()), w, &colour_depth(gt, lo, hi));
    }
    // The shared colour bar: near (lo) on the left, far (hi) on the right.
    let bar_y = HEADER_H + rows.len() * (h + GAP) + GAP;
    let bar_x0 = LABEL_W;
    let bar_w = width - LABEL_W - GAP;
    for x in 0..bar_w {
        let t = x as f64 / (bar_w - 1).max(1) as f64;
        for y in 0..bar_h {
            canvas.set(bar_x0 + x, bar_y + y, turbo(1.0 - t));
        }
    }
    let ticks = 5;
    for i in 0..ticks {
        let t = i as f64 / (ticks - 1) as f64;
        let x = bar_x0 + (t * (bar_w - 1) as f64) as usize;
        for y in 0..4 {
            canvas.set(x, bar_y + bar_h + y, INK);
        }
        let label = format!("{:.0}", lo + t * (hi - lo));
        let lw = Canvas::text_w(&label);
        let lx = x.saturating_sub(lw / 2).min(width - lw);
        canvas.text(lx, bar_y + bar_h + 4, &label);
    }
    canvas.text(GAP, bar_y, "DEPTH");
    let caption = "METRES, ALL PANELS; GREY = NO DEPTH";
    canvas.text(bar_x0, bar_y + bar_h + 4 + 8 * TEXT_SCALE + GAP, caption);
    let png = canvas.png()?;
    if let Some(dir) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    write_atomic(&a.out, &png)?;
    eprintln!("figure: {} keyframes x {} rows, depth {lo:.1} .. {hi:.1} m -> {}", columns.len(), rows.len(), a.out.display());
    Ok(())
}
