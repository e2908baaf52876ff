//! The refinement network of paper Sec. V-B: ResNet-18 features (eq. (9)), vertex-image alignment
//! (eq. (10)) and three stages of graph convolution predicting vertex offsets (eq. (11)).

use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};
use terramesh_mesh::GridMesh;

use crate::config::{ModelConfig, Offsets};
use crate::resnet::{FrozenResNet18, ResNet18, STAGE_CHANNELS};
use crate::tensors::Batch;
use crate::Result;

/// The grid's undirected edges as a padded neighbour table, on the model's device.
#[derive(Debug)]
pub struct GraphEdges {
    /// Each vertex's neighbours, `[vertices * degree]` int64 (`degree` slots per vertex, in order),
    /// the unused slots holding `vertices` (a zero row appended to the gathered tensor).
    neighbours: Tensor,
    vertices: i64,
    degree: i64,
}

impl GraphEdges {
    /// The edges of the `n x n` grid.
    pub fn grid(n: usize, device: Device) -> Result<Self> {
        let grid = GridMesh::new(n, 64, 64)?;
        let vertices = n * n;
        let mut lists: Vec<Vec<i64>> = vec![Vec::new(); vertices];
        for &[a, b] in grid.edges() {
            lists[b as usize].push(a as i64);
            lists[a as usize].push(b as i64);
        }
        let degree = lists.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let neighbours: Vec<i64> =
            lists.iter().flat_map(|l| l.iter().copied().chain(std::iter::repeat(vertices as i64)).take(degree)).collect();
        Ok(Self { neighbours: Tensor::from_slice(&neighbours).to_device(device), vertices: vertices as i64, degree: degree as i64 })
    }

    /// For `[batch, vertices, c]`, each vertex's sum over its neighbours, `[batch, vertices, c]`: one
    /// gather from the padded table and a sum (a scatter-add over the edge list is several times slower
    /// on the CPU).
    pub fn neighbour_sum(&self, x: &Tensor) -> Tensor {
        let size = x.size();
        let (b, c) = (size[0], size[2]);
        let padded = Tensor::cat(&[x, &Tensor::zeros([b, 1, c], (x.kind(), x.device()))], 1);
        padded.index_select(1, &self.neighbours).view([b, self.vertices, self.degree, c]).sum_dim_intlist(2, false, None)
    }
}

/// Mesh R-CNN's graph convolution: y_i = W0 x_i + sum over neighbours j of W1 x_j.
#[derive(Debug)]
pub struct GraphConv {
    w0: nn::Linear,
    w1: nn::Linear,
}

impl GraphConv {
    /// A graph convolution from `c_in` to `c_out` features under `p` (`w0`, `w1`), initialised as
    /// Mesh R-CNN does (weights normal with std 0.01, zero bias): with sums over up to six neighbours,
    /// default initialisations grow the features about tenfold per layer, and the stages compound it.
    pub fn new(p: &nn::Path<'_>, c_in: i64, c_out: i64) -> Self {
        let cfg = nn::LinearConfig {
            ws_init: nn::Init::Randn { mean: 0.0, stdev: 0.01 },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        };
        Self { w0: nn::linear(p / "w0", c_in, c_out, cfg), w1: nn::linear(p / "w1", c_in, c_out, cfg) }
    }

    /// `[batch, vertices, c_in]` to `[batch, vertices, c_out]`.
    pub fn forward(&self, x: &Tensor, edges: &GraphEdges) -> Tensor {
        x.apply(&self.w0) + edges.neighbour_sum(&x.apply(&self.w1))
    }
}

/// Samples every feature map bilinearly at the projected vertices: `[batch, vertices, 960]`.
///
/// A vertex (x, y, z) projects to u = cx + fx x / z (DESIGN.md: pixel (i, j) has its centre at
/// (j + 0.5, i + 0.5)); `grid_sampler` with align_corners = false puts -1 and +1 at the outer pixel
/// edges of every map, so the normalised coordinate is 2 u / W - 1 whatever the map's resolution.
/// Vertices outside the image (the grid's margin) read the border.
pub fn vert_align(maps: &[Tensor; 4], vertices_norm: &Tensor, intrinsics_norm: &Tensor) -> Tensor {
    let grid = vertex_grid(vertices_norm, intrinsics_norm);
    Tensor::cat(&maps.iter().map(|m| sample(m, &grid)).collect::<Vec<_>>(), 2)
}

