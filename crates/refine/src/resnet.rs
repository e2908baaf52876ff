//! ResNet-18 (He et al. 2016) in torchvision's layout and variable names (`conv1`, `bn1`,
//! `layer1.0.conv1`, `layer2.0.downsample.0`, ...), with the first convolution widened to the input's
//! channel count and the four stages' feature maps returned instead of class scores (paper eq. (9)).

use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

fn conv(p: nn::Path<'_>, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    nn::conv2d(p, c_in, c_out, k, nn::ConvConfig { stride, padding, bias: false, ..Default::default() })
}

/// torchvision's `BasicBlock`.
#[derive(Debug)]
struct BasicBlock {
    stride: i64,
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl BasicBlock {
    fn new(p: &nn::Path<'_>, c_in: i64, c_out: i64, stride: i64) -> Self {
        let downsample = (stride != 1 || c_in != c_out).then(|| {
            let d = p / "downsample";
            (conv(&d / "0", c_in, c_out, 1, stride, 0), nn::batch_norm2d(&d / "1", c_out, Default::default()))
        });
        Self {
            stride,
            conv1: conv(p / "conv1", c_in, c_out, 3, stride, 1),
            bn1: nn::batch_norm2d(p / "bn1", c_out, Default::default()),
            conv2: conv(p / "conv2", c_out, c_out, 3, 1, 1),
            bn2: nn::batch_norm2d(p / "bn2", c_out, Default::default()),
            downsample,
        }
    }

    fn forward(&self, xs: &Tensor, train: bool) -> Tensor {
        let ys = xs.apply(&self.conv1).apply_t(&self.bn1, train).relu().apply(&self.conv2).apply_t(&self.bn2, train);
        let shortcut = match &self.downsample {
            Some((c, b)) => xs.apply(c).apply_t(b, train),
            None => xs.shallow_clone(),
        };
        (shortcut + ys).relu()
    }
}

/// The ResNet-18 feature extractor φ of eq. (9).
#[derive(Debug)]
pub struct ResNet18 {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    layers: [Vec<BasicBlock>; 4],
}

/// Channels of the four stages' feature maps L1..L4.
pub const STAGE_CHANNELS: [i64; 4] = [64, 128, 256, 512];

impl ResNet18 {
    /// A randomly initialised ResNet-18 under `p` taking `in_channels` input channels (weights from
    /// scratch, as the paper trains them).
    pub fn new(p: &nn::Path<'_>, in_channels: i64) -> Self {
        let layer = |name: &str, c_in: i64, c_out: i64, stride: i64| {
            let lp = p / name;
            vec![BasicBlock::new(&(&lp / "0"), c_in, c_out, stride), BasicBlock::new(&(&lp / "1"), c_out, c_out, 1)]
        };
        Self {
            conv1: conv(p / "conv1", in_channels, 64, 7, 2, 3),
            bn1: nn::batch_norm2d(p / "bn1", 64, Default::default()),
            layers: [layer("layer1", 64, 64, 1), layer("layer2", 64, 128, 2), layer("layer3", 128, 256, 2), layer("layer4", 256, 512, 2)],
        }
    }

    /// `[batch, C, H, W]` to the four feature maps `[batch, 64, H/4, W/4]`, `[batch, 128, H/8, W/8]`,
    /// `[batch, 256, H/16, W/16]`, `[batch, 512, H/32, W/32]`.
    pub fn forward(&self, images: &Tensor, train: bool) -> [Tensor; 4] {
        let mut x = images.apply(&self.conv1).apply_t(&self.bn1, train).relu().max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        let mut out: Vec<Tensor> = Vec::with_capacity(4);
        for blocks in &self.layers {
            for b in blocks {
                x = b.forward(&x, train);
            }
            out.push(x.shallow_clone());
        }
        let [a, b, c, d]: [Tensor; 4] = out.try_into().expect("four stages");
        [a, b, c, d]
    }
}

impl ModuleT for ResNet18 {
    /// The last stage's map, for use as a plain module.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let [_, _, _, l4] = self.forward(xs, train);
        l4
    }
}

/// The batch norms' epsilon (tch's default, which every batch norm here uses).
const BN_EPS: f64 = 1e-5;

