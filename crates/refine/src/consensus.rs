//! Mirror consensus: a judge of the refiner's moves that is not the sparse depths.
//!
//! The do-no-harm gate ([`crate::gate`]) cannot tell a right move from a wrong one where the sparse depths
//! are (the initial mesh is a robust fit to those same depths, so any move looks further from them). The
//! refiner's agreement with itself can: the keyframe is refined a second time mirrored left-right (image,
//! sparse-depth mask, sparse depths and intrinsics, with its own initial mesh fitted to the mirrored
//! sparse depths), the second mesh is mirrored back, and per vertex
//!
//! - the two offsets are averaged, m = (a + b) / 2 (b: the mirrored run's vertex depth at the twin vertex,
//!   as an offset along this vertex's ray when the model moves along rays);
//! - their disagreement relative to the move, rel = |a_z - b_z| / max(|m_z|, `floor_m`), gives a weight
//!   w = 1 for rel <= t, 0 for rel >= 2 t, linear between (t = `tolerance`);
//! - the consensus vertex is v_init + w m.
//!
//! A move the model makes only when it sees the image one way round rests on something it does not
//! understand; one both runs make (the same direction and about the same size) it keeps. Measured with the
//! bundled model (`examples/consensus_probe.rs`, docs/MODEL.md): among the refiner's 10 % most disputed
//! moves 42-47 % were harmful, among the 10 % least disputed 14-17 %, against a base rate of 27-32 %. The
//! consensus mesh then passes the gate like any refinement ([`crate::Refiner::refine_gated`]).
//!
//! It costs a second forward, preparation and initial fit: the two keyframes run as one batch, about twice
//! the time of refine + gate on a 2-core CPU (`cargo bench -p terramesh-refine --bench refine -- gated_`,
//! 512 px keyframe: 138.5 ms against 64.5 ms on an Intel Xeon in f32; 44.5 ms against 23.2 ms on an AMD
//! EPYC with the backbone in bfloat16, [`crate::compute`]). [`ConsensusConfig::off`] is the single forward.
//!
//! [`ConsensusMode::HalfTurn`] takes the keyframe turned by 180 degrees as the second run instead of its
//! mirror image, combined by the same rule: level with the mirror on the choice splits (docs/MODEL.md,
//! stop 42), an option.

use serde::{Deserialize, Serialize};
use terramesh_init::DepthMeasurement;
use terramesh_mesh::glam::DVec3;
use terramesh_mesh::{Camera, TriMesh};

use crate::augment::Symmetry;
use crate::{RefineError, Result};

/// The left-right mirror.
pub const MIRROR: Symmetry = Symmetry { mirror: true, quarter_turns: 0 };

/// The half turn (180 degrees), the other partner a consensus may take ([`ConsensusMode::HalfTurn`]).
pub const HALF_TURN: Symmetry = Symmetry { mirror: false, quarter_turns: 2 };

/// Whether the refiner also runs on the mirrored keyframe.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConsensusMode {
    /// One forward: the refiner's offsets as they come.
    Off,
    /// Two forwards (the keyframe and its mirror image); offsets averaged and weighted by agreement.
    #[default]
    Mirror,
    /// Two forwards (the keyframe and the keyframe turned by 180 degrees), combined as the mirror's.
    HalfTurn,
}

impl ConsensusMode {
    /// Every name a mode parses from (lower case), with the mode.
    pub const NAMES: [(&'static str, ConsensusMode); 4] = [
        ("off", ConsensusMode::Off),
        ("none", ConsensusMode::Off),
        ("mirror", ConsensusMode::Mirror),
        ("half-turn", ConsensusMode::HalfTurn),
    ];

    /// The CLI name (`off`, `mirror`, `half-turn`).
    pub fn name(self) -> &'static str {
        match self {
            ConsensusMode::Off => "off",
            ConsensusMode::Mirror => "mirror",
            ConsensusMode::HalfTurn => "half-turn",
        }
    }

    /// The second run's symmetry; `None` when off.
    pub fn symmetry(self) -> Option<Symmetry> {
        match self {
            ConsensusMode::Off => None,
            ConsensusMode::Mirror => Some(MIRROR),
            ConsensusMode::HalfTurn => Some(HALF_TURN),
        }
    }
}

named_mode!(ConsensusMode, "consensus", "one of off, mirror, half-turn");

