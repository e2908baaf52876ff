//! The one place where Rust geometry becomes tensors and back (STYLE.md 9): the backbone's input
//! image, normalised vertices, intrinsics, and vertex gradients.

use tch::{Device, Kind, Tensor};
use terramesh_mesh::glam::DVec3;
use terramesh_init::DepthMeasurement;
use terramesh_mesh::{Camera, TriMesh};

use crate::config::{Channels, ModelConfig};
use crate::{RefineError, Result};

/// One keyframe as the refiner takes it: what a drone has after initialisation.
#[derive(Clone, Copy, Debug)]
pub struct RefineInput<'a> {
    /// Intrinsics of the keyframe.
    pub camera: &'a Camera,
    /// RGB pixels, row-major, `camera.width * camera.height`.
    pub rgb: &'a [[u8; 3]],
    /// The initial grid mesh (camera frame, `grid * grid` vertices, grid faces).
    pub initial: &'a TriMesh,
    /// Where a sparse depth was measured, row-major (for the EDT channel).
    pub sparse_mask: &'a [bool],
    /// The sparse depths themselves (for the residual inputs of [`crate::config::ExtraInputs`] and the
    /// do-no-harm gate; the paper's inputs read only the mask).
    pub sparse: &'a [DepthMeasurement],
}

/// The tensors of one keyframe, on the CPU.
#[derive(Debug)]
pub struct PreparedInput {
    /// Backbone input, `[channels, backbone_px, backbone_px]`, f32.
    pub image: Tensor,
    /// Initial vertices divided by `scale_m`, `[vertices, 3]`, f32.
    pub vertices_norm: Tensor,
    /// (fx / W, fy / H, cx / W, cy / H): the projection in units of the image size.
    pub intrinsics_norm: [f32; 4],
    /// The metric scale d (mean initial vertex depth, metres): vertices in metres = `vertices_norm * d`.
    pub scale_m: f64,
    /// Per-vertex features `[vertices, F]` when the model reads them ([`crate::config::ExtraInputs::vertex_residuals`]).
    pub vertex_features: Option<Tensor>,
}

/// A batch of prepared keyframes, on the model's device.
#[derive(Debug)]
pub struct Batch {
    /// `[batch, channels, backbone_px, backbone_px]`.
    pub images: Tensor,
    /// `[batch, vertices, 3]`, normalised.
    pub vertices_norm: Tensor,
    /// `[batch, 4]`: fx / W, fy / H, cx / W, cy / H.
    pub intrinsics_norm: Tensor,
    /// `[batch]`: the metric scale of each keyframe, metres.
    pub scale_m: Tensor,
    /// `[batch, vertices, F]` when the model reads per-vertex features.
    pub vertex_features: Option<Tensor>,
}

impl Batch {
    /// Stacks prepared keyframes onto `device`.
    pub fn stack(inputs: &[&PreparedInput], device: Device) -> Result<Self> {
        if inputs.is_empty() {
            return Err(RefineError::BadInput("an empty batch".into()));
        }
        let images = Tensor::f_stack(&inputs.iter().map(|p| &p.image).collect::<Vec<_>>(), 0)?;
        let vertices_norm = Tensor::f_stack(&inputs.iter().map(|p| &p.vertices_norm).collect::<Vec<_>>(), 0)?;
        let intr: Vec<f32> = inputs.iter().flat_map(|p| p.intrinsics_norm).collect();
        let intrinsics_norm = Tensor::from_slice(&intr).view([inputs.len() as i64, 4]);
        let scales: Vec<f32> = inputs.iter().map(|p| p.scale_m as f32).collect();
        let features: Vec<&Tensor> = inputs.iter().filter_map(|p| p.vertex_features.as_ref()).collect();
        let vertex_features = match features.len() {
            0 => None,
            n if n == inputs.len() => Some(Tensor::f_stack(&features, 0)?.to_device(device)),
            _ => return Err(RefineError::BadInput("a batch mixes keyframes with and without vertex features".into())),
        };
        Ok(Self {
            images: images.to_device(device),
            vertices_norm: vertices_norm.to_device(device),
            intrinsics_norm: intrinsics_norm.to_device(device),
            scale_m: Tensor::from_slice(&scales).to_device(device),
            vertex_features,
        })
    }
}

