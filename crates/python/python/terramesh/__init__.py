"""TerraMesh: metric terrain meshes from aerial keyframes (Feng & Atanasov, ICRA 2021, made fast).

A thin skin over the Rust crates: NumPy arrays in and out (dtype and shape in every docstring and in the
type stubs), the GIL released in every heavy call, and every library error raised as one
``TerraMeshError`` carrying the library's own message. Each function runs the same Rust path as the
``terramesh`` command line tool.

    >>> import numpy as np, terramesh as tm
    >>> cam = tm.Camera(64.0, 64.0, 32.0, 32.0, 64, 64)
    >>> sparse = np.zeros((64, 64)); sparse[8::16, 8::16] = 50.0
    >>> V, F = tm.initialize(sparse, cam, grid=8)
    >>> V.shape, F.shape, V.dtype, F.dtype
    ((64, 3), (98, 3), dtype('float64'), dtype('uint32'))

Sparse depths may also be (N, 3) points (u, v, depth in metres) at sub-pixel positions, as a feature
tracker gives them (pixel (row i, col j) spans u in [j, j + 1), v in [i, i + 1)):

    >>> rows, cols = np.nonzero(sparse)
    >>> points = np.stack([cols + 0.5, rows + 0.5, sparse[rows, cols]], axis=1)
    >>> bool(np.array_equal(tm.initialize(points, cam, grid=8)[0], V))
    True
"""

from ._native import (
    Camera,
    Dataset,
    KeyframeMapper,
    Map,
    Refiner,
    Sequence,
    TerraMeshError,
    initialize,
    l2,
    l3,
    refiner_summary,
    render_depth,
    sd_tri,
)
from . import distributed  # noqa: E402  (imports ray only when called)

__all__ = [
    "Camera",
    "Dataset",
    "KeyframeMapper",
    "Map",
    "Refiner",
    "Sequence",
    "TerraMeshError",
    "initialize",
    "l2",
    "l3",
    "refiner_summary",
    "render_depth",
    "sd_tri",
]
