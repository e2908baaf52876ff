//! The `terramesh` Python package's native module (`terramesh._native`): a thin skin over the TerraMesh
//! crates, as polars and pydantic-core are. Types and logic live in Rust (`terramesh-pipeline` and the
//! crates it calls); this module converts NumPy arrays (dtype and shape in every docstring and in the
//! `.pyi` stubs), releases the GIL around every heavy call, and turns each library error into one
//! `terramesh.TerraMeshError` with the library's own message.
//!
//! It is not a second implementation of anything: every function calls the same Rust path as the
//! `terramesh` command, and the pytest suite (`tests/`) checks that they agree exactly. It is the only
//! crate that names pyo3.

use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use terramesh_data::{DepthImage, SparseDepthImage};
use terramesh_init::{DataUnits, SmoothnessNorm};
use terramesh_map::{ExportOptions, Fusion, MapConfig};
use terramesh_mesh::glam::{DMat4, DVec3};
use terramesh_mesh::io::RgbTexture;
use terramesh_mesh::{GridMesh, Pose, TriMesh};
use terramesh_pipeline::{DataLossKind, DeviceChoice, InitOptions, KeyframeOutcome, MapOptions, Mapper, Method, ModelSource, OpenedSequence, Reconstructor, SharedRefiner};

pyo3::create_exception!(
    _native,
    TerraMeshError,
    PyException,
    "Raised by every TerraMesh call that fails; the message is the Rust library's own."
);

/// One library error as the one Python exception.
fn err(e: impl std::fmt::Display) -> PyErr {
    TerraMeshError::new_err(e.to_string())
}

/// An (H, W) float64 array as a depth image of metres.
fn depth_image(depth: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<DepthImage> {
    let a = depth.as_array();
    let (h, w) = a.dim();
    let values = a.as_slice().map_or_else(|| a.iter().copied().collect(), <[f64]>::to_vec);
    DepthImage::new(w as u32, h as u32, values).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// The sparse depths an array holds: an (H, W) depth image of metres (0 = none; each measurement at its
/// pixel's centre), or an (N, 3) array of (u, v, depth_m) points at sub-pixel positions (pixel (row i,
/// col j) spans u in [j, j + 1), v in [i, i + 1): what a feature tracker gives). An array of the
/// camera's size is always the image; any other (N, 3) array the points.
fn sparse_measurements(sparse: &PyReadonlyArray2<'_, f64>, camera: &terramesh_mesh::Camera) -> PyResult<Vec<terramesh_init::DepthMeasurement>> {
    let a = sparse.as_array();
    let (rows, cols) = a.dim();
    if cols == 3 && (rows, cols) != (camera.height as usize, camera.width as usize) {
        return Ok(a.rows().into_iter().map(|r| terramesh_init::DepthMeasurement::new(r[0], r[1], r[2])).collect());
    }
    // Read straight from the array, without a full-size copy: a 12-megapixel array holds a few thousand depths.
    Ok(terramesh_pipeline::measurements(&SparseDepthImage::from_depths(cols as u32, rows as u32, a.iter().copied())))
}

/// An (n, 3) float64 array as vertices.
fn vertices(v: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<DVec3>> {
    let a = v.as_array();
    if a.ncols() != 3 {
        return Err(PyValueError::new_err(format!("V must have shape (n, 3), got {:?}", a.shape())));
    }
    Ok(a.rows().into_iter().map(|r| DVec3::new(r[0], r[1], r[2])).collect())
}

/// (n, 3) float64 vertices and (m, 3) uint32 faces as a mesh.
fn mesh(v: &PyReadonlyArray2<'_, f64>, f: &PyReadonlyArray2<'_, u32>) -> PyResult<TriMesh> {
    let fa = f.as_array();
    if fa.ncols() != 3 {
        return Err(PyValueError::new_err(format!("F must have shape (m, 3), got {:?}", fa.shape())));
    }
    let faces = fa.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
    TriMesh::new(vertices(v)?, faces).map_err(err)
}

type MeshArrays<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<u32>>);

/// A mesh as (V (n, 3) float64, F (m, 3) uint32).
fn mesh_arrays<'py>(py: Python<'py>, m: &TriMesh) -> MeshArrays<'py> {
    let v = Array2::from_shape_vec((m.vertices.len(), 3), m.vertices.iter().flat_map(|p| [p.x, p.y, p.z]).collect()).expect("n x 3");
    let f = Array2::from_shape_vec((m.faces.len(), 3), m.faces.iter().flatten().copied().collect()).expect("m x 3");
    (v.into_pyarray(py), f.into_pyarray(py))
}

/// A 4 x 4 row-major matrix as a pose.
fn pose(m: &PyReadonlyArray2<'_, f64>) -> PyResult<Pose> {
    let a = m.as_array();
    if a.dim() != (4, 4) {
        return Err(PyValueError::new_err(format!("world_from_camera must have shape (4, 4), got {:?}", a.shape())));
    }
    let row_major: Vec<f64> = a.iter().copied().collect();
    let cols = DMat4::from_cols_array(&row_major.try_into().expect("16 values")).transpose();
    Pose::from_matrix(cols).map_err(err)
}

/// An (H, W, 3) uint8 array as RGB pixels.
fn rgb_pixels(rgb: &PyReadonlyArray3<'_, u8>) -> PyResult<(u32, u32, Vec<[u8; 3]>)> {
    let a = rgb.as_array();
    let (h, w, c) = a.dim();
    if c != 3 {
        return Err(PyValueError::new_err(format!("rgb must have shape (H, W, 3), got {:?}", a.shape())));
    }
    let pixels = match a.as_slice() {
        Some(flat) => flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
        None => a.rows().into_iter().map(|p| [p[0], p[1], p[2]]).collect(),
    };
    Ok((w as u32, h as u32, pixels))
}

/// (height, variance, GDAL geotransform) of [`PyMap::dsm`].
type DsmArrays<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>, (f64, f64, f64, f64, f64, f64));

