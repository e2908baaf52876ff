"""The building blocks of the refiner probes in crates/python/examples (corner_probe.py, appearance_probe.py):
the corner depths they make, the image changes towards real capture and the image statistics DESIGN.md
compares, each against a value worked out by hand on a small synthetic image."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import appearance_probe as ap  # noqa: E402
import corner_probe as cp  # noqa: E402
import turns_probe as tp  # noqa: E402


def checkerboard(h=64, w=64, cell=8):
    """A grey checkerboard (corners where four cells meet) with a coloured tint, uint8."""
    r, c = np.mgrid[0:h, 0:w]
    v = np.where(((r // cell) + (c // cell)) % 2 == 0, 200, 60)
    return np.stack([v, (v * 0.8).astype(int), (v * 0.5).astype(int)], axis=2).astype(np.uint8)


def test_corners_are_where_four_cells_meet_and_kept_apart():
    pts = cp.corners(checkerboard(), 20, min_dist=5)
    assert len(pts) == 20
    for r, c in pts:
        # A corner of the board lies at a multiple of 8 between pixels: each corner is within 2 px of one.
        assert min(r % 8, 8 - r % 8) <= 2 and min(c % 8, 8 - c % 8) <= 2
    for i, a in enumerate(pts):
        for b in pts[i + 1:]:
            assert max(abs(a[0] - b[0]), abs(a[1] - b[1])) > 5


def test_exact_corner_depths_are_the_truth_and_noisy_ones_have_the_bands_outliers():
    rgb = checkerboard(128, 128, 8)
    depth = np.full((128, 128), 60.0)
    exact = cp.corner_depths(rgb, depth, 200, np.random.default_rng(0), exact=True)
    assert np.count_nonzero(exact) > 100
    assert np.all(exact[exact > 0] == 60.0)
    # Flat depth: no depth edge, every point in the > 10 px band (7 % outliers, median error 0.21 %).
    rels = []
    for seed in range(10):
        noisy = cp.corner_depths(rgb, depth, 200, np.random.default_rng(seed), exact=False)
        rels.append(noisy[noisy > 0] / 60.0 - 1.0)
    rel = np.concatenate(rels)
    outliers = np.abs(rel) > 0.05
    assert 0.04 < outliers.mean() < 0.10
    assert np.mean(rel[outliers] > 0) > 0.8  # behind the surface: deeper
    assert 0.0015 < np.median(np.abs(rel[~outliers])) < 0.0028


def test_clustered_outliers_keep_the_share_and_come_in_patches():
    """cluster > 0: the same expected outlier share as independent draws, but the nearest corner of an
    outlier is far more often an outlier too (DESIGN.md's real 55 % at 17 %); 0 draws as before."""
    rgb = checkerboard(256, 256, 8)
    depth = np.full((256, 256), 60.0)  # one band: 7 % outliers everywhere
    stats = {k: [] for k in (0.0, 2.0)}
    for seed in range(12):
        for k in stats:
            rows, cols, truth, measured = cp.corner_samples(rgb, depth, 1000, np.random.default_rng(seed), cluster=k)
            stats[k].append(cp.outlier_clustering(rows, cols, truth, measured))
    (share0, nn0), (share2, nn2) = (np.mean(stats[k], 0) for k in (0.0, 2.0))
    assert 0.05 < share0 < 0.09 and 0.05 < share2 < 0.09
    assert nn0 < 0.15 and nn2 > 2 * nn0 and nn2 > 0.2
    a = cp.corner_samples(rgb, depth, 300, np.random.default_rng(5), cluster=0.0)
    b = cp.corner_samples(rgb, depth, 300, np.random.default_rng(5))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    f = cp.cluster_field((64, 96), np.random.default_rng(1), 2.0)
    assert f.shape == (64, 96) and np.all(f > 0) and f.mean() == pytest.approx(1.0)
    z = np.log(f)  # the Gaussian field times the strength: unit spread times 2, smooth from pixel to pixel
    assert z.std() == pytest.approx(2.0) and np.abs(np.diff(z, axis=1)).max() < 0.25 * z.std()
    assert np.all(cp.cluster_field((8, 8), np.random.default_rng(1), 0.0) == 1.0)


def test_outlier_clustering_counts_outliers_whose_nearest_point_is_one():
    rows, cols = np.array([0, 0, 10, 30, 31]), np.array([0, 1, 10, 30, 30])
    truth = np.full(5, 50.0)
    # Points 0 and 1 are neighbours and both off; point 3 is off, its neighbour 4 is not.
    measured = truth * np.array([1.2, 1.1, 1.0, 0.9, 1.01])
    share, nn = cp.outlier_clustering(rows, cols, truth, measured)
    assert share == pytest.approx(3 / 5) and nn == pytest.approx(2 / 3)
    assert cp.outlier_clustering(rows, cols, truth, truth) == (0.0, 0.0)


def test_edge_distance_counts_steps_to_a_depth_jump():
    depth = np.full((20, 20), 50.0)
    depth[:, 10:] = 60.0
    d = cp.edge_distance(depth, limit=11)
    assert d[5, 9] == 0 and d[5, 10] == 0
    assert d[5, 6] == 3 and d[5, 15] == 5
    assert d[5, 0] == 9


def test_image_stats_follow_designs_definitions():
    # A horizontal grey ramp of 0.01 per pixel: central-difference gradient 0.01 everywhere inside, no
    # Laplacian, no saturation; the darkest fifth (value < 0.2) is dark.
    h, w = 16, 100
    g = np.tile(np.arange(w) / 100.0, (h, 1))
    rgb = np.rint(np.repeat(g[..., None], 3, axis=2) * 255).astype(np.uint8)
    dark, med, p90, lap, sat = ap.image_stats(rgb)
    assert med == pytest.approx(0.01, abs=0.002) and p90 == pytest.approx(0.01, abs=0.003)
    assert lap < 0.005 and sat == 0.0
    # Pixels without data (black) are left out: column 0 is black, and 0.2 * 255 rounds to 51.
    assert dark == pytest.approx(np.mean((rgb[..., 0] < 51)[rgb[..., 0] > 0]), abs=1e-12)
    assert np.all(np.isnan(ap.image_stats(np.zeros((8, 8, 3), np.uint8))))  # no pixel with data


def test_the_image_changes_move_the_statistics_the_way_they_are_named():
    rgb = checkerboard()
    rgb[:4, :4] = 0  # a hole
    rng = lambda: np.random.default_rng(3)
    base = ap.image_stats(rgb)
    out = {n: ap.variant(n, rgb, rng()) for n in ["none", "shadow", "bright", "desat", "sat", "sharp", "noise", "jpeg", "real", "black"]}
    assert np.array_equal(out["none"], rgb)
    for n, img in out.items():
        assert img.dtype == np.uint8 and img.shape == rgb.shape
        assert np.all(img[:4, :4] == 0), n  # holes stay holes
    assert np.array_equal(ap.variant("noise", rgb, rng()), out["noise"])  # seeded
    stats = {n: ap.image_stats(img) for n, img in out.items() if n != "black"}
    # The tone curve darkens: the 60-grey cells (value 0.235) fall below 0.2 (0.235^1.6 = 0.099).
    assert base[0] == 0.0 and stats["shadow"][0] > 0.45
    # Most pixels of the board are inside a cell (no gradient): the 90th percentile sees its edges.
    assert stats["bright"][2] > base[2] * 1.1
    # Half the chroma about the grey level: HSV saturation 0.5 -> 0.27 on the lit cells.
    assert base[4] * 0.4 < stats["desat"][4] < base[4] * 0.65
    assert stats["sat"][4] > base[4] * 1.3
    assert stats["sharp"][3] > base[3] * 1.3
    assert np.all(out["black"] == 0)
    # The tone curve keeps hue: channel ratios of a lit pixel stay.
    p, q = rgb[10, 10].astype(float), out["shadow"][10, 10].astype(float)
    assert q[1] / q[0] == pytest.approx(p[1] / p[0], abs=0.03)


def test_a_corner_copy_of_a_dataset_holds_the_corner_depths_and_reads_back(data, tmp_path):
    """corner_dataset.py: the same keyframes (linked), sparse depths at the image's strongest corners, exact
    in Pcds_N_gt and with the probe's SfM-like errors in Pcds_N, the smaller sizes the strongest of the
    larger; the same bytes from a second run with the seed, nothing rewritten when resumed."""
    import subprocess

    import terramesh as tm

    script = Path(__file__).resolve().parents[1] / "examples" / "corner_dataset.py"
    run = lambda dst: subprocess.run([sys.executable, str(script), str(data.root), str(dst), "--splits", "test", "--seed", "3"],
                                     capture_output=True, text=True, check=True)
    a, b = tmp_path / "a", tmp_path / "b"
    run(a)
    run(b)
    seqs = tm.Dataset(str(a), data.scale).sequences("test")
    assert len(seqs) == len(data.sequences)
    rels = []
    for seq, src in zip(seqs, data.sequences):
        assert (a / "test" / src.name / "Images").resolve() == (src / "Images").resolve()
        for fid in seq.ids():
            exact = {n: seq.keyframe(fid, points=n, noisy=False) for n in (500, 1000)}
            noisy = seq.keyframe(fid, points=500, noisy=True)
            rgb, depth = exact[500]["rgb"], exact[500]["depth"]
            want = [(r, c) for r, c in cp.corners(rgb, 500) if depth[r, c] > 0]
            got = set(zip(*np.nonzero(exact[500]["sparse"])))
            assert got == set(want) and len(want) > 20
            assert got <= set(zip(*np.nonzero(exact[1000]["sparse"])))
            rows, cols = np.array(want).T
            assert np.allclose(exact[500]["sparse"][rows, cols], depth[rows, cols], atol=1.0 / data.scale)
            assert set(zip(*np.nonzero(noisy["sparse"]))) == got
            rels.append(noisy["sparse"][rows, cols] / depth[rows, cols] - 1.0)
            for n in (500, 1000, 2000):
                for kind in ("", "_gt"):
                    rel = f"test/{src.name}/Pcds_{n}{kind}/{fid}.png"
                    assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    rel = np.concatenate(rels)
    # Between the bands' extremes (7-28 % outliers; inlier medians 0.21-1.5 %).
    outliers = np.abs(rel) > 0.05
    assert 0.05 < np.mean(outliers) < 0.35
    assert 0.0015 < np.median(np.abs(rel[~outliers])) < 0.016
    stamp = {p: p.stat().st_mtime_ns for p in a.rglob("*.png") if "Pcds_" in str(p)}
    run(a)
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp, "a complete copy is kept"


def test_a_distilled_copy_holds_the_teachers_rendered_depths(data, tmp_path):
    """distil_dataset.py: the same keyframes (linked) with Depths replaced by the depth the teacher's mesh
    renders (Refiner(turns=2) from the keyframe's own sparse depths), 0 where the ground truth is;
    --blend 0 gives the ground truth back; a stopped copy resumes without rewriting what it has."""
    import subprocess

    import terramesh as tm

    script = Path(__file__).resolve().parents[1] / "examples" / "distil_dataset.py"
    run = lambda dst, *extra: subprocess.run([sys.executable, str(script), str(data.root), str(dst), "--splits", "test",
                                              "--turns", "2", "--points", "300", "--exact", *extra], capture_output=True, text=True, check=True)
    a, g = tmp_path / "a", tmp_path / "g"
    out = run(a).stdout
    assert out.count("teacher") == len(data.sequences), out
    run(g, "--blend", "0")
    refiner = tm.Refiner(device="cpu", turns=2)
    seqs = tm.Dataset(str(a), data.scale).sequences("test")
    truths = tm.Dataset(str(g), data.scale).sequences("test")
    assert len(seqs) == len(data.sequences)
    moved = []
    for seq, truth, src in zip(seqs, truths, data.sequences):
        assert (a / "test" / src.name / "Images").resolve() == (src / "Images").resolve()
        assert (a / "test" / src.name / "Pcds_300_gt").resolve() == (src / "Pcds_300_gt").resolve()
        for fid in seq.ids():
            kf, orig = (q.keyframe(fid, points=300, noisy=False) for q in (seq, tm.Sequence(str(src), data.scale)))
            assert np.array_equal(kf["sparse"], orig["sparse"]) and np.array_equal(kf["rgb"], orig["rgb"])
            v0, f = tm.initialize(orig["sparse"], orig["camera"], grid=refiner.grid)
            v = refiner.refine(orig["rgb"], orig["sparse"], orig["camera"], v0)
            want = np.where(orig["depth"] > 0, tm.render_depth(v, f, orig["camera"]), 0.0)
            assert np.array_equal(kf["depth"] > 0, orig["depth"] > 0)
            assert np.abs(kf["depth"] - want).max() <= 0.5 / data.scale + 1e-9
            assert np.array_equal(truth.keyframe(fid, points=300, noisy=False)["depth"], orig["depth"])
            valid = orig["depth"] > 0
            moved.append(np.mean(np.abs(kf["depth"][valid] - orig["depth"][valid])))
    # The teacher's depths are a mesh's, not the ground truth's.
    assert np.mean(moved) > 0.05
    stamp = {p: p.stat().st_mtime_ns for p in a.rglob("Depths/*.png")}
    assert "kept" in run(a).stdout
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp, "a complete copy is kept"


def test_a_quarter_turn_moves_image_camera_and_points_alike():
    """turns_probe: the turned camera sees the turned point where the turned image has the turned pixel."""
    import terramesh as tm

    cam = tm.Camera(70.0, 90.0, 21.3, 17.9, 48, 32)  # fx != fy, off-centre, not square: conventions show
    x, y, z = 3.0, -2.0, 40.0
    u, v = cam.cx + cam.fx * x / z, cam.cy + cam.fy * y / z
    t = tp.turn_camera(cam)
    assert (t.width, t.height) == (32, 48)
    assert t.cx + t.fx * (-y) / z == pytest.approx(cam.height - v) and t.cy + t.fy * x / z == pytest.approx(u)
    img = np.zeros((32, 48), np.uint8)
    i, j = int(v), int(u)  # the pixel holding (u, v): centre (j + 0.5, i + 0.5)
    img[i, j] = 255
    turned = tp.turn_image(img)
    assert turned.shape == (48, 32)
    # Its centre moves to (H - v, u) = (32 - i - 0.5, j + 0.5): column 31 - i, row j.
    assert turned[j, 31 - i] == 255 and np.count_nonzero(turned) == 1
    four = cam
    for _ in range(4):
        four = tp.turn_camera(four)
    assert four == cam


def test_turned_initial_meshes_come_back_onto_the_keyframes_grid():
    """The initial mesh of each turned keyframe, turned back, lies on the keyframe's own initial mesh (a
    sloping plane): the grid's vertices map to their twins, not to neighbours."""
    import terramesh as tm

    n, g = 64, 8
    cam = tm.Camera(64.0, 64.0, 32.0, 32.0, n, n)
    vv, uu = np.mgrid[0:n, 0:n] + 0.5
    # Depth of the plane 0.02 x + 0.01 y + z = 50 along each pixel's ray (1.2-2.2 m across the image).
    rays = np.stack([(uu - 32.0) / 64.0, (vv - 32.0) / 64.0, np.ones_like(uu)], -1)
    depth = 50.0 / (rays @ np.array([0.02, 0.01, 1.0]))
    sparse = np.zeros_like(depth)
    sparse[1::3, 1::3] = depth[1::3, 1::3]
    v0, _ = tm.initialize(sparse, cam, grid=g)
    c, sp = cam, sparse
    for q in range(1, 4):
        c, sp = tp.turn_camera(c), tp.turn_image(sp)
        w0, _ = tm.initialize(sp, c, grid=g)
        back = tp.turned_back(w0, q, g)
        assert np.abs(back[:, 2] / v0[:, 2] - 1.0).max() < 0.004, q
        # Within the grid's 1 px of asymmetric margin (0.78 m at 50 m); a neighbour is 9 px (7 m) away.
        assert np.abs(back[:, :2] - v0[:, :2]).max() < 1.2
        wrong = np.asarray(w0)  # not turned back: vertices land on other vertices' rays
        assert np.abs(wrong[:, 2] / v0[:, 2] - 1.0).max() > 0.01
    z = np.full(g * g, 55.0)
    moved = tp.along_rays(np.asarray(v0), z)
    assert np.allclose(moved[:, 2], 55.0) and np.allclose(moved[:, 0] / moved[:, 2], np.asarray(v0)[:, 0] / np.asarray(v0)[:, 2])