/// Vertices divided by `scale_m`, as a `[vertices, 3]` f32 tensor.
pub fn vertices_to_tensor(vertices: &[DVec3], scale_m: f64) -> Tensor {
    let flat: Vec<f32> = vertices.iter().flat_map(|v| (*v / scale_m).to_array().map(|x| x as f32)).collect();
    Tensor::from_slice(&flat).view([vertices.len() as i64, 3])
}

/// The inverse of [`vertices_to_tensor`]: a `[vertices, 3]` tensor (any device, any float kind) times
/// `scale_m`.
pub fn tensor_to_vertices(t: &Tensor, scale_m: f64) -> Result<Vec<DVec3>> {
    let size = t.size();
    if size.len() != 2 || size[1] != 3 {
        return Err(RefineError::BadInput(format!("vertex tensor of shape {size:?}, want [vertices, 3]")));
    }
    let flat: Vec<f64> = Vec::try_from(t.to_device(Device::Cpu).to_kind(Kind::Double).contiguous().view([-1]))?;
    Ok(flat.chunks_exact(3).map(|c| DVec3::new(c[0], c[1], c[2]) * scale_m).collect())
}

/// d loss / d vertex (metres) as a `[vertices, 3]` f32 tensor, each row times `factor`.
pub fn gradient_to_tensor(grad: &[DVec3], factor: f64) -> Tensor {
    let flat: Vec<f32> = grad.iter().flat_map(|g| (*g * factor).to_array().map(|x| x as f32)).collect();
    Tensor::from_slice(&flat).view([grad.len() as i64, 3])
}

/// The mean depth (camera z) of `vertices`, the metric scale d of the normalised frame.
pub fn mean_depth(vertices: &[DVec3]) -> Result<f64> {
    let d = vertices.iter().map(|v| v.z).sum::<f64>() / vertices.len().max(1) as f64;
    if !(d.is_finite() && d > 0.0) {
        return Err(RefineError::BadInput(format!("initial mesh mean depth {d} m, want finite and > 0")));
    }
    Ok(d)
}

/// Builds the backbone input and normalised vertices of one keyframe (DESIGN.md "The refiner"):
/// RGB / 255; rendered depth of the initial mesh as `rd_gain * (rho / d - 1)`, 0 where uncovered;
/// EDT of the sparse mask in pixels scaled to 512 px width, / 20, clamped to [0, 2]; all resampled to
/// `backbone_px` (area average for integer factors, antialiased bilinear with pixel-centre alignment
/// otherwise).
///
/// A keyframe whose longer side exceeds [`working_side`] (a photograph of many megapixels) is first
/// reduced to it ([`Reduced`]): the planes are computed at that size, as for the frames the model was
/// trained on, and the cost no longer grows with the camera's pixel count.
pub fn prepare(config: &ModelConfig, input: &RefineInput<'_>) -> Result<PreparedInput> {
    check_input(config, input)?;
    if let Some(reduced) = Reduced::of(config, input)? {
        let input = reduced.input(input.initial);
        return prepare_from(config, &input, image_planes(config, &input)?);
    }
    prepare_from(config, input, image_planes(config, input)?)
}

/// The longest image side at which a keyframe's backbone planes are computed: twice the backbone's input,
/// and never under [`MIN_WORKING_SIDE`] (512 px for the shipped model, whose training frames were 256 and
/// 512 px; 1024 px for the paper's 512 px backbone). Larger keyframes are reduced first ([`Reduced`]).
pub fn working_side(config: &ModelConfig) -> u32 {
    u32::try_from(2 * config.backbone_px).unwrap_or(u32::MAX).max(MIN_WORKING_SIDE)
}

/// The smallest working side: every preset's training frames (256 and 512 px) are refined as they were
/// trained, whatever the backbone input (the `cpu` preset's 128 px too).
pub const MIN_WORKING_SIDE: u32 = 512;

/// A keyframe reduced to at most [`working_side`] by an integer factor k (the smallest that fits): each
/// pixel of the reduced image is the mean of a k x k block (the last k - 1 columns or rows, if any, left
/// out), the camera scaled with it (u' = u / k keeps pixel centres: fx, fy, cx, cy divided by k), the
/// mask's pixels and the sparse depths moved to where they fall (those in the left-out strip drop out).
/// The initial mesh is the keyframe's own (camera-frame vertices do not depend on the image size).
#[derive(Clone, Debug)]
pub struct Reduced {
    /// The reduction factor.
    pub factor: u32,
    /// The scaled intrinsics.
    pub camera: Camera,
    /// The block-averaged image, row-major.
    pub rgb: Vec<[u8; 3]>,
    /// The sparse-depth mask at the reduced size.
    pub sparse_mask: Vec<bool>,
    /// The sparse depths at the reduced pixel positions.
    pub sparse: Vec<DepthMeasurement>,
}