/// A pinhole camera: focal lengths and principal point in pixels, image size; pixel (row i, col j) has
/// its centre at (u, v) = (j + 0.5, i + 0.5), u = cx + fx x / z, v = cy + fy y / z (x right, y down,
/// z forward).
#[pyclass(name = "Camera", module = "terramesh._native", frozen, eq)]
#[derive(Clone, Copy, PartialEq)]
struct PyCamera {
    inner: terramesh_mesh::Camera,
}

#[pymethods]
impl PyCamera {
    #[new]
    fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> PyResult<Self> {
        Ok(Self { inner: terramesh_mesh::Camera::new(fx, fy, cx, cy, width, height).map_err(err)? })
    }

    /// Focal length along x, pixels.
    #[getter]
    fn fx(&self) -> f64 {
        self.inner.fx
    }
    /// Focal length along y, pixels.
    #[getter]
    fn fy(&self) -> f64 {
        self.inner.fy
    }
    /// Principal point x, pixels.
    #[getter]
    fn cx(&self) -> f64 {
        self.inner.cx
    }
    /// Principal point y, pixels.
    #[getter]
    fn cy(&self) -> f64 {
        self.inner.cy
    }
    /// Image width, pixels.
    #[getter]
    fn width(&self) -> u32 {
        self.inner.width
    }
    /// Image height, pixels.
    #[getter]
    fn height(&self) -> u32 {
        self.inner.height
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!("Camera(fx={}, fy={}, cx={}, cy={}, width={}, height={})", c.fx, c.fy, c.cx, c.cy, c.width, c.height)
    }
}

fn parse<T>(name: &str, value: Option<&str>, choices: &[(&str, T)]) -> PyResult<Option<T>>
where
    T: Copy,
{
    let Some(v) = value else { return Ok(None) };
    choices.iter().find(|(n, _)| *n == v).map(|(_, t)| Some(*t)).ok_or_else(|| {
        let names: Vec<_> = choices.iter().map(|(n, _)| *n).collect();
        PyValueError::new_err(format!("{name} must be one of {}, got {v:?}", names.join(", ")))
    })
}

/// The keyframe reconstruction of `method` on the measurements of `sparse`, as `terramesh reconstruct`.
fn reconstruct(py: Python<'_>, method: Method, options: InitOptions, sparse: &PyReadonlyArray2<'_, f64>, camera: &PyCamera) -> PyResult<TriMesh> {
    let camera = camera.inner;
    let measurements = sparse_measurements(sparse, &camera)?;
    py.detach(move || {
        let mut r = Reconstructor::new(method, &options, camera, None)?;
        r.reconstruct_keyframe(&measurements, None).map(|r| r.mesh)
    })
    .map_err(err)
}

/// The fast initialiser (`terramesh reconstruct --method init`, or an `init-*` preset with `method`).
///
/// sparse: (H, W) float64, metres, 0 = no measurement (the camera's size), or (N, 3) float64 points
/// (u, v, depth_m) at sub-pixel positions, pixel (row i, col j) spanning u in [j, j + 1), v in [i, i + 1);
/// camera: its Camera.
/// Returns V (n, 3) float64 in the camera frame (n = grid * grid) and F (m, 3) uint32.
#[pyfunction]
#[pyo3(signature = (sparse, camera, grid=32, *, method="init", data_loss=None, smoothness=None, w_laplacian=None, irls_iterations=None, huber_k=None, huber_k_behind=None, units=None))]
#[allow(clippy::too_many_arguments)]
fn initialize<'py>(
    py: Python<'py>,
    sparse: PyReadonlyArray2<'py, f64>,
    camera: &PyCamera,
    grid: usize,
    method: &str,
    data_loss: Option<&str>,
    smoothness: Option<&str>,
    w_laplacian: Option<f64>,
    irls_iterations: Option<usize>,
    huber_k: Option<f64>,
    huber_k_behind: Option<f64>,
    units: Option<&str>,
) -> PyResult<MeshArrays<'py>> {
    let method = match method {
        "init" => Method::Init,
        "init-ls" => Method::InitLs,
        "init-original" => Method::InitOriginal,
        "init-huber" => Method::InitHuber,
        m => return Err(PyValueError::new_err(format!("method must be one of init, init-ls, init-original, init-huber, got {m:?}"))),
    };
    let options = InitOptions {
        grid,
        data_loss: parse("data_loss", data_loss, &[("l1", DataLossKind::L1), ("huber", DataLossKind::Huber), ("skewed-huber", DataLossKind::SkewedHuber), ("squared", DataLossKind::Squared)])?,
        smoothness: parse("smoothness", smoothness, &[("squared", SmoothnessNorm::Squared), ("l21", SmoothnessNorm::L21)])?,
        w_laplacian,
        irls_iterations,
        huber_k,
        huber_k_behind,
        units: parse("units", units, &[("inverse-depth", DataUnits::InverseDepth), ("depth", DataUnits::Depth)])?,
    };
    let m = reconstruct(py, method, options, &sparse, camera)?;
    Ok(mesh_arrays(py, &m))
}

/// The paper's SD-tri baseline (`terramesh reconstruct --method sdtri`): Delaunay triangulation of the
/// sparse pixels lifted with their depths.
///
/// sparse: (H, W) float64, metres, 0 = no measurement, or (N, 3) points (u, v, depth_m) as for
/// `initialize`. Returns V (n, 3) float64 (camera frame), F (m, 3) uint32.
#[pyfunction]
fn sd_tri<'py>(py: Python<'py>, sparse: PyReadonlyArray2<'py, f64>, camera: &PyCamera) -> PyResult<MeshArrays<'py>> {
    let m = reconstruct(py, Method::Sdtri, InitOptions::default(), &sparse, camera)?;
    Ok(mesh_arrays(py, &m))
}

