//! Inference: a loaded model that turns initial keyframe meshes into refined ones.

use std::path::Path;

use tch::nn::VarStore;
use tch::Device;
use terramesh_mesh::TriMesh;

use crate::checkpoint::{self, CheckpointMeta, Precision, TrainingInfo};
use crate::config::ModelConfig;
use crate::gate::{self, GateConfig, GateReport};
use crate::model::RefinerNet;
use crate::tensors::{self, Batch, PreparedInput, RefineInput};
use crate::{RefineError, Result};

/// Every stage's mesh of one refined keyframe (camera frame, the initial mesh's faces).
#[derive(Clone, Debug, PartialEq)]
pub struct Refined {
    /// Stage 1, 2, 3 meshes; the last is the refiner's output.
    pub stages: Vec<TriMesh>,
}

impl Refined {
    /// The final mesh.
    pub fn mesh(&self) -> &TriMesh {
        self.stages.last().expect("a refiner has at least one stage")
    }
}

/// A keyframe refined and then gated against its sparse depths ([`crate::gate`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Gated {
    /// The refiner's own stages, ungated.
    pub refined: Refined,
    /// The gated final mesh: the initial mesh plus the kept share of the refined offsets.
    pub mesh: TriMesh,
    /// What the gate decided.
    pub report: GateReport,
}

/// A refiner model and its variables on one device, and the gate its refinements pass
/// ([`Refiner::refine_gated`]; [`GateConfig::default`] unless [`Refiner::with_gate`] says otherwise).
#[derive(Debug)]
pub struct Refiner {
    vs: VarStore,
    net: RefinerNet,
    training: Option<TrainingInfo>,
    gate: GateConfig,
}

impl Refiner {
    /// An untrained model (weights drawn from `seed`; zero offset heads, so it returns its input).
    pub fn new(config: ModelConfig, device: Device, seed: u64) -> Result<Self> {
        // libtorch's generator is global: hold a lock from seeding to the last variable drawn so that
        // two models built at once in one process (parallel tests, a server) still get their seeds.
        static SEEDED_INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _lock = SEEDED_INIT.lock().unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(seed as i64);
        let vs = VarStore::new(device);
        let net = RefinerNet::new(&vs.root(), config)?;
        Ok(Self { vs, net, training: None, gate: GateConfig::default() })
    }

    /// Loads a checkpoint (`NAME.safetensors` + `NAME.json`; either path or the stem) onto `device`,
    /// in f32 whatever the stored precision.
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let (weights, json) = checkpoint::checkpoint_paths(path);
        let meta = CheckpointMeta::read(&json)?;
        let mut refiner = Self::new(meta.model, device, 0)?;
        checkpoint::load_into(&refiner.vs, checkpoint::read_tensors(&weights)?, &weights)?;
        refiner.training = meta.training;
        refiner.freeze();
        Ok(refiner)
    }

    /// Freezes the weights for inference ([`RefinerNet::freeze`]: batch norms folded into the
    /// convolutions, channels-last; the same meshes up to float rounding, a faster forward). A loaded
    /// refiner is frozen already; weights changed afterwards through [`Refiner::var_store`] are not
    /// seen until this is called again.
    pub fn freeze(&mut self) {
        self.net.freeze();
    }

    /// Writes the checkpoint `path` (both files, atomically; the JSON last) with weights in `precision`.
    pub fn save(&self, path: &Path, precision: Precision, training: Option<TrainingInfo>) -> Result<()> {
        let (weights, json) = checkpoint::checkpoint_paths(path);
        checkpoint::save_tensors(&checkpoint::named_variables(&self.vs, precision), &weights)?;
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT.into(),
            version: 1,
            model: *self.net.config(),
            precision,
            training: training.or_else(|| self.training.clone()),
        };
        meta.write(&json)
    }

    /// The same model with the gate `gate` (checked).
    pub fn with_gate(mut self, gate: GateConfig) -> Result<Self> {
        gate.validate()?;
        self.gate = gate;
        Ok(self)
    }

    /// The gate of [`Refiner::refine_gated`].
    pub fn gate(&self) -> &GateConfig {
        &self.gate
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        self.net.config()
    }

    /// How the loaded checkpoint was trained, when it says.
    pub fn training(&self) -> Option<&TrainingInfo> {
        self.training.as_ref()
    }

    /// The device the model runs on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The network.
    pub fn net(&self) -> &RefinerNet {
        &self.net
    }

    /// The variables (for training; a frozen refiner's forward reads copies, see [`Refiner::freeze`]).
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Prepares one keyframe's tensors (CPU); see [`tensors::prepare`].
    pub fn prepare(&self, input: &RefineInput<'_>) -> Result<PreparedInput> {
        tensors::prepare(self.config(), input)
    }

    /// Refines one keyframe.
    pub fn refine(&self, input: &RefineInput<'_>) -> Result<Refined> {
        Ok(self.refine_batch(std::slice::from_ref(input))?.pop().expect("one input gives one output"))
    }

    /// Refines one keyframe and gates the result against its sparse depths (`input.sparse`): the refined
    /// offsets are kept only where the refined mesh agrees with them at least as well as the initial mesh
    /// does ([`crate::gate`]).
    pub fn refine_gated(&self, input: &RefineInput<'_>) -> Result<Gated> {
        let refined = self.refine(input)?;
        let (mesh, report) = gate::gate(input.initial, refined.mesh(), input.camera, self.config().grid, input.sparse, &self.gate)?;
        Ok(Gated { refined, mesh, report })
    }

    /// Refines keyframes in one batch (any mix of cameras; inference batch norms). Deterministic on CPU.
    pub fn refine_batch(&self, inputs: &[RefineInput<'_>]) -> Result<Vec<Refined>> {
        let prepared = inputs.iter().map(|i| self.prepare(i)).collect::<Result<Vec<_>>>()?;
        let refs: Vec<&PreparedInput> = prepared.iter().collect();
        let stages = self.forward_prepared(&refs)?;
        inputs
            .iter()
            .enumerate()
            .map(|(b, input)| {
                let meshes = stages[b]
                    .iter()
                    .map(|v| TriMesh::new(v.clone(), input.initial.faces.clone()).map_err(RefineError::from))
                    .collect::<Result<Vec<_>>>()?;
                Ok(Refined { stages: meshes })
            })
            .collect()
    }

    /// Inference on prepared keyframes: per keyframe, every stage's vertices in metres.
    pub fn forward_prepared(&self, prepared: &[&PreparedInput]) -> Result<Vec<Vec<Vec<terramesh_mesh::glam::DVec3>>>> {
        let _guard = tch::no_grad_guard();
        let batch = Batch::stack(prepared, self.device())?;
        let stages = self.net.forward(&batch, false)?;
        prepared
            .iter()
            .enumerate()
            .map(|(b, p)| stages.iter().map(|s| tensors::tensor_to_vertices(&s.get(b as i64), p.scale_m)).collect())
            .collect()
    }
}
