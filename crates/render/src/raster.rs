//! The z-buffer rasterizer: vertex projection, exact edge functions with the top-left fill rule,
//! screen-band binning for large scenes, and the per-pixel coverage count used to check the fill rule.
//!
//! Coverage is decided on the projected vertex positions in `f64`, with two properties that make the
//! fill rule exact rather than approximately right:
//! - every edge function is evaluated from its edge's *canonical* end point (the lexicographically
//!   smaller projected vertex) with one fixed expression, so two faces that share an edge compute
//!   bit-identical values of opposite sign at every pixel centre, and the value is exactly zero at both
//!   end points;
//! - a pixel centre with a zero edge value belongs to the face whose interior lies in the direction
//!   (1, ε) from it (just to the right, a hair below): the top-left rule (a face owns its left edges
//!   and its horizontal top edges) for y-down images. It decides as if the centre were moved that
//!   infinitesimal step, so of the two faces on an edge exactly one owns such a pixel, and of the
//!   faces around a vertex exactly one.

use rayon::prelude::*;
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_mesh::{Camera, MeshError, TriMesh};

use crate::{Fragments, NO_FACE, RasterOptions, RenderError};

/// Projected coordinates beyond this (pixels) drop their faces: edge products stay far from overflow
/// and the integer column arithmetic of a row's run cannot overflow.
pub(crate) const MAX_SCREEN_COORD: f64 = (1u64 << 40) as f64;

/// A rasterization runs in parallel, when `parallel` is asked for, from this many pixels or from
/// [`PARALLEL_MIN_ITEMS`] faces. Below both it runs on one thread (the result is the same): handing a
/// job to the thread pool and back costs about 0.1 ms on the 2-core reference machine, and the
/// 32 x 32 grid at 512 x 512 (1922 faces, 0.26 M pixels) measured slower in parallel than serial.
const PARALLEL_MIN_PIXELS: usize = 1 << 20;

/// Lists shorter than this (vertices, faces) are checked, projected and binned on one thread: a
/// parallel pass over them would cost more in hand-off to the thread pool than it saves.
const PARALLEL_MIN_ITEMS: usize = 1 << 15;

/// Rows per screen band when rasterizing in parallel.
const BAND_ROWS: usize = 16;

/// A vertex after projection: pixel position and inverse depth `w = 1 / z`; `w == 0` marks a vertex
/// whose faces are dropped (closer than the near plane, behind the camera, or projecting too far out).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Projected {
    pub(crate) uv: DVec2,
    pub(crate) w: f64,
}

impl Projected {
    const DROPPED: Self = Self { uv: DVec2::ZERO, w: 0.0 };

    #[inline]
    pub(crate) fn new(camera: &Camera, p: DVec3, near_m: f64) -> Self {
        if p.z.is_nan() || p.z < near_m {
            return Self::DROPPED;
        }
        // u = cx + fx x / z with one division per vertex (the backward pass differentiates this).
        let w = 1.0 / p.z;
        let uv = DVec2::new(camera.cx + camera.fx * (p.x * w), camera.cy + camera.fy * (p.y * w));
        if !(uv.x.abs() <= MAX_SCREEN_COORD && uv.y.abs() <= MAX_SCREEN_COORD) {
            return Self::DROPPED;
        }
        Self { uv, w }
    }

    #[inline]
    pub(crate) fn is_visible(&self) -> bool {
        self.w > 0.0
    }
}

/// Projects every vertex (in parallel when asked).
pub(crate) fn project_all(mesh: &TriMesh, camera: &Camera, near_m: f64, parallel: bool) -> Vec<Projected> {
    if parallel && mesh.vertices.len() >= PARALLEL_MIN_ITEMS {
        mesh.vertices.par_iter().with_min_len(PARALLEL_MIN_ITEMS / 2).map(|&p| Projected::new(camera, p, near_m)).collect()
    } else {
        mesh.vertices.iter().map(|&p| Projected::new(camera, p, near_m)).collect()
    }
}

/// One oriented edge function E(p) = dx (p.y - ay) - dy (p.x - ax), positive inside the face.
///
/// (ax, ay) is the edge's canonical end point; (dx, dy) the canonical direction times the orientation
/// sign, so the same edge seen from its other face has exactly the negated (dx, dy).
#[derive(Clone, Copy, Debug)]
pub(crate) struct EdgeFn {
    pub(crate) ax: f64,
    pub(crate) ay: f64,
    pub(crate) dx: f64,
    pub(crate) dy: f64,
    /// Whether a pixel centre exactly on this edge belongs to this face (top-left rule).
    tie: bool,
}

impl EdgeFn {
    /// The directed edge p -> q, anchored at its canonical end point.
    #[inline]
    fn directed(p: DVec2, q: DVec2) -> Self {
        let p_first = p.x < q.x || (p.x == q.x && p.y <= q.y);
        let (a, b, dir) = if p_first { (p, q, 1.0) } else { (q, p, -1.0) };
        // dir = +-1 keeps E_{p->q} = dir * E_canonical bit for bit (negation is exact). A subnormal
        // difference is flushed to zero (identically for both faces of the edge), so that 1 / dy is
        // finite wherever dy != 0.
        let flush = |d: f64| if d.abs() < f64::MIN_POSITIVE { 0.0 } else { d };
        Self { ax: a.x, ay: a.y, dx: dir * flush(b.x - a.x), dy: dir * flush(b.y - a.y), tie: false }
    }