/// The depth image of a camera-frame mesh: (H, W) float64 camera z in metres, 0.0 where nothing is hit.
///
/// V: (n, 3) float64; F: (m, 3) uint32.
#[pyfunction]
#[pyo3(name = "render_depth")]
fn render_depth_py<'py>(py: Python<'py>, v: PyReadonlyArray2<'py, f64>, f: PyReadonlyArray2<'py, u32>, camera: &PyCamera) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = mesh(&v, &f)?;
    let camera = camera.inner;
    let depth = py.detach(move || terramesh_render::render_depth(&m, &camera)).map_err(err)?;
    Ok(Array2::from_shape_vec((camera.height as usize, camera.width as usize), depth).expect("H x W").into_pyarray(py))
}

/// l2 of DESIGN.md (paper eq. (2)): mean |rendered depth - depth| over pixels valid in both, metres, and
/// the coverage (pixels valid in both / pixels valid in depth), as `terramesh eval`.
///
/// V: (n, 3) float64; F: (m, 3) uint32; depth: (H, W) float64 metres, 0 = invalid. Returns (l2, coverage).
#[pyfunction]
fn l2(py: Python<'_>, v: PyReadonlyArray2<'_, f64>, f: PyReadonlyArray2<'_, u32>, camera: &PyCamera, depth: PyReadonlyArray2<'_, f64>) -> PyResult<(f64, f64)> {
    let m = mesh(&v, &f)?;
    let depth = depth_image(&depth, "depth")?;
    let camera = camera.inner;
    let out = py.detach(move || terramesh_loss::l2(&m, &camera, &depth.depth_m)).map_err(err)?;
    Ok((out.value, out.coverage))
}

/// l3 of DESIGN.md (paper eq. (3)): the symmetric mean Euclidean chamfer distance between `samples`
/// area-uniform points of the mesh and of the pseudo-ground-truth mesh of `depth`, metres, as
/// `terramesh eval` (seed 1 by default).
///
/// V: (n, 3) float64; F: (m, 3) uint32; depth: (H, W) float64 metres, 0 = invalid.
#[pyfunction]
#[pyo3(signature = (v, f, camera, depth, samples=10_000, seed=1))]
fn l3(py: Python<'_>, v: PyReadonlyArray2<'_, f64>, f: PyReadonlyArray2<'_, u32>, camera: &PyCamera, depth: PyReadonlyArray2<'_, f64>, samples: usize, seed: u64) -> PyResult<f64> {
    let m = mesh(&v, &f)?;
    let depth = depth_image(&depth, "depth")?;
    let camera = camera.inner;
    py.detach(move || {
        let cloud = terramesh_loss::PointCloud::from_depth(&depth.depth_m, &camera, &terramesh_loss::PseudoGtOptions { stride: 1, samples, seed })?;
        terramesh_loss::l3(&m, &cloud, &terramesh_loss::L3Options { samples, seed }).map(|o| o.value)
    })
    .map_err(err)
}

/// The learned refiner (paper Sec. V-B). `path`: a checkpoint (`NAME.safetensors` beside `NAME.json`, or
/// their stem); default: $TERRAMESH_MODEL, else the model bundled with TerraMesh. `device`: "auto"
/// (CUDA when available), "cpu" or "cuda". `gate`, `gate_tolerance`: the do-no-harm gate, as
/// `terramesh reconstruct --gate`; `consensus`: "mirror" (each keyframe also refined mirrored left-right,
/// offsets kept where the two runs agree; about twice the time), "half-turn" (the second run turned by 180
/// degrees instead) or "off", as `--consensus`; `precision`:
/// "auto" (the backbone in bfloat16 on a CPU with native bfloat16, else f32), "f32" or "bf16", as
/// `--precision`; `passes` as `--passes`; `turns`: 1, 2 or 4, as `--turns` (each keyframe also refined
/// turned, the median depth per vertex; that many times the time).
#[pyclass(name = "Refiner", module = "terramesh._native", frozen)]
struct PyRefiner {
    inner: SharedRefiner,
}

#[pymethods]
impl PyRefiner {
    #[new]
    #[pyo3(signature = (path=None, device="auto", gate="per-vertex", gate_tolerance=None, consensus="mirror", precision="auto", passes=None, turns=None))]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments, one each
    fn new(
        py: Python<'_>,
        path: Option<PathBuf>,
        device: &str,
        gate: &str,
        gate_tolerance: Option<f64>,
        consensus: &str,
        precision: &str,
        passes: Option<usize>,
        turns: Option<usize>,
    ) -> PyResult<Self> {
        let device = parse("device", Some(device), &[("auto", DeviceChoice::Auto), ("cpu", DeviceChoice::Cpu), ("cuda", DeviceChoice::Cuda)])?.expect("given");
        let gate = gate.parse::<terramesh_refine::GateMode>().map_err(|e| PyValueError::new_err(e.to_string()))?;
        let consensus = consensus.parse::<terramesh_refine::ConsensusMode>().map_err(|e| PyValueError::new_err(e.to_string()))?;
        let precision = precision.parse::<terramesh_refine::ComputePrecision>().map_err(|e| PyValueError::new_err(e.to_string()))?;
        let source = ModelSource { path, device, gate, gate_tolerance, consensus, precision, passes, turns };
        Ok(Self { inner: py.detach(move || source.load()).map_err(err)? })
    }

    /// Grid vertices per side of the meshes this model refines (its initialiser's grid).
    #[getter]
    fn grid(&self) -> usize {
        self.inner.config().grid
    }

    /// Refinement passes `refine` runs (`passes` of the constructor; default 2 with a consensus (mirror or half turn),
    /// 1 with it off).
    #[getter]
    fn passes(&self) -> usize {
        self.inner.lock().passes()
    }

    /// Turns `refine` refines each keyframe at (`turns` of the constructor: 1, 2 or 4; default 1).
    #[getter]
    fn turns(&self) -> usize {
        self.inner.lock().turns()
    }