/// The consensus' parameters (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConsensusConfig {
    /// Off, or the mirrored second run.
    pub mode: ConsensusMode,
    /// t: the disagreement relative to the mean move still kept in full; 2 t keeps nothing.
    pub tolerance: f64,
    /// Smallest move the disagreement is measured against, metres (a vertex that barely moves is not
    /// judged on rounding).
    pub floor_m: f64,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        Self { mode: ConsensusMode::Mirror, tolerance: 0.5, floor_m: 0.05 }
    }
}

impl ConsensusConfig {
    /// One forward, no consensus.
    pub fn off() -> Self {
        Self { mode: ConsensusMode::Off, ..Self::default() }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [("consensus tolerance", self.tolerance), ("consensus floor_m", self.floor_m)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RefineError::bad(name, v, "must be finite and > 0"));
            }
        }
        Ok(())
    }
}

/// What the consensus did to one keyframe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConsensusReport {
    /// Per vertex: the weight of the averaged offset (1 = both runs agree, 0 = the initial vertex).
    pub weights: Vec<f64>,
    /// Mean |a_z - b_z| over the vertices, metres: how far the two runs disagree.
    pub mean_disagreement_m: f64,
    /// Mean |m_z| over the vertices, metres: how far the averaged offsets move.
    pub mean_move_m: f64,
}

impl ConsensusReport {
    /// Mean vertex weight.
    pub fn mean_weight(&self) -> f64 {
        self.weights.iter().sum::<f64>() / self.weights.len().max(1) as f64
    }

    /// The keyframe's disagreement relative to its move (0 = the runs agree everywhere).
    pub fn relative_disagreement(&self) -> f64 {
        self.mean_disagreement_m / self.mean_move_m.max(1e-9)
    }

    /// One line for the CLI.
    pub fn summary(&self) -> String {
        format!(
            "mirror consensus: kept {:.0} % of the averaged offsets (runs {:.3} m apart on average, {:.0} % of the mean move {:.3} m)",
            100.0 * self.mean_weight(),
            self.mean_disagreement_m,
            100.0 * self.relative_disagreement(),
            self.mean_move_m
        )
    }
}

/// A keyframe's mirror consensus.
#[derive(Clone, Debug, PartialEq)]
pub struct Consensus {
    /// The mirrored run's final mesh mirrored back onto the keyframe's grid ([`mirrored_back`]; with
    /// [`ConsensusMode::HalfTurn`] the half-turned run's turned back, [`symmetric_back`]).
    pub mirrored: TriMesh,
    /// The consensus mesh (what the gate judges).
    pub mesh: TriMesh,
    /// What was decided.
    pub report: ConsensusReport,
}

/// One keyframe under a pixel-grid symmetry (the consensus' mirror, [`crate::turns`]' turns), owned: what
/// a [`crate::RefineInput`] borrows.
#[derive(Clone, Debug)]
pub struct SymmetricKeyframe {
    /// The symmetry.
    pub symmetry: Symmetry,
    /// The intrinsics after the symmetry (the mirror: cx' = W - cx).
    pub camera: Camera,
    /// The image, row-major.
    pub rgb: Vec<[u8; 3]>,
    /// The sparse-depth mask, row-major.
    pub sparse_mask: Vec<bool>,
    /// The sparse depths at their moved positions ([`Symmetry::position`]; the mirror: u' = W - u).
    pub sparse: Vec<DepthMeasurement>,
    /// The initial mesh fitted to the moved sparse depths on the moved camera's grid.
    pub initial: TriMesh,
}

/// The keyframe mirrored left-right for the consensus.
pub type MirroredKeyframe = SymmetricKeyframe;

impl SymmetricKeyframe {
    /// Mirrors a keyframe's inputs; `fit` gives the initial mesh of the mirrored camera and sparse depths
    /// (the initialiser `input.initial` came from, with the same options). A fitted mesh, not the
    /// keyframe's initial surface resampled: the grid's quads split along the other diagonal once
    /// mirrored, so the resampled surface carries creases a fit on that grid would not have, and the
    /// refiner, reading the sparse depths' residuals, spends its moves on them (a second opinion 11 %
    /// worse in l2 on xd 512 val-xd, 0.881 m against the fitted mesh's 0.810 m). The sparse depths keep
    /// their order.
    pub fn new(
        input: &crate::RefineInput<'_>,
        fit: impl FnOnce(&Camera, &[DepthMeasurement]) -> Result<TriMesh>,
    ) -> Result<Self> {
        Self::under(input, MIRROR, false, fit)
    }