    #[inline(always)]
    pub(crate) fn eval(&self, p: DVec2) -> f64 {
        self.dx * (p.y - self.ay) - self.dy * (p.x - self.ax)
    }

    /// Gradient of E with respect to the pixel position.
    #[inline]
    pub(crate) fn gradient(&self) -> DVec2 {
        DVec2::new(-self.dy, self.dx)
    }

    #[inline]
    fn orient(mut self, sign: f64) -> Self {
        self.dx *= sign;
        self.dy *= sign;
        // Owned when the interior lies along (1, ε) from the edge: dE = -dy + ε dx > 0.
        self.tie = self.dy < 0.0 || (self.dy == 0.0 && self.dx > 0.0);
        self
    }

    #[inline(always)]
    fn covers(&self, e: f64) -> bool {
        (e > 0.0) | ((e == 0.0) & self.tie)
    }
}

/// Everything needed to rasterize, interpolate over and differentiate one projected face.
///
/// Edge k is the edge opposite vertex k (from vertex k + 1 to vertex k + 2); the screen-space
/// barycentric of vertex k at p is `E_k(p) / area`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FaceSetup {
    pub(crate) edges: [EdgeFn; 3],
    /// Projected vertex positions.
    pub(crate) q: [DVec2; 3],
    /// Inverse vertex depths 1 / z_k.
    pub(crate) w: [f64; 3],
    /// 1 / (twice the screen area), positive: the edge functions are oriented to match.
    pub(crate) inv_area: f64,
}

impl FaceSetup {
    /// `None` for faces with a dropped vertex or zero screen area.
    #[inline]
    pub(crate) fn new(p: [Projected; 3]) -> Option<Self> {
        if !(p[0].is_visible() && p[1].is_visible() && p[2].is_visible()) {
            return None;
        }
        Self::from_visible([p[0].uv, p[1].uv, p[2].uv], [p[0].w, p[1].w, p[2].w])
    }

    #[inline]
    fn from_visible(q: [DVec2; 3], w: [f64; 3]) -> Option<Self> {
        let raw = [EdgeFn::directed(q[1], q[2]), EdgeFn::directed(q[2], q[0]), EdgeFn::directed(q[0], q[1])];
        // Each edge function at its opposite vertex equals the signed doubled area; demanding that all
        // three agree in sign keeps rounding from giving a sliver an inconsistent orientation.
        let a = [raw[0].eval(q[0]), raw[1].eval(q[1]), raw[2].eval(q[2])];
        let sign = if a[0] > 0.0 && a[1] > 0.0 && a[2] > 0.0 {
            1.0
        } else if a[0] < 0.0 && a[1] < 0.0 && a[2] < 0.0 {
            -1.0
        } else {
            return None;
        };
        let area = sign * (q[1] - q[0]).perp_dot(q[2] - q[0]);
        if area.is_nan() || area <= 0.0 {
            return None;
        }
        Some(Self {
            edges: [raw[0].orient(sign), raw[1].orient(sign), raw[2].orient(sign)],
            q,
            w,
            inv_area: 1.0 / area,
        })
    }

    /// Screen-space barycentrics at pixel position `p` (they sum to 1 up to rounding).
    #[inline]
    pub(crate) fn screen_barycentric(&self, p: DVec2) -> [f64; 3] {
        self.edges.map(|e| e.eval(p) * self.inv_area)
    }

    /// Screen-space gradients of the three screen barycentrics.
    #[inline]
    pub(crate) fn barycentric_gradients(&self) -> [DVec2; 3] {
        self.edges.map(|e| e.gradient() * self.inv_area)
    }

    /// ∇ζ: the screen-space gradient of the interpolated inverse depth ζ = Σ b'_k w_k.
    #[inline]
    pub(crate) fn inverse_depth_gradient(&self) -> DVec2 {
        let g = self.barycentric_gradients();
        g[0] * self.w[0] + g[1] * self.w[1] + g[2] * self.w[2]
    }

    /// Whether the face covers pixel position `p` under the fill rule.
    #[inline(always)]
    fn covers(&self, p: DVec2) -> bool {
        let [e0, e1, e2] = &self.edges;
        e0.covers(e0.eval(p)) & e1.covers(e1.eval(p)) & e2.covers(e2.eval(p))
    }
}

/// floor(x) as an integer without a libm call (the baseline x86-64 target has no SSE4.1 `roundsd`);
/// exact for |x| < 2^63, saturating beyond.
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t - ((t as f64) > x) as i64
}

/// ceil(x) as an integer, like [`floor_i64`].
#[inline(always)]
fn ceil_i64(x: f64) -> i64 {
    let t = x as i64;
    t + ((t as f64) < x) as i64
}