/// The projected vertices as `grid_sampler`'s normalised coordinates, `[batch, 1, vertices, 2]`.
fn vertex_grid(vertices_norm: &Tensor, intrinsics_norm: &Tensor) -> Tensor {
    let x = vertices_norm.select(2, 0);
    let y = vertices_norm.select(2, 1);
    let z = vertices_norm.select(2, 2).clamp_min(1e-3);
    let k = |i: i64| intrinsics_norm.select(1, i).unsqueeze(1);
    let u = (k(0) * &x / &z + k(2)) * 2.0 - 1.0;
    let v = (k(1) * &y / &z + k(3)) * 2.0 - 1.0;
    Tensor::stack(&[u, v], -1).unsqueeze(1)
}

/// One map `[batch, C, H, W]` sampled bilinearly (border padding) at `grid`: `[batch, vertices, C]`.
fn sample(map: &Tensor, grid: &Tensor) -> Tensor {
    map.grid_sampler_2d(grid, 0, 1, false).squeeze_dim(2).transpose(1, 2)
}

/// The inference form of a trained network's image path ([`RefinerNet::freeze`]). Bilinear sampling is
/// linear in the map, so each stage's reduce layer (960 -> hidden, applied to the sampled features)
/// equals the sum over the four maps of that layer's slice applied to the map as a 1 x 1 convolution,
/// then sampled: the maps are projected once for all stages to `stages * hidden` channels and each stage
/// samples its `hidden` of them, a quarter to a fifteenth of the channels `vert_align` samples.
#[derive(Debug)]
struct Frozen {
    backbone: FrozenResNet18,
    /// Per feature map, every stage's slice of its reduce weights, `[stages * hidden, C_l, 1, 1]`.
    project: Vec<Tensor>,
    /// Per stage, the reduce layer's bias, `[hidden]`.
    bias: Vec<Tensor>,
    hidden: i64,
}

impl Frozen {
    fn new(backbone: &ResNet18, stages: &[Stage], hidden: i64, kind: Kind) -> Self {
        let _guard = tch::no_grad_guard();
        let mut first = 0;
        let project = STAGE_CHANNELS
            .iter()
            .map(|&c| {
                let slices: Vec<Tensor> = stages.iter().map(|s| s.reduce.ws.detach().narrow(1, first, c)).collect();
                first += c;
                Tensor::cat(&slices, 0).view([-1, c, 1, 1]).to_kind(kind).contiguous()
            })
            .collect();
        let bias = stages
            .iter()
            .map(|s| s.reduce.bs.as_ref().map(|b| b.detach().copy()).unwrap_or_else(|| s.reduce.ws.zeros_like().select(1, 0)))
            .collect();
        Self { backbone: FrozenResNet18::new(backbone, kind), project, bias, hidden }
    }

    /// The backbone's maps projected for every stage (computed in the backbone's kind, returned in
    /// f32): per map `[batch, stages * hidden, H_l, W_l]`.
    fn projected(&self, images: &Tensor) -> Vec<Tensor> {
        let maps = self.backbone.forward(images);
        maps.iter()
            .zip(&self.project)
            .map(|(m, w)| m.conv2d(w, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1).to_kind(Kind::Float))
            .collect()
    }

    /// Stage `stage`'s reduce layer on the sampled features, before its ReLU: `[batch, vertices, hidden]`.
    fn reduced(&self, stage: usize, projected: &[Tensor], vertices_norm: &Tensor, intrinsics_norm: &Tensor) -> Tensor {
        let grid = vertex_grid(vertices_norm, intrinsics_norm);
        let first = stage as i64 * self.hidden;
        projected.iter().fold(self.bias[stage].shallow_clone(), |acc, p| acc + sample(&p.narrow(1, first, self.hidden), &grid))
    }
}

