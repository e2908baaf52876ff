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
    /// What the mirror consensus and the do-no-harm gate let through of the refiner (`None` for the
    /// other methods).
    pub refiner: Option<RefinerDecision>,
}

/// How much of the learned refiner one keyframe's mesh holds: the do-no-harm gate's and the mirror
/// consensus' decisions, in numbers (a report on real data says whether the refiner was used at all).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RefinerDecision {
    /// Share of the (consensus) offsets the gate kept in the first pass, the mean over the vertices
    /// (1 = all).
    pub kept: f64,
    /// Refinement passes run (`terramesh_refine::Refiner::with_passes`).
    #[serde(default = "one")]
    pub passes: usize,
    /// The share the gate kept in the last pass, of that pass's offsets (`None` with one pass).
    #[serde(default)]
    pub kept_last: Option<f64>,
    /// The keyframe's own decision (the weight every vertex's was multiplied by).
    pub global_weight: f64,
    /// The gate's noise scale, relative inverse depth.
    pub sigma: f64,
    /// The cost increase per sparse depth allowed for the initial fit's advantage.
    pub allowance: f64,
    /// Share of the averaged offsets the mirror consensus kept (`None` with the consensus off).
    pub consensus_kept: Option<f64>,
    /// Mean distance of the final mesh's vertices from the initial mesh's, metres.
    pub mean_offset_m: f64,
}

fn one() -> usize {
    1
}

/// A map's refiner decisions in short: how much of the learned refiner its fused meshes hold
/// (`terramesh map`'s and the distributed map's `report.json` `refiner`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RefinerSummary {
    /// Refined keyframes.
    pub keyframes: usize,
    /// Mean over the keyframes of the share of offsets the gate kept.
    pub mean_kept: f64,
    /// The smallest keyframe share.
    pub min_kept: f64,
    /// Keyframes whose gate kept under half of the offsets (the sparse depths disagreed with the
    /// refiner: those meshes are mostly the initial ones).
    pub mostly_rejected: Vec<String>,
    /// Mean vertex distance of the final meshes from the initial ones, metres.
    pub mean_offset_m: f64,
    /// Every keyframe's decision, in the order given.
    pub per_keyframe: Vec<KeyframeDecision>,
}

/// One keyframe's entry in a [`RefinerSummary`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KeyframeDecision {
    /// The keyframe's name (its id, `SEQ/ID` in a map of several sequences).
    pub id: String,
    /// What the consensus and the gate decided for it.
    #[serde(flatten)]
    pub decision: RefinerDecision,
}

