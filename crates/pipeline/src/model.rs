//! Where the refiner's model comes from, where it runs, and the shared handle every front end passes on.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use terramesh_refine::tch::Device;
use terramesh_refine::{ModelConfig, PreparedInput, RefineInput, Refined, Refiner};

use crate::{Method, PipelineError, Result};

/// The device a refiner runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a GPU, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// The first CUDA GPU.
    Cuda,
}

impl DeviceChoice {
    /// The libtorch device; [`PipelineError::NoCuda`] when CUDA is asked for and absent.
    pub fn device(self) -> Result<Device> {
        Ok(match self {
            DeviceChoice::Cpu => Device::Cpu,
            DeviceChoice::Auto => Device::cuda_if_available(),
            DeviceChoice::Cuda => {
                if !terramesh_refine::tch::Cuda::is_available() {
                    return Err(PipelineError::NoCuda);
                }
                Device::Cuda(0)
            }
        })
    }
}

/// A refiner checkpoint to load: a path (`NAME.safetensors` beside `NAME.json`, or their stem), else
/// `$TERRAMESH_MODEL`, else the model bundled with TerraMesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ModelSource {
    /// The checkpoint given by the caller.
    pub path: Option<PathBuf>,
    /// Where it runs.
    pub device: DeviceChoice,
    /// The do-no-harm gate on its output (see `terramesh_refine::GateMode`).
    pub gate: terramesh_refine::GateMode,
    /// The gate's tolerance t (`terramesh_refine::GateConfig::tolerance`, noise units); `None`: the default.
    pub gate_tolerance: Option<f64>,
    /// The mirror consensus before the gate (see `terramesh_refine::consensus`).
    pub consensus: terramesh_refine::ConsensusMode,
    /// The arithmetic of the backbone (see `terramesh_refine::compute`).
    pub precision: terramesh_refine::ComputePrecision,
    /// Refinement passes (`terramesh_refine::Refiner::with_passes`); `None`: the refiner's default (2
    /// with the mirror consensus, 1 with it off).
    pub passes: Option<usize>,
    /// Turns each keyframe is refined at (`terramesh_refine::Refiner::with_turns`: 1, 2 or 4); `None`:
    /// 1.
    pub turns: Option<usize>,
}

impl ModelSource {
    /// The gate these settings give.
    pub fn gate_config(&self) -> terramesh_refine::GateConfig {
        let default = terramesh_refine::GateConfig::default();
        terramesh_refine::GateConfig { mode: self.gate, tolerance: self.gate_tolerance.unwrap_or(default.tolerance), ..default }
    }

    /// The mirror consensus these settings give.
    pub fn consensus_config(&self) -> terramesh_refine::ConsensusConfig {
        terramesh_refine::ConsensusConfig { mode: self.consensus, ..Default::default() }
    }

    /// The checkpoint path this resolves to.
    pub fn path(&self) -> PathBuf {
        self.path
            .clone()
            .or_else(|| std::env::var_os("TERRAMESH_MODEL").map(PathBuf::from))
            .unwrap_or_else(terramesh_refine::bundled_model)
    }

    /// Whether a checkpoint exists there.
    pub fn available(&self) -> bool {
        let (weights, json) = terramesh_refine::checkpoint::checkpoint_paths(&self.path());
        weights.exists() && json.exists()
    }

    /// Loads the model, with libtorch's threads set to the machine's cores.
    pub fn load(&self) -> Result<SharedRefiner> {
        terramesh_refine::set_threads_from_cores();
        let path = self.path();
        let device = self.device.device()?;
        let refiner = Refiner::load(&path, device)
            .and_then(|r| r.with_gate(self.gate_config()))
            .and_then(|r| r.with_consensus(self.consensus_config()))
            .and_then(|r| match self.passes {
                Some(p) => r.with_passes(p),
                None => Ok(r),
            })
            .and_then(|r| match self.turns {
                Some(t) => r.with_turns(t),
                None => Ok(r),
            })
            .map(|r| r.with_precision(self.precision))
            .map_err(|error| PipelineError::LoadModel { path, error })?;
        Ok(SharedRefiner::new(refiner))
    }

    /// Loads the model once when any of `methods` needs it.
    pub fn load_for(&self, methods: &[Method]) -> Result<Option<SharedRefiner>> {
        if methods.contains(&Method::Refine) { self.load().map(Some) } else { Ok(None) }
    }
}

/// The method a front end uses when none is named: the refiner when the keyframe's image and a model
/// are there, else the fast initialiser.
pub fn default_method(have_image: bool, model: &ModelSource) -> Method {
    if have_image && model.available() { Method::Refine } else { Method::Init }
}

/// Checks that a checkpoint named by the caller exists before any work is done.
pub fn check_model_file(path: &Path) -> Result<()> {
    let (weights, json) = terramesh_refine::checkpoint::checkpoint_paths(path);
    for p in [weights, json] {
        if !p.exists() {
            return Err(PipelineError::NoCheckpoint { path: p });
        }
    }
    Ok(())
}