    /// The arithmetic the backbone runs in: "f32" or "bf16" (what `precision` resolved to).
    #[getter]
    fn backbone_precision(&self) -> &'static str {
        self.inner.backbone_precision()
    }

    /// Refines an initial grid mesh (`initialize(sparse, camera, grid=refiner.grid)`'s V), as
    /// `terramesh reconstruct --method refine` does after its initialiser, behind the model's do-no-harm
    /// gate (`gate` of the constructor: "per-vertex", "global" or "off").
    ///
    /// rgb: (H, W, 3) uint8; sparse: (H, W) float64 metres, 0 = none, or (N, 3) points (u, v, depth_m)
    /// as for `initialize` (their pixels are the distance transform's mask); V: (grid * grid, 3) float64
    /// camera frame. Returns V (grid * grid, 3) float64.
    fn refine<'py>(&self, py: Python<'py>, rgb: PyReadonlyArray3<'py, u8>, sparse: PyReadonlyArray2<'py, f64>, camera: &PyCamera, v: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let out = self.gated(py, &rgb, &sparse, camera, &v)?;
        Ok(mesh_arrays(py, &out.mesh).0)
    }

    /// `refine`, and what decided the mesh: returns (V, report), V as `refine`'s and
    /// report a dict of the first pass (from the initial mesh V0): "ungated" (the mesh the gate judged:
    /// the mirror consensus', else the refiner's own, V (grid * grid, 3)); "gate": mode, points (sparse
    /// depths scored), sigma (the noise scale, relative inverse depth), cost_initial / cost_refined (mean
    /// capped Huber cost per sparse depth), allowance (for the initial fit's advantage), fit_dof (its
    /// effective number of parameters), global_weight (the keyframe's decision), weights ((grid * grid,)
    /// float64: each vertex's kept share of its offset, so the first pass gives V0 + weights (ungated -
    /// V0): V itself with passes=1), mean_weight, local_vertices, summary (the line `terramesh
    /// reconstruct` prints); "consensus" (None with consensus="off"): weights ((grid * grid,)),
    /// mean_weight, mean_disagreement_m, mean_move_m, summary; "passes": one dict per pass, first to last,
    /// with "kept" (the gate's mean weight of that pass's offsets), "weights" (that pass's per-vertex
    /// weights), "consensus_kept" (None with the consensus off) and "ungated" (V of the mesh that pass's
    /// gate judged): pass k gives V_k = V_(k-1) + weights (ungated - V_(k-1)), the last V_k is V. On
    /// real data, the first pass's mean_weight says how much of the refiner the sparse depths let through.
    fn refine_with_report<'py>(
        &self,
        py: Python<'py>,
        rgb: PyReadonlyArray3<'py, u8>,
        sparse: PyReadonlyArray2<'py, f64>,
        camera: &PyCamera,
        v: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, pyo3::types::PyDict>)> {
        let out = self.gated(py, &rgb, &sparse, camera, &v)?;
        let report = pyo3::types::PyDict::new(py);
        let judged = terramesh_refine::consensus::judged(&out.refined, out.consensus.as_ref());
        report.set_item("ungated", mesh_arrays(py, judged).0)?;
        let g = &out.report;
        let gate = pyo3::types::PyDict::new(py);
        gate.set_item("mode", g.mode.name())?;
        gate.set_item("points", g.points)?;
        gate.set_item("sigma", g.sigma)?;
        gate.set_item("cost_initial", g.cost_initial)?;
        gate.set_item("cost_refined", g.cost_refined)?;
        gate.set_item("allowance", g.allowance)?;
        gate.set_item("fit_dof", g.fit_dof)?;
        gate.set_item("global_weight", g.global_weight)?;
        gate.set_item("weights", g.weights.clone().into_pyarray(py))?;
        gate.set_item("mean_weight", g.mean_weight())?;
        gate.set_item("local_vertices", g.local_vertices)?;
        gate.set_item("summary", g.summary())?;
        report.set_item("gate", gate)?;
        match &out.consensus {
            Some(c) => {
                let d = pyo3::types::PyDict::new(py);
                d.set_item("weights", c.report.weights.clone().into_pyarray(py))?;
                d.set_item("mean_weight", c.report.mean_weight())?;
                d.set_item("mean_disagreement_m", c.report.mean_disagreement_m)?;
                d.set_item("mean_move_m", c.report.mean_move_m)?;
                d.set_item("summary", c.report.summary())?;
                report.set_item("consensus", d)?;
            }
            None => report.set_item("consensus", py.None())?,
        }
        let passes = pyo3::types::PyList::empty(py);
        let first = (&out.report, out.consensus.as_ref(), &out.refined);
        for (gate, consensus, refined) in std::iter::once(first).chain(out.later.iter().map(|p| (&p.report, p.consensus.as_ref(), &p.refined))) {
            let d = pyo3::types::PyDict::new(py);
            d.set_item("kept", gate.mean_weight())?;
            d.set_item("weights", gate.weights.clone().into_pyarray(py))?;
            d.set_item("consensus_kept", consensus.map(|c| c.report.mean_weight()))?;
            d.set_item("ungated", mesh_arrays(py, terramesh_refine::consensus::judged(refined, consensus)).0)?;
            passes.append(d)?;
        }
        report.set_item("passes", passes)?;
        Ok((mesh_arrays(py, &out.mesh).0, report))
    }
}

