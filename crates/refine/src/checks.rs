//! Checks of whether the refiner helps on a keyframe: its l2 against the initial mesh's, with and without
//! the mirror consensus and the do-no-harm gate, and whether it looks at the image (the same keyframe refined with a black image
//! and with the image mirrored left-right, whose content then sits where the sparse depths say nothing
//! of it). `terramesh bench` runs them over a split and reports the means and the share of keyframes
//! the refiner makes more than 5 % worse.

use serde::{Deserialize, Serialize};
use terramesh_mesh::{Camera, GridMesh, TriMesh};

use crate::consensus;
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
    /// The mirror consensus' mesh ([`crate::consensus`]), no gate (`NaN` with the consensus off).
    #[serde(default = "nan")]
    pub consensus: f64,
    /// Gated per vertex ([`GateMode::PerVertex`]), after the consensus unless it is off.
    pub gated: f64,
    /// Gated once per keyframe ([`GateMode::Global`]), after the consensus unless it is off.
    pub gated_global: f64,
    /// The default path: gated per vertex, then the refiner's later passes ([`Refiner::passes`]; each
    /// gated per vertex against the mesh it started from); = `gated` with one pass.
    #[serde(default = "nan")]
    pub passes: f64,
    /// The refiner's mesh (no gate) from an all-black image.
    pub black: f64,
    /// The refiner's mesh (no gate) from the image mirrored left-right.
    pub mirrored: f64,
    /// Mean offset weight the per-vertex gate kept.
    pub kept: f64,
    /// The previous keyframe's offsets transplanted onto this one ([`probes::transplanted`]) and gated:
    /// what the gate lets through of a refiner that does not see the image it is given (`NaN` without a
    /// previous keyframe).
    #[serde(default = "nan")]
    pub transplanted: f64,
}