/// One loaded refiner shared by many reconstructors and threads. libtorch tensors may move between
/// threads but not be shared (`Send`, not `Sync`), so the model sits behind a mutex: one forward pass at a
/// time per model, each already parallel inside libtorch. Cloning shares the model.
#[derive(Clone, Debug)]
pub struct SharedRefiner {
    inner: Arc<Mutex<Refiner>>,
    config: ModelConfig,
    device: Device,
    backbone_kind: terramesh_refine::tch::Kind,
}

impl SharedRefiner {
    /// Shares `refiner`.
    pub fn new(refiner: Refiner) -> Self {
        let config = *refiner.config();
        let device = refiner.device();
        let backbone_kind = refiner.backbone_kind();
        Self { inner: Arc::new(Mutex::new(refiner)), config, device, backbone_kind }
    }

    /// The arithmetic its backbone runs in (`"f32"` or `"bf16"`; `terramesh_refine::compute`).
    pub fn backbone_precision(&self) -> &'static str {
        terramesh_refine::compute::kind_name(self.backbone_kind)
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The device it runs on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The model itself, for as long as the guard lives (a panic elsewhere does not poison it: a forward
    /// pass changes no state).
    pub fn lock(&self) -> MutexGuard<'_, Refiner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// [`Refiner::refine`].
    pub fn refine(&self, input: &RefineInput<'_>) -> Result<Refined> {
        Ok(self.lock().refine(input)?)
    }

    /// [`Refiner::refine_gated`]: the refined mesh behind the model's do-no-harm gate.
    pub fn refine_gated(&self, input: &RefineInput<'_>) -> Result<terramesh_refine::Gated> {
        Ok(self.lock().refine_gated(input)?)
    }

    /// [`Refiner::refine_gated_with`]: the mirrored keyframe's initial mesh fitted with `init`.
    pub fn refine_gated_with(&self, input: &RefineInput<'_>, init: &terramesh_init::InitConfig) -> Result<terramesh_refine::Gated> {
        Ok(self.lock().refine_gated_with(input, init)?)
    }

    /// [`Refiner::refine_gated_fitted`]: as `refine_gated_with`, the initial fit's effective number of
    /// parameters given.
    pub fn refine_gated_fitted(&self, input: &RefineInput<'_>, init: &terramesh_init::InitConfig, fit_dof: Option<f64>) -> Result<terramesh_refine::Gated> {
        Ok(self.lock().refine_gated_fitted(input, init, fit_dof)?)
    }

    /// Whether the model's gate reads the initial fit's effective number of parameters
    /// ([`terramesh_refine::GateConfig::needs_fit_dof`]).
    pub fn gate_needs_fit_dof(&self) -> bool {
        self.lock().gate().needs_fit_dof()
    }

    /// [`Refiner::prepare`].
    pub fn prepare(&self, input: &RefineInput<'_>) -> Result<PreparedInput> {
        Ok(self.lock().prepare(input)?)
    }

    /// [`Refiner::forward_prepared`]: per input, per stage, the vertices.
    pub fn forward_prepared(&self, prepared: &[&PreparedInput]) -> Result<Vec<Vec<Vec<terramesh_mesh::glam::DVec3>>>> {
        Ok(self.lock().forward_prepared(prepared)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_checkpoint_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("m");
        let e = check_model_file(&stem).unwrap_err().to_string();
        assert_eq!(e, format!("{}: no such refiner checkpoint file", dir.path().join("m.safetensors").display()));
        let source = ModelSource { path: Some(stem), device: DeviceChoice::Cpu, ..Default::default() };
        assert!(!source.available());
        assert_eq!(default_method(true, &source), Method::Init);
        assert!(source.load_for(&[Method::Init, Method::Sdtri]).unwrap().is_none());
        assert!(source.load().unwrap_err().to_string().starts_with("loading the refiner model "));
    }

    #[test]
    fn the_bundled_model_loads_on_the_cpu() {
        let source = ModelSource { path: Some(terramesh_refine::bundled_model()), device: DeviceChoice::Cpu, ..Default::default() };
        assert!(source.available());
        assert_eq!(default_method(true, &source), Method::Refine);
        assert_eq!(default_method(false, &source), Method::Init);
        let r = source.load_for(&[Method::Refine]).unwrap().unwrap();
        assert_eq!(r.device(), Device::Cpu);
        assert_eq!(r.config(), r.lock().config());
        assert_eq!(*r.lock().gate(), terramesh_refine::GateConfig::default());
    }

    #[test]
    fn the_gate_tolerance_reaches_the_model_and_a_bad_one_is_refused() {
        let source = |t| ModelSource { path: Some(terramesh_refine::bundled_model()), device: DeviceChoice::Cpu, gate_tolerance: t, ..Default::default() };
        assert_eq!(source(None).gate_config().tolerance, terramesh_refine::GateConfig::default().tolerance);
        let r = source(Some(0.2)).load().unwrap();
        assert_eq!(r.lock().gate().tolerance, 0.2);
        assert_eq!(r.lock().gate().mode, terramesh_refine::GateMode::PerVertex);
        for bad in [0.0, -1.0, f64::NAN] {
            let e = source(Some(bad)).load().unwrap_err();
            assert!(format!("{e:#}").contains("tolerance"), "{e:#}");
        }
    }
}