impl PyRefiner {
    /// The checked inputs of `refine` through the refiner, its consensus and its gate.
    fn gated(
        &self,
        py: Python<'_>,
        rgb: &PyReadonlyArray3<'_, u8>,
        sparse: &PyReadonlyArray2<'_, f64>,
        camera: &PyCamera,
        v: &PyReadonlyArray2<'_, f64>,
    ) -> PyResult<terramesh_refine::Gated> {
        let (w, h, rgb) = rgb_pixels(rgb)?;
        let camera = camera.inner;
        if (w, h) != (camera.width, camera.height) {
            return Err(PyValueError::new_err(format!("rgb is {w} x {h} but the camera is {} x {}", camera.width, camera.height)));
        }
        let measurements = sparse_measurements(sparse, &camera)?;
        let verts = vertices(v)?;
        let grid = self.inner.config().grid;
        if verts.len() != grid * grid {
            return Err(PyValueError::new_err(format!("V has {} vertices but this model refines {grid} x {grid} grids", verts.len())));
        }
        let refiner = self.inner.clone();
        py.detach(move || -> terramesh_pipeline::Result<terramesh_refine::Gated> {
            let faces = GridMesh::new(grid, camera.width, camera.height).map_err(terramesh_pipeline::PipelineError::from)?.faces().to_vec();
            let initial = TriMesh::new(verts, faces)?;
            let mask = terramesh_pipeline::measurement_mask(&measurements, &camera);
            let input = terramesh_refine::RefineInput { camera: &camera, rgb: &rgb, initial: &initial, sparse_mask: &mask, sparse: &measurements };
            refiner.refine_gated(&input)
        })
        .map_err(err)
    }
}

/// The global map (`terramesh map`'s): keyframe meshes fused into a tiled height grid (DSM) with
/// variance. `fusion`: "robust" (ours; mergeable, see `merge`) or "kalman" (the reference filter).
#[pyclass(name = "Map", module = "terramesh._native")]
struct PyMap {
    inner: terramesh_map::Map,
}

#[pymethods]
impl PyMap {
    #[new]
    #[pyo3(signature = (resolution=0.5, fusion="robust", *, epsg=None, keep_merged_mesh=true))]
    fn new(resolution: f64, fusion: &str, epsg: Option<u16>, keep_merged_mesh: bool) -> PyResult<Self> {
        let fusion = parse("fusion", Some(fusion), &[("robust", Fusion::Robust), ("kalman", Fusion::Kalman)])?.expect("given");
        let config = MapConfig { resolution_m: resolution, fusion, epsg, keep_merged_mesh, ..MapConfig::default() };
        Ok(Self { inner: terramesh_map::Map::new(config).map_err(err)? })
    }

    /// Fuses one keyframe mesh (camera frame) with its pose. V: (n, 3) float64; F: (m, 3) uint32;
    /// world_from_camera: (4, 4) float64, row-major [R t; 0 1]; rgb: (H, W, 3) uint8 with `camera` (then
    /// cells get colours and the image position weights the views). `key`: the keyframe's place in delivery
    /// order (default: the number fused so far), unique per map. Returns the insert's statistics as a dict.
    #[pyo3(signature = (v, f, world_from_camera, rgb=None, camera=None, key=None))]
    #[allow(clippy::too_many_arguments)]
    fn insert(
        &mut self,
        py: Python<'_>,
        v: PyReadonlyArray2<'_, f64>,
        f: PyReadonlyArray2<'_, u32>,
        world_from_camera: PyReadonlyArray2<'_, f64>,
        rgb: Option<PyReadonlyArray3<'_, u8>>,
        camera: Option<&PyCamera>,
        key: Option<u32>,
    ) -> PyResult<Vec<(&'static str, f64)>> {
        let m = mesh(&v, &f)?;
        let pose = pose(&world_from_camera)?;
        let view = match (rgb, camera) {
            (Some(rgb), Some(camera)) => {
                let (w, h, px) = rgb_pixels(&rgb)?;
                Some((camera.inner, RgbTexture::new(w, h, px.into_iter().flatten().collect()).map_err(err)?))
            }
            (None, None) => None,
            _ => return Err(PyValueError::new_err("rgb and camera go together: give both or neither")),
        };
        let key = match key {
            Some(k) => k,
            None => u32::try_from(self.inner.frames()).map_err(|_| err("too many keyframes"))?,
        };
        let map = &mut self.inner;
        let s = py.detach(move || map.insert_keyed(key, &m, &pose, view.as_ref().map(|(c, i)| (c, i)))).map_err(err)?;
        Ok(vec![
            ("cells_measured", s.cells_measured as f64),
            ("cells_accepted", s.cells_accepted as f64),
            ("cells_rejected", s.cells_rejected as f64),
            ("new_tiles", s.new_tiles as f64),
        ])
    }