/// Inclusive `[row_lo, row_hi, col_lo, col_hi]` of pixel centres inside the box of `q`, clipped to the
/// image; `None` when there are none.
#[inline(always)]
fn pixel_box(q: [DVec2; 3], width: usize, height: usize) -> Option<[usize; 4]> {
    let lo = q[0].min(q[1]).min(q[2]);
    let hi = q[0].max(q[1]).max(q[2]);
    // Pixel centre j + 0.5 lies in [lo, hi] iff ceil(lo - 0.5) <= j <= floor(hi - 0.5).
    let c0 = ceil_i64(lo.x - 0.5).max(0);
    let r0 = ceil_i64(lo.y - 0.5).max(0);
    let c1 = floor_i64(hi.x - 0.5).min(width as i64 - 1);
    let r1 = floor_i64(hi.y - 0.5).min(height as i64 - 1);
    (c0 <= c1 && r0 <= r1).then_some([r0 as usize, r1 as usize, c0 as usize, c1 as usize])
}

/// A run of covered pixels in one row: columns `lo..=hi`, inverse depth `base + slope * px` at pixel
/// centre px (`px_lo` = lo + 0.5, carried as a float to spare an integer conversion per run).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Span {
    row: usize,
    lo: usize,
    hi: usize,
    px_lo: f64,
    base: f64,
    slope: f64,
}

/// Calls `span` for every row of `rows` (inclusive) in which the face covers pixel centres.
///
/// Along a row each edge value is a monotone function of the column even in floating point (every
/// rounded step is monotone), so each edge admits a half-line of columns and the face a single run.
/// The run's ends come from each edge's crossing point; a crossing closer than a rounding bound to a
/// pixel centre is settled by evaluating the edge there, so every run is exactly the set of pixels the
/// fill rule gives the face, without a coverage test per pixel.
#[inline(always)]
fn raster_face(s: &FaceSetup, bbox: [usize; 4], rows: (usize, usize), extent: f64, mut span: impl FnMut(Span)) {
    let r_lo = bbox[0].max(rows.0);
    let r_hi = bbox[1].min(rows.1);
    if r_lo > r_hi {
        return;
    }
    // Inverse depth is affine on the screen: ζ(p) = w0 + ∇ζ · (p - q0).
    let g = s.inverse_depth_gradient();
    let row_base = |py: f64| s.w[0] + g.y * (py - s.q[0].y) - g.x * s.q[0].x;
    if bbox[0] == bbox[1] && bbox[2] == bbox[3] {
        // Faces smaller than a pixel: one candidate centre, no per-row set-up.
        let (row, col) = (bbox[0], bbox[2]);
        let p = Camera::pixel_center(row, col);
        if s.covers(p) {
            span(Span { row, lo: col, hi: col, px_lo: p.x, base: row_base(p.y), slope: g.x });
        }
        return;
    }
    // Column bounds stay in f64 (small integers, exact) until the run is emitted.
    let (c_lo, c_hi) = (bbox[2] as i64 as f64, bbox[3] as i64 as f64);
    let py_lo = r_lo as i64 as f64 + 0.5;
    // Edge k meets a row at t = ax + r / dy - 0.5 in column units (r = dx (py - ay)). Its rounding
    // error, relative to the crossing that the exact edge test implies, is below ~8 eps (2 |ax| +
    // 2 |t| + 3) computed directly, and below ~9 eps (|ax| + |c1| (|ay| + |py|) + |t| + 1) as the
    // affine c0 + c1 py; a crossing only matters within the image (|t|, |py| <= extent). `delta`
    // takes 1e-14 per unit: a fivefold margin at least.
    let qmax = s.q.iter().fold(0.0f64, |m, q| m.max(q.x.abs()).max(q.y.abs()));
    let direct_delta = 1e-14 * (2.0 * qmax + 2.0 * extent + 8.0);
    let lines = s.edges.map(|e| {
        let inv = if e.dy != 0.0 { 1.0 / e.dy } else { 0.0 };
        let c1 = e.dx * inv;
        let c0 = e.ax - 0.5 - c1 * e.ay;
        // The affine form is used where its rounding bound stays well under half a column. A nearly
        // horizontal edge has a huge c1, and c0 then cancels catastrophically; the test at the nearest
        // pixel centre only settles a crossing known to within half a column, so such an edge is
        // computed directly. (The face's row range used to decide, and a face clipped to a band of
        // one or two rows could then take the affine form and lose or gain pixels against the fill
        // rule.) The bound also keeps the affine crossing far below 2^50 on every row of the image:
        // |c0 + c1 py| <= |ax| + 0.5 + |c1| (|ay| + extent) < 2.5e13.
        let affine_delta =
            direct_delta.max(1e-14 * (2.0 * e.ax.abs() + c1.abs() * (e.ay.abs() + extent + 2.0) + 2.0 * extent + 8.0));
        let affine = affine_delta < 0.25;
        let delta = if affine { affine_delta } else { direct_delta };
        Line { inv, c0, c1, affine, delta }
    });
    // Edges whose crossing is the same in every row (vertical ones: dx = 0 makes r = 0, so both the
    // crossing and the exact test at it are row-independent) bound the columns once, before the rows;
    // horizontal edges only decide whether a row is covered at all.
    let (mut lo0, mut hi0) = (c_lo, c_hi);
    let (mut varying, mut n_varying) = ([0usize; 3], 0);
    let (mut level, mut n_level) = ([0usize; 3], 0);
    for (k, e) in s.edges.iter().enumerate() {
        if e.dy == 0.0 {
            level[n_level] = k;
            n_level += 1;
        } else if e.dx == 0.0 {
            let (lo, hi) = crossing_bounds(e, &lines[k], py_lo);
            lo0 = lo0.max(lo);
            hi0 = hi0.min(hi);
        } else {
            varying[n_varying] = k;
            n_varying += 1;
        }
    }
    if lo0 > hi0 {
        return;
    }
    // Row centres are small integers + 0.5: stepping them by 1.0 is exact.
    let mut py = py_lo - 1.0;
    for row in r_lo..=r_hi {
        py += 1.0;
        if level[..n_level].iter().any(|&k| !s.edges[k].covers(s.edges[k].dx * (py - s.edges[k].ay))) {
            continue;
        }
        let (mut lo, mut hi) = (lo0, hi0);
        for &k in &varying[..n_varying] {
            let (l, h) = crossing_bounds(&s.edges[k], &lines[k], py);
            lo = lo.max(l);
            hi = hi.min(h);
        }
        if lo <= hi {
            // lo, hi are exact integers in [0, width): the signed conversion is the cheap one.
            let (lo_i, hi_i) = (lo as i64 as usize, hi as i64 as usize);
            span(Span { row, lo: lo_i, hi: hi_i, px_lo: lo + 0.5, base: row_base(py), slope: g.x });
        }
    }
}

