//! One method bound to one camera: a keyframe's measurements (and image) in, its mesh out.

use terramesh_init::{DepthMeasurement, InitConfig, Initializer, sd_tri};
use terramesh_mesh::{Camera, GridMesh, TriMesh};
use terramesh_refine::RefineInput;

use crate::{InitOptions, Method, PipelineError, Result, SharedRefiner, measurement_mask};

/// A reconstructed mesh and what to say about it.
#[derive(Clone, Debug)]
pub struct Reconstruction {
    /// The mesh, camera frame.
    pub mesh: TriMesh,
    /// Measurements that entered the reconstruction.
    pub used: usize,
    /// One line of diagnostics.
    pub note: String,
}

/// One method bound to one camera; the initialiser's symbolic factorisation is reused across calls.
pub struct Reconstructor {
    method: Method,
    camera: Camera,
    config: InitConfig,
    initializer: Option<Initializer>,
    refiner: Option<SharedRefiner>,
}

impl Reconstructor {
    /// Prepares `method` for images of `camera`; `refiner` is required by [`Method::Refine`] (whose grid
    /// and initialiser are the model's own, whatever `options` say).
    pub fn new(method: Method, options: &InitOptions, camera: Camera, refiner: Option<SharedRefiner>) -> Result<Self> {
        let config = match (method, &refiner) {
            // A model refines the meshes of the initialiser it was trained on.
            (Method::Refine, Some(r)) if r.config().initialiser != terramesh_refine::Initialiser::Robust => {
                r.config().initialiser.config()
            }
            (Method::Sdtri | Method::Init | Method::Refine, _) => options.config(),
            (Method::InitLs, _) => InitConfig::least_squares(),
            (Method::InitOriginal, _) => InitConfig::original(),
            (Method::InitHuber, _) => InitConfig::huber(),
        };
        config.validate()?;
        let initializer = match method {
            Method::Sdtri => None,
            _ => {
                let grid = match (&refiner, method) {
                    (Some(r), Method::Refine) => r.config().grid,
                    (None, Method::Refine) => return Err(PipelineError::NoModel),
                    _ => options.grid,
                };
                if grid < 2 {
                    return Err(PipelineError::GridTooSmall(grid));
                }
                // Before the grid is built: a too large one would take gigabytes first.
                terramesh_init::check_grid_side(grid)?;
                Some(Initializer::new(GridMesh::new(grid, camera.width, camera.height)?, camera)?)
            }
        };
        let refiner = if method == Method::Refine { refiner } else { None };
        Ok(Self { method, camera, config, initializer, refiner })
    }

    /// The camera this reconstructor was built for.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The method.
    pub fn method(&self) -> Method {
        self.method
    }

    /// Builds the mesh (camera frame) from one keyframe's measurements and, for the refiner, its RGB
    /// pixels (row-major, the camera's size).
    pub fn reconstruct_keyframe(&mut self, measurements: &[DepthMeasurement], rgb: Option<&[[u8; 3]]>) -> Result<Reconstruction> {
        if let Some(refiner) = &self.refiner {
            let rgb = rgb.ok_or(PipelineError::NoImage)?;
            let init = self.initializer.as_mut().expect("refine has an initialiser");
            let initial = init.initialize(measurements, &self.config)?;
            let mask = measurement_mask(measurements, &self.camera);
            let input = RefineInput { camera: &self.camera, rgb, initial: &initial.mesh, sparse_mask: &mask, sparse: measurements };
            let gated = refiner.refine_gated_with(&input, &self.config)?;
            let moved = gated
                .mesh
                .vertices
                .iter()
                .zip(&initial.mesh.vertices)
                .map(|(a, b)| (*a - *b).length())
                .sum::<f64>()
                / initial.mesh.vertices.len().max(1) as f64;
            let consensus = gated.consensus.as_ref().map(|c| format!("{}; ", c.report.summary())).unwrap_or_default();
            let note = format!(
                "{} stages on {:?} ({} backbone), mean vertex offset {moved:.3} m from the initial mesh; {consensus}{}",
                gated.refined.stages.len(),
                refiner.device(),
                refiner.backbone_precision(),
                gated.report.summary()
            );
            return Ok(Reconstruction { used: initial.diagnostics.measurements_used, mesh: gated.mesh, note });
        }
        match &mut self.initializer {
            None => {
                let r = sd_tri(measurements, &self.camera)?;
                let d = &r.diagnostics;
                Ok(Reconstruction { used: r.mesh.vertices.len(), mesh: r.mesh, note: format!("{d:?}") })
            }
            Some(init) => {
                let r = init.initialize(measurements, &self.config)?;
                let d = &r.diagnostics;
                let note = format!(
                    "{} rejected, {} IRLS iterations, median |residual| {:.3} m",
                    d.rejected.total(),
                    d.iterations,
                    d.median_abs_residual_m
                );
                Ok(Reconstruction { used: d.measurements_used, mesh: r.mesh, note })
            }
        }
    }
}