fn nan() -> f64 {
    f64::NAN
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
/// the gate's parameters, whose mode is overridden per column). No transplant check.
pub fn check_keyframe(refiner: &Refiner, input: &RefineInput<'_>, depth_m: &[f64], gate_config: &GateConfig) -> Result<KeyframeCheck> {
    Ok(check_keyframe_after(refiner, input, depth_m, gate_config, None)?.0)
}

/// As [`check_keyframe`], with the transplant check when `previous` gives another keyframe's initial and
/// refined meshes (same grid); also returns this keyframe's refined mesh, for the next one.
pub fn check_keyframe_after(
    refiner: &Refiner,
    input: &RefineInput<'_>,
    depth_m: &[f64],
    gate_config: &GateConfig,
    previous: Option<(&TriMesh, &TriMesh)>,
) -> Result<(KeyframeCheck, TriMesh)> {
    let grid = refiner.config().grid;
    let (refined, consensus) = refiner.refine_with_consensus(input, &refiner.config().initialiser.config())?;
    let judged = consensus::judged(&refined, consensus.as_ref());
    let fit_dof = if gate_config.needs_fit_dof() { refiner.fit_dof(input, &refiner.config().initialiser.config())? } else { None };
    let transplanted = match previous {
        Some((other_initial, other_refined)) if other_initial.vertices.len() == input.initial.vertices.len() => {
            let t = probes::transplanted(input.initial, other_initial, other_refined)?;
            let (gated, _) = gate::gate_fitted(input.initial, &t, input.camera, grid, input.sparse, fit_dof, &GateConfig { mode: GateMode::PerVertex, ..*gate_config })?;
            l2(&gated, input, depth_m)?
        }
        _ => f64::NAN,
    };
    let gated = |mode| gate::gate_fitted(input.initial, judged, input.camera, grid, input.sparse, fit_dof, &GateConfig { mode, ..*gate_config });
    let (per_vertex, report) = gated(GateMode::PerVertex)?;
    let (global, _) = gated(GateMode::Global)?;
    let gated_l2 = l2(&per_vertex, input, depth_m)?;
    let passes = if refiner.passes() > 1 {
        let planes = crate::tensors::ImagePlanes::of(refiner.config(), input)?;
        let later_gate = GateConfig { mode: GateMode::PerVertex, ..*gate_config };
        let (last, _) = refiner.later_passes(input, consensus.as_ref(), per_vertex, fit_dof, &later_gate, &planes)?;
        l2(&last, input, depth_m)?
    } else {
        gated_l2
    };
    let black = vec![[0u8; 3]; input.rgb.len()];
    let mirrored = crate::consensus::MIRROR.image(input.rgb, input.camera.width, input.camera.height);
    let black_mesh = refiner.refine(&RefineInput { rgb: &black, ..*input })?;
    let mirrored_mesh = refiner.refine(&RefineInput { rgb: &mirrored, ..*input })?;
    let check = KeyframeCheck {
        initial: l2(input.initial, input, depth_m)?,
        refined: l2(refined.mesh(), input, depth_m)?,
        consensus: match &consensus {
            Some(c) => l2(&c.mesh, input, depth_m)?,
            None => f64::NAN,
        },
        gated: gated_l2,
        gated_global: l2(&global, input, depth_m)?,
        passes,
        black: l2(black_mesh.mesh(), input, depth_m)?,
        mirrored: l2(mirrored_mesh.mesh(), input, depth_m)?,
        kept: report.mean_weight(),
        transplanted,
    };
    Ok((check, refined.mesh().clone()))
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
    /// See `initial` (`NaN` with the consensus off).
    #[serde(default = "nan")]
    pub consensus: f64,
    /// See `initial`.
    pub gated: f64,
    /// See `initial`.
    pub gated_global: f64,
    /// See `initial` (`NaN` in summaries written before the refiner had passes).
    #[serde(default = "nan")]
    pub passes: f64,
    /// See `initial`.
    pub black: f64,
    /// See `initial`.
    pub mirrored: f64,
    /// Mean share of the offsets the per-vertex gate kept.
    pub kept: f64,
    /// Keyframes with a transplant check, and over them the mean initial and gated transplanted l2 and
    /// the share harmed by the transplanted offsets behind the gate.
    #[serde(default)]
    pub transplant_keyframes: usize,
    /// See `transplant_keyframes`.
    #[serde(default)]
    pub transplant_initial: f64,
    /// See `transplant_keyframes`.
    #[serde(default)]
    pub transplanted: f64,
    /// See `transplant_keyframes`.
    #[serde(default)]
    pub harmed_transplanted: f64,
    /// Share of keyframes whose l2 is more than [`HARM_MARGIN`] above the initial mesh's: refined, no gate.
    pub harmed: f64,
    /// The same, gated per vertex.
    pub harmed_gated: f64,
    /// The same, gated per keyframe.
    pub harmed_gated_global: f64,
    /// The same, the default path with its passes.
    #[serde(default)]
    pub harmed_passes: f64,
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
        let probed: Vec<&&KeyframeCheck> = ok.iter().filter(|c| c.transplanted.is_finite()).collect();
        let np = probed.len().max(1) as f64;
        Self {
            transplant_keyframes: probed.len(),
            transplant_initial: probed.iter().map(|c| c.initial).sum::<f64>() / np,
            transplanted: probed.iter().map(|c| c.transplanted).sum::<f64>() / np,
            harmed_transplanted: probed.iter().filter(|c| c.transplanted > (1.0 + HARM_MARGIN) * c.initial).count() as f64 / np,
            keyframes: n,
            initial: mean(|c| c.initial),
            refined: mean(|c| c.refined),
            consensus: mean(|c| c.consensus),
            gated: mean(|c| c.gated),
            gated_global: mean(|c| c.gated_global),
            passes: mean(|c| c.passes),
            black: mean(|c| c.black),
            mirrored: mean(|c| c.mirrored),
            kept: mean(|c| c.kept),
            harmed: harmed(|c| c.refined),
            harmed_gated: harmed(|c| c.gated),
            harmed_gated_global: harmed(|c| c.gated_global),
            harmed_passes: harmed(|c| c.passes),
        }
    }
}

