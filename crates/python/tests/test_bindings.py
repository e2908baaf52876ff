"""Each function of the `terramesh` package against the Rust path it wraps, exactly: the `terramesh`
command line on the same files (its OBJ meshes and JSON metrics print shortest round-trip floats, its map
writes the same GeoTIFF bytes)."""

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import terramesh as tm
from conftest import cli, read_obj

POINTS = 300


def frame(data, seq_index=0, k=0, noisy=False):
    seq = tm.Sequence(data.sequences[seq_index], data.scale)
    fid = seq.ids()[k]
    return seq, fid, seq.keyframe(fid, points=POINTS, noisy=noisy)


def sparse_png(seq, fid):
    return Path(seq.path) / f"Pcds_{POINTS}_gt" / f"{fid}.png"


def test_the_dataset_reader_reads_what_the_layout_holds(data):
    ds = tm.Dataset(data.root, data.scale)
    assert ds.splits() == ["test"]
    seqs = ds.sequences("test")
    assert [Path(s.path) for s in seqs] == data.sequences
    seq, fid, kf = frame(data)
    assert seq.ids() == ["0000", "0001", "0002", "0003"]
    cam = kf["camera"]
    assert (cam.width, cam.height) == (64, 64) and cam == seq.camera(fid)
    assert kf["rgb"].shape == (64, 64, 3) and kf["rgb"].dtype == np.uint8
    assert kf["depth"].shape == (64, 64) and kf["depth"].dtype == np.float64
    # The sparse depths are the PNG's values / scale: multiples of 1 / scale, fewer than the points asked.
    s = kf["sparse"]
    assert 0 < np.count_nonzero(s) <= POINTS
    assert np.allclose(s * data.scale, np.round(s * data.scale), atol=1e-9)
    # world_from_camera is the Cams file's extrinsic, row-major.
    lines = (Path(seq.path) / "Cams" / f"{fid}.txt").read_text().split("extrinsic")[1].split()
    assert np.array_equal(kf["world_from_camera"], np.array([float(x) for x in lines[:16]]).reshape(4, 4))


@pytest.mark.parametrize("method", ["init", "init-ls", "init-huber", "sdtri"])
def test_reconstruction_equals_the_cli(data, tmp_path, method):
    seq, fid, kf = frame(data)
    out = tmp_path / "m.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--method", method, "--grid", 12, "--out", out)
    v_cli, f_cli = read_obj(out)
    if method == "sdtri":
        v, f = tm.sd_tri(kf["sparse"], kf["camera"])
    else:
        v, f = tm.initialize(kf["sparse"], kf["camera"], grid=12, method=method)
        assert v.shape == (144, 3)
    assert v.dtype == np.float64 and f.dtype == np.uint32
    assert np.array_equal(v, v_cli) and np.array_equal(f, f_cli)


def test_initialiser_options_reach_the_solver(data, tmp_path):
    seq, fid, kf = frame(data)
    out = tmp_path / "m.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--method", "init", "--grid", 10, "--data-loss", "l1", "--smoothness", "squared", "--w-laplacian", 2.0, "--irls-iterations", 3, "--units", "depth", "--out", out)
    v, _ = tm.initialize(kf["sparse"], kf["camera"], 10, data_loss="l1", smoothness="squared", w_laplacian=2.0, irls_iterations=3, units="depth")
    assert np.array_equal(v, read_obj(out)[0])
    default, _ = tm.initialize(kf["sparse"], kf["camera"], 10)
    assert not np.array_equal(v, default)