    /// A keyframe's inputs under `symmetry`, its initial mesh from `fit` (as [`SymmetricKeyframe::new`]);
    /// with `row_major` the sparse depths in the moved image's row-major order, as that image's own
    /// sparse-depth image lists them (the gate's estimate of the fit's effective parameters draws its
    /// probes in this order), else in the keyframe's.
    pub fn under(
        input: &crate::RefineInput<'_>,
        symmetry: Symmetry,
        row_major: bool,
        fit: impl FnOnce(&Camera, &[DepthMeasurement]) -> Result<TriMesh>,
    ) -> Result<Self> {
        let c = input.camera;
        let (w, h) = (c.width, c.height);
        let pixels = w as usize * h as usize;
        if input.rgb.len() != pixels || input.sparse_mask.len() != pixels {
            let what = if symmetry.mirror { "mirror consensus" } else { "turns" };
            return Err(RefineError::BadInput(format!(
                "{what}: {} RGB pixels and {} mask pixels for a {w} x {h} camera",
                input.rgb.len(),
                input.sparse_mask.len()
            )));
        }
        let camera = symmetry.camera(c)?;
        let mut sparse: Vec<DepthMeasurement> = input
            .sparse
            .iter()
            .map(|m| {
                let (u, v) = symmetry.position(m.u, m.v, w, h);
                DepthMeasurement::new(u, v, m.depth_m)
            })
            .collect();
        if row_major {
            sparse.sort_by(|a, b| a.v.total_cmp(&b.v).then(a.u.total_cmp(&b.u)));
        }
        let initial = fit(&camera, &sparse)?;
        Ok(Self { symmetry, camera, rgb: symmetry.image(input.rgb, w, h), sparse_mask: symmetry.image(input.sparse_mask, w, h), sparse, initial })
    }

    /// The keyframe as a refiner input.
    pub fn input(&self) -> crate::RefineInput<'_> {
        crate::RefineInput { camera: &self.camera, rgb: &self.rgb, initial: &self.initial, sparse_mask: &self.sparse_mask, sparse: &self.sparse }
    }
}

/// A mesh over the mirrored camera's `grid x grid` grid mirrored back onto the keyframe's grid: vertex (r, c)
/// takes the mirrored grid's vertex (r, grid - 1 - c), mirrored back (it projects to within the grid's 1 px
/// of asymmetric margin of its twin); faces from `like`.
pub fn mirrored_back(mirrored: &TriMesh, like: &TriMesh, grid: usize) -> Result<TriMesh> {
    symmetric_back(mirrored, like, grid, MIRROR)
}

/// [`mirrored_back`] for the partner of either consensus (the mirror or the half turn, each its own
/// inverse): vertex (r, c) takes the partner grid's vertex at `symmetry.pixel(r, c)`, its point moved back.
pub fn symmetric_back(partner: &TriMesh, like: &TriMesh, grid: usize, symmetry: Symmetry) -> Result<TriMesh> {
    if partner.vertices.len() != grid * grid {
        return Err(RefineError::BadInput(format!("consensus: a mesh of {} vertices for a {grid} x {grid} grid", partner.vertices.len())));
    }
    if symmetry != MIRROR && symmetry != HALF_TURN {
        return Err(RefineError::BadInput(format!("consensus: {symmetry:?} is neither the mirror nor the half turn")));
    }
    let g = grid as u32;
    let v = (0..grid * grid)
        .map(|i| {
            let (r, c) = symmetry.pixel((i / grid) as u32, (i % grid) as u32, g, g);
            symmetry.point(partner.vertices[(r * g + c) as usize])
        })
        .collect();
    Ok(TriMesh::new(v, like.faces.clone())?)
}

/// The mesh the gate judges: the consensus mesh when there is one, else the refiner's own.
pub fn judged<'a>(refined: &'a crate::Refined, consensus: Option<&'a Consensus>) -> &'a TriMesh {
    consensus.map(|c| &c.mesh).unwrap_or_else(|| refined.mesh())
}

