//! Checks of whether the refiner helps on a keyframe: its l2 against the initial mesh's, with and without
//! the do-no-harm gate, and whether it looks at the image (the same keyframe refined with a black image
//! and with the image mirrored left-right, whose content then sits where the sparse depths say nothing
//! of it). `terramesh bench` runs them over a split and reports the means and the share of keyframes
//! the refiner makes more than 5 % worse.

use serde::{Deserialize, Serialize};
use terramesh_mesh::TriMesh;

use crate::gate::{self, GateConfig, GateMode};
use crate::tensors::RefineInput;
use crate::{Refiner, Result};

/// A keyframe counts as harmed when its l2 exceeds the initial mesh's by more than this share.
pub const HARM_MARGIN: f64 = 0.05;

/// The l2 (metres) of one keyframe's meshes against its ground-truth depth.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyframeCheck {
    /// The initial mesh.
    pub initial: f64,
    /// The refiner's mesh, no gate.
    pub refined: f64,
    /// Gated per vertex ([`GateMode::PerVertex`]).
    pub gated: f64,
    /// Gated once per keyframe ([`GateMode::Global`]).
    pub gated_global: f64,
    /// The refiner's mesh (no gate) from an all-black image.
    pub black: f64,
    /// The refiner's mesh (no gate) from the image mirrored left-right.
    pub mirrored: f64,
    /// Mean offset weight the per-vertex gate kept.
    pub kept: f64,
}

/// l2 of `mesh` against `depth_m` (metres), `NaN` when it covers no valid pixel.
fn l2(mesh: &TriMesh, input: &RefineInput<'_>, depth_m: &[f64]) -> Result<f64> {
    match terramesh_loss::l2(mesh, input.camera, depth_m) {
        Ok(l) => Ok(l.value),
        Err(terramesh_loss::LossError::NoOverlap { .. }) => Ok(f64::NAN),
        Err(e) => Err(e.into()),
    }
}

/// Runs every check on one keyframe (`input.initial` is the mesh the refiner starts from; `gate` gives
/// the gate's parameters, whose mode is overridden per column).
pub fn check_keyframe(refiner: &Refiner, input: &RefineInput<'_>, depth_m: &[f64], gate_config: &GateConfig) -> Result<KeyframeCheck> {
    let grid = refiner.config().grid;
    let refined = refiner.refine(input)?;
    let gated = |mode| gate::gate(input.initial, refined.mesh(), input.camera, grid, input.sparse, &GateConfig { mode, ..*gate_config });
    let (per_vertex, report) = gated(GateMode::PerVertex)?;
    let (global, _) = gated(GateMode::Global)?;
    let black = vec![[0u8; 3]; input.rgb.len()];
    let (w, h) = (input.camera.width as usize, input.camera.height as usize);
    let mirrored: Vec<[u8; 3]> = (0..w * h).map(|i| input.rgb[(i / w) * w + (w - 1 - i % w)]).collect();
    let black_mesh = refiner.refine(&RefineInput { rgb: &black, ..*input })?;
    let mirrored_mesh = refiner.refine(&RefineInput { rgb: &mirrored, ..*input })?;
    Ok(KeyframeCheck {
        initial: l2(input.initial, input, depth_m)?,
        refined: l2(refined.mesh(), input, depth_m)?,
        gated: l2(&per_vertex, input, depth_m)?,
        gated_global: l2(&global, input, depth_m)?,
        black: l2(black_mesh.mesh(), input, depth_m)?,
        mirrored: l2(mirrored_mesh.mesh(), input, depth_m)?,
        kept: report.mean_weight(),
    })
}

/// Means over keyframes and the shares harmed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckSummary {
    /// Keyframes with every l2 defined.
    pub keyframes: usize,
    /// Mean l2 of each column (metres), as in [`KeyframeCheck`].
    pub initial: f64,
    /// See `initial`.
    pub refined: f64,
    /// See `initial`.
    pub gated: f64,
    /// See `initial`.
    pub gated_global: f64,
    /// See `initial`.
    pub black: f64,
    /// See `initial`.
    pub mirrored: f64,
    /// Mean share of the offsets the per-vertex gate kept.
    pub kept: f64,
    /// Share of keyframes whose l2 is more than [`HARM_MARGIN`] above the initial mesh's: refined, no gate.
    pub harmed: f64,
    /// The same, gated per vertex.
    pub harmed_gated: f64,
    /// The same, gated per keyframe.
    pub harmed_gated_global: f64,
}

impl CheckSummary {
    /// Summarises `checks` (keyframes with an undefined l2 are left out).
    pub fn of(checks: &[KeyframeCheck]) -> Self {
        let ok: Vec<&KeyframeCheck> = checks
            .iter()
            .filter(|c| [c.initial, c.refined, c.gated, c.gated_global, c.black, c.mirrored].iter().all(|v| v.is_finite()))
            .collect();
        let n = ok.len();
        if n == 0 {
            return Self::default();
        }
        let mean = |f: fn(&KeyframeCheck) -> f64| ok.iter().map(|c| f(c)).sum::<f64>() / n as f64;
        let harmed = |f: fn(&KeyframeCheck) -> f64| ok.iter().filter(|c| f(c) > (1.0 + HARM_MARGIN) * c.initial).count() as f64 / n as f64;
        Self {
            keyframes: n,
            initial: mean(|c| c.initial),
            refined: mean(|c| c.refined),
            gated: mean(|c| c.gated),
            gated_global: mean(|c| c.gated_global),
            black: mean(|c| c.black),
            mirrored: mean(|c| c.mirrored),
            kept: mean(|c| c.kept),
            harmed: harmed(|c| c.refined),
            harmed_gated: harmed(|c| c.gated),
            harmed_gated_global: harmed(|c| c.gated_global),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(initial: f64, refined: f64, gated: f64) -> KeyframeCheck {
        KeyframeCheck { initial, refined, gated, gated_global: initial, black: refined, mirrored: refined, kept: 0.5 }
    }

    #[test]
    fn summary_counts_keyframes_more_than_five_percent_worse() {
        let checks = [check(1.0, 1.06, 1.0), check(2.0, 2.09, 2.2), check(1.0, 0.8, 0.9), check(1.0, f64::NAN, 1.0)];
        let s = CheckSummary::of(&checks);
        assert_eq!(s.keyframes, 3);
        assert!((s.harmed - 1.0 / 3.0).abs() < 1e-12, "{s:?}");
        assert!((s.harmed_gated - 1.0 / 3.0).abs() < 1e-12, "{s:?}");
        assert_eq!(s.harmed_gated_global, 0.0);
        assert!((s.initial - 4.0 / 3.0).abs() < 1e-12);
        assert!((s.refined - (1.06 + 2.09 + 0.8) / 3.0).abs() < 1e-12);
        assert_eq!(CheckSummary::of(&[]), CheckSummary::default());
    }
}