def test_the_skewed_huber_options_reach_the_solver(data, tmp_path):
    seq, fid, kf = frame(data)
    cam = kf["camera"]
    out = tmp_path / "m.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--method", "init", "--grid", 10, "--data-loss", "skewed-huber", "--huber-k", 0.8, "--huber-k-behind", 0.3, "--out", out)
    v, _ = tm.initialize(kf["sparse"], cam, 10, data_loss="skewed-huber", huber_k=0.8, huber_k_behind=0.3)
    assert np.array_equal(v, read_obj(out)[0])
    # Every fifth depth 20 % too far, as SfM's outliers behind the surface: the default is the skewed Huber
    # with k = 0.5 and 0.35 behind, and with equal thresholds the skewed Huber is the Huber.
    sparse = kf["sparse"].copy()
    rows, cols = np.nonzero(sparse)
    sparse[rows[::5], cols[::5]] *= 1.2
    default, _ = tm.initialize(sparse, cam, 10)
    assert np.array_equal(default, tm.initialize(sparse, cam, 10, data_loss="skewed-huber")[0])
    assert np.array_equal(default, tm.initialize(sparse, cam, 10, huber_k_behind=0.35)[0])
    equal, _ = tm.initialize(sparse, cam, 10, data_loss="skewed-huber", huber_k=0.5, huber_k_behind=0.5)
    assert np.array_equal(equal, tm.initialize(sparse, cam, 10, data_loss="huber", huber_k=0.5)[0])
    assert not np.array_equal(default, equal)
    with pytest.raises(tm.TerraMeshError, match="k_behind"):
        tm.initialize(sparse, cam, 10, huber_k_behind=0.0)


def test_metrics_equal_terramesh_eval(data, tmp_path):
    seq, fid, kf = frame(data)
    v, f = tm.initialize(kf["sparse"], kf["camera"], grid=12)
    out = tmp_path / "m.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--method", "init", "--grid", 12, "--out", out)
    res = cli("eval", "--mesh", out, "--gt-depth", Path(seq.path) / "Depths" / f"{fid}.png", "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--json", "--samples", 2000)
    want = json.loads(res.stdout)
    l2, coverage = tm.l2(v, f, kf["camera"], kf["depth"])
    assert (l2, coverage) == (want["l2"], want["coverage"])
    assert tm.l3(v, f, kf["camera"], kf["depth"], samples=2000) == want["l3"]


def test_render_depth_of_a_plane_is_its_depth():
    cam = tm.Camera(32.0, 32.0, 16.0, 16.0, 32, 32)
    # A fronto-parallel square at z = 10 m covering the image: every pixel sees 10 m.
    v = np.array([[-20.0, -20.0, 10.0], [20.0, -20.0, 10.0], [20.0, 20.0, 10.0], [-20.0, 20.0, 10.0]])
    f = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.uint32)
    d = tm.render_depth(v, f, cam)
    assert d.shape == (32, 32) and d.dtype == np.float64
    assert np.all(d == 10.0)
    # Half the square: the other half is 0.0 (nothing hit), and l2 against itself is 0 over all of it.
    half = tm.render_depth(v, f[:1], cam)
    assert 0 < np.count_nonzero(half) < 32 * 32 and set(np.unique(half)) == {0.0, 10.0}
    assert tm.l2(v, f, cam, d) == (0.0, 1.0)