/// Combines the keyframe's refined mesh with the second run's (`partner_refined`, over the grid of the
/// keyframe under `symmetry`: the mirror or the half turn) into the consensus mesh (module docs), with the
/// second run brought back ([`symmetric_back`]) and what was decided.
/// `along_ray`: the model moves vertices along their rays (the consensus then keeps every vertex on its
/// ray).
pub fn combine(
    initial: &TriMesh,
    refined: &TriMesh,
    partner_refined: &TriMesh,
    grid: usize,
    symmetry: Symmetry,
    along_ray: bool,
    config: &ConsensusConfig,
) -> Result<Consensus> {
    combine_mirrored(initial, refined, symmetric_back(partner_refined, initial, grid, symmetry)?, grid, along_ray, config)
}

/// [`combine`] with the mirrored run already mirrored back onto the keyframe's grid (`mirrored`, as
/// [`Consensus::mirrored`]): how a later refinement pass is judged by the first pass's mirrored run
/// ([`crate::Refiner::with_passes`]).
pub fn combine_mirrored(
    initial: &TriMesh,
    refined: &TriMesh,
    mirrored: TriMesh,
    grid: usize,
    along_ray: bool,
    config: &ConsensusConfig,
) -> Result<Consensus> {
    config.validate()?;
    let nv = grid * grid;
    if initial.vertices.len() != nv || refined.vertices.len() != nv || mirrored.vertices.len() != nv {
        return Err(RefineError::BadInput(format!(
            "mirror consensus: meshes of {}, {} and {} vertices for a {grid} x {grid} grid",
            initial.vertices.len(),
            refined.vertices.len(),
            mirrored.vertices.len()
        )));
    }
    let (mut disagreement, mut moved) = (0.0, 0.0);
    let mut weights = Vec::with_capacity(nv);
    let vertices: Vec<DVec3> = (0..nv)
        .map(|i| {
            let twin = mirrored.vertices[i];
            let v0 = initial.vertices[i];
            let a = refined.vertices[i] - v0;
            let b = if along_ray { v0 * (twin.z / v0.z - 1.0) } else { twin - v0 };
            let m = (a + b) * 0.5;
            let d = (a.z - b.z).abs();
            disagreement += d;
            moved += m.z.abs();
            let weight = if d.is_finite() { (2.0 - d / m.z.abs().max(config.floor_m) / config.tolerance).clamp(0.0, 1.0) } else { 0.0 };
            weights.push(weight);
            v0 + m * weight
        })
        .collect();
    let n = nv as f64;
    let mesh = TriMesh::new(vertices, refined.faces.clone())?;
    Ok(Consensus { mirrored, mesh, report: ConsensusReport { weights, mean_disagreement_m: disagreement / n, mean_move_m: moved / n } })
}

#[cfg(test)]
mod tests {
    use super::*;
    use terramesh_mesh::GridMesh;

    const N: usize = 12;

    fn camera() -> Camera {
        // An off-centre principal point: the mirror moves it.
        Camera::new(100.0, 100.0, 52.0, 47.0, 96, 96).unwrap()
    }

    fn lifted(camera: &Camera, depth: impl Fn(f64, f64) -> f64) -> TriMesh {
        let g = GridMesh::new(N, camera.width, camera.height).unwrap();
        let d: Vec<f64> = (0..N * N).map(|i| depth(g.vertex_uv(i).x, g.vertex_uv(i).y)).collect();
        g.lift(camera, &d).unwrap()
    }