impl Reduced {
    /// The keyframe reduced to at most [`working_side`], `None` when it is not larger than that.
    pub fn of(config: &ModelConfig, input: &RefineInput<'_>) -> Result<Option<Self>> {
        let c = input.camera;
        let longest = c.width.max(c.height);
        let side = working_side(config).max(1);
        if longest <= side {
            return Ok(None);
        }
        let pixels = c.width as usize * c.height as usize;
        if input.rgb.len() != pixels || input.sparse_mask.len() != pixels {
            return Err(RefineError::BadInput(format!(
                "{} RGB pixels and {} mask pixels for a {} x {} camera",
                input.rgb.len(),
                input.sparse_mask.len(),
                c.width,
                c.height
            )));
        }
        let k = longest.div_ceil(side);
        let (w, w2, h2) = (c.width as usize, (c.width / k).max(1) as usize, (c.height / k).max(1) as usize);
        let kf = k as f64;
        let camera = Camera::new(c.fx / kf, c.fy / kf, c.cx / kf, c.cy / kf, w2 as u32, h2 as u32)?;
        let k = k as usize;
        let mut sums = vec![[0u32; 3]; w2 * h2];
        for (row2, out) in sums.chunks_exact_mut(w2).enumerate() {
            for row in row2 * k..(row2 + 1) * k {
                let line = &input.rgb[row * w..row * w + w2 * k];
                for (block, sum) in line.chunks_exact(k).zip(out.iter_mut()) {
                    for p in block {
                        sum[0] += u32::from(p[0]);
                        sum[1] += u32::from(p[1]);
                        sum[2] += u32::from(p[2]);
                    }
                }
            }
        }
        let n = (k * k) as u32;
        let rgb = sums.iter().map(|s| s.map(|x| ((x + n / 2) / n) as u8)).collect();
        let mut sparse_mask = vec![false; w2 * h2];
        for (i, _) in input.sparse_mask.iter().enumerate().filter(|(_, m)| **m) {
            let (row2, col2) = (i / w / k, i % w / k);
            if row2 < h2 && col2 < w2 {
                sparse_mask[row2 * w2 + col2] = true;
            }
        }
        let sparse = input.sparse.iter().map(|m| DepthMeasurement::new(m.u / kf, m.v / kf, m.depth_m)).collect();
        Ok(Some(Self { factor: k as u32, camera, rgb, sparse_mask, sparse }))
    }

    /// The reduced keyframe with `initial`, the keyframe's initial mesh.
    pub fn input<'a>(&'a self, initial: &'a TriMesh) -> RefineInput<'a> {
        RefineInput { camera: &self.camera, rgb: &self.rgb, initial, sparse_mask: &self.sparse_mask, sparse: &self.sparse }
    }
}

/// [`prepare`] of a keyframe and of its mirror image ([`crate::consensus::MirroredKeyframe`]'s input):
/// the mirror's RGB, EDT and gradient planes are the keyframe's mirrored (what [`prepare`] computes for
/// it, to float rounding in the vertical gradient's sums), only what depends on its own initial mesh is
/// computed again.
pub fn prepare_with_mirror(config: &ModelConfig, input: &RefineInput<'_>, mirrored: &RefineInput<'_>) -> Result<(PreparedInput, PreparedInput)> {
    check_input(config, input)?;
    check_input(config, mirrored)?;
    if (mirrored.camera.width, mirrored.camera.height) != (input.camera.width, input.camera.height) {
        return Err(RefineError::BadInput(format!(
            "a {} x {} mirror of a {} x {} keyframe",
            mirrored.camera.width, mirrored.camera.height, input.camera.width, input.camera.height
        )));
    }
    // A keyframe larger than the working size: each prepared from its own reduction (the block grid
    // starts at the left edge, so where the width is not a multiple of the factor the reduction of the
    // mirror is not the mirror of the reduction). `Refiner::refine_with_consensus` mirrors the reduced
    // keyframe instead, and never comes here with a large one.
    if input.camera.width.max(input.camera.height) > working_side(config) {
        return Ok((prepare(config, input)?, prepare(config, mirrored)?));
    }
    prepare_with_mirror_planes(config, input, mirrored, image_planes(config, input)?)
}