def test_the_refiner_equals_the_cli(data, tmp_path):
    seq, fid, kf = frame(data)
    refiner = tm.Refiner(device="cpu")
    out = tmp_path / "m.obj"
    cams = Path(seq.path) / "Cams" / f"{fid}.txt"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--out", out)
    v0, f = tm.initialize(kf["sparse"], kf["camera"], grid=refiner.grid)
    v1 = refiner.refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    v_cli, f_cli = read_obj(out)
    assert np.array_equal(v1, v_cli) and np.array_equal(f, f_cli)
    # The gate's tolerance is the CLI's --gate-tolerance.
    tight = tmp_path / "tight.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--gate-tolerance", 0.01, "--out", tight)
    v2 = tm.Refiner(device="cpu", gate_tolerance=0.01).refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert np.array_equal(v2, read_obj(tight)[0])
    with pytest.raises(tm.TerraMeshError, match="tolerance"):
        tm.Refiner(device="cpu", gate_tolerance=-1.0)
    # The gate names the package accepts come from the one parser; each of them builds a refiner.
    assert {"off", "global", "per-vertex"} <= set(tm._native.GATE_MODES)
    for name in tm._native.GATE_MODES:
        tm.Refiner(device="cpu", gate=name)
    with pytest.raises(ValueError, match="gate"):
        tm.Refiner(device="cpu", gate="sometimes")
    # The consensus is the CLI's --consensus: off is one forward, and a different mesh from the default.
    single = tmp_path / "single.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--consensus", "off", "--out", single)
    v3 = tm.Refiner(device="cpu", consensus="off").refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert np.array_equal(v3, read_obj(single)[0]) and not np.array_equal(v3, v1)
    assert set(tm._native.CONSENSUS_MODES) >= {"off", "mirror", "half-turn"}
    # The half-turn consensus is the CLI's, another mesh than the mirror's, and before the gate the
    # mirror's rule applied to the keyframe's own run and its half turn's (image, sparse depths and camera
    # turned by 180 degrees, its own initial mesh), turned back: z0 + w (za + zb - 2 z0) / 2 per vertex.
    turned_obj = tmp_path / "half-turn.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--consensus", "half-turn", "--out", turned_obj)
    v4 = tm.Refiner(device="cpu", consensus="half-turn").refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert np.array_equal(v4, read_obj(turned_obj)[0]) and not np.array_equal(v4, v1) and not np.array_equal(v4, v3)
    opts = dict(device="cpu", gate="off", passes=1, precision="f32")
    vh, rep = tm.Refiner(consensus="half-turn", **opts).refine_with_report(kf["rgb"], kf["sparse"], kf["camera"], v0)
    one = tm.Refiner(consensus="off", **opts)
    c = kf["camera"]
    c2 = tm.Camera(c.fx, c.fy, c.width - c.cx, c.height - c.cy, c.width, c.height)
    rgb2, sparse2 = np.ascontiguousarray(np.rot90(kf["rgb"], 2)), np.ascontiguousarray(np.rot90(kf["sparse"], 2))
    w0, _ = tm.initialize(sparse2, c2, grid=one.grid)
    za = one.refine(kf["rgb"], kf["sparse"], c, v0)[:, 2]
    zb = one.refine(rgb2, sparse2, c2, w0)[:, 2][::-1]  # vertex (r, c) <- (g - 1 - r, g - 1 - c)
    w = rep["consensus"]["weights"]
    assert 0 < np.mean(w) < 1
    err = np.abs(vh[:, 2] - (v0[:, 2] + w * (za + zb - 2 * v0[:, 2]) / 2)).max()
    # (5e-7 m here, against moves of 1-1.6 m: the two runs' batch against single forwards)
    assert err < 1e-5 and np.abs(za - zb).mean() > 0.01
    with pytest.raises(ValueError, match="consensus"):
        tm.Refiner(device="cpu", consensus="twice")
    # The precision is the CLI's --precision: f32 is a different mesh from bf16 (within a small share of
    # the offsets), and auto is one of the two, whichever this CPU runs.
    exact = tmp_path / "f32.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--precision", "f32", "--out", exact)
    r32 = tm.Refiner(device="cpu", precision="f32")
    assert r32.backbone_precision == "f32" and tm.Refiner(device="cpu", precision="bf16").backbone_precision == "bf16"
    v4 = r32.refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert np.array_equal(v4, read_obj(exact)[0])
    v5 = tm.Refiner(device="cpu", precision="bf16").refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert not np.array_equal(v4, v5)
    assert np.abs(v4 - v5).sum() < 0.05 * np.abs(v4 - v0).sum()
    assert np.array_equal(v1, v4 if refiner.backbone_precision == "f32" else v5)
    assert set(tm._native.PRECISIONS) >= {"auto", "f32", "bf16"}
    with pytest.raises(ValueError, match="precision"):
        tm.Refiner(device="cpu", precision="half")
    # The passes are the CLI's --passes: two by default with the consensus (one without), one pass a
    # different mesh; 0 is an error.
    assert refiner.passes == 2 and tm.Refiner(device="cpu", consensus="off").passes == 1
    once = tmp_path / "once.obj"
    cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--passes", 1, "--out", once)
    one = tm.Refiner(device="cpu", passes=1)
    v6 = one.refine(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert one.passes == 1 and np.array_equal(v6, read_obj(once)[0]) and not np.array_equal(v6, v1)
    with pytest.raises(tm.TerraMeshError, match="passes"):
        tm.Refiner(device="cpu", passes=0)


def test_turns_are_the_clis_and_the_median_of_the_turned_keyframes(data, tmp_path):
    """Refiner(turns=4) is `--turns 4` and what turns_probe.py computes by hand from four Refiner() runs on
    the turned keyframe (its own initial mesh each, turned back, the median depth per vertex along the
    initial mesh's rays); turns=2 the half turn's mean; 1 the default; 3 is refused."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import turns_probe as tp

    seq, fid, kf = frame(data)
    rgb, sparse, cam = kf["rgb"], kf["sparse"], kf["camera"]
    base = tm.Refiner(device="cpu")
    g = base.grid
    v0, _ = tm.initialize(sparse, cam, grid=g)
    z0, z = tp.turned_depths(base, rgb, sparse, cam, g)
    four = tm.Refiner(device="cpu", turns=4)
    assert four.turns == 4 and base.turns == 1
    v4 = four.refine(rgb, sparse, cam, v0)
    assert np.allclose(v4, tp.along_rays(v0, np.median(z, 0)), rtol=0, atol=1e-9)
    assert not np.allclose(v4, base.refine(rgb, sparse, cam, v0))
    v2 = tm.Refiner(device="cpu", turns=2).refine(rgb, sparse, cam, v0)
    assert np.allclose(v2, tp.along_rays(v0, z[[0, 2]].mean(0)), rtol=0, atol=1e-9)
    assert np.array_equal(tm.Refiner(device="cpu", turns=1).refine(rgb, sparse, cam, v0), base.refine(rgb, sparse, cam, v0))
    out = tmp_path / "turns.obj"
    cams = Path(seq.path) / "Cams" / f"{fid}.txt"
    args = ["reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", cams, "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu"]
    cli(*args, "--turns", 4, "--out", out)
    assert np.array_equal(v4, read_obj(out)[0])
    assert "1, 2 or 4" in cli(*args, "--turns", 3, "--out", tmp_path / "bad.obj", ok=False).stderr
    with pytest.raises(tm.TerraMeshError, match="turns"):
        tm.Refiner(device="cpu", turns=3)


def test_the_refiners_report_says_what_decided_its_mesh(data, tmp_path):
    seq, fid, kf = frame(data)
    refiner = tm.Refiner(device="cpu")
    v0, _ = tm.initialize(kf["sparse"], kf["camera"], grid=refiner.grid)
    v, report = refiner.refine_with_report(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert np.array_equal(v, refiner.refine(kf["rgb"], kf["sparse"], kf["camera"], v0))
    gate, cons = report["gate"], report["consensus"]
    n = refiner.grid**2
    assert gate["mode"] == "per-vertex" and gate["points"] == np.count_nonzero(kf["sparse"])
    assert gate["weights"].shape == (n,) and np.all((gate["weights"] >= 0) & (gate["weights"] <= 1))
    assert gate["mean_weight"] == pytest.approx(gate["weights"].mean(), abs=1e-12)
    assert 0 <= gate["global_weight"] <= 1 and gate["sigma"] > 0 and gate["fit_dof"] > 0 and gate["allowance"] >= 0
    # Each pass's gated mesh is the mesh it started from plus each vertex's kept share of the offsets the
    # gate judged: the first pass from the initial mesh, the second from the first's.
    u = report["ungated"]
    assert u.shape == (n, 3) and not np.array_equal(u, v0)
    first, second = report["passes"]
    assert np.array_equal(first["ungated"], u) and np.array_equal(first["weights"], gate["weights"]) and first["kept"] == gate["mean_weight"]
    v1 = v0 + gate["weights"][:, None] * (u - v0)
    assert np.allclose(v1, tm.Refiner(device="cpu", passes=1).refine(kf["rgb"], kf["sparse"], kf["camera"], v0), rtol=0, atol=1e-9)
    assert np.allclose(v, v1 + second["weights"][:, None] * (second["ungated"] - v1), rtol=0, atol=1e-9)
    assert 0 <= second["kept"] <= 1 and 0 <= second["consensus_kept"] <= 1 and not np.array_equal(second["ungated"], u)
    # The mesh judged is the consensus': the refiner with the gate off, in one pass, gives it.
    assert np.array_equal(u, tm.Refiner(device="cpu", gate="off", passes=1).refine(kf["rgb"], kf["sparse"], kf["camera"], v0))
    assert cons["weights"].shape == (n,) and 0 <= cons["mean_weight"] <= 1 and cons["mean_move_m"] > 0
    # The summaries are the lines `terramesh reconstruct` prints for the same keyframe.
    out = cli("reconstruct", "--sparse", sparse_png(seq, fid), "--depth-scale", data.scale, "--camera", Path(seq.path) / "Cams" / f"{fid}.txt", "--method", "refine", "--image", Path(seq.path) / "Images" / f"{fid}.png", "--device", "cpu", "--out", tmp_path / "m.obj")
    assert gate["summary"] in out.stdout + out.stderr and cons["summary"] in out.stdout + out.stderr
    # Without the consensus there is none to report, and with the gate off every offset is kept.
    _, single = tm.Refiner(device="cpu", consensus="off").refine_with_report(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert single["consensus"] is None
    v_off, off = tm.Refiner(device="cpu", gate="off").refine_with_report(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert off["gate"]["mode"] == "off" and np.all(off["gate"]["weights"] == 1) and np.array_equal(v_off, off["passes"][-1]["ungated"])
    assert len(single["passes"]) == 1 and single["passes"][0]["consensus_kept"] is None


def test_sparse_depths_as_points_are_the_depths_their_image_holds(data):
    # (N, 3) points (u, v, depth) at the pixel centres of the depth image's measurements give exactly its
    # meshes; off the centres they keep their sub-pixel positions (a feature tracker's), which the image
    # cannot hold.
    seq, fid, kf = frame(data)
    sparse, cam, rgb = kf["sparse"], kf["camera"], kf["rgb"]
    rows, cols = np.nonzero(sparse)
    points = np.stack([cols + 0.5, rows + 0.5, sparse[rows, cols]], axis=1)
    assert points.shape == (np.count_nonzero(sparse), 3) and points.shape[0] > 50
    for fn in (tm.initialize, tm.sd_tri):
        (vi, fi), (vp, fp) = fn(sparse, cam), fn(points, cam)
        assert np.array_equal(vi, vp) and np.array_equal(fi, fp), fn
    refiner = tm.Refiner(device="cpu")
    v0, _ = tm.initialize(sparse, cam, grid=refiner.grid)
    assert np.array_equal(refiner.refine(rgb, sparse, cam, v0), refiner.refine(rgb, points, cam, v0))
    _, report = refiner.refine_with_report(rgb, points, cam, v0)
    assert report["gate"]["points"] == len(points)
    moved = points + [0.3, -0.2, 0.0]
    assert not np.array_equal(tm.initialize(moved, cam)[0], tm.initialize(points, cam)[0])
    # Points off the image are left out, as the image's own would be; none usable is the library's error.
    outside = np.vstack([points, [[-3.0, 2.0, 50.0], [cam.width + 1.0, 2.0, 50.0]]])
    assert np.array_equal(tm.initialize(outside, cam)[0], tm.initialize(points, cam)[0])
    with pytest.raises(tm.TerraMeshError):
        tm.initialize(np.array([[-3.0, 2.0, 50.0]]), cam)


def test_arrays_are_read_by_their_values_not_their_memory_layout(data):
    # Fortran-ordered arrays and strided views hold the same values as the C-ordered ones they came
    # from, and give the same meshes (contiguous arrays are read without an element-wise copy).
    _, _, kf = frame(data)
    sparse, cam, rgb = kf["sparse"], kf["camera"], kf["rgb"]
    assert rgb.flags.c_contiguous and sparse.flags.c_contiguous
    refiner = tm.Refiner(device="cpu", consensus="off")
    v0, _ = tm.initialize(sparse, cam, grid=refiner.grid)
    want = refiner.refine(rgb, sparse, cam, v0)
    strided_rgb, strided_sparse = np.repeat(rgb, 2, axis=1)[:, ::2], np.repeat(sparse, 2, axis=0)[::2]
    assert not strided_rgb.flags.c_contiguous and not strided_sparse.flags.c_contiguous
    for r, s in [(np.asfortranarray(rgb), np.asfortranarray(sparse)), (strided_rgb, strided_sparse)]:
        assert np.array_equal(r, rgb) and np.array_equal(s, sparse)
        assert np.array_equal(refiner.refine(r, s, cam, v0), want)
        assert np.array_equal(tm.initialize(s, cam)[0], tm.initialize(sparse, cam)[0])
    # A depth image holds its measurements wherever it is > 0 (negative and NaN values are none).
    marked = sparse.copy()
    marked[sparse == 0] = -1.0
    marked[0, 0] = np.nan
    assert np.array_equal(tm.initialize(marked, cam)[0], tm.initialize(sparse, cam)[0])


def test_the_keyframe_mapper_reports_the_refiners_decision(data):
    seq, fid, kf = frame(data)
    refiner = tm.Refiner(device="cpu")
    m = tm.KeyframeMapper("refine", refiner=refiner, keep_merged_mesh=False)
    assert m.refiner_decision() is None
    assert m.add(seq.path, fid, 0, data.scale, POINTS, False) is None
    d = m.refiner_decision()
    # The same keyframe through the refiner directly: the gate's and the consensus' own shares.
    v0, _ = tm.initialize(kf["sparse"], kf["camera"], grid=refiner.grid)
    v, report = refiner.refine_with_report(kf["rgb"], kf["sparse"], kf["camera"], v0)
    assert d["kept"] == pytest.approx(report["gate"]["mean_weight"], abs=1e-9)
    assert d["consensus_kept"] == pytest.approx(report["consensus"]["mean_weight"], abs=1e-9)
    assert (d["global_weight"], d["sigma"], d["allowance"]) == pytest.approx((report["gate"]["global_weight"], report["gate"]["sigma"], report["gate"]["allowance"]), abs=1e-9)
    assert d["mean_offset_m"] == pytest.approx(np.linalg.norm(v - v0, axis=1).mean(), abs=1e-9)
    assert d["passes"] == 2 and d["kept_last"] == pytest.approx(report["passes"][-1]["kept"], abs=1e-9)
    # The summary of decisions is report.json's refiner: means, the least, the keyframes kept under half.
    low = dict(d, kept=0.25)
    s = tm.refiner_summary([("a", d), ("b", low)])
    assert s["keyframes"] == 2 and s["mostly_rejected"] == ["b"] and s["min_kept"] == 0.25
    assert s["mean_kept"] == pytest.approx((d["kept"] + 0.25) / 2, abs=1e-12)
    assert [k["id"] for k in s["per_keyframe"]] == ["a", "b"] and s["per_keyframe"][1] == dict(low, id="b")
    assert tm.refiner_summary([]) is None
    with pytest.raises(ValueError, match="sigma"):
        tm.refiner_summary([("a", {k: x for k, x in d.items() if k != "sigma"})])
    # The initialiser's mapper decides nothing.
    init = tm.KeyframeMapper("init", keep_merged_mesh=False)
    assert init.add(seq.path, fid, 0, data.scale, POINTS, False) is None and init.refiner_decision() is None


def map_cli(data, seq_dir, out, fusion="robust", method="init"):
    cli("map", seq_dir, "--out", out, "--clean", "--points", POINTS, "--method", method, "--fusion", fusion, "--resolution", 1.0, "--grid", 12)


def map_py(data, seq_dir, fusion="robust", keys=None):
    """The map of a sequence built in Python: the reader, the initialiser and Map.insert."""
    seq = tm.Sequence(seq_dir, data.scale)
    m = tm.Map(resolution=1.0, fusion=fusion)
    for key, fid in enumerate(seq.ids()):
        if keys is not None and key not in keys:
            continue
        kf = seq.keyframe(fid, points=POINTS, noisy=False)
        v, f = tm.initialize(kf["sparse"], kf["camera"], grid=12)
        m.insert(v, f, kf["world_from_camera"], rgb=kf["rgb"], camera=kf["camera"], key=key)
    return m


@pytest.mark.parametrize("fusion", ["robust", "kalman"])
def test_the_map_writes_the_bytes_of_terramesh_map(data, tmp_path, fusion):
    seq_dir = data.sequences[0]
    map_cli(data, seq_dir, tmp_path / "cli", fusion)
    m = map_py(data, seq_dir, fusion)
    assert m.frames == 4
    files = m.write(tmp_path / "py")
    names = sorted(Path(p).name for p in files)
    assert names == sorted(p.name for p in (tmp_path / "cli").iterdir() if p.name != "report.json")
    for name in names:
        assert (tmp_path / "py" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
    h, var, geo = m.dsm()
    assert h.dtype == np.float32 and var.shape == h.shape
    sidecar = json.loads((tmp_path / "cli" / "dsm.json").read_text())
    assert geo == (sidecar["origin_x"], 1.0, 0.0, sidecar["origin_y"], 0.0, -1.0)
    assert h.shape == (sidecar["height"], sidecar["width"])
    assert np.count_nonzero(~np.isnan(h)) == sidecar["valid_cells"]
    x, y = geo[0] + 0.5, geo[3] - 0.5
    assert m.height_at(x, y) == (None if np.isnan(h[0, 0]) else float(h[0, 0]))


def test_partial_maps_merge_into_the_whole(data):
    seq_dir = data.sequences[1]
    whole = map_py(data, seq_dir)
    a, b = map_py(data, seq_dir, keys={0, 3}), map_py(data, seq_dir, keys={1, 2})
    b = tm.Map.from_bytes(b.to_bytes())
    b.merge(a)
    assert b.to_bytes() == whole.to_bytes()
    hw, vw, gw = whole.dsm()
    hb, vb, gb = b.dsm()
    assert gw == gb and np.array_equal(hw, hb, equal_nan=True) and np.array_equal(vw, vb, equal_nan=True)
    with pytest.raises(tm.TerraMeshError, match="a kalman map does not merge"):
        tm.Map(fusion="kalman").to_bytes()


def test_library_errors_are_one_exception_with_the_cli_message(data, tmp_path):
    missing = tmp_path / "nothing"
    res = cli("map", missing, "--out", tmp_path / "out", "--depth-scale", 100, ok=False)
    assert res.returncode == 1
    with pytest.raises(tm.TerraMeshError) as e:
        tm.Sequence(missing, 100.0)
    assert res.stderr.strip() == f"error: {e.value}"
    with pytest.raises(tm.TerraMeshError, match="resolution_m"):
        tm.Map(resolution=0.0)
    with pytest.raises(tm.TerraMeshError, match="no valid sparse depth measurement"):
        tm.initialize(np.zeros((16, 16)), tm.Camera(16.0, 16.0, 8.0, 8.0, 16, 16), grid=4)
    with pytest.raises(tm.TerraMeshError, match="no such refiner checkpoint file|loading the refiner model"):
        tm.Refiner(tmp_path / "nope")
    # Shapes and dtypes are the binding's own checks: ValueError / TypeError.
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        tm.render_depth(np.zeros((4, 2)), np.zeros((1, 3), dtype=np.uint32), tm.Camera(8.0, 8.0, 4.0, 4.0, 8, 8))
    with pytest.raises(TypeError):
        tm.sd_tri(np.zeros((8, 8), dtype=np.float32), tm.Camera(8.0, 8.0, 4.0, 4.0, 8, 8))


def test_heavy_calls_release_the_gil():
    # While one thread sits in l3 (100 000 samples a side, well over 100 ms), another keeps running
    # Python: it could not if the GIL were held.
    cam = tm.Camera(256.0, 256.0, 128.0, 128.0, 256, 256)
    v = np.array([[-200.0, -200.0, 100.0], [200.0, -200.0, 100.0], [200.0, 200.0, 100.0], [-200.0, 200.0, 100.0]])
    f = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.uint32)
    depth = np.full((256, 256), 100.0)
    done = threading.Event()
    ticks = 0

    def heavy():
        tm.l3(v, f, cam, depth, samples=100_000)
        done.set()

    t = threading.Thread(target=heavy)
    started = time.perf_counter()
    t.start()
    while not done.is_set():
        ticks += 1
        time.sleep(0.001)
    t.join()
    assert time.perf_counter() - started > 0.05
    assert ticks >= 10, ticks


def test_the_package_docstrings_examples_run():
    import doctest

    result = doctest.testmod(tm)
    assert result.attempted >= 8 and result.failed == 0, result