    /// The DSM: (height (H, W) float32 metres, variance (H, W) float32 m^2, both NaN where no data, and
    /// the GDAL geotransform (origin_x, resolution, 0, origin_y, 0, -resolution); row 0 is north).
    fn dsm<'py>(&self, py: Python<'py>) -> PyResult<DsmArrays<'py>> {
        let map = &self.inner;
        let d = py.detach(move || map.dsm()).map_err(err)?;
        let shape = (d.height as usize, d.width as usize);
        let geo = (d.min_x, d.resolution_m, 0.0, d.max_y, 0.0, -d.resolution_m);
        Ok((Array2::from_shape_vec(shape, d.heights).expect("H x W").into_pyarray(py), Array2::from_shape_vec(shape, d.variance).expect("H x W").into_pyarray(py), geo))
    }

    /// Writes every product of `terramesh map` but report.json (dsm.tif, variance.tif, dsm.json, terrain
    /// GLB, orthophoto, merged mesh when kept, hillshade with `preview`) into `out_dir`; returns the paths.
    #[pyo3(signature = (out_dir, preview=false))]
    fn write(&self, py: Python<'_>, out_dir: PathBuf, preview: bool) -> PyResult<Vec<PathBuf>> {
        let map = &self.inner;
        let options = ExportOptions { preview, merged_mesh: map.config().keep_merged_mesh, cog: false };
        py.detach(move || {
            std::fs::create_dir_all(&out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
            terramesh_map::write_outputs(map, &out_dir, &options, &terramesh_map::NoProgress).map(|r| r.files).map_err(|e| e.to_string())
        })
        .map_err(err)
    }

    /// Adds the keyframes of `other` (same configuration, other keys); robust maps only. Merging is
    /// associative and commutative: any partition of the keyframes, merged in any order, gives the map
    /// of all of them.
    fn merge(&mut self, py: Python<'_>, other: &PyMap) -> PyResult<()> {
        let (map, other) = (&mut self.inner, &other.inner);
        py.detach(move || map.merge(other)).map_err(err)
    }

    /// The fusion state as bytes (robust maps; canonical, so equal maps give equal bytes).
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let map = &self.inner;
        let b = py.detach(move || map.to_bytes()).map_err(err)?;
        Ok(PyBytes::new(py, &b))
    }

    /// A map read back from `to_bytes`.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: Vec<u8>) -> PyResult<Self> {
        Ok(Self { inner: py.detach(move || terramesh_map::Map::from_bytes(&data)).map_err(err)? })
    }

    /// The frame gate's evidence in this map's tiles, as bytes (see `gate_factors`): the samples of
    /// disjoint tile blocks together are the samples of the whole map.
    fn gate_samples<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let map = &self.inner;
        let b = py.detach(move || map.gate_samples().to_bytes());
        PyBytes::new(py, &b)
    }

    /// The frame factors (key -> factor, for the keyframes judged wrong) that the `gate_samples` of
    /// every tile block of a map, `parts`, decide for the whole map (with this map's parameters).
    fn gate_factors(&self, py: Python<'_>, parts: Vec<Vec<u8>>) -> PyResult<std::collections::BTreeMap<u32, f64>> {
        let params = self.inner.config().params;
        py.detach(move || {
            let mut all = terramesh_map::GateSamples::default();
            for p in &parts {
                all.merge(&terramesh_map::GateSamples::from_bytes(p)?);
            }
            Ok::<_, terramesh_map::MapError>(all.factors(&params))
        })
        .map_err(err)
    }

    /// The frame factors this map uses (its own, or the pinned ones).
    fn frame_factors(&self, py: Python<'_>) -> std::collections::BTreeMap<u32, f64> {
        let map = &self.inner;
        py.detach(move || map.frame_factors())
    }

    /// Estimates this map's tiles with the whole map's frame factors (from `gate_factors`), so a map
    /// holding some tile blocks of a larger one writes them as the larger one would.
    fn pin_frame_factors(&mut self, factors: std::collections::BTreeMap<u32, f64>) {
        self.inner.pin_frame_factors(factors);
    }

    /// Keeps only the tiles (tx, ty) in `tiles` (each 64 x 64 cells).
    fn retain_tiles(&mut self, tiles: Vec<(i64, i64)>) {
        let keep: std::collections::HashSet<(i64, i64)> = tiles.into_iter().collect();
        self.inner.retain_tiles(|at| keep.contains(&at));
    }

    /// The allocated tiles (tx, ty), sorted.
    fn tiles(&self) -> Vec<(i64, i64)> {
        self.inner.tiles()
    }

    /// Writes the DSM products as `write` does, the DSM and variance as cloud-optimised GeoTIFFs when `cog`,
    /// without the terrain mesh's merged keyframes when `merged_mesh` is false.
    #[pyo3(signature = (out_dir, *, cog=false, merged_mesh=true, preview=false))]
    fn write_cog(&self, py: Python<'_>, out_dir: PathBuf, cog: bool, merged_mesh: bool, preview: bool) -> PyResult<Vec<PathBuf>> {
        let map = &self.inner;
        let options = ExportOptions { preview, merged_mesh: merged_mesh && map.config().keep_merged_mesh, cog };
        py.detach(move || {
            std::fs::create_dir_all(&out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
            terramesh_map::write_outputs(map, &out_dir, &options, &terramesh_map::NoProgress).map(|r| r.files).map_err(|e| e.to_string())
        })
        .map_err(err)
    }

    /// The keyframe count the exports report (`dsm.json`'s frames); settable for a map assembled from
    /// tile blocks, which counts a keyframe once per block.
    #[setter]
    fn set_frames(&mut self, frames: usize) {
        self.inner.set_frames(frames);
    }

    /// Keyframes fused.
    #[getter]
    fn frames(&self) -> usize {
        self.inner.frames()
    }

    /// Tiles allocated (64 x 64 cells each).
    #[getter]
    fn tile_count(&self) -> usize {
        self.inner.tile_count()
    }

    /// The fused height at world (x, y), or None where nothing was seen.
    fn height_at(&self, py: Python<'_>, x: f64, y: f64) -> Option<f64> {
        let map = &self.inner;
        py.detach(move || map.height_at(x, y))
    }
}

/// `terramesh map`'s keyframe pipeline (reconstruct, fuse) for keyframes given one at a time with their
/// global key (delivery order over every sequence of the map, skipped keyframes included): the map of
/// some keyframes, mergeable with the maps of the others. `method`: init, init-ls, init-original,
/// init-huber, sd-tri, refine (needs `refiner`); `resolution`: metres, or None for the default of the
/// first fused keyframe (see `resolution_for`).
#[pyclass(name = "KeyframeMapper", module = "terramesh._native")]
struct PyKeyframeMapper {
    inner: Option<Mapper>,
    options: MapOptions,
    refiner: Option<SharedRefiner>,
    seq: Option<(PathBuf, f64, usize, bool, OpenedSequence)>,
}

impl PyKeyframeMapper {
    fn keyframe(&mut self, path: PathBuf, id: &str, depth_scale: f64, points: usize, noisy: bool) -> Result<terramesh_pipeline::Keyframe, terramesh_pipeline::PipelineError> {
        let same = self.seq.as_ref().is_some_and(|(p, d, n, z, _)| *p == path && *d == depth_scale && *n == points && *z == noisy);
        if !same {
            let opened = OpenedSequence::open(&path, depth_scale, points, noisy)?;
            self.seq = Some((path, depth_scale, points, noisy, opened));
        }
        self.seq.as_ref().expect("opened above").4.keyframe(id)
    }
}