/// The columns that the non-horizontal edge `e` admits in the row with centre `py`, as inclusive
/// `(lo, hi)` bounds (one of them infinite): `E(px) = r - dy (px - ax) >= 0` iff `px <= ax + r / dy`
/// for `dy > 0` (`>=` for `dy < 0`), and column j has `px = j + 0.5`.
#[inline(always)]
fn crossing_bounds(e: &EdgeFn, l: &Line, py: f64) -> (f64, f64) {
    let t = if l.affine {
        l.c0 + l.c1 * py
    } else {
        let t = e.ax + e.dx * (py - e.ay) * l.inv - 0.5;
        // 0 * inf: the crossing of a row through the edge's own line is at ax.
        if t.is_nan() { e.ax - 0.5 } else { t }
    };
    // Far outside the image a crossing only has to stay far outside.
    let t = t.clamp(-TWO_POW_50, TWO_POW_50);
    let near = round_half_even(t);
    let last = if (t - near).abs() > l.delta {
        // Clear of every pixel centre: the rounded crossing decides.
        if e.dy > 0.0 {
            if near > t { near - 1.0 } else { near }
        } else if near < t {
            near + 1.0
        } else {
            near
        }
    } else {
        // Within rounding of pixel centre `near`: the exact edge test there decides.
        let inside = e.covers(e.dx * (py - e.ay) - e.dy * ((near + 0.5) - e.ax));
        match (e.dy > 0.0, inside) {
            (true, true) | (false, true) => near,
            (true, false) => near - 1.0,
            (false, false) => near + 1.0,
        }
    };
    if e.dy > 0.0 { (f64::NEG_INFINITY, last) } else { (last, f64::INFINITY) }
}

/// 2^50: crossings are clamped to +-2^50 columns, where [`round_half_even`] is exact.
const TWO_POW_50: f64 = (1u64 << 50) as f64;

/// Per-face constants of one edge for the row loop of [`raster_face`].
#[derive(Clone, Copy)]
struct Line {
    /// 1 / dy (0 for horizontal edges).
    inv: f64,
    /// The crossing column as the affine function c0 + c1 py.
    c0: f64,
    c1: f64,
    /// Whether that affine form is used (it stays below 2^50 over the face's rows).
    affine: bool,
    /// Rounding bound of the crossing, in columns.
    delta: f64,
}

/// The integer nearest to `x` (ties to even) for |x| <= 2^51, without leaving floating point: adding
/// and subtracting 1.5 * 2^52 rounds the fraction away.
#[inline(always)]
fn round_half_even(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    (x + MAGIC) - MAGIC
}

/// What every band of one rasterization shares: the projected vertices, the faces, the image size.
#[derive(Clone, Copy)]
struct Scene<'a> {
    proj: &'a [Projected],
    faces: &'a [[u32; 3]],
    width: usize,
    height: usize,
}

/// Rasterizes the faces `ids` of `scene` into the band of image rows `rows` (inclusive), calling
/// `plot(face, span)` for every run of covered pixels, faces in the order given.
#[inline(always)]
fn raster_band(scene: Scene<'_>, ids: impl Iterator<Item = u32>, rows: (usize, usize), mut plot: impl FnMut(u32, Span)) {
    let Scene { proj, faces, width, height } = scene;
    let extent = width.max(height) as f64;
    for f in ids {
        let [a, b, c] = faces[f as usize];
        let p = [proj[a as usize], proj[b as usize], proj[c as usize]];
        if !(p[0].is_visible() && p[1].is_visible() && p[2].is_visible()) {
            continue;
        }
        let q = [p[0].uv, p[1].uv, p[2].uv];
        // Cull on the pixel box before the edge set-up: most faces of a large scene fall between
        // pixel centres or outside the image.
        let Some(bbox) = pixel_box(q, width, height) else {
            continue;
        };
        let Some(setup) = FaceSetup::from_visible(q, [p[0].w, p[1].w, p[2].w]) else {
            continue;
        };
        raster_face(&setup, bbox, rows, extent, |s| plot(f, s));
    }
}