/// The image features the stages sample: the backbone's maps (training), or the frozen form's
/// projections of them.
enum ImageFeatures<'a> {
    Maps([Tensor; 4]),
    Projected(&'a Frozen, Vec<Tensor>),
}

/// One refinement stage: align, reduce, graph convolutions, offset head.
#[derive(Debug)]
struct Stage {
    offsets: Offsets,
    reduce: nn::Linear,
    gconvs: Vec<GraphConv>,
    head: nn::Linear,
}

impl Stage {
    fn new(p: &nn::Path<'_>, config: &ModelConfig, first: bool) -> Self {
        let h = config.hidden;
        let features: i64 = STAGE_CHANNELS.iter().sum();
        // Coordinates (3) and any per-vertex input features are re-appended to every layer's input.
        let appended = 3 + config.extra.vertex_features();
        let c_in0 = h + appended + if first { 0 } else { h };
        let gconvs = (0..config.gconvs_per_stage)
            .map(|i| GraphConv::new(&(p / "gconv" / i), if i == 0 { c_in0 } else { h + appended }, h))
            .collect();
        // Zero-initialised head: an untrained stage returns its input mesh exactly.
        let zero = nn::LinearConfig { ws_init: nn::Init::Const(0.0), bs_init: Some(nn::Init::Const(0.0)), bias: true };
        Self {
            offsets: config.offsets,
            reduce: nn::linear(p / "reduce", features, h, Default::default()),
            gconvs,
            head: nn::linear(p / "head", h, config.offsets.dims(), zero),
        }
    }

    /// From the reduce layer's output on the sampled features (before its ReLU), returns (the moved
    /// vertices `[batch, vertices, 3]`, features `[batch, vertices, hidden]`).
    fn forward(
        &self,
        reduced: Tensor,
        vertices_norm: &Tensor,
        previous: Option<&Tensor>,
        vertex_features: Option<&Tensor>,
        edges: &GraphEdges,
    ) -> (Tensor, Tensor) {
        // Coordinates re-appended to every layer's input: (x/d, y/d, z/d - 1), centred on the mean depth,
        // followed by the per-vertex input features when the model has them.
        let shift = Tensor::from_slice(&[0f32, 0.0, 1.0]).to_device(vertices_norm.device());
        let coords = match vertex_features {
            Some(f) => Tensor::cat(&[vertices_norm - shift, f.to_kind(Kind::Float)], 2),
            None => vertices_norm - shift,
        };
        let reduced = reduced.relu();
        let mut x = match previous {
            Some(p) => Tensor::cat(&[&reduced, p, &coords], 2),
            None => Tensor::cat(&[&reduced, &coords], 2),
        };
        let mut features = reduced;
        for (i, g) in self.gconvs.iter().enumerate() {
            features = g.forward(&x, edges).relu();
            if i + 1 < self.gconvs.len() {
                x = Tensor::cat(&[&features, &coords], 2);
            }
        }
        let delta = self.head.forward(&features);
        let moved = match self.offsets {
            Offsets::Free3d => vertices_norm + delta,
            Offsets::AlongRay => vertices_norm * (delta + 1.0),
        };
        (moved, features)
    }
}

/// The whole refiner network, its variables under `backbone.*` (torchvision's ResNet names) and
/// `stage{i}.*`.
#[derive(Debug)]
pub struct RefinerNet {
    config: ModelConfig,
    backbone: ResNet18,
    /// The image path's inference form ([`RefinerNet::freeze`]), used by `forward(_, false)` when set.
    frozen: Option<Frozen>,
    stages: Vec<Stage>,
    edges: GraphEdges,
}

impl RefinerNet {
    /// Builds the network's variables in `root` (random weights, zero offset heads).
    pub fn new(root: &nn::Path<'_>, config: ModelConfig) -> Result<Self> {
        config.validate()?;
        let backbone = ResNet18::new(&(root / "backbone"), config.image_channels());
        let stages = (0..config.stages).map(|i| Stage::new(&(root / format!("stage{i}")), &config, i == 0)).collect();
        let edges = GraphEdges::grid(config.grid, root.device())?;
        Ok(Self { config, backbone, frozen: None, stages, edges })
    }