#[pymethods]
impl PyKeyframeMapper {
    #[new]
    #[pyo3(signature = (method="init", *, resolution=None, fusion="robust", grid=32, epsg=None, keep_merged_mesh=true, refiner=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(method: &str, resolution: Option<f64>, fusion: &str, grid: usize, epsg: Option<u16>, keep_merged_mesh: bool, refiner: Option<&PyRefiner>) -> PyResult<Self> {
        let method: Method = method.parse().map_err(|e: String| PyValueError::new_err(e))?;
        let fusion = parse("fusion", Some(fusion), &[("robust", Fusion::Robust), ("kalman", Fusion::Kalman)])?.expect("given");
        let options = MapOptions {
            method,
            init: InitOptions { grid, ..InitOptions::default() },
            resolution_m: resolution,
            fusion,
            epsg,
            crs_origin_m: [0.0, 0.0],
            alignment_rms_m: None,
            keep_merged_mesh,
        };
        let refiner = refiner.map(|r| r.inner.clone());
        Ok(Self { inner: Some(Mapper::new(options.clone(), refiner.clone())), options, refiner, seq: None })
    }

    /// The resolution this mapper's map takes if keyframe `id` of `sequence` is the first one fused;
    /// None when that keyframe would be skipped.
    #[pyo3(signature = (sequence, id, depth_scale, points=1000, noisy=true))]
    fn resolution_for(&mut self, py: Python<'_>, sequence: PathBuf, id: &str, depth_scale: f64, points: usize, noisy: bool) -> PyResult<Option<f64>> {
        let kf = py.detach(|| self.keyframe(sequence, id, depth_scale, points, noisy)).map_err(err)?;
        Ok(terramesh_pipeline::resolution_for(&self.options, &kf))
    }

    /// Reconstructs keyframe `id` of `sequence` and fuses it with `key`. Returns None when fused, or
    /// the message saying why it was skipped.
    #[pyo3(signature = (sequence, id, key, depth_scale, points=1000, noisy=true))]
    #[allow(clippy::too_many_arguments)]
    fn add(&mut self, py: Python<'_>, sequence: PathBuf, id: &str, key: u32, depth_scale: f64, points: usize, noisy: bool) -> PyResult<Option<String>> {
        py.detach(|| {
            let kf = self.keyframe(sequence, id, depth_scale, points, noisy)?;
            let mapper = self.inner.as_mut().ok_or(terramesh_pipeline::PipelineError::NothingToMap { dir: PathBuf::from("(map taken)") })?;
            mapper.add_keyed(key, &kf)
        })
        .map(|o| match o {
            KeyframeOutcome::Fused(_) => None,
            KeyframeOutcome::Skipped(m) => Some(m),
        })
        .map_err(err)
    }

    /// What the refiner's mirror consensus and do-no-harm gate decided for the keyframe the last `add`
    /// fused: a dict (kept, global_weight, sigma, allowance, consensus_kept, mean_offset_m, as in
    /// `terramesh map`'s report.json), None after a skipped keyframe and unless the method is "refine".
    fn refiner_decision<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, pyo3::types::PyDict>>> {
        self.inner.as_ref().and_then(Mapper::last_refiner_decision).map(|d| decision_dict(py, &d)).transpose()
    }

    /// The map of the keyframes fused so far (None when none was); the mapper starts a new one after.
    fn take_map(&mut self) -> Option<PyMap> {
        let old = self.inner.replace(Mapper::new(self.options.clone(), self.refiner.clone()))?;
        old.into_map().map(|inner| PyMap { inner })
    }
}

/// One keyframe's refiner decision as the dict `KeyframeMapper.refiner_decision` returns.
fn decision_dict<'py>(py: Python<'py>, d: &terramesh_pipeline::RefinerDecision) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let out = pyo3::types::PyDict::new(py);
    out.set_item("kept", d.kept)?;
    out.set_item("global_weight", d.global_weight)?;
    out.set_item("sigma", d.sigma)?;
    out.set_item("allowance", d.allowance)?;
    out.set_item("consensus_kept", d.consensus_kept)?;
    out.set_item("mean_offset_m", d.mean_offset_m)?;
    out.set_item("passes", d.passes)?;
    out.set_item("kept_last", d.kept_last)?;
    Ok(out)
}

/// The decision a `decision_dict` holds (every key required but `passes` and `kept_last`, which a
/// one-pass decision may leave out: 1 and None).
fn decision_of(d: &Bound<'_, pyo3::types::PyDict>) -> PyResult<terramesh_pipeline::RefinerDecision> {
    let get = |key: &str| -> PyResult<Bound<'_, PyAny>> {
        d.get_item(key)?.ok_or_else(|| PyValueError::new_err(format!("a refiner decision needs `{key}`")))
    };
    let kept: f64 = get("kept")?.extract()?;
    Ok(terramesh_pipeline::RefinerDecision {
        kept,
        passes: d.get_item("passes")?.map(|p| p.extract()).transpose()?.unwrap_or(1),
        kept_last: d.get_item("kept_last")?.map(|p| p.extract()).transpose()?.flatten(),
        global_weight: get("global_weight")?.extract()?,
        sigma: get("sigma")?.extract()?,
        allowance: get("allowance")?.extract()?,
        consensus_kept: get("consensus_kept")?.extract()?,
        mean_offset_m: get("mean_offset_m")?.extract()?,
    })
}

