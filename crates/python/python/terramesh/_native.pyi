"""Type stubs of the native module (``terramesh._native``); see the ``terramesh`` package docstring."""

from os import PathLike
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U32 = npt.NDArray[np.uint32]
U8 = npt.NDArray[np.uint8]

class TerraMeshError(Exception):
    """Raised by every TerraMesh call that fails; the message is the Rust library's own."""

class Camera:
    """A pinhole camera (pixels): u = cx + fx x / z, v = cy + fy y / z; pixel (i, j) centre at (j + .5, i + .5)."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> None: ...
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...

def initialize(
    sparse: F64,
    camera: Camera,
    grid: int = 32,
    *,
    method: Literal["init", "init-ls", "init-original", "init-huber"] = "init",
    data_loss: Literal["l1", "huber", "skewed-huber", "squared"] | None = None,
    smoothness: Literal["squared", "l21"] | None = None,
    w_laplacian: float | None = None,
    irls_iterations: int | None = None,
    huber_k: float | None = None,
    huber_k_behind: float | None = None,
    units: Literal["inverse-depth", "depth"] | None = None,
) -> tuple[F64, U32]:
    """The fast initialiser. sparse: (H, W) float64 metres, 0 = none, or (N, 3) float64 points (u, v, depth_m)
    at sub-pixel positions (pixel (i, j) spans u in [j, j + 1), v in [i, i + 1)). Returns V (grid**2, 3) float64
    (camera frame) and F (m, 3) uint32. The default data loss is the skewed Huber: threshold huber_k (0.5)
    robust scales for depths nearer than the mesh, huber_k_behind (0.7 huber_k) for depths behind it."""

def sd_tri(sparse: F64, camera: Camera) -> tuple[F64, U32]:
    """SD-tri. sparse: (H, W) float64 metres, 0 = none, or (N, 3) points (u, v, depth_m). Returns V (n, 3)
    float64, F (m, 3) uint32."""

def render_depth(v: F64, f: U32, camera: Camera) -> F64:
    """Depth image (H, W) float64, camera z in metres, 0.0 where nothing is hit. V (n, 3) float64, F (m, 3) uint32."""

def l2(v: F64, f: U32, camera: Camera, depth: F64) -> tuple[float, float]:
    """(l2 metres, coverage) against depth (H, W) float64 metres, 0 = invalid."""

def l3(v: F64, f: U32, camera: Camera, depth: F64, samples: int = 10000, seed: int = 1) -> float:
    """Symmetric Euclidean chamfer (metres) against the pseudo-GT mesh of depth (H, W) float64."""

class Refiner:
    """The learned refiner; path=None loads $TERRAMESH_MODEL or the bundled model. Its output passes the
    do-no-harm gate (gate="per-vertex", "global" or "off"; gate_tolerance: its tolerance in noise units,
    None for the default 1), as every terramesh command's does, after the mirror consensus
    (consensus="mirror": each keyframe also refined mirrored left-right, offsets kept where the two runs
    agree, about twice the time; "half-turn": the second run turned by 180 degrees instead; "off": one forward). precision: the backbone's arithmetic, "auto" (bfloat16
    on a CPU with native bfloat16, else f32), "f32" or "bf16". passes: refinement passes, 1 to 8 (None: 2 with the consensus, 1 without);
    after the first the refiner runs again from the previous pass's gated mesh, one more forward each.
    turns: 1 (default), 2 or 4: each keyframe also refined turned by 180 degrees or by each quarter turn,
    each vertex moved along its ray to the median of the turns' depths (turns times the time)."""

    def __init__(
        self,
        path: str | PathLike[str] | None = None,
        device: Literal["auto", "cpu", "cuda"] = "auto",
        gate: Literal["per-vertex", "global", "off"] = "per-vertex",
        gate_tolerance: float | None = None,
        consensus: Literal["mirror", "half-turn", "off"] = "mirror",
        precision: Literal["auto", "f32", "bf16"] = "auto",
        passes: int | None = None,
        turns: int | None = None,
    ) -> None: ...
    @property
    def grid(self) -> int:
        """Grid vertices per side of the meshes this model refines."""
    @property
    def passes(self) -> int:
        """Refinement passes refine runs."""
    @property
    def turns(self) -> int:
        """Turns refine refines each keyframe at (1, 2 or 4)."""
    @property
    def backbone_precision(self) -> Literal["f32", "bf16"]:
        """The arithmetic the backbone runs in (what precision resolved to)."""
    def refine(self, rgb: U8, sparse: F64, camera: Camera, v: F64) -> F64:
        """rgb (H, W, 3) uint8, sparse (H, W) float64 metres or (N, 3) points (u, v, depth_m), V (grid**2, 3)
        float64 -> V (grid**2, 3) float64."""
    def refine_with_report(self, rgb: U8, sparse: F64, camera: Camera, v: F64) -> tuple[F64, dict[str, Any]]:
        """refine's V and what decided it, of the first pass: {"ungated": V the gate judged, "gate": {mode,
        points, sigma, cost_initial, cost_refined, allowance, fit_dof, global_weight, weights (grid**2,),
        mean_weight, local_vertices, summary}, "consensus": None or {weights (grid**2,), mean_weight,
        mean_disagreement_m, mean_move_m, summary}, "passes": [{kept, weights, consensus_kept, ungated}] per
        pass}; the first pass gives V0 + gate["weights"][:, None] * (ungated - V0) (V with passes=1), pass k
        V_k = V_(k-1) + weights[:, None] * (ungated - V_(k-1)), the last one V."""