impl RefinerSummary {
    /// The summary of `decisions` (keyframe name, decision); `None` when there are none (a map that was
    /// not refined).
    pub fn of(decisions: Vec<(String, RefinerDecision)>) -> Option<Self> {
        if decisions.is_empty() {
            return None;
        }
        let n = decisions.len() as f64;
        Some(Self {
            keyframes: decisions.len(),
            mean_kept: decisions.iter().map(|(_, d)| d.kept).sum::<f64>() / n,
            min_kept: decisions.iter().map(|(_, d)| d.kept).fold(f64::INFINITY, f64::min),
            mostly_rejected: decisions.iter().filter(|(_, d)| d.kept < 0.5).map(|(id, _)| id.clone()).collect(),
            mean_offset_m: decisions.iter().map(|(_, d)| d.mean_offset_m).sum::<f64>() / n,
            per_keyframe: decisions.into_iter().map(|(id, decision)| KeyframeDecision { id, decision }).collect(),
        })
    }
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
            // The gate allows for the fit's advantage at its own sparse depths: its effective number of
            // parameters comes with the fit (a few more solves), not from a refit.
            let initial = if refiner.gate_needs_fit_dof() {
                init.initialize_with_dof(measurements, &self.config, terramesh_refine::DOF_PROBES)?
            } else {
                init.initialize(measurements, &self.config)?
            };
            let mask = measurement_mask(measurements, &self.camera);
            let input = RefineInput { camera: &self.camera, rgb, initial: &initial.mesh, sparse_mask: &mask, sparse: measurements };
            let gated = refiner.refine_gated_fitted(&input, &self.config, initial.diagnostics.effective_dof)?;
            let moved = gated
                .mesh
                .vertices
                .iter()
                .zip(&initial.mesh.vertices)
                .map(|(a, b)| (*a - *b).length())
                .sum::<f64>()
                / initial.mesh.vertices.len().max(1) as f64;
            let consensus = gated.consensus.as_ref().map(|c| format!("{}; ", c.report.summary())).unwrap_or_default();
            let later = match gated.later.as_slice() {
                [] => String::new(),
                passes => format!(
                    "; {} more pass(es), gate kept {}",
                    passes.len(),
                    passes.iter().map(|p| format!("{:.0} %", 100.0 * p.report.mean_weight())).collect::<Vec<_>>().join(", ")
                ),
            };
            let note = format!(
                "{} stages on {:?} ({} backbone), mean vertex offset {moved:.3} m from the initial mesh; {consensus}{}{later}",
                gated.refined.stages.len(),
                refiner.device(),
                refiner.backbone_precision(),
                gated.report.summary()
            );
            let decision = RefinerDecision {
                kept: gated.report.mean_weight(),
                passes: gated.passes(),
                kept_last: gated.later.last().map(|p| p.report.mean_weight()),
                global_weight: gated.report.global_weight,
                sigma: gated.report.sigma,
                allowance: gated.report.allowance,
                consensus_kept: gated.consensus.as_ref().map(|c| c.report.mean_weight()),
                mean_offset_m: moved,
            };
            return Ok(Reconstruction { used: initial.diagnostics.measurements_used, mesh: gated.mesh, note, refiner: Some(decision) });
        }
        match &mut self.initializer {
            None => {
                let r = sd_tri(measurements, &self.camera)?;
                let d = &r.diagnostics;
                Ok(Reconstruction { used: r.mesh.vertices.len(), mesh: r.mesh, note: format!("{d:?}"), refiner: None })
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
                Ok(Reconstruction { used: d.measurements_used, mesh: r.mesh, note, refiner: None })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DeviceChoice, ModelSource};
    use terramesh_init::synthetic::{NoiseModel, SyntheticScene};

    /// The pipeline gives the gate the effective number of parameters of its own fit, and the mesh is the
    /// one the refiner's refitting path gives (same estimate, nothing refitted); the report carries it.
    #[test]
    fn a_refined_keyframe_is_gated_with_its_own_fits_effective_dof() {
        let source = ModelSource { path: Some(terramesh_refine::bundled_model()), device: DeviceChoice::Cpu, ..Default::default() };
        let refiner = source.load().unwrap();
        let camera = Camera::new(512.0, 512.0, 256.0, 256.0, 512, 512).unwrap();
        let scene = SyntheticScene::city(camera, 65.0, 8, 2);
        let meas = scene.sample(500, &NoiseModel::sfm_like(), 3);
        let rgb: Vec<[u8; 3]> = scene.depth_image().iter().map(|d| [(d * 3.0) as u8, 90, (255.0 - d * 2.0) as u8]).collect();
        let mut rec = Reconstructor::new(Method::Refine, &InitOptions::default(), camera, Some(refiner.clone())).unwrap();
        let out = rec.reconstruct_keyframe(&meas, Some(&rgb)).unwrap();
        assert!(out.note.contains("allowance"), "{}", out.note);
        let config = InitConfig::default();
        let mut init = Initializer::new(GridMesh::new(refiner.config().grid, 512, 512).unwrap(), camera).unwrap();
        let initial = init.initialize(&meas, &config).unwrap().mesh;
        let mask = measurement_mask(&meas, &camera);
        let input = RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &meas };
        let refit = refiner.refine_gated_with(&input, &config).unwrap();
        assert!(refit.report.fit_dof.is_some_and(|p| p > 10.0 && p < 500.0), "{:?}", refit.report.fit_dof);
        assert_eq!(out.mesh, refit.mesh);
        // The decision in numbers is the gate's and the consensus' own.
        let d = out.refiner.expect("a refined keyframe reports its decision");
        assert_eq!(d.kept, refit.report.mean_weight());
        assert_eq!((d.global_weight, d.sigma, d.allowance), (refit.report.global_weight, refit.report.sigma, refit.report.allowance));
        assert_eq!(d.consensus_kept, refit.consensus.as_ref().map(|c| c.report.mean_weight()));
        // Two passes by default with the consensus: the second's share is reported beside the first's.
        assert_eq!((d.passes, refit.passes()), (terramesh_refine::DEFAULT_PASSES, 2));
        assert_eq!(d.kept_last, Some(refit.later[0].report.mean_weight()));
        assert!(out.note.contains("1 more pass(es)"), "{}", out.note);
        let moved = out.mesh.vertices.iter().zip(&initial.vertices).map(|(a, b)| (*a - *b).length()).sum::<f64>() / initial.vertices.len() as f64;
        assert!((d.mean_offset_m - moved).abs() < 1e-12 && moved > 0.0);
        assert!(d.kept > 0.0 && d.kept <= 1.0);
        let mut plain = Reconstructor::new(Method::Init, &InitOptions::default(), camera, None).unwrap();
        assert!(plain.reconstruct_keyframe(&meas, None).unwrap().refiner.is_none());
    }

    /// The summary's numbers are those of its decisions; none gives none; each entry flattens the decision
    /// beside its id (report.json's shape) and reads back unchanged.
    #[test]
    fn a_refiner_summary_is_its_decisions_in_short() {
        let d = |kept: f64, moved: f64| RefinerDecision {
            kept,
            global_weight: kept,
            sigma: 0.008,
            allowance: 0.2,
            consensus_kept: Some(0.9),
            mean_offset_m: moved,
            passes: 2,
            kept_last: Some(kept / 2.0),
        };
        assert!(RefinerSummary::of(Vec::new()).is_none());
        let s = RefinerSummary::of(vec![("0000".into(), d(0.9, 0.4)), ("0001".into(), d(0.3, 0.1)), ("0002".into(), d(0.6, 0.1))]).unwrap();
        assert_eq!(s.keyframes, 3);
        assert!((s.mean_kept - 0.6).abs() < 1e-12 && s.min_kept == 0.3);
        assert!((s.mean_offset_m - 0.2).abs() < 1e-12);
        assert_eq!(s.mostly_rejected, vec!["0001".to_string()]);
        assert_eq!(s.per_keyframe[2].id, "0002");
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["per_keyframe"][1]["kept"], 0.3);
        assert_eq!(json["per_keyframe"][1]["id"], "0001");
        assert_eq!(serde_json::from_value::<RefinerSummary>(json.clone()).unwrap(), s);
        // A report written before the refiner had passes reads as one pass.
        let mut old = json["per_keyframe"][0].clone();
        let o = old.as_object_mut().unwrap();
        o.remove("passes");
        o.remove("kept_last");
        o.remove("id");
        let d: RefinerDecision = serde_json::from_value(old).unwrap();
        assert_eq!((d.passes, d.kept_last, d.kept), (1, None, 0.9));
    }
}