/// [`prepare_with_mirror`] of a keyframe at most [`working_side`], given its planes
/// ([`ImagePlanes::of`]).
pub(crate) fn prepare_with_mirror_planes(
    config: &ModelConfig,
    input: &RefineInput<'_>,
    mirrored: &RefineInput<'_>,
    planes: ImagePlanes,
) -> Result<(PreparedInput, PreparedInput)> {
    let flipped = planes.mirrored(config, input.camera.width, input.camera.height);
    Ok((prepare_from(config, input, planes)?, prepare_from(config, mirrored, flipped)?))
}

/// [`prepare`] of a keyframe at most [`working_side`], given its planes ([`ImagePlanes::of`], from the
/// same keyframe with any initial mesh): what a later refinement pass prepares, its planes from the
/// first pass's (the RGB, the EDT and the gradients do not depend on the mesh).
pub(crate) fn prepare_with_planes(config: &ModelConfig, input: &RefineInput<'_>, planes: ImagePlanes) -> Result<PreparedInput> {
    check_input(config, input)?;
    prepare_from(config, input, planes)
}

/// The input's sizes against its camera and the model's grid.
fn check_input(config: &ModelConfig, input: &RefineInput<'_>) -> Result<()> {
    let camera = input.camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    if input.rgb.len() != w * h || input.sparse_mask.len() != w * h {
        return Err(RefineError::BadInput(format!(
            "{} RGB pixels and {} mask pixels for a {w} x {h} camera",
            input.rgb.len(),
            input.sparse_mask.len()
        )));
    }
    if input.initial.vertices.len() != config.vertices() {
        return Err(RefineError::BadInput(format!(
            "initial mesh has {} vertices, the model's {}-grid needs {}",
            input.initial.vertices.len(),
            config.grid,
            config.vertices()
        )));
    }
    Ok(())
}

/// A keyframe's full-resolution backbone planes that do not depend on its initial mesh: RGB, the EDT
/// of the sparse mask, the luminance gradients, with the rendered-depth plane left zero; `planes * H * W`,
/// row-major. The residual channel is built at the backbone's resolution after the resampling.
#[derive(Clone, Debug)]
pub(crate) struct ImagePlanes {
    data: Vec<f32>,
    planes: usize,
}

/// Index of the rendered-depth plane, when the model reads it.
const RD_PLANE: usize = 3;

fn image_planes(config: &ModelConfig, input: &RefineInput<'_>) -> Result<ImagePlanes> {
    let camera = input.camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let pixels = w * h;
    let base = config.channels.count() as usize;
    let planes = base + 2 * usize::from(config.extra.image_gradients);
    let mut data = vec![0f32; planes * pixels];
    for (i, p) in input.rgb.iter().enumerate() {
        for c in 0..3 {
            data[c * pixels + i] = p[c] as f32 / 255.0;
        }
    }
    if config.channels == Channels::RgbRdEdt {
        let n = &config.normalisation;
        let edt = terramesh_data::distance_transform(input.sparse_mask, camera.width, camera.height)?;
        let factor = n.edt_reference_px / w as f64 / n.edt_divisor;
        for (i, &e) in edt.iter().enumerate() {
            // An empty mask gives infinite distances: the clamp turns them into "far from everything".
            data[4 * pixels + i] = (e * factor).min(n.edt_clamp) as f32;
        }
    }
    if config.extra.image_gradients {
        let gain = config.normalisation.gradient_gain;
        let (gx, gy) = luminance_gradients(input.rgb, w, h);
        data[base * pixels..(base + 1) * pixels].iter_mut().zip(&gx).for_each(|(d, g)| *d = (gain * g) as f32);
        data[(base + 1) * pixels..(base + 2) * pixels].iter_mut().zip(&gy).for_each(|(d, g)| *d = (gain * g) as f32);
    }
    Ok(ImagePlanes { data, planes })
}

impl ImagePlanes {
    /// The planes of a keyframe at most [`working_side`] (checked).
    pub(crate) fn of(config: &ModelConfig, input: &RefineInput<'_>) -> Result<Self> {
        check_input(config, input)?;
        let (w, h) = (input.camera.width, input.camera.height);
        if w.max(h) > working_side(config) {
            return Err(RefineError::BadInput(format!("a {w} x {h} keyframe's planes: reduce it to at most {} px first", working_side(config))));
        }
        image_planes(config, input)
    }