    /// Freezes the backbone's current weights for inference: `forward(_, false)` then runs them with
    /// the batch norms folded into the convolutions, channels-last (the same output up to float
    /// rounding, faster). Weights changed afterwards are not seen until `freeze` is called again;
    /// `forward(_, true)` always runs the trainable backbone.
    pub fn freeze(&mut self) {
        self.freeze_in(Kind::Float);
    }

    /// [`RefinerNet::freeze`] with the backbone and its projections computed in `kind` (`Kind::Float`,
    /// or `Kind::BFloat16`: [`crate::compute`]); sampling and graph convolutions stay f32.
    pub fn freeze_in(&mut self, kind: Kind) {
        self.frozen = Some(Frozen::new(&self.backbone, &self.stages, self.config.hidden, kind));
    }

    /// The kind the frozen backbone runs in; `None` when not frozen.
    pub fn frozen_kind(&self) -> Option<Kind> {
        self.frozen.as_ref().map(|f| f.backbone.kind())
    }

    /// Whether [`RefinerNet::freeze`] was called.
    pub fn is_frozen(&self) -> bool {
        self.frozen.is_some()
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Every stage's vertices, normalised (metres / the keyframe's scale): `stages` tensors of shape
    /// `[batch, vertices, 3]`. `train` runs the trainable backbone with batch statistics in its batch
    /// norms (updating their running statistics); otherwise the frozen form when there is one.
    pub fn forward(&self, batch: &Batch, train: bool) -> Result<Vec<Tensor>> {
        self.forward_with_batch_norm(batch, train, train)
    }

    /// [`RefinerNet::forward`], choosing the batch norms' statistics apart: with `train` and not
    /// `batch_statistics`, the trainable backbone normalises by the running statistics (and leaves them
    /// as they are) while every weight, the norms' scales and shifts included, still gets its gradient:
    /// training with frozen batch norms ([`crate::train::TrainConfig::freeze_batch_norm`]).
    pub fn forward_with_batch_norm(&self, batch: &Batch, train: bool, batch_statistics: bool) -> Result<Vec<Tensor>> {
        let size = batch.vertices_norm.size();
        if size.len() != 3 || size[1] != self.config.vertices() as i64 || size[2] != 3 {
            return Err(crate::RefineError::BadInput(format!(
                "vertices of shape {size:?}, the model needs [batch, {}, 3]",
                self.config.vertices()
            )));
        }
        let want_features = self.config.extra.vertex_features();
        match &batch.vertex_features {
            None if want_features > 0 => {
                return Err(crate::RefineError::BadInput(format!("the model reads {want_features} features per vertex, the batch has none")));
            }
            Some(f) if f.size() != [size[0], size[1], want_features] => {
                return Err(crate::RefineError::BadInput(format!(
                    "vertex features of shape {:?}, the model needs [batch, {}, {want_features}]",
                    f.size(),
                    size[1]
                )));
            }
            _ => {}
        }
        let images = batch.images.to_kind(Kind::Float);
        let image = match self.frozen.as_ref().filter(|_| !train) {
            Some(f) => ImageFeatures::Projected(f, f.projected(&images)),
            None => ImageFeatures::Maps(self.backbone.forward(&images, train && batch_statistics)),
        };
        let mut vertices = batch.vertices_norm.shallow_clone();
        let mut previous: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.stages.len());
        for (i, stage) in self.stages.iter().enumerate() {
            let reduced = match &image {
                ImageFeatures::Maps(maps) => vert_align(maps, &vertices, &batch.intrinsics_norm).apply(&stage.reduce),
                ImageFeatures::Projected(f, projected) => f.reduced(i, projected, &vertices, &batch.intrinsics_norm),
            };
            // A new tensor each stage (tch's `+=` is in place and would clobber what autograd saved).
            let (moved, features) = stage.forward(
                reduced,
                &vertices,
                previous.as_ref(),
                batch.vertex_features.as_ref(),
                &self.edges,
            );
            vertices = moved;
            out.push(vertices.shallow_clone());
            previous = Some(features);
        }
        Ok(out)
    }
}