/// Refinements of known quality, to see what a gate keeps and what it stops (`examples/gate_sweep.rs`).
///
/// The oracle is the grid lifted to the ground truth at its vertices (a refiner that is right everywhere
/// its vertices are; vertices over holes keep the initial depth); the negated refinement moves every
/// vertex by minus the refiner's offset (as wrong as the refiner is right, with the same sizes and the same
/// places); the transplanted one applies another keyframe's relative offsets (plausible sizes, the
/// content of another image: a refiner that does not see the image it is given).
pub mod probes {
    use super::*;
    use crate::RefineError;

    fn same_layout(a: &TriMesh, b: &TriMesh) -> Result<()> {
        if a.vertices.len() != b.vertices.len() {
            return Err(RefineError::BadInput(format!("probe: meshes of {} and {} vertices", a.vertices.len(), b.vertices.len())));
        }
        Ok(())
    }

    /// The `grid x grid` mesh over `camera`'s image lifted to `depth_m` (row-major, 0 = none) at each
    /// vertex's pixel; where the truth has none, the initial mesh's depth.
    pub fn oracle(initial: &TriMesh, camera: &Camera, grid: usize, depth_m: &[f64]) -> Result<TriMesh> {
        let g = GridMesh::new(grid, camera.width, camera.height)?;
        let (w, h) = (camera.width as usize, camera.height as usize);
        if initial.vertices.len() != grid * grid || depth_m.len() != w * h {
            return Err(RefineError::BadInput(format!(
                "probe: {} vertices for a {grid} x {grid} grid, {} depths for {w} x {h} px",
                initial.vertices.len(),
                depth_m.len()
            )));
        }
        let depths: Vec<f64> = (0..grid * grid)
            .map(|i| {
                let uv = g.vertex_uv(i);
                let (col, row) = ((uv.x.max(0.0) as usize).min(w - 1), (uv.y.max(0.0) as usize).min(h - 1));
                let z = depth_m[row * w + col];
                if z > 0.0 && z.is_finite() { z } else { initial.vertices[i].z }
            })
            .collect();
        Ok(g.lift(camera, &depths)?)
    }

    /// v_init - (v_refined - v_init) for every vertex.
    pub fn negated(initial: &TriMesh, refined: &TriMesh) -> Result<TriMesh> {
        same_layout(initial, refined)?;
        let v = initial.vertices.iter().zip(&refined.vertices).map(|(a, b)| *a * 2.0 - *b).collect();
        Ok(TriMesh::new(v, initial.faces.clone())?)
    }

