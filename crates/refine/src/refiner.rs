//! Inference: a loaded model that turns initial keyframe meshes into refined ones.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use tch::nn::VarStore;
use tch::Device;
use terramesh_init::{InitConfig, Initializer};
use terramesh_mesh::TriMesh;

use crate::checkpoint::{self, CheckpointMeta, Precision, TrainingInfo};
use crate::compute::ComputePrecision;
use crate::config::{ModelConfig, Offsets};
use crate::consensus::{self, Consensus, ConsensusConfig, ConsensusMode, MirroredKeyframe, SymmetricKeyframe};
use crate::gate::{self, GateConfig, GateReport};
use crate::model::RefinerNet;
use crate::tensors::{self, Batch, ImagePlanes, PreparedInput, RefineInput};
use crate::train;
use crate::turns;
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

/// How many cameras' initialisers a refiner keeps (the keyframes' own and their mirror images').
const CACHED_INITIALISERS: usize = 8;

/// Random probes of the initial fit's effective number of parameters for the gate (Hutchinson's
/// estimator: at most 2.5 % relative standard deviation for p >= 100).
pub const DOF_PROBES: usize = 32;

/// Refinement passes of [`Refiner::refine_gated`] with the mirror consensus unless
/// [`Refiner::with_passes`] says otherwise: the refiner runs a second time from the first pass's gated
/// mesh (docs/MODEL.md "Refining twice": 0.3-6.7 % lower l2 on every test split, at one more forward).
/// With the consensus off the default is one pass: without the mirrored run to judge it, a second pass
/// was 3-8 % worse on 256 px keyframes.
pub const DEFAULT_PASSES: usize = 2;

/// The most passes [`Refiner::with_passes`] takes (each one costs a forward).
pub const MAX_PASSES: usize = 8;

/// A keyframe refined (with the mirror consensus, [`crate::consensus`], unless it is off) and then gated
/// against its sparse depths ([`crate::gate`]), once or over several passes ([`Refiner::with_passes`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Gated {
    /// The first pass: the refiner's own stages on the keyframe's initial mesh, before consensus and gate.
    pub refined: Refined,
    /// The first pass's mirror consensus (the mesh the gate judged); `None` with the consensus off.
    pub consensus: Option<Consensus>,
    /// The final mesh: the last pass's gated mesh (with one pass, the initial mesh plus the kept share of
    /// the (consensus) offsets).
    pub mesh: TriMesh,
    /// What the gate decided in the first pass (against the initial mesh).
    pub report: GateReport,
    /// The passes after the first, in order (empty with one pass).
    pub later: Vec<LaterPass>,
}

/// One pass after the first ([`Refiner::with_passes`]): the refiner run again from the previous pass's
/// gated mesh, its offsets judged by the first pass's mirrored run and gated against the previous mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct LaterPass {
    /// The refiner's own stages from the previous pass's mesh.
    pub refined: Refined,
    /// The consensus of those offsets with the first pass's mirrored run; `None` with the consensus off.
    pub consensus: Option<Consensus>,
    /// What the gate decided (against the previous pass's mesh).
    pub report: GateReport,
}

impl Gated {
    /// The gate's kept share of every pass, first to last.
    pub fn kept_per_pass(&self) -> Vec<f64> {
        std::iter::once(self.report.mean_weight()).chain(self.later.iter().map(|p| p.report.mean_weight())).collect()
    }

    /// Passes run.
    pub fn passes(&self) -> usize {
        1 + self.later.len()
    }
}