    /// The planes of the keyframe mirrored left-right: every row of every plane reversed, the horizontal
    /// gradient negated (the Sobel x kernel is odd under the mirror, the y kernel even, the EDT of a
    /// mirrored mask the mirrored EDT).
    fn mirrored(&self, config: &ModelConfig, width: u32, height: u32) -> Self {
        let gx_plane = config.extra.image_gradients.then(|| config.channels.count() as usize);
        let mut data = Vec::with_capacity(self.data.len());
        for (k, plane) in self.data.chunks_exact(width as usize * height as usize).enumerate() {
            let mut flipped = crate::consensus::MIRROR.image(plane, width, height);
            if Some(k) == gx_plane {
                flipped.iter_mut().for_each(|g| *g = -*g);
            }
            data.extend(flipped);
        }
        Self { data, planes: self.planes }
    }
}

/// [`prepare`] from the keyframe's image planes: the rendered depth of its initial mesh, the resampling,
/// the residual inputs.
fn prepare_from(config: &ModelConfig, input: &RefineInput<'_>, planes: ImagePlanes) -> Result<PreparedInput> {
    let camera = input.camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let pixels = w * h;
    let scale_m = mean_depth(&input.initial.vertices)?;
    let extra = config.extra;
    let ImagePlanes { mut data, planes: channels } = planes;
    let needs_rho = matches!(config.channels, Channels::RgbRd | Channels::RgbRdEdt) || extra.sparse_residual || extra.vertex_residuals;
    let rho = if needs_rho { terramesh_render::render_depth(input.initial, camera)? } else { Vec::new() };
    if matches!(config.channels, Channels::RgbRd | Channels::RgbRdEdt) {
        let gain = config.normalisation.rd_gain;
        let plane = &mut data[RD_PLANE * pixels..(RD_PLANE + 1) * pixels];
        for (d, &r) in plane.iter_mut().zip(&rho) {
            *d = if r > 0.0 && r.is_finite() { (gain * (r / scale_m - 1.0)) as f32 } else { 0.0 };
        }
    }
    let side = config.backbone_px as usize;
    let mut image = match area_average(&data, channels, h, w, side) {
        // An integer factor (512 -> 256, the shipped model's): the block average in place, without the
        // full-resolution tensor (a third of the preparation's time in libtorch's pooling and the copy).
        Some(pooled) => Tensor::from_slice(&pooled).view([channels as i64, side as i64, side as i64]),
        None => {
            let full = Tensor::from_slice(&data).view([1, channels as i64, h as i64, w as i64]);
            resample(&full, config.backbone_px)?.squeeze_dim(0)
        }
    };
    let residuals = if extra.sparse_residual || extra.vertex_residuals {
        sparse_residuals(config, input, &rho, scale_m)
    } else {
        Vec::new()
    };
    if extra.sparse_residual {
        let side = config.backbone_px as usize;
        let (mut sum, mut count) = (vec![0f64; side * side], vec![0u32; side * side]);
        for &(u, v, r) in &residuals {
            let col = ((u / w as f64 * side as f64).floor() as usize).min(side - 1);
            let row = ((v / h as f64 * side as f64).floor() as usize).min(side - 1);
            sum[row * side + col] += r;
            count[row * side + col] += 1;
        }
        let cell: Vec<f32> = sum.iter().zip(&count).map(|(s, &c)| if c > 0 { (s / c as f64) as f32 } else { 0.0 }).collect();
        let channel = Tensor::from_slice(&cell).view([1, side as i64, side as i64]);
        image = Tensor::f_cat(&[image, channel], 0)?;
    }
    let vertex_features = if extra.vertex_residuals {
        Some(vertex_residual_features(config, camera, &residuals)?)
    } else {
        None
    };
    let intrinsics_norm = [
        (camera.fx / w as f64) as f32,
        (camera.fy / h as f64) as f32,
        (camera.cx / w as f64) as f32,
        (camera.cy / h as f64) as f32,
    ];
    Ok(PreparedInput {
        image,
        vertices_norm: vertices_to_tensor(&input.initial.vertices, scale_m),
        intrinsics_norm,
        scale_m,
        vertex_features,
    })
}