    #[test]
    fn agreeing_runs_keep_their_mean_and_disagreeing_runs_are_dropped() {
        let c = camera();
        let m = MIRROR.camera(&c).unwrap();
        let initial = lifted(&c, |_, _| 60.0);
        // Both runs lift the left half of the image by 2 m (the mirrored run sees it on its right).
        let refined = lifted(&c, |u, _| if u < 40.0 { 58.0 } else { 60.0 });
        let mirrored_agree = lifted(&m, |u, _| if u > 56.0 { 58.0 } else { 60.0 });
        let cfg = ConsensusConfig::default();
        let Consensus { mesh, report, .. } = combine(&initial, &refined, &mirrored_agree, N, MIRROR, true, &cfg).unwrap();
        let g = GridMesh::new(N, c.width, c.height).unwrap();
        for i in 0..N * N {
            let u = g.vertex_uv(i).x;
            // Away from the boundary the twins agree: weight 1, the common move.
            if u < 38.0 || (u > 42.0 && u < 54.0) {
                assert!((report.weights[i] - 1.0).abs() < 1e-12, "vertex {i} at u {u}: weight {}", report.weights[i]);
                assert!((mesh.vertices[i].z - refined.vertices[i].z).abs() < 1e-9);
            }
        }
        // The mirrored run lowers the left half instead: every moved vertex disagrees by more than 2 t.
        let mirrored_other = lifted(&m, |u, _| if u > 56.0 { 62.0 } else { 60.0 });
        let Consensus { mesh, report, .. } = combine(&initial, &refined, &mirrored_other, N, MIRROR, true, &cfg).unwrap();
        for i in 0..N * N {
            if g.vertex_uv(i).x < 38.0 {
                assert_eq!(report.weights[i], 0.0);
                assert!((mesh.vertices[i].z - 60.0).abs() < 1e-9);
            }
        }
        assert!(report.relative_disagreement() > 10.0, "{}", report.summary());
        // Half the size in the mirrored run: rel = 1 / 1.5 = 0.67, between t and 2 t: a partial weight
        // of the averaged 1.5 m lift, along each vertex's ray.
        let mirrored_half = lifted(&m, |u, _| if u > 56.0 { 59.0 } else { 60.0 });
        let Consensus { mesh, report, .. } = combine(&initial, &refined, &mirrored_half, N, MIRROR, true, &cfg).unwrap();
        let i = 5 * N + 1;
        let w = 2.0 - (1.0 / 1.5) / 0.5;
        assert!((report.weights[i] - w).abs() < 1e-9, "{}", report.weights[i]);
        assert!((mesh.vertices[i].z - (60.0 - 1.5 * w)).abs() < 1e-9);
        let ray = initial.vertices[i] / initial.vertices[i].z;
        assert!((mesh.vertices[i] / mesh.vertices[i].z - ray).length() < 1e-12);
    }

    #[test]
    fn modes_parse_and_bad_configs_are_errors() {
        assert_eq!("MIRROR".parse::<ConsensusMode>().unwrap(), ConsensusMode::Mirror);
        assert_eq!("off".parse::<ConsensusMode>().unwrap(), ConsensusMode::Off);
        assert!("both".parse::<ConsensusMode>().is_err());
        assert!(ConsensusConfig { tolerance: 0.0, ..ConsensusConfig::default() }.validate().is_err());
        assert!(ConsensusConfig { floor_m: f64::NAN, ..ConsensusConfig::default() }.validate().is_err());
        let c = camera();
        let small = GridMesh::new(4, c.width, c.height).unwrap().flat(&c, 60.0).unwrap();
        let big = lifted(&c, |_, _| 60.0);
        assert!(combine(&big, &big, &small, N, MIRROR, true, &ConsensusConfig::default()).is_err());
        assert!(mirrored_back(&small, &big, N).is_err());
        assert_eq!("half-turn".parse::<ConsensusMode>().unwrap(), ConsensusMode::HalfTurn);
        assert_eq!(ConsensusMode::HalfTurn.name(), "half-turn");
        assert_eq!((ConsensusMode::Off.symmetry(), ConsensusMode::Mirror.symmetry()), (None, Some(MIRROR)));
    }

    #[test]
    fn the_partner_comes_back_to_its_twin_vertices() {
        // A 3 x 3 mesh whose vertex (r, c) sits at (r, c, 10 r + c + 1): the mirror's twin of (r, c) is
        // (r, 2 - c) with x negated, the half turn's (2 - r, 2 - c) with x and y negated.
        let grid = 3;
        let p = |r: usize, c: usize| DVec3::new(r as f64, c as f64, (10 * r + c) as f64 + 1.0);
        let partner = TriMesh::new((0..9).map(|i| p(i / 3, i % 3)).collect(), vec![[0u32, 1, 3]]).unwrap();
        let mirrored = symmetric_back(&partner, &partner, grid, MIRROR).unwrap();
        let turned = symmetric_back(&partner, &partner, grid, HALF_TURN).unwrap();
        for i in 0..9 {
            let (r, c) = (i / 3, i % 3);
            let m = p(r, 2 - c);
            assert_eq!(mirrored.vertices[i], DVec3::new(-m.x, m.y, m.z), "mirror, vertex {i}");
            let t = p(2 - r, 2 - c);
            assert_eq!(turned.vertices[i], DVec3::new(-t.x, -t.y, t.z), "half turn, vertex {i}");
        }
        assert_eq!(mirrored, mirrored_back(&partner, &partner, grid).unwrap());
        assert!(symmetric_back(&partner, &partner, grid, Symmetry { mirror: false, quarter_turns: 1 }).is_err());
    }
}