/// A refiner model and its variables on one device, the mirror consensus and the gate its refinements pass
/// ([`Refiner::refine_gated`]; [`ConsensusConfig::default`] and [`GateConfig::default`] unless
/// [`Refiner::with_consensus`] and [`Refiner::with_gate`] say otherwise).
#[derive(Debug)]
pub struct Refiner {
    vs: VarStore,
    net: RefinerNet,
    training: Option<TrainingInfo>,
    gate: GateConfig,
    consensus: ConsensusConfig,
    /// The arithmetic [`Refiner::freeze`] gives the backbone.
    precision: ComputePrecision,
    /// Refinement passes of [`Refiner::refine_gated`]; `None`: [`Refiner::passes`]' default.
    passes: Option<usize>,
    /// Turns of [`Refiner::refine_gated`] ([`Refiner::with_turns`]): 1, 2 or 4.
    turns: usize,
    /// Initialisers per camera (their factorisations reused): the mirrored keyframes' and the refits that
    /// give the gate the initial fit's effective number of parameters.
    initialisers: Mutex<HashMap<train::CameraKey, Initializer>>,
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
        Ok(Self {
            vs,
            net,
            training: None,
            gate: GateConfig::default(),
            consensus: ConsensusConfig::default(),
            precision: ComputePrecision::default(),
            passes: None,
            turns: 1,
            initialisers: Mutex::new(HashMap::new()),
        })
    }

    /// Loads a checkpoint (`NAME.safetensors` + `NAME.json`; either path or the stem) onto `device`,
    /// in f32 whatever the stored precision, frozen with [`ComputePrecision::Auto`] (bfloat16 backbone on
    /// a CPU with native bfloat16, else f32; [`Refiner::with_precision`]).
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let (weights, json) = checkpoint::checkpoint_paths(path);
        let meta = CheckpointMeta::read(&json)?;
        let mut refiner = Self::new(meta.model, device, 0)?;
        checkpoint::load_into(&refiner.vs, checkpoint::read_tensors(&weights)?, &weights)?;
        refiner.training = meta.training;
        refiner.freeze();
        Ok(refiner)
    }

    /// Freezes the weights for inference ([`RefinerNet::freeze_in`]: batch norms folded into the
    /// convolutions, channels-last, the backbone in the refiner's [`Refiner::precision`]; the same meshes
    /// up to float rounding, a faster forward). A loaded refiner is frozen already; weights changed
    /// afterwards through [`Refiner::var_store`] are not seen until this is called again.
    pub fn freeze(&mut self) {
        self.net.freeze_in(self.precision.kind_on(self.device()));
    }

    /// The same model frozen ([`Refiner::freeze`]) with its backbone in `precision`
    /// ([`crate::compute`]); a refiner frozen in that precision already is returned as it is.
    pub fn with_precision(mut self, precision: ComputePrecision) -> Self {
        if precision != self.precision || !self.net.is_frozen() {
            self.precision = precision;
            self.freeze();
        }
        self
    }

    /// The arithmetic asked for the backbone ([`Refiner::with_precision`]).
    pub fn precision(&self) -> ComputePrecision {
        self.precision
    }

    /// The kind the backbone runs in now: the frozen one's, else f32 (the trainable network).
    pub fn backbone_kind(&self) -> tch::Kind {
        self.net.frozen_kind().unwrap_or(tch::Kind::Float)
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

    /// The same model with the mirror consensus `consensus` (checked).
    pub fn with_consensus(mut self, consensus: ConsensusConfig) -> Result<Self> {
        consensus.validate()?;
        self.consensus = consensus;
        Ok(self)
    }

    /// The mirror consensus of [`Refiner::refine_gated`].
    pub fn consensus(&self) -> &ConsensusConfig {
        &self.consensus
    }

    /// The same model refining in `passes` passes (1 to [`MAX_PASSES`]; unless set, [`DEFAULT_PASSES`]
    /// with the mirror consensus and 1 with it off):
    /// after the first, the refiner runs again from the previous pass's gated mesh (one more forward
    /// each; the first pass's mirrored run is the consensus' second opinion in every pass, not rerun),
    /// and each pass's offsets pass the gate against the mesh they started from. Why: the model, trained
    /// for one pass, moves its vertices part of the way; a second pass re-renders the moved mesh, samples
    /// the image where its vertices now project, and goes further (docs/MODEL.md "Refining twice").
    pub fn with_passes(mut self, passes: usize) -> Result<Self> {
        if !(1..=MAX_PASSES).contains(&passes) {
            return Err(RefineError::BadInput(format!("refinement passes {passes}: must be 1 to {MAX_PASSES}")));
        }
        self.passes = Some(passes);
        Ok(self)
    }

    /// Refines every keyframe of [`Refiner::refine_gated`] `turns` times (1, the default: as it is; 2:
    /// also turned by 180 degrees; 4: by each quarter turn), each turn through the whole path (its own
    /// initial mesh fitted to the turned sparse depths, the mirror consensus, the gate, the passes), and
    /// moves each vertex of the initial mesh along its ray to the median of the turns' depths
    /// ([`crate::turns`]). Costs `turns` times one refinement; with 4, 3.0-6.4 % lower l2 on every split
    /// measured (docs/MODEL.md "Turns at test time"). Needs a model that moves vertices along their rays.
    pub fn with_turns(mut self, turns: usize) -> Result<Self> {
        turns::symmetries(turns)?;
        if turns > 1 && self.config().offsets != Offsets::AlongRay {
            return Err(RefineError::BadInput(format!("turns {turns}: the model must move vertices along their rays (offsets along-ray)")));
        }
        self.turns = turns;
        Ok(self)
    }

    /// Turns of [`Refiner::refine_gated`] ([`Refiner::with_turns`]).
    pub fn turns(&self) -> usize {
        self.turns
    }

    /// Refinement passes of [`Refiner::refine_gated`]: as set ([`Refiner::with_passes`]), else
    /// [`DEFAULT_PASSES`] with the mirror consensus and 1 with it off.
    pub fn passes(&self) -> usize {
        self.passes.unwrap_or(if self.consensus.mode == ConsensusMode::Off { 1 } else { DEFAULT_PASSES })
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

    /// Refines one keyframe, with the mirror consensus unless it is off ([`crate::consensus`]: the keyframe
    /// mirrored left-right is refined in the same batch and the offsets kept where the two runs agree),
    /// and gates the result against its sparse depths (`input.sparse`): the offsets are kept only where the
    /// mesh agrees with them at least as well as the initial mesh does ([`crate::gate`]); then refines the
    /// gated mesh again, once per pass after the first ([`Refiner::passes`], [`Refiner::with_passes`]). The mirrored
    /// keyframe's initial mesh is fitted with the model's own initialiser
    /// ([`crate::config::Initialiser::config`]); [`Refiner::refine_gated_with`] takes the options the
    /// caller fitted `input.initial` with.
    pub fn refine_gated(&self, input: &RefineInput<'_>) -> Result<Gated> {
        self.refine_gated_with(input, &self.config().initialiser.config())
    }

    /// [`Refiner::refine_gated`], the mirrored keyframe's initial mesh fitted with `init` (the options
    /// `input.initial` was fitted with).
    ///
    /// The gate's allowance for the initial fit's advantage ([`GateConfig::fit_allowance`]) takes the
    /// fit's effective number of parameters from a refit ([`Refiner::fit_dof`]);
    /// [`Refiner::refine_gated_fitted`] takes it from the caller's fit.
    pub fn refine_gated_with(&self, input: &RefineInput<'_>, init: &InitConfig) -> Result<Gated> {
        let reduced = tensors::Reduced::of(self.config(), input)?;
        let input = &reduced.as_ref().map_or(*input, |r| r.input(input.initial));
        let fit_dof = if self.gate.needs_fit_dof() { self.fit_dof(input, init)? } else { None };
        self.refine_gated_fitted(input, init, fit_dof)
    }

    /// [`Refiner::refine_gated_with`], told the effective number of parameters of the fit that gave
    /// `input.initial` ([`terramesh_init::Initializer::initialize_with_dof`] with [`DOF_PROBES`] probes;
    /// `None`: no allowance for the fit's advantage), so that nothing is refitted.
    ///
    /// A keyframe larger than [`tensors::working_side`] is reduced first ([`tensors::Reduced`]) for the
    /// refiner and the gate alike: the gate judges the sparse depths at the resolution it was chosen at
    /// (256 and 512 px frames), and its two renders cost what a 512 px keyframe's do.
    ///
    /// With [`Refiner::with_turns`] above 1 the turns are refined the same way and combined
    /// ([`crate::turns`]); the returned record is the keyframe's own turn's, its mesh the combination.
    pub fn refine_gated_fitted(&self, input: &RefineInput<'_>, init: &InitConfig, fit_dof: Option<f64>) -> Result<Gated> {
        let reduced = tensors::Reduced::of(self.config(), input)?;
        let input = &reduced.as_ref().map_or(*input, |r| r.input(input.initial));
        let own = self.refine_gated_once(input, init, fit_dof)?;
        if self.turns == 1 {
            return Ok(own);
        }
        let grid = self.config().grid;
        let mut depths = vec![own.mesh.vertices.iter().map(|v| v.z).collect::<Vec<f64>>()];
        for symmetry in turns::symmetries(self.turns)?.into_iter().skip(1) {
            let turned = match turns::turned(input, symmetry, |camera, sparse| self.fitted(camera, sparse, init)) {
                Ok(t) => t,
                // Nothing to fit the turned keyframe's initial mesh to: the keyframe as it is.
                Err(RefineError::Init(terramesh_init::InitError::NoValidMeasurement { .. })) => return Ok(own),
                Err(e) => return Err(e),
            };
            let t = turned.input();
            let dof = if self.gate.needs_fit_dof() { self.fit_dof(&t, init)? } else { None };
            depths.push(turns::depths_back(&self.refine_gated_once(&t, init, dof)?.mesh, symmetry, grid)?);
        }
        let mesh = turns::combine(input.initial, &depths)?;
        Ok(Gated { mesh, ..own })
    }

    /// [`Refiner::refine_gated_fitted`] of one turn: a keyframe at most the working size.
    fn refine_gated_once(&self, input: &RefineInput<'_>, init: &InitConfig, fit_dof: Option<f64>) -> Result<Gated> {
        let grid = self.config().grid;
        // The planes that do not depend on the mesh (RGB, EDT, gradients), computed once for every pass.
        let planes = ImagePlanes::of(self.config(), input)?;
        let later_planes = (self.passes() > 1).then(|| planes.clone());
        let (refined, consensus) = self.consensus_pass(input, init, planes)?;
        let judged = consensus::judged(&refined, consensus.as_ref());
        let (first, report) = gate::gate_fitted(input.initial, judged, input.camera, grid, input.sparse, fit_dof, &self.gate)?;
        // Without a usable sparse depth there is no consensus (nothing to fit the mirrored keyframe to)
        // and nothing for the gate to judge by: a later pass would have no judge at all; one pass.
        let judged_later = later_planes.filter(|_| consensus.is_some() || self.consensus.mode == ConsensusMode::Off);
        let (mesh, later) = match judged_later {
            Some(planes) => self.later_passes(input, consensus.as_ref(), first, fit_dof, &self.gate, &planes)?,
            None => (first, Vec::new()),
        };
        Ok(Gated { refined, consensus, mesh, report, later })
    }

    /// The passes after the first ([`Refiner::passes`] - 1 of them) from `first`, the first pass's gated
    /// mesh of `input` (reduced to the working size already, as [`Refiner::refine_gated_fitted`] does),
    /// with the keyframe's planes (the first pass's): each refines the previous pass's mesh, takes the
    /// consensus with the first pass's mirrored run (`consensus`; `None` with the consensus off) and
    /// passes `gate` against the mesh it started from. Returns the last mesh and the passes.
    pub(crate) fn later_passes(
        &self,
        input: &RefineInput<'_>,
        consensus: Option<&Consensus>,
        first: TriMesh,
        fit_dof: Option<f64>,
        gate: &GateConfig,
        planes: &ImagePlanes,
    ) -> Result<(TriMesh, Vec<LaterPass>)> {
        let grid = self.config().grid;
        let along_ray = self.config().offsets == Offsets::AlongRay;
        let mut mesh = first;
        let mut later = Vec::with_capacity(self.passes() - 1);
        for _ in 1..self.passes() {
            let again = self.refine_with_planes(&RefineInput { initial: &mesh, ..*input }, planes.clone())?;
            let agreed = match consensus {
                Some(c) => Some(consensus::combine_mirrored(&mesh, again.mesh(), c.mirrored.clone(), grid, along_ray, &self.consensus)?),
                None => None,
            };
            let (next, report) = gate::gate_fitted(&mesh, consensus::judged(&again, agreed.as_ref()), input.camera, grid, input.sparse, fit_dof, gate)?;
            later.push(LaterPass { refined: again, consensus: agreed, report });
            mesh = next;
        }
        Ok((mesh, later))
    }

    /// The effective number of parameters of the initial mesh fitted with `init` to `input.sparse` (the
    /// gate's allowance for the fit's advantage at its own sparse depths, [`GateConfig::fit_allowance`]):
    /// refitted with this refiner's initialiser for the camera, [`DOF_PROBES`] probes; `None` without a
    /// usable sparse depth. A refit of what the caller fitted: 1.5 ms for 1000 depths on a 32 x 32 grid.
    pub fn fit_dof(&self, input: &RefineInput<'_>, init: &InitConfig) -> Result<Option<f64>> {
        match self.with_initialiser(input.camera, |i| Ok(i.initialize_with_dof(input.sparse, init, DOF_PROBES)?)) {
            Ok(fit) => Ok(fit.diagnostics.effective_dof),
            Err(RefineError::Init(terramesh_init::InitError::NoValidMeasurement { .. })) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Runs `f` with the cached initialiser of `camera` (the refiner's grid).
    fn with_initialiser<T>(&self, camera: &terramesh_mesh::Camera, f: impl FnOnce(&mut Initializer) -> Result<T>) -> Result<T> {
        let mut cache = self.initialisers.lock().unwrap_or_else(|e| e.into_inner());
        // Bounded: a flight whose intrinsics change per image (self-calibrated per frame) must not keep a
        // factorisation per frame.
        if cache.len() >= CACHED_INITIALISERS && !cache.contains_key(&train::camera_key(camera)) {
            cache.clear();
        }
        f(train::cached_initialiser(&mut cache, self.config().grid, camera)?)
    }

    /// The refiner's own stages on the keyframe and, unless the consensus is off, the mirror consensus
    /// (both runs in one batch; the mirrored keyframe's initial mesh fitted with `init`); no gate. A
    /// keyframe without a usable sparse depth (whose initial mesh came from elsewhere) has nothing to fit
    /// the mirrored initial mesh to: it is refined once, without a consensus, as the gate then passes it.
    /// A keyframe larger than [`tensors::working_side`] is reduced first ([`tensors::Reduced`]), its
    /// mirror made from the reduced one.
    pub fn refine_with_consensus(&self, input: &RefineInput<'_>, init: &InitConfig) -> Result<(Refined, Option<Consensus>)> {
        let reduced = tensors::Reduced::of(self.config(), input)?;
        let input = &reduced.as_ref().map_or(*input, |r| r.input(input.initial));
        self.consensus_pass(input, init, ImagePlanes::of(self.config(), input)?)
    }

    /// [`Refiner::refine_with_consensus`] of a keyframe at most the working size, given its planes.
    fn consensus_pass(&self, input: &RefineInput<'_>, init: &InitConfig, planes: ImagePlanes) -> Result<(Refined, Option<Consensus>)> {
        if self.consensus.mode == ConsensusMode::Off {
            return Ok((self.refine_with_planes(input, planes)?, None));
        }
        let grid = self.config().grid;
        let symmetry = self.consensus.mode.symmetry().expect("a consensus that is not off has a partner");
        let partner = match self.keyframe_under(input, init, symmetry) {
            Ok(m) => m,
            Err(RefineError::Init(terramesh_init::InitError::NoValidMeasurement { .. })) => return Ok((self.refine_with_planes(input, planes)?, None)),
            Err(e) => return Err(e),
        };
        let (own, other) = if symmetry == consensus::MIRROR {
            tensors::prepare_with_mirror_planes(self.config(), input, &partner.input(), planes)?
        } else {
            let other = tensors::prepare_with_planes(self.config(), &partner.input(), ImagePlanes::of(self.config(), &partner.input())?)?;
            (tensors::prepare_with_planes(self.config(), input, planes)?, other)
        };
        let mut both = self.refined_from(&[*input, partner.input()], &[&own, &other])?;
        let partner_refined = both.pop().expect("two inputs give two outputs");
        let refined = both.pop().expect("two inputs give two outputs");
        let along_ray = self.config().offsets == Offsets::AlongRay;
        let consensus = consensus::combine(input.initial, refined.mesh(), partner_refined.mesh(), grid, symmetry, along_ray, &self.consensus)?;
        Ok((refined, Some(consensus)))
    }

    /// The keyframe mirrored left-right, its initial mesh fitted with `init` to the mirrored sparse depths.
    pub fn mirror(&self, input: &RefineInput<'_>, init: &InitConfig) -> Result<MirroredKeyframe> {
        self.keyframe_under(input, init, consensus::MIRROR)
    }

    /// The keyframe under a consensus partner's `symmetry` (its sparse depths in the keyframe's order),
    /// its initial mesh fitted with `init` to the moved sparse depths.
    fn keyframe_under(&self, input: &RefineInput<'_>, init: &InitConfig, symmetry: crate::augment::Symmetry) -> Result<SymmetricKeyframe> {
        SymmetricKeyframe::under(input, symmetry, false, |camera, sparse| self.fitted(camera, sparse, init))
    }

    /// The initial mesh of `camera`'s grid fitted with `init` to `sparse` (the cached initialiser).
    fn fitted(&self, camera: &terramesh_mesh::Camera, sparse: &[terramesh_init::DepthMeasurement], init: &InitConfig) -> Result<TriMesh> {
        self.with_initialiser(camera, |i| Ok(i.initialize(sparse, init)?.mesh))
    }

    /// One keyframe at most the working size refined, given its planes.
    fn refine_with_planes(&self, input: &RefineInput<'_>, planes: ImagePlanes) -> Result<Refined> {
        let prepared = tensors::prepare_with_planes(self.config(), input, planes)?;
        Ok(self.refined_from(std::slice::from_ref(input), &[&prepared])?.pop().expect("one input gives one output"))
    }

    /// Refines keyframes in one batch (any mix of cameras; inference batch norms). Deterministic on CPU.
    pub fn refine_batch(&self, inputs: &[RefineInput<'_>]) -> Result<Vec<Refined>> {
        let prepared = inputs.iter().map(|i| self.prepare(i)).collect::<Result<Vec<_>>>()?;
        let refs: Vec<&PreparedInput> = prepared.iter().collect();
        self.refined_from(inputs, &refs)
    }

    /// One forward of `prepared` (prepared from `inputs`, in order), as meshes with the inputs' faces.
    fn refined_from(&self, inputs: &[RefineInput<'_>], prepared: &[&PreparedInput]) -> Result<Vec<Refined>> {
        let stages = self.forward_prepared(prepared)?;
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