class Map:
    """The global map: keyframe meshes fused into a tiled DSM with variance."""

    def __init__(
        self, resolution: float = 0.5, fusion: Literal["robust", "kalman"] = "robust", *, epsg: int | None = None, keep_merged_mesh: bool = True
    ) -> None: ...
    def insert(
        self, v: F64, f: U32, world_from_camera: F64, rgb: U8 | None = None, camera: Camera | None = None, key: int | None = None
    ) -> list[tuple[str, float]]:
        """V (n, 3) float64 camera frame, F (m, 3) uint32, world_from_camera (4, 4) float64 row-major,
        rgb (H, W, 3) uint8 with its camera; key: place in delivery order (default: frames so far)."""
    def dsm(self) -> tuple[F32, F32, tuple[float, float, float, float, float, float]]:
        """(height (H, W) float32 m, variance (H, W) float32 m^2, NaN = no data; GDAL geotransform)."""
    def write(self, out_dir: str | PathLike[str], preview: bool = False) -> list[Path]:
        """Writes the map's products (as `terramesh map`, without report.json); returns their paths."""
    def merge(self, other: Map) -> None:
        """Adds another robust map's keyframes (associative, commutative)."""
    def to_bytes(self) -> bytes:
        """The robust map's fusion state, canonical bytes."""
    @staticmethod
    def from_bytes(data: bytes) -> Map: ...
    @property
    def frames(self) -> int: ...
    @frames.setter
    def frames(self, frames: int) -> None:
        """The keyframe count the exports report (for a map assembled from tile blocks)."""
    @property
    def tile_count(self) -> int: ...
    def height_at(self, x: float, y: float) -> float | None: ...
    def gate_samples(self) -> bytes:
        """The frame gate's evidence in this map's tiles (disjoint blocks together: the whole map's)."""
    def gate_factors(self, parts: list[bytes]) -> dict[int, float]:
        """The frame factors that the gate samples of every tile block decide for the whole map."""
    def frame_factors(self) -> dict[int, float]: ...
    def pin_frame_factors(self, factors: dict[int, float]) -> None:
        """Estimates this map's tiles with the whole map's frame factors."""
    def retain_tiles(self, tiles: list[tuple[int, int]]) -> None: ...
    def tiles(self) -> list[tuple[int, int]]: ...
    def write_cog(self, out_dir: str | PathLike[str], *, cog: bool = False, merged_mesh: bool = True, preview: bool = False) -> list[Path]: ...

class KeyframeMapper:
    """`terramesh map`'s keyframe pipeline, keyframes given one at a time with their global key."""
    def __init__(
        self, method: str = "init", *, resolution: float | None = None, fusion: str = "robust", grid: int = 32,
        epsg: int | None = None, keep_merged_mesh: bool = True, refiner: Refiner | None = None,
    ) -> None: ...
    def resolution_for(self, sequence: str | PathLike[str], id: str, depth_scale: float, points: int = 1000, noisy: bool = True) -> float | None:
        """The resolution the map takes if this keyframe is the first fused; None if it would be skipped."""
    def add(self, sequence: str | PathLike[str], id: str, key: int, depth_scale: float, points: int = 1000, noisy: bool = True) -> str | None:
        """Reconstructs and fuses one keyframe; None when fused, else why it was skipped."""
    def refiner_decision(self) -> dict[str, Any] | None:
        """The refiner's decision for the keyframe the last `add` fused (kept, global_weight, sigma,
        allowance, consensus_kept, mean_offset_m); None after a skipped keyframe or without the refiner."""
    def take_map(self) -> Map | None: ...

def refiner_summary(decisions: list[tuple[str, dict[str, Any]]]) -> dict[str, Any] | None:
    """report.json's `refiner` of (name, `KeyframeMapper.refiner_decision()`) pairs: keyframes, mean_kept,
    min_kept, mostly_rejected, mean_offset_m, per_keyframe; None when there are none."""

class Sequence:
    """A sequence folder in the TerrainMesh layout."""

    def __init__(self, path: str | PathLike[str], depth_scale: float) -> None: ...
    @property
    def path(self) -> Path: ...
    @property
    def name(self) -> str: ...
    def ids(self) -> list[str]: ...
    def camera(self, id: str) -> Camera: ...
    def keyframe(self, id: str, points: int = 1000, noisy: bool = True) -> dict[str, object]:
        """camera, world_from_camera (4, 4) float64, rgb (H, W, 3) uint8, depth / sparse (H, W) float64 metres."""

class Dataset:
    """A dataset in the TerrainMesh layout (split/sequence/...)."""

    def __init__(self, root: str | PathLike[str], depth_scale: float) -> None: ...
    def splits(self) -> list[str]: ...
    def sequences(self, split: str) -> list[Sequence]: ...