/// The summary of a map's refiner decisions, `terramesh map`'s report.json `refiner`: keyframes,
/// mean_kept, min_kept, mostly_rejected (names of the keyframes the gate kept under half of),
/// mean_offset_m and per_keyframe (each decision with its "id"). decisions: (name, the dict
/// `KeyframeMapper.refiner_decision` returned) in map order. None when there are none.
#[pyfunction]
fn refiner_summary<'py>(py: Python<'py>, decisions: Vec<(String, Bound<'py, pyo3::types::PyDict>)>) -> PyResult<Option<Bound<'py, pyo3::types::PyDict>>> {
    let decisions = decisions.iter().map(|(id, d)| Ok((id.clone(), decision_of(d)?))).collect::<PyResult<Vec<_>>>()?;
    let Some(s) = terramesh_pipeline::RefinerSummary::of(decisions) else {
        return Ok(None);
    };
    let out = pyo3::types::PyDict::new(py);
    out.set_item("keyframes", s.keyframes)?;
    out.set_item("mean_kept", s.mean_kept)?;
    out.set_item("min_kept", s.min_kept)?;
    out.set_item("mostly_rejected", s.mostly_rejected)?;
    out.set_item("mean_offset_m", s.mean_offset_m)?;
    let per = s
        .per_keyframe
        .iter()
        .map(|k| {
            let d = decision_dict(py, &k.decision)?;
            d.set_item("id", &k.id)?;
            Ok(d)
        })
        .collect::<PyResult<Vec<_>>>()?;
    out.set_item("per_keyframe", per)?;
    Ok(Some(out))
}

/// A sequence folder in the TerrainMesh layout (`Cams/`, `Images/`, `Depths/`, `Pcds_N/` ...), depth
/// PNGs in metres = value / depth_scale.
#[pyclass(name = "Sequence", module = "terramesh._native", frozen)]
struct PySequence {
    inner: terramesh_data::Sequence,
}

#[pymethods]
impl PySequence {
    #[new]
    fn new(path: PathBuf, depth_scale: f64) -> PyResult<Self> {
        Ok(Self { inner: terramesh_data::Sequence::open(&path, depth_scale).map_err(err)? })
    }

    /// The sequence's folder.
    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.dir().to_path_buf()
    }

    /// Its name (the folder's).
    #[getter]
    fn name(&self) -> String {
        self.inner.name().to_string()
    }

    /// The keyframe ids (`NNNN`), in delivery order.
    fn ids(&self) -> PyResult<Vec<String>> {
        self.inner.frame_ids().map_err(err)
    }

    /// The Camera of keyframe `id`.
    fn camera(&self, id: &str) -> PyResult<PyCamera> {
        Ok(PyCamera { inner: self.inner.read_cams(id).map_err(err)?.camera })
    }

    /// Keyframe `id` with the sparse depths of `Pcds_{points}` (noisy) or `Pcds_{points}_gt`, as a dict:
    /// camera (Camera), world_from_camera ((4, 4) float64, row-major), rgb ((H, W, 3) uint8), depth and
    /// sparse ((H, W) float64 metres, 0 = none).
    #[pyo3(signature = (id, points=1000, noisy=true))]
    fn keyframe<'py>(&self, py: Python<'py>, id: &str, points: usize, noisy: bool) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let seq = &self.inner;
        let s = py.detach(move || seq.sample(id, points, noisy)).map_err(err)?;
        let (w, h) = (s.camera.width as usize, s.camera.height as usize);
        let d = pyo3::types::PyDict::new(py);
        d.set_item("camera", PyCamera { inner: s.camera })?;
        let m = s.world_from_camera.to_matrix().transpose().to_cols_array();
        d.set_item("world_from_camera", Array2::from_shape_vec((4, 4), m.to_vec()).expect("4 x 4").into_pyarray(py))?;
        let rgb: Vec<u8> = s.rgb.pixels.iter().flatten().copied().collect();
        d.set_item("rgb", Array3::from_shape_vec((h, w, 3), rgb).expect("H x W x 3").into_pyarray(py))?;
        d.set_item("depth", Array2::from_shape_vec((h, w), s.depth.depth_m).expect("H x W").into_pyarray(py))?;
        d.set_item("sparse", Array2::from_shape_vec((h, w), s.sparse.to_image().depth_m).expect("H x W").into_pyarray(py))?;
        Ok(d)
    }
}

/// A dataset in the TerrainMesh layout (`split/seq/...`).
#[pyclass(name = "Dataset", module = "terramesh._native", frozen)]
struct PyDataset {
    inner: terramesh_data::Dataset,
}

#[pymethods]
impl PyDataset {
    #[new]
    fn new(root: PathBuf, depth_scale: f64) -> PyResult<Self> {
        Ok(Self { inner: terramesh_data::Dataset::open(&root, depth_scale).map_err(err)? })
    }

    /// The split names (`train`, `val`, `test` ...).
    fn splits(&self) -> PyResult<Vec<String>> {
        self.inner.splits().map_err(err)
    }

    /// The sequences of `split`.
    fn sequences(&self, split: &str) -> PyResult<Vec<PySequence>> {
        Ok(self.inner.sequences(split).map_err(err)?.into_iter().map(|inner| PySequence { inner }).collect())
    }
}

/// The native module: see the `terramesh` package for the documented interface.
#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("TerraMeshError", m.py().get_type::<TerraMeshError>())?;
    // The names `Refiner(gate=...)` and `terramesh.distributed` accept, from the one parser.
    m.add("GATE_MODES", terramesh_refine::GateMode::NAMES.iter().map(|(name, _)| *name).collect::<Vec<_>>())?;
    m.add("PRECISIONS", terramesh_refine::ComputePrecision::NAMES.iter().map(|(name, _)| *name).collect::<Vec<_>>())?;
    m.add("CONSENSUS_MODES", terramesh_refine::ConsensusMode::NAMES.iter().map(|(name, _)| *name).collect::<Vec<_>>())?;
    m.add_class::<PyCamera>()?;
    m.add_class::<PyRefiner>()?;
    m.add_class::<PyMap>()?;
    m.add_class::<PyKeyframeMapper>()?;
    m.add_class::<PySequence>()?;
    m.add_class::<PyDataset>()?;
    m.add_function(wrap_pyfunction!(initialize, m)?)?;
    m.add_function(wrap_pyfunction!(sd_tri, m)?)?;
    m.add_function(wrap_pyfunction!(render_depth_py, m)?)?;
    m.add_function(wrap_pyfunction!(l2, m)?)?;
    m.add_function(wrap_pyfunction!(l3, m)?)?;
    m.add_function(wrap_pyfunction!(refiner_summary, m)?)?;
    Ok(())
}
