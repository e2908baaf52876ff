//! ResNet-18 (He et al. 2016) in torchvision's layout and variable names (`conv1`, `bn1`,
//! `layer1.0.conv1`, `layer2.0.downsample.0`, ...), with the first convolution widened to the input's
//! channel count and the four stages' feature maps returned instead of class scores (paper eq. (9)).

use tch::nn::{self, ModuleT};
use tch::Tensor;

fn conv(p: nn::Path<'_>, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    nn::conv2d(p, c_in, c_out, k, nn::ConvConfig { stride, padding, bias: false, ..Default::default() })
}

/// torchvision's `BasicBlock`.
#[derive(Debug)]
struct BasicBlock {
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
