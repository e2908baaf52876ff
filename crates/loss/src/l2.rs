//! l2, the rendered-depth error (eq. (2)), with its gradient through the renderer's backward pass.

use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, TriMesh};
use terramesh_render::{Fragments, rasterize};

use crate::depth::check_depth_image;
use crate::{LossError, Result};

/// l2, its coverage and its gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct L2Output {
    /// Mean |ρ_ij(M) - D_ij| over the pixels U valid in both the rendering and the target (metres).
    pub value: f64,
    /// |U| / |valid in D|: l2 alone rewards a mesh that shrinks, so it is reported beside it.
    pub coverage: f64,
    /// |U|, the pixels valid in both.
    pub valid_both: usize,
    /// Pixels valid (non-zero) in the target.
    pub valid_target: usize,
    /// d l2 / d vertex, one per vertex (the set U and each pixel's face held fixed).
    pub grad: Vec<DVec3>,
}

/// l2 (eq. (2)) of `mesh` (camera frame) against `target_depth_m`, rasterizing the mesh once.
///
/// The target is one depth per pixel (row-major), 0 where it has no data: a dense ground-truth depth
/// or a sparse depth map (then l2 is evaluated only at its pixels, as the initialiser's objective
/// is). Errors: a target of the wrong size or with NaN / infinite / negative values, a target
/// without valid pixels, and zero coverage (l2 is undefined then, not 0).
pub fn l2(mesh: &TriMesh, camera: &Camera, target_depth_m: &[f64]) -> Result<L2Output> {
    check_depth_image(target_depth_m, camera)?;
    let fragments = rasterize(mesh, camera)?;
    l2_with_fragments(mesh, camera, &fragments, target_depth_m)
}

/// l2 (eq. (2)) from fragments already rasterized from `mesh` with `camera` (so that a training step
/// renders each mesh once for every term that needs the rendering).
///
/// Gradient: dl2/dρ_ij = sign(ρ_ij - D_ij) / |U| on U (sign(0) = 0), pushed to the vertices by
/// [`Fragments::backward_depth`].
pub fn l2_with_fragments(
    mesh: &TriMesh,
    camera: &Camera,
    fragments: &Fragments,
    target_depth_m: &[f64],
) -> Result<L2Output> {
    let valid_target = check_depth_image(target_depth_m, camera)?;
    if (fragments.width, fragments.height) != (camera.width, camera.height) {
        return Err(LossError::FragmentsSize {
            width: camera.width,
            height: camera.height,
            got_width: fragments.width,
            got_height: fragments.height,
        });
    }
    if valid_target == 0 {
        return Err(LossError::EmptyTarget);
    }
    let rendered = fragments.depth();
    let mut sum = 0.0;
    let mut valid_both = 0usize;
    for (&rho, &d) in rendered.iter().zip(target_depth_m) {
        if rho > 0.0 && d > 0.0 {
            sum += (rho - d).abs();
            valid_both += 1;
        }
    }
    if valid_both == 0 {
        let rendered_valid = rendered.iter().filter(|&&rho| rho > 0.0).count();
        return Err(LossError::NoOverlap { rendered_valid, target_valid: valid_target });
    }
    let inv = 1.0 / valid_both as f64;
    let grad_depth: Vec<f64> = rendered
        .iter()
        .zip(target_depth_m)
        .map(|(&rho, &d)| if rho > 0.0 && d > 0.0 { sign0(rho - d) * inv } else { 0.0 })
        .collect();
    let grad = fragments.backward_depth(mesh, camera, &grad_depth)?;
    Ok(L2Output { value: sum * inv, coverage: valid_both as f64 / valid_target as f64, valid_both, valid_target, grad })
}

/// sign(x) with sign(0) = 0, the subgradient of |x| that PyTorch's autograd uses.
#[inline]
fn sign0(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}
