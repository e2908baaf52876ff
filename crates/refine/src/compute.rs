//! The arithmetic a frozen refiner's image path runs in.
//!
//! The ResNet-18 is nearly all of a forward pass on the CPU (docs/MODEL.md). CPUs with native
//! bfloat16 dot products (x86 `avx512_bf16`: AMD Zen 4 and later, Intel Cooper Lake, Sapphire Rapids and
//! later) run its convolutions in bfloat16 about 1.7x as fast as in f32 through oneDNN; without them
//! libtorch emulates bfloat16 and is slower than f32. bfloat16 keeps f32's range with an 8-bit mantissa:
//! the backbone's maps and their projections are computed in it and everything after them (bilinear
//! sampling, graph convolutions, offsets) stays f32. On the bundled test's keyframes the vertices sit
//! 0.5 % of the mean offset from f32's (the worst 0.4 % of its depth) and the l2 agrees to 1 mm
//! (`crates/refine/tests/bundled.rs`; docs/MODEL.md: every split's l2 within 2 mm). Training always
//! runs in f32.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind};

/// Which arithmetic the frozen backbone uses (`--precision`; Python `Refiner(precision=)`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ComputePrecision {
    /// bfloat16 on a CPU with native bfloat16 dot products ([`cpu_has_native_bf16`]), else f32
    /// (always f32 on CUDA).
    #[default]
    Auto,
    /// f32 everywhere.
    F32,
    /// bfloat16 backbone, on any device (slow where the hardware emulates it).
    Bf16,
}

impl ComputePrecision {
    /// Every name a precision parses from (lower case), with the precision.
    pub const NAMES: [(&'static str, ComputePrecision); 5] = [
        ("auto", ComputePrecision::Auto),
        ("f32", ComputePrecision::F32),
        ("float32", ComputePrecision::F32),
        ("bf16", ComputePrecision::Bf16),
        ("bfloat16", ComputePrecision::Bf16),
    ];

    /// The CLI name (`auto`, `f32`, `bf16`).
    pub fn name(self) -> &'static str {
        match self {
            ComputePrecision::Auto => "auto",
            ComputePrecision::F32 => "f32",
            ComputePrecision::Bf16 => "bf16",
        }
    }

    /// The tensor kind the backbone runs in on `device`.
    pub fn kind_on(self, device: Device) -> Kind {
        match self {
            ComputePrecision::F32 => Kind::Float,
            ComputePrecision::Bf16 => Kind::BFloat16,
            ComputePrecision::Auto if device == Device::Cpu && cpu_has_native_bf16() => Kind::BFloat16,
            ComputePrecision::Auto => Kind::Float,
        }
    }
}

named_mode!(ComputePrecision, "precision", "one of auto, f32, bf16");

/// Whether this CPU has native bfloat16 dot products (x86-64 `avx512_bf16`); `false` elsewhere.
pub fn cpu_has_native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The name of a backbone kind as the CLI and reports print it.
pub fn kind_name(kind: Kind) -> &'static str {
    match kind {
        Kind::BFloat16 => "bf16",
        _ => "f32",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_resolve() {
        assert_eq!("BF16".parse::<ComputePrecision>().unwrap(), ComputePrecision::Bf16);
        assert_eq!("float32".parse::<ComputePrecision>().unwrap(), ComputePrecision::F32);
        assert_eq!(ComputePrecision::default(), ComputePrecision::Auto);
        let err = "half".parse::<ComputePrecision>().unwrap_err().to_string();
        assert!(err.contains("half") && err.contains("auto, f32, bf16"), "{err}");
        for (name, p) in ComputePrecision::NAMES {
            assert_eq!(name.parse::<ComputePrecision>().unwrap(), p);
            assert_eq!(p.to_string().parse::<ComputePrecision>().unwrap(), p);
        }
        assert_eq!(ComputePrecision::F32.kind_on(Device::Cpu), Kind::Float);
        assert_eq!(ComputePrecision::Bf16.kind_on(Device::Cpu), Kind::BFloat16);
        assert_eq!(ComputePrecision::Auto.kind_on(Device::Cuda(0)), Kind::Float);
        let auto = if cpu_has_native_bf16() { Kind::BFloat16 } else { Kind::Float };
        assert_eq!(ComputePrecision::Auto.kind_on(Device::Cpu), auto);
    }
}