/// Every usable sparse depth as (u, v, scaled residual): `residual_gain * (d / z_s - d / rho)` at its
/// pixel (rho = the initial mesh's rendered depth), clamped; points off the image or where the mesh
/// covers nothing are left out.
pub fn sparse_residuals(config: &ModelConfig, input: &RefineInput<'_>, rho: &[f64], scale_m: f64) -> Vec<(f64, f64, f64)> {
    let (w, h) = (input.camera.width as usize, input.camera.height as usize);
    let n = &config.normalisation;
    input
        .sparse
        .iter()
        .filter(|m| m.check(input.camera).is_none())
        .filter_map(|m| {
            let (col, row) = (m.u.floor(), m.v.floor());
            if !(col >= 0.0 && row >= 0.0 && (col as usize) < w && (row as usize) < h) {
                return None;
            }
            let r = rho[row as usize * w + col as usize];
            (r > 0.0 && r.is_finite()).then(|| {
                let res = n.residual_gain * (scale_m / m.depth_m - scale_m / r);
                (m.u, m.v, res.clamp(-n.residual_clamp, n.residual_clamp))
            })
        })
        .collect()
}

/// Per vertex: the median and mean absolute scaled residual of the sparse depths within two grid cells,
/// and log(1 + count) / log(11); zeros where there are none. `[vertices, 3]`, f32.
fn vertex_residual_features(config: &ModelConfig, camera: &Camera, residuals: &[(f64, f64, f64)]) -> Result<Tensor> {
    let nv = config.vertices();
    let near = crate::gate::NearVertices::new(config.grid, camera)?;
    let mut lists: Vec<Vec<f64>> = vec![Vec::new(); nv];
    for &(u, v, r) in residuals {
        near.for_each(u, v, 2.0, |i| lists[i].push(r));
    }
    let mut flat = Vec::with_capacity(nv * 3);
    for list in &mut lists {
        if list.is_empty() {
            flat.extend([0f32, 0.0, 0.0]);
            continue;
        }
        let mean_abs = list.iter().map(|r| r.abs()).sum::<f64>() / list.len() as f64;
        let mid = list.len() / 2;
        let median = *list.select_nth_unstable_by(mid, f64::total_cmp).1;
        flat.extend([median as f32, mean_abs as f32, ((1.0 + list.len() as f64).ln() / 11f64.ln()) as f32]);
    }
    Ok(Tensor::from_slice(&flat).view([nv as i64, 3]))
}

/// Horizontal and vertical Sobel gradients of the luminance (RGB / 255, Rec. 601 weights), edges
/// replicated, divided by 8 (so a step of 1 between neighbours reads about 0.5).
pub fn luminance_gradients(rgb: &[[u8; 3]], w: usize, h: usize) -> (Vec<f64>, Vec<f64>) {
    let y: Vec<f64> = rgb.iter().map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) / 255.0).collect();
    let at = |r: isize, c: isize| y[r.clamp(0, h as isize - 1) as usize * w + c.clamp(0, w as isize - 1) as usize];
    let (mut gx, mut gy) = (vec![0.0; w * h], vec![0.0; w * h]);
    for r in 0..h as isize {
        for c in 0..w as isize {
            let i = r as usize * w + c as usize;
            gx[i] = ((at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1)) - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1))) / 8.0;
            gy[i] = ((at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1)) - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1))) / 8.0;
        }
    }
    (gx, gy)
}

/// `channels` planes of `h x w` (row-major, one after the other) averaged over `k x k` blocks to
/// `side x side` when both sides are `side` times an integer `k > 1` ([`resample`]'s area average, row-major
/// within each block); `None` for any other size.
fn area_average(data: &[f32], channels: usize, h: usize, w: usize, side: usize) -> Option<Vec<f32>> {
    if side == 0 || !h.is_multiple_of(side) || !w.is_multiple_of(side) || h / side != w / side || h == side {
        return None;
    }
    let k = h / side;
    let inv = 1.0 / (k * k) as f32;
    let mut out = vec![0f32; channels * side * side];
    for (plane, pooled) in data.chunks_exact(h * w).zip(out.chunks_exact_mut(side * side)) {
        for (r, row_out) in pooled.chunks_exact_mut(side).enumerate() {
            for (c, o) in row_out.iter_mut().enumerate() {
                let mut sum = 0f32;
                for dr in 0..k {
                    let start = (r * k + dr) * w + c * k;
                    sum += plane[start..start + k].iter().sum::<f32>();
                }
                *o = sum * inv;
            }
        }
    }
    Some(out)
}