    /// Each initial vertex scaled along its ray by the depth ratio another keyframe's refiner gave the same
    /// vertex (`other_refined.z / other_initial.z`).
    pub fn transplanted(initial: &TriMesh, other_initial: &TriMesh, other_refined: &TriMesh) -> Result<TriMesh> {
        same_layout(initial, other_initial)?;
        same_layout(other_initial, other_refined)?;
        let v = initial
            .vertices
            .iter()
            .zip(other_initial.vertices.iter().zip(&other_refined.vertices))
            .map(|(a, (oi, or))| *a * (or.z / oi.z))
            .collect();
        Ok(TriMesh::new(v, initial.faces.clone())?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probes_compute_the_meshes_they_name() {
        let camera = Camera::new(64.0, 64.0, 32.0, 32.0, 64, 64).unwrap();
        let g = GridMesh::new(5, 64, 64).unwrap();
        let initial = g.flat(&camera, 50.0).unwrap();
        // Truth: 40 m over the left half, 60 m over the right, no depth on row 0.
        let depth: Vec<f64> = (0..64 * 64).map(|i| if i < 64 { 0.0 } else if i % 64 < 32 { 40.0 } else { 60.0 }).collect();
        let o = probes::oracle(&initial, &camera, 5, &depth).unwrap();
        for i in 0..25 {
            let uv = g.vertex_uv(i);
            let want = if uv.y < 1.0 { 50.0 } else if uv.x < 32.0 { 40.0 } else { 60.0 };
            assert!((o.vertices[i].z - want).abs() < 1e-9, "vertex {i} at {uv}: {}", o.vertices[i].z);
            // On the vertex's own ray.
            let dir = o.vertices[i] / o.vertices[i].z - initial.vertices[i] / initial.vertices[i].z;
            assert!(dir.length() < 1e-12);
        }
        let n = probes::negated(&initial, &o).unwrap();
        for i in 0..25 {
            assert!((n.vertices[i].z - (100.0 - o.vertices[i].z)).abs() < 1e-9);
        }
        assert_eq!(probes::negated(&initial, &n).unwrap().vertices.len(), 25);
        // Another keyframe at 100 m refined to 110 m everywhere: this one moves by the same 10 %.
        let other = g.flat(&camera, 100.0).unwrap();
        let t = probes::transplanted(&initial, &other, &g.flat(&camera, 110.0).unwrap()).unwrap();
        assert!(t.vertices.iter().all(|v| (v.z - 55.0).abs() < 1e-9));
        assert!(probes::transplanted(&initial, &GridMesh::new(4, 64, 64).unwrap().flat(&camera, 1.0).unwrap(), &other).is_err());
        assert!(probes::oracle(&initial, &camera, 5, &depth[1..]).is_err());
    }

    fn check(initial: f64, refined: f64, gated: f64) -> KeyframeCheck {
        KeyframeCheck {
            initial,
            refined,
            consensus: 0.5 * (refined + gated),
            gated,
            gated_global: initial,
            passes: 0.9 * gated,
            black: refined,
            mirrored: refined,
            kept: 0.5,
            transplanted: f64::NAN,
        }
    }

    #[test]
    fn summary_counts_keyframes_more_than_five_percent_worse() {
        let checks = [check(1.0, 1.06, 1.0), check(2.0, 2.09, 2.2), check(1.0, 0.8, 0.9), check(1.0, f64::NAN, 1.0)];
        let s = CheckSummary::of(&checks);
        assert_eq!(s.keyframes, 3);
        assert!((s.harmed - 1.0 / 3.0).abs() < 1e-12, "{s:?}");
        assert!((s.harmed_gated - 1.0 / 3.0).abs() < 1e-12, "{s:?}");
        assert_eq!(s.harmed_gated_global, 0.0);
        // 0.9 x gated: 0.9, 1.98 and 0.81 against initial meshes of 1.0, 2.0 and 1.0: none 5 % worse.
        assert_eq!(s.harmed_passes, 0.0);
        assert!((s.passes - 0.9 * (1.0 + 2.2 + 0.9) / 3.0).abs() < 1e-12, "{s:?}");
        assert!((s.initial - 4.0 / 3.0).abs() < 1e-12);
        assert!((s.refined - (1.06 + 2.09 + 0.8) / 3.0).abs() < 1e-12);
        assert!((s.consensus - (2.06 + 4.29 + 1.7) / 6.0).abs() < 1e-12, "{s:?}");
        // Without the consensus the column is undefined, not zero.
        let off: Vec<KeyframeCheck> = checks.iter().map(|c| KeyframeCheck { consensus: f64::NAN, ..*c }).collect();
        assert!(CheckSummary::of(&off).consensus.is_nan() && CheckSummary::of(&off).keyframes == 3);
        assert_eq!(CheckSummary::of(&[]), CheckSummary::default());
        // The transplant check: over the keyframes that have one only.
        let mut with = checks;
        with[0].transplanted = 1.2;
        with[1].transplanted = 2.05;
        let s = CheckSummary::of(&with);
        assert_eq!((s.keyframes, s.transplant_keyframes), (3, 2));
        assert!((s.transplanted - 1.625).abs() < 1e-12 && (s.transplant_initial - 1.5).abs() < 1e-12, "{s:?}");
        assert!((s.harmed_transplanted - 0.5).abs() < 1e-12, "{s:?}");
    }
}