/// Face lists per screen band, kept per chunk of faces so that concatenating a band's chunks in order
/// lists its faces in increasing face order (the z-buffer's tie-break then matches the serial path).
struct Bins {
    per_chunk: Vec<Vec<Vec<u32>>>,
}

impl Bins {
    fn new(scene: Scene<'_>) -> Self {
        let Scene { proj, faces, width, height } = scene;
        let n_bands = height.div_ceil(BAND_ROWS);
        let chunk = (faces.len() / (8 * rayon::current_num_threads()).max(1)).max(PARALLEL_MIN_ITEMS / 4);
        let bin_chunk = |(ci, fs): (usize, &[[u32; 3]])| {
            let mut bins: Vec<Vec<u32>> = vec![Vec::new(); n_bands];
            for (k, &[a, b, c]) in fs.iter().enumerate() {
                let p = [proj[a as usize], proj[b as usize], proj[c as usize]];
                if !(p[0].is_visible() && p[1].is_visible() && p[2].is_visible()) {
                    continue;
                }
                if let Some([r0, r1, ..]) = pixel_box([p[0].uv, p[1].uv, p[2].uv], width, height) {
                    let f = (ci * chunk + k) as u32;
                    for bin in &mut bins[r0 / BAND_ROWS..=r1 / BAND_ROWS] {
                        bin.push(f);
                    }
                }
            }
            bins
        };
        let per_chunk = if faces.len() > chunk {
            faces.par_chunks(chunk).enumerate().map(bin_chunk).collect()
        } else {
            vec![bin_chunk((0, faces))]
        };
        Self { per_chunk }
    }

    fn band(&self, b: usize) -> impl Iterator<Item = u32> + '_ {
        self.per_chunk.iter().flat_map(move |c| c[b].iter().copied())
    }
}

/// [`TriMesh::validate`]'s checks as branch-free reductions (a large scene is checked in a fraction
/// of the time); on failure `validate` itself names the offending element.
fn check_mesh(mesh: &TriMesh, parallel: bool) -> Result<(), RenderError> {
    let n = mesh.vertices.len();
    let face_max = |f: &[u32; 3]| f[0].max(f[1]).max(f[2]);
    let finite = |v: &DVec3| v.x.is_finite() & v.y.is_finite() & v.z.is_finite();
    let (max_index, finite) = if parallel && mesh.faces.len().max(n) >= PARALLEL_MIN_ITEMS {
        (
            mesh.faces.par_iter().with_min_len(PARALLEL_MIN_ITEMS).map(face_max).max().unwrap_or(0),
            mesh.vertices.par_iter().with_min_len(PARALLEL_MIN_ITEMS).map(finite).reduce(|| true, |a, b| a & b),
        )
    } else {
        (mesh.faces.iter().map(face_max).fold(0, u32::max), mesh.vertices.iter().fold(true, |ok, v| ok & finite(v)))
    };
    let indices_ok = mesh.faces.is_empty() || (max_index as usize) < n;
    let colors_ok = mesh.colors.as_ref().is_none_or(|c| c.len() == n);
    let uvs_ok = mesh.uvs.as_ref().is_none_or(|t| t.len() == n);
    if !(indices_ok && finite && colors_ok && uvs_ok) {
        mesh.validate()?;
    }
    Ok(())
}