/// Resamples `[1, C, H, W]` to `[1, C, side, side]` keeping pixel-centre alignment: an exact area
/// average when both sides divide by `side`, bilinear (align_corners = false) otherwise.
fn resample(image: &Tensor, side: i64) -> Result<Tensor> {
    let size = image.size();
    let (h, w) = (size[2], size[3]);
    if h == side && w == side {
        return Ok(image.shallow_clone());
    }
    if h % side == 0 && w % side == 0 {
        let (kh, kw) = (h / side, w / side);
        return Ok(image.f_avg_pool2d([kh, kw], [kh, kw], [0, 0], false, true, None::<i64>)?);
    }
    if h > side || w > side {
        // Antialiased: each output pixel averages the footprint it covers, as the integer-factor area
        // average does, where plain bilinear would read 2 x 2 input pixels and alias fine texture.
        return Ok(image.f_internal_upsample_bilinear2d_aa([side, side], false, None, None)?);
    }
    Ok(image.f_upsample_bilinear2d([side, side], false, None, None)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every preset refines the 256 and 512 px frames it was trained on unreduced; the paper's 512 px
    /// backbone works up to 1024 px.
    #[test]
    fn the_working_side_keeps_training_sized_frames_whole() {
        assert_eq!(working_side(&ModelConfig::cpu()), 512);
        assert_eq!(working_side(&ModelConfig::transfer()), 512);
        assert_eq!(working_side(&ModelConfig::paper()), 1024);
    }

    /// Downsampling by a non-integer factor averages what each output pixel covers: one-pixel stripes
    /// become their mean grey, as with the integer factors, instead of aliasing into new stripes.
    #[test]
    fn non_integer_downsampling_does_not_alias() {
        let (h, w) = (48i64, 40i64);
        let stripes: Vec<f32> = (0..h * w).map(|i| ((i % w) % 2) as f32).collect();
        let image = Tensor::from_slice(&stripes).view([1, 1, h, w]);
        for side in [16i64, 15, 12] {
            let out = resample(&image, side).unwrap();
            assert_eq!(out.size(), vec![1, 1, side, side]);
            let worst = (out - 0.5).abs().max().double_value(&[]);
            assert!(worst < 0.1, "side {side}: a pixel {worst} from the stripes' mean");
        }
        // Plain bilinear, for contrast, keeps stripes at these factors (the test can tell them apart).
        let plain = image.upsample_bilinear2d([15, 15], false, None, None);
        assert!((plain - 0.5).abs().max().double_value(&[]) > 0.2);
        let flat = Tensor::full([1, 2, 48, 40], 0.75, (Kind::Float, Device::Cpu));
        assert!((resample(&flat, 15).unwrap() - 0.75).abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn vertices_round_trip_through_tensors() {
        let v = vec![DVec3::new(1.5, -2.0, 60.0), DVec3::new(-0.25, 3.0, 64.0)];
        let t = vertices_to_tensor(&v, 62.0);
        assert_eq!(t.size(), vec![2, 3]);
        assert!((t.double_value(&[0, 2]) - 60.0 / 62.0).abs() < 1e-7);
        let back = tensor_to_vertices(&t, 62.0).unwrap();
        for (a, b) in v.iter().zip(&back) {
            assert!((*a - *b).length() < 1e-5, "{a} vs {b}");
        }
        assert!(tensor_to_vertices(&Tensor::zeros([2, 2], (Kind::Float, Device::Cpu)), 1.0).is_err());
    }

    #[test]
    fn gradients_become_scaled_rows() {
        let g = gradient_to_tensor(&[DVec3::new(1.0, 2.0, 3.0)], 0.5);
        assert_eq!(Vec::<f32>::try_from(g.view([-1])).unwrap(), vec![0.5, 1.0, 1.5]);
    }

    #[test]
    fn sobel_gradients_of_a_ramp_and_a_constant() {
        // Luminance rising by 1/255 * 30 per column: gx = 30 / 255 * 8 / 8 inside, gy = 0.
        let (w, h) = (6usize, 5usize);
        let rgb: Vec<[u8; 3]> = (0..w * h).map(|i| [(30 * (i % w)) as u8; 3]).collect();
        let (gx, gy) = luminance_gradients(&rgb, w, h);
        for r in 0..h {
            for c in 1..w - 1 {
                assert!((gx[r * w + c] - 30.0 / 255.0).abs() < 1e-12, "{}", gx[r * w + c]);
                assert!(gy[r * w + c].abs() < 1e-12);
            }
        }
        let (gx, gy) = luminance_gradients(&[[7, 7, 7]; 12], 4, 3);
        assert!(gx.iter().chain(&gy).all(|g| *g == 0.0));
    }

    #[test]
    fn the_mirror_prepared_from_the_keyframes_planes_equals_its_own_preparation() {
        use terramesh_init::{DepthMeasurement, InitConfig, Initializer};
        let config = ModelConfig::transfer();
        let camera = Camera::new(128.0, 128.0, 60.0, 66.0, 128, 128).unwrap();
        let rgb: Vec<[u8; 3]> = (0..128 * 128u32).map(|i| [(i * 37 % 251) as u8, (i * 11 % 199) as u8, (i / 128 * 2) as u8]).collect();
        let sparse: Vec<DepthMeasurement> = (0..300usize)
            .map(|k| DepthMeasurement::at_pixel(k * 53 % 128, k * 29 % 128, 55.0 + (k % 17) as f64 * 0.4))
            .collect();
        let mut mask = vec![false; 128 * 128];
        sparse.iter().for_each(|m| mask[m.uv().y as usize * 128 + m.uv().x as usize] = true);
        let grid = terramesh_mesh::GridMesh::new(config.grid, 128, 128).unwrap();
        let initial = Initializer::new(grid.clone(), camera).unwrap().initialize(&sparse, &InitConfig::default()).unwrap().mesh;
        let input = RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &sparse };
        let mirrored = crate::consensus::MirroredKeyframe::new(&input, |c, s| {
            Ok(Initializer::new(terramesh_mesh::GridMesh::new(config.grid, 128, 128)?, *c)?.initialize(s, &InitConfig::default())?.mesh)
        })
        .unwrap();
        let (own, other) = prepare_with_mirror(&config, &input, &mirrored.input()).unwrap();
        let (want_own, want_other) = (prepare(&config, &input).unwrap(), prepare(&config, &mirrored.input()).unwrap());
        for (got, want) in [(&own, &want_own), (&other, &want_other)] {
            assert_eq!(got.image.size(), want.image.size());
            let worst = (&got.image - &want.image).abs().max().double_value(&[]);
            assert!(worst < 1e-6, "backbone input {worst} from the separate preparation");
            assert_eq!(got.vertices_norm, want.vertices_norm);
            assert_eq!(got.vertex_features, want.vertex_features);
            assert_eq!((got.intrinsics_norm, got.scale_m), (want.intrinsics_norm, want.scale_m));
        }
        // The mirror is a different input (the gradient and residual planes are not symmetric here).
        assert!((&own.image - &other.image).abs().max().double_value(&[]) > 0.1);
        let small = Camera::new(64.0, 64.0, 32.0, 32.0, 64, 64).unwrap();
        let wrong = RefineInput { camera: &small, rgb: &rgb[..64 * 64], sparse_mask: &mask[..64 * 64], ..input };
        assert!(prepare_with_mirror(&config, &input, &wrong).is_err());
    }

    #[test]
    fn the_block_average_in_place_equals_the_tensor_resample() {
        let (c, h, w) = (3usize, 12usize, 12usize);
        let data: Vec<f32> = (0..c * h * w).map(|i| ((i * 7919) % 1000) as f32 / 37.0).collect();
        let full = Tensor::from_slice(&data).view([1, c as i64, h as i64, w as i64]);
        for side in [6usize, 4, 3, 1] {
            let ours = area_average(&data, c, h, w, side).unwrap();
            let theirs = Vec::<f32>::try_from(resample(&full, side as i64).unwrap().view([-1])).unwrap();
            assert_eq!(ours.len(), theirs.len());
            let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst < 1e-4, "side {side}: {worst}");
        }
        // Not an integer factor, not a downsampling, not square blocks: the tensor path.
        assert!(area_average(&data, c, h, w, 5).is_none() && area_average(&data, c, h, w, 12).is_none());
        assert!(area_average(&data[..c * 12 * 6], c, 12, 6, 3).is_none());
    }

    #[test]
    fn area_resample_averages_blocks() {
        let t = Tensor::from_slice(&[1f32, 2., 3., 4., 5., 6., 7., 8., 9., 10., 11., 12., 13., 14., 15., 16.])
            .view([1, 1, 4, 4]);
        let r = resample(&t, 2).unwrap();
        assert_eq!(Vec::<f32>::try_from(r.view([-1])).unwrap(), vec![3.5, 5.5, 11.5, 13.5]);
    }
}