/// The batch norms' momentum (tch's default, which every batch norm here uses): a training-mode forward
/// sets each running statistic to `(1 - m) x running + m x the batch's`.
pub(crate) const BN_MOMENTUM: f64 = 0.1;

/// A tensor of the same shape and values with channels-last strides (NHWC in memory), the layout
/// oneDNN's CPU convolutions run fastest on; libtorch keeps it through convolutions and pointwise ops.
fn channels_last(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// A convolution with the inference-mode batch norm after it folded in: w' = w γ / sqrt(σ² + ε),
/// b' = β - μ γ / sqrt(σ² + ε) (folded in f32, then stored in the backbone's kind), the weights
/// channels-last.
#[derive(Debug)]
struct Folded {
    w: Tensor,
    b: Tensor,
    stride: i64,
    padding: i64,
}

impl Folded {
    fn new(conv: &nn::Conv2D, bn: &nn::BatchNorm, stride: i64, padding: i64, kind: Kind) -> Self {
        let _guard = tch::no_grad_guard();
        let gamma = bn.ws.as_ref().map(|w| w.detach().copy()).unwrap_or_else(|| bn.running_var.ones_like());
        let beta = bn.bs.as_ref().map(|b| b.detach().copy()).unwrap_or_else(|| bn.running_mean.zeros_like());
        let scale = gamma / (&bn.running_var + BN_EPS).sqrt();
        let w = conv.ws.detach() * scale.view([-1, 1, 1, 1]);
        let b = beta - &bn.running_mean * &scale;
        Self { w: channels_last(&w.to_kind(kind)), b: b.to_kind(kind), stride, padding }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.conv2d(&self.w, Some(&self.b), [self.stride, self.stride], [self.padding, self.padding], [1, 1], 1)
    }
}

#[derive(Debug)]
struct FrozenBlock {
    conv1: Folded,
    conv2: Folded,
    downsample: Option<Folded>,
}

/// [`ResNet18`] for inference only: every batch norm folded into its convolution and the weights laid
/// out channels-last; the same feature maps as `ResNet18::forward(_, false)` up to float rounding, about
/// a fifth faster on the CPU (docs/BENCHMARKS.md), in f32 or bfloat16 ([`crate::compute`]). It copies the
/// weights: a later change to them (training) needs a new one.
#[derive(Debug)]
pub struct FrozenResNet18 {
    conv1: Folded,
    layers: Vec<Vec<FrozenBlock>>,
    kind: Kind,
}

impl FrozenResNet18 {
    /// Freezes `net`'s current weights and batch-norm statistics, to run in `kind` (`Kind::Float` or
    /// `Kind::BFloat16`).
    pub fn new(net: &ResNet18, kind: Kind) -> Self {
        let layers = net
            .layers
            .iter()
            .map(|blocks| {
                blocks
                    .iter()
                    .map(|b| FrozenBlock {
                        conv1: Folded::new(&b.conv1, &b.bn1, b.stride, 1, kind),
                        conv2: Folded::new(&b.conv2, &b.bn2, 1, 1, kind),
                        downsample: b.downsample.as_ref().map(|(c, n)| Folded::new(c, n, b.stride, 0, kind)),
                    })
                    .collect()
            })
            .collect();
        Self { conv1: Folded::new(&net.conv1, &net.bn1, 2, 3, kind), layers, kind }
    }

    /// The kind its convolutions run in.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// As [`ResNet18::forward`] in inference mode (call under `tch::no_grad`); the maps come back
    /// channels-last, in [`FrozenResNet18::kind`].
    pub fn forward(&self, images: &Tensor) -> [Tensor; 4] {
        let mut x = self.conv1.forward(&channels_last(&images.to_kind(self.kind))).relu_().max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        let mut out: Vec<Tensor> = Vec::with_capacity(4);
        for blocks in &self.layers {
            for b in blocks {
                let mut y = b.conv2.forward(&b.conv1.forward(&x).relu_());
                match &b.downsample {
                    Some(d) => y += d.forward(&x),
                    None => y += &x,
                }
                x = y.relu_();
            }
            out.push(x.shallow_clone());
        }
        let [a, b, c, d]: [Tensor; 4] = out.try_into().expect("four stages");
        [a, b, c, d]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn a_training_forward_moves_the_running_statistics_by_the_momentum() {
        // What `train::recalibrate_batch_norm` relies on: from zero, one training-mode forward leaves
        // BN_MOMENTUM x the batch's mean.
        let _guard = tch::no_grad_guard();
        let vs = nn::VarStore::new(Device::Cpu);
        let bn = nn::batch_norm2d(vs.root() / "bn", 2, Default::default());
        let x = Tensor::from_slice(&[1.0f32, 3.0, 5.0, 7.0, -2.0, 0.0, 2.0, 4.0]).view([2, 2, 1, 2]);
        let _ = bn.running_mean.shallow_clone().zero_();
        let _ = x.apply_t(&bn, true);
        // Channel 0 holds 1, 3, -2, 0 (mean 0.5); channel 1 holds 5, 7, 2, 4 (mean 4.5).
        let got: Vec<f32> = Vec::try_from(&bn.running_mean).unwrap();
        assert!((got[0] as f64 - BN_MOMENTUM * 0.5).abs() < 1e-6 && (got[1] as f64 - BN_MOMENTUM * 4.5).abs() < 1e-6, "{got:?}");
    }

    #[test]
    fn the_frozen_backbone_gives_the_inference_mode_maps() {
        let _guard = tch::no_grad_guard();
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = ResNet18::new(&vs.root(), 5);
        // Batch-norm statistics and affine parameters far from the identity a fresh net has.
        for (name, mut t) in vs.variables() {
            let r = t.rand_like();
            if name.ends_with("running_var") || name.ends_with("bn1.weight") || name.ends_with("bn2.weight") || name.ends_with(".1.weight") {
                t.copy_(&(r * 1.5 + 0.25));
            } else if name.ends_with("running_mean") || name.ends_with(".bias") {
                t.copy_(&(r - 0.5));
            }
        }
        let x = Tensor::randn([2, 5, 64, 96], (Kind::Float, Device::Cpu));
        let want = net.forward(&x, false);
        let got = FrozenResNet18::new(&net, Kind::Float).forward(&x);
        for (w, g) in want.iter().zip(&got) {
            assert_eq!(w.size(), g.size());
            let scale = w.abs().max().double_value(&[]);
            let err = (w - g).abs().max().double_value(&[]);
            assert!(scale > 0.1 && err <= 1e-4 * scale, "max error {err} at scale {scale}");
        }
        // Frozen means a copy: changing the net afterwards leaves the frozen maps alone.
        let frozen = FrozenResNet18::new(&net, Kind::Float);
        let before = frozen.forward(&x)[3].copy();
        for (_, mut t) in vs.variables() {
            t.copy_(&t.zeros_like());
        }
        assert_eq!(frozen.forward(&x)[3], before);
    }

    #[test]
    fn the_bfloat16_backbone_gives_the_f32_maps_to_its_precision() {
        let _guard = tch::no_grad_guard();
        tch::manual_seed(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = ResNet18::new(&vs.root(), 4);
        let x = Tensor::randn([1, 4, 64, 64], (Kind::Float, Device::Cpu));
        let want = FrozenResNet18::new(&net, Kind::Float).forward(&x);
        let half = FrozenResNet18::new(&net, Kind::BFloat16);
        assert_eq!(half.kind(), Kind::BFloat16);
        for (w, g) in want.iter().zip(&half.forward(&x)) {
            assert_eq!(g.kind(), Kind::BFloat16);
            let g = g.to_kind(Kind::Float);
            // Relative to the map's spread: bfloat16 keeps 8 mantissa bits, so about 0.4 % per value,
            // growing a little through the 17 convolutions.
            let spread = w.std(false).double_value(&[]);
            let err = (w - &g).abs().mean(Kind::Float).double_value(&[]);
            assert!(spread > 0.0 && err < 0.03 * spread, "mean error {err} against a spread of {spread}");
            assert!(err > 0.0, "bfloat16 arithmetic rounds: the maps cannot be bit-equal");
        }
    }
}