/// Checks the inputs shared by every entry point; returns the pixel count.
pub(crate) fn check_inputs(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> Result<usize, RenderError> {
    camera.validate()?;
    check_mesh(mesh, opts.parallel)?;
    if !(opts.near_m.is_finite() && opts.near_m > 0.0) {
        return Err(RenderError::NearPlane(opts.near_m));
    }
    if mesh.faces.len() >= NO_FACE as usize {
        return Err(RenderError::TooManyFaces { got: mesh.faces.len() });
    }
    (camera.width as usize)
        .checked_mul(camera.height as usize)
        .ok_or(RenderError::ImageTooLarge { width: camera.width, height: camera.height })
}

/// Rasterizes with the default options (near plane 1 mm, parallel on images of 2^16 pixels or more).
///
/// See [`rasterize_with`].
pub fn rasterize(mesh: &TriMesh, camera: &Camera) -> Result<Fragments, RenderError> {
    rasterize_with(mesh, camera, &RasterOptions::default())
}

/// Hard z-buffer rasterization of `mesh` (vertices in the camera frame) through `camera`.
///
/// Per pixel (row i, col j), sampled at its centre (j + 0.5, i + 0.5), it keeps the nearest covering
/// face and its perspective-correct depth 1 / sum_k(b'_k / z_k) (b' = screen-space barycentrics).
/// Both windings are drawn (no back-face culling). Faces with any vertex closer than
/// `opts.near_m` (which includes vertices on or behind the camera plane) are dropped whole rather
/// than clipped, as are faces that project beyond 2^40 pixels or have zero screen area. Faces that tie
/// exactly in depth keep the lower face id. The result is bit-identical with and without
/// `opts.parallel`.
pub fn rasterize_with(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> Result<Fragments, RenderError> {
    let (face, depth) = draw(mesh, camera, opts, true)?;
    Ok(Fragments::from_buffers(camera, face.unwrap_or_default(), depth, mesh, opts))
}

/// The depth image alone: what [`rasterize_with`] gives as [`Fragments::depth`], bit for bit, without
/// the face-id buffer (a third less memory traffic, and a depth test that vectorises).
pub(crate) fn depth_only(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> Result<Vec<f64>, RenderError> {
    Ok(draw(mesh, camera, opts, false)?.1)
}

/// Face ids (when `faces` is asked for) and depth per pixel, band-parallel when [`runs_parallel`].
/// A parallel job called from outside the thread pool is handed over whole, once: each parallel pass
/// started from outside would wait for the pool on its own (about 0.1 ms each on the 2-core
/// reference machine).
fn draw(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions, faces: bool) -> Result<Buffers, RenderError> {
    let parallel = runs_parallel(mesh, camera, opts);
    let job = || draw_here(mesh, camera, opts, parallel, faces);
    if parallel && rayon::current_thread_index().is_none() { rayon::scope(|_| job()) } else { job() }
}

/// Face ids (when asked for) and depth per pixel.
type Buffers = (Option<Vec<u32>>, Vec<f64>);

/// Whether rasterizing `mesh` through `camera` runs in parallel (see [`PARALLEL_MIN_PIXELS`]).
fn runs_parallel(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> bool {
    let n_pixels = camera.width as u64 * camera.height as u64;
    opts.parallel
        && camera.height as usize > BAND_ROWS
        && (n_pixels >= PARALLEL_MIN_PIXELS as u64 || mesh.faces.len() >= PARALLEL_MIN_ITEMS)
}

/// [`draw`] on the current thread (band-parallel from it when `parallel`).
fn draw_here(
    mesh: &TriMesh,
    camera: &Camera,
    opts: &RasterOptions,
    parallel: bool,
    faces: bool,
) -> Result<Buffers, RenderError> {
    let n_pixels = check_inputs(mesh, camera, opts)?;
    let (width, height) = (camera.width as usize, camera.height as usize);
    let proj = project_all(mesh, camera, opts.near_m, parallel);
    let scene = Scene { proj: &proj, faces: &mesh.faces, width, height };
    // The z-buffer holds inverse depth (no division per fragment) and is turned into depth in place.
    let (mut face, mut inv_depth) = if parallel {
        let mut inv_depth: Vec<f64> = Vec::with_capacity(n_pixels);
        inv_depth.par_extend(rayon::iter::repeat_n(0.0, n_pixels));
        let face = faces.then(|| {
            let mut face: Vec<u32> = Vec::with_capacity(n_pixels);
            face.par_extend(rayon::iter::repeat_n(NO_FACE, n_pixels));
            face
        });
        (face, inv_depth)
    } else {
        (faces.then(|| vec![NO_FACE; n_pixels]), vec![0.0f64; n_pixels])
    };
    if parallel {
        // Rasterising and converting run band by band on every core.
        let bins = Bins::new(scene);
        let band = BAND_ROWS * width;
        let face_bands: Vec<Option<&mut [u32]>> = match &mut face {
            Some(f) => f.chunks_mut(band).map(Some).collect(),
            None => (0..n_pixels.div_ceil(band)).map(|_| None).collect(),
        };
        inv_depth.par_chunks_mut(band).zip(face_bands).enumerate().for_each(|(b, (zbuf, fbuf))| {
            let rows = (b * BAND_ROWS, ((b + 1) * BAND_ROWS).min(height) - 1);
            draw_band(scene, bins.band(b), rows, fbuf, zbuf);
        });
    } else {
        let all = 0..mesh.faces.len() as u32;
        draw_band(scene, all, (0, height - 1), face.as_deref_mut(), &mut inv_depth);
    }
    Ok((face, inv_depth))
}

/// Rasterizes the faces `ids` into the cleared buffers of the image rows `rows` (the face ids only
/// when `fbuf` is given) and turns the band's inverse depths into depths.
#[inline(always)]
fn draw_band(
    scene: Scene<'_>,
    ids: impl Iterator<Item = u32>,
    rows: (usize, usize),
    fbuf: Option<&mut [u32]>,
    zbuf: &mut [f64],
) {
    let width = scene.width;
    match fbuf {
        Some(fbuf) => raster_band(scene, ids, rows, depth_test(fbuf, zbuf, rows.0, width)),
        None => raster_band(scene, ids, rows, depth_max(zbuf, rows.0, width)),
    }
    // Branch-free so that it vectorises.
    for z in zbuf.iter_mut() {
        let d = 1.0 / *z;
        *z = if *z > 0.0 { d } else { 0.0 };
    }
}

/// The depth-only z-buffer update: the larger inverse depth, as [`depth_test`] keeps it.
#[inline(always)]
fn depth_max(zbuf: &mut [f64], row0: usize, width: usize) -> impl FnMut(u32, Span) + '_ {
    move |_, s| {
        let start = (s.row - row0) * width;
        // Two pixels a step, with their own exact running centres (small integers + 0.5, the values
        // depth_test sums), so that the pair shares one vector register.
        let row = &mut zbuf[start + s.lo..=start + s.hi];
        let (mut pa, mut pb) = (s.px_lo, s.px_lo + 1.0);
        let mut pairs = row.chunks_exact_mut(2);
        for pair in &mut pairs {
            let (ia, ib) = (s.base + s.slope * pa, s.base + s.slope * pb);
            pair[0] = if ia > pair[0] { ia } else { pair[0] };
            pair[1] = if ib > pair[1] { ib } else { pair[1] };
            pa += 2.0;
            pb += 2.0;
        }
        if let [z] = pairs.into_remainder() {
            let iz = s.base + s.slope * pa;
            *z = if iz > *z { iz } else { *z };
        }
    }
}

/// The z-buffer update for a band starting at image row `row0`: keep the larger inverse depth.
#[inline(always)]
fn depth_test<'a>(fbuf: &'a mut [u32], zbuf: &'a mut [f64], row0: usize, width: usize) -> impl FnMut(u32, Span) + 'a {
    move |f, s| {
        let start = (s.row - row0) * width;
        let (zrow, frow) = (&mut zbuf[start + s.lo..=start + s.hi], &mut fbuf[start + s.lo..=start + s.hi]);
        let mut px = s.px_lo;
        for (z, id) in zrow.iter_mut().zip(frow) {
            let iz = s.base + s.slope * px;
            if iz > *z {
                *z = iz;
                *id = f;
            }
            px += 1.0;
        }
    }
}

/// How many faces cover each pixel centre under the fill rule, ignoring depth (row-major, W x H).
///
/// The same coverage test as [`rasterize_with`]; a closed, non-overlapping surface seen from the
/// camera gives 1 everywhere it spans (no cracks, no double hits along shared edges or at vertices).
pub fn coverage_counts(mesh: &TriMesh, camera: &Camera, opts: &RasterOptions) -> Result<Vec<u32>, RenderError> {
    let n_pixels = check_inputs(mesh, camera, opts)?;
    let (width, height) = (camera.width as usize, camera.height as usize);
    let proj = project_all(mesh, camera, opts.near_m, opts.parallel);
    let mut count = vec![0u32; n_pixels];
    let scene = Scene { proj: &proj, faces: &mesh.faces, width, height };
    raster_band(scene, 0..mesh.faces.len() as u32, (0, height - 1), |_, s| {
        count[s.row * width + s.lo..=s.row * width + s.hi].iter_mut().for_each(|c| *c += 1);
    });
    Ok(count)
}

/// Projects face `f` of `mesh` for interpolation and gradients.
///
/// Fragments are used with a mesh of the same counts as the one rasterized but not re-validated as a
/// whole, so vertex indices are checked here, on the faces actually seen.
#[inline]
pub(crate) fn setup_face(mesh: &TriMesh, camera: &Camera, near_m: f64, f: u32) -> Result<FaceSetup, RenderError> {
    let face = mesh.faces.get(f as usize).ok_or(RenderError::MeshMismatch {
        what: "faces",
        expected: f as usize + 1,
        got: mesh.faces.len(),
    })?;
    let n_vertices = mesh.vertices.len();
    let mut p = [Projected::DROPPED; 3];
    for (k, &i) in face.iter().enumerate() {
        let v = mesh.vertices.get(i as usize).ok_or(MeshError::FaceIndexOutOfRange {
            face: f as usize,
            index: i,
            n_vertices,
        })?;
        p[k] = Projected::new(camera, *v, near_m);
    }
    FaceSetup::new(p).ok_or(RenderError::FaceNotVisible { face: f, near_m })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn proj(u: f64, v: f64) -> Projected {
        Projected { uv: DVec2::new(u, v), w: 1.0 }
    }

    #[test]
    fn shared_edge_values_are_exact_negations() {
        // Two faces on the edge (0.3, 0.7)-(5.1, 3.9), one on each side, in both vertex orders.
        let (p, q) = (proj(0.3, 0.7), proj(5.1, 3.9));
        let left = FaceSetup::new([p, q, proj(0.2, 4.4)]).unwrap();
        let right = FaceSetup::new([q, p, proj(4.9, 0.1)]).unwrap();
        let (el, er) = (left.edges[2], right.edges[2]);
        for i in 0..50 {
            for j in 0..50 {
                let x = DVec2::new(j as f64 * 0.1 + 0.05, i as f64 * 0.1 + 0.05);
                assert_eq!(el.eval(x), -er.eval(x));
            }
        }
        assert_eq!(el.eval(p.uv), 0.0);
        assert_eq!(el.eval(q.uv), 0.0);
        assert_ne!(el.tie, er.tie);
    }

    #[test]
    fn pixel_centre_on_a_vertex_belongs_to_exactly_one_face_of_its_fan() {
        // Eight faces around the pixel centre (2.5, 2.5), including axis-aligned and diagonal edges.
        let c = proj(2.5, 2.5);
        let ring: Vec<Projected> = (0..8)
            .map(|k| {
                let a = k as f64 * std::f64::consts::FRAC_PI_4;
                proj(2.5 + 2.0 * a.cos().round(), 2.5 + 2.0 * a.sin().round())
            })
            .collect();
        let hits = (0..8).filter(|&k| FaceSetup::new([c, ring[k], ring[(k + 1) % 8]]).unwrap().covers(c.uv)).count();
        assert_eq!(hits, 1);
    }

    #[test]
    fn degenerate_and_dropped_faces_have_no_setup() {
        assert!(FaceSetup::new([proj(0.0, 0.0), proj(1.0, 1.0), proj(2.0, 2.0)]).is_none());
        let behind =
            Projected::new(&Camera::new(10.0, 10.0, 5.0, 5.0, 10, 10).unwrap(), DVec3::new(0.0, 0.0, -1.0), 1e-3);
        assert!(!behind.is_visible());
        assert!(FaceSetup::new([proj(0.0, 0.0), behind, proj(2.0, 0.0)]).is_none());
    }

    /// The runs of `raster_face` against the per-pixel fill-rule test over the whole box, for all rows
    /// and for the face clipped to the band of rows `band` (as the parallel path draws it).
    fn check_runs_match_per_pixel_test(q: [DVec2; 3], width: usize, height: usize, band: (usize, usize)) -> usize {
        let Some(s) = FaceSetup::from_visible(q, [1.0, 0.5, 0.25]) else {
            return 0;
        };
        let Some(bbox) = pixel_box(q, width, height) else {
            return 0;
        };
        let mut n = 0;
        for rows in [(0, height - 1), band] {
            let mut from_runs = vec![false; width * height];
            raster_face(&s, bbox, rows, width.max(height) as f64, |sp| {
                assert!(rows.0 <= sp.row && sp.row <= rows.1, "run outside the rows asked for");
                for c in sp.lo..=sp.hi {
                    assert!(!from_runs[sp.row * width + c], "pixel in two runs");
                    from_runs[sp.row * width + c] = true;
                }
            });
            for r in rows.0..=rows.1 {
                for c in 0..width {
                    let expect = s.covers(Camera::pixel_center(r, c));
                    assert_eq!(from_runs[r * width + c], expect, "face {q:?}, rows {rows:?}, pixel ({r}, {c})");
                    n += expect as usize;
                }
            }
        }
        n
    }

    #[test]
    fn runs_are_exactly_the_pixels_the_fill_rule_covers() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (w, h) = (40usize, 30usize);
        let mut covered = 0;
        for trial in 0..4000 {
            // Vertices on the half-pixel lattice (edges through pixel centres, exact ties), random
            // positions, and some far outside the image.
            let mut q: [DVec2; 3] = std::array::from_fn(|_| match trial % 5 {
                0 => DVec2::new(rng.random_range(-6..90) as f64 * 0.5, rng.random_range(-6..70) as f64 * 0.5),
                1 => DVec2::new(rng.random_range(-5.0..45.0), rng.random_range(-5.0..35.0)),
                _ => DVec2::new(rng.random_range(-1e4..1e4), rng.random_range(-1e4..1e4)),
            });
            if trial % 5 == 3 {
                // Nearly horizontal edges far across the image (crossings beyond 2^50 columns).
                q[1].y = q[0].y + rng.random_range(-1e-12..1e-12);
                q[2] = DVec2::new(rng.random_range(-5.0..45.0), rng.random_range(-5.0..35.0));
            }
            if trial % 5 == 4 {
                // Pixel centres that went through unproject and project (a few ulps off), two of them
                // in one row: a nearly horizontal edge inside the image, as SD-tri meshes have.
                let ulps = |rng: &mut rand_chacha::ChaCha8Rng| rng.random_range(-4..=4) as f64 * 1e-14;
                let row = rng.random_range(0..h) as f64 + 0.5;
                for (k, v) in q.iter_mut().enumerate() {
                    let y = if k < 2 { row } else { rng.random_range(0..h) as f64 + 0.5 };
                    *v = DVec2::new(rng.random_range(0..w) as f64 + 0.5 + ulps(&mut rng), y + ulps(&mut rng));
                }
            }
            let a = rng.random_range(0..h);
            let band = (a, (a + rng.random_range(0..3)).min(h - 1));
            covered += check_runs_match_per_pixel_test(q, w, h, band);
        }
        assert!(covered > 100_000, "{covered}");
    }

    #[test]
    fn the_parallel_path_runs_for_many_faces_or_many_pixels_only() {
        // The sizes of the parallel-equals-serial tests in tests/forward.rs, and the budgeted render.
        let case = |n: usize, width: u32, height: u32| {
            let cam = Camera::new(160.0, 160.0, width as f64 / 2.0, height as f64 / 2.0, width, height).unwrap();
            let grid = terramesh_mesh::GridMesh::new(n, width, height).unwrap();
            let mesh = grid.lift(&cam, &vec![30.0; grid.num_vertices()]).unwrap();
            runs_parallel(&mesh, &cam, &RasterOptions { parallel: true, ..Default::default() })
        };
        assert!(case(130, 200, 150));
        assert!(case(32, 1024, 1024));
        assert!(!case(32, 512, 512));
        assert!(!case(130, 200, BAND_ROWS as u32));
    }

    #[test]
    fn pixel_box_uses_pixel_centres() {
        let q = [DVec2::new(0.5, 0.5), DVec2::new(2.4, 0.5), DVec2::new(0.5, 1.5)];
        assert_eq!(pixel_box(q, 10, 10), Some([0, 1, 0, 1]));
        let tiny = [DVec2::new(0.6, 0.6), DVec2::new(0.9, 0.6), DVec2::new(0.6, 0.9)];
        assert_eq!(pixel_box(tiny, 10, 10), None);
    }
}
