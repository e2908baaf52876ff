"""The refiner on sparse depths made the way issue 19's real-data check makes them: 1000 image corners
(Shi-Tomasi: the smaller eigenvalue of the 5 x 5 structure tensor of the luminance, at least 5 px apart),
each given the ground-truth depth at its pixel with structured SfM-like errors (DESIGN.md "Real data": by
distance to a depth edge of > 0.5 m per pixel, 0-2 / 2-5 / 5-10 / > 10 px, 28 / 20 / 18 / 7 % outliers of
5-36 %, 91 % of them behind the surface, and median relative errors of 1.5 / 0.9 / 0.56 / 0.21 % on the
rest), instead of the dataset's COLMAP points. Every keyframe of the split through the library's default
path (robust initialiser, refiner with the mirror consensus and the gate, two passes), beside SD-tri, the
refiner's first pass ungated and the same keyframes with the dataset's own noisy COLMAP points. Usage:

    python crates/python/examples/corner_probe.py DATASET_ROOT [--split test-xd] [--seed 0] [--exact]
        [--points 1000] [--colmap-points N] [--cluster K] [--depth-scale 100] [--passes N]

Prints one line of mean l2 (metres) and one JSON line. Keyframes with no registered SfM pose (no COLMAP
points to compare with) are left out.
"""

import argparse
import json

import numpy as np
import terramesh as tm

# (distance to a depth edge below, outlier share, median relative error of the inliers)
BANDS = [(2, 0.28, 0.015), (5, 0.20, 0.009), (10, 0.18, 0.0056), (np.inf, 0.07, 0.0021)]


def box_sum(a, r):
    """Sum over the (2 r + 1)^2 window around each pixel, edges replicated."""
    c = np.cumsum(np.cumsum(np.pad(a, ((r + 1, r), (r + 1, r)), mode="edge"), 0), 1)
    return c[2 * r + 1:, 2 * r + 1:] - c[:-2 * r - 1, 2 * r + 1:] - c[2 * r + 1:, :-2 * r - 1] + c[:-2 * r - 1, :-2 * r - 1]


def corners(rgb, n, min_dist=5):
    """Row, column of the n strongest Shi-Tomasi corners of rgb (H, W, 3) uint8, at least min_dist apart."""
    g = rgb.astype(np.float64) @ [0.299, 0.587, 0.114] / 255.0
    p = np.pad(g, 1, mode="edge")
    gx = (p[:-2, 2:] + 2 * p[1:-1, 2:] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[1:-1, :-2] + p[2:, :-2])
    gy = (p[2:, :-2] + 2 * p[2:, 1:-1] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[:-2, 1:-1] + p[:-2, 2:])
    a, b, c = box_sum(gx * gx, 2), box_sum(gx * gy, 2), box_sum(gy * gy, 2)
    response = (a + c) / 2 - np.sqrt(((a - c) / 2) ** 2 + b ** 2)
    h, w = g.shape
    taken = np.zeros((h, w), bool)
    out = []
    for i in np.argsort(-response, axis=None, kind="stable"):
        r, col = divmod(int(i), w)
        if response[r, col] <= 0 or len(out) == n:
            break
        if not taken[r, col]:
            out.append((r, col))
            taken[max(0, r - min_dist):r + min_dist + 1, max(0, col - min_dist):col + min_dist + 1] = True
    return out


def edge_distance(depth, limit=11):
    """Pixels (4-connected steps, capped at limit) to the nearest pixel whose depth steps > 0.5 m to a neighbour."""
    h, w = depth.shape
    d = np.pad(depth, 1, mode="edge")
    edge = np.zeros((h, w), bool)
    for dr, dc in [(0, 1), (1, 0), (0, -1), (-1, 0)]:
        edge |= np.abs(depth - d[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]) > 0.5
    dist = np.full((h, w), float(limit))
    reached = edge
    for k in range(limit):
        dist[reached & (dist == limit)] = k
        p = np.pad(reached, 1)
        reached = reached | p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]
    return dist


def cluster_field(shape, rng, strength, cell=32):
    """A smooth random modulation of the outlier rate (mean 1 over the image): exp(k z - k^2 / 2) of a unit
    Gaussian field z, bilinear between independent draws every `cell` pixels, so that outliers come in
    patches (DESIGN.md "Real data": the nearest neighbour of a real outlier is one 55 % of the time, at a
    base rate of 17 %); strength k = 0 gives ones (i.i.d. outliers) and draws nothing."""
    if strength <= 0:
        return np.ones(shape)
    h, w = shape
    grid = rng.standard_normal((h // cell + 2, w // cell + 2))
    y, x = np.arange(h) / cell, np.arange(w) / cell
    y0, x0 = y.astype(int), x.astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    z = (grid[y0][:, x0] * (1 - fy) * (1 - fx) + grid[y0 + 1][:, x0] * fy * (1 - fx)
         + grid[y0][:, x0 + 1] * (1 - fy) * fx + grid[y0 + 1][:, x0 + 1] * fy * fx)
    z = (z - z.mean()) / max(z.std(), 1e-12)
    m = np.exp(strength * z)
    return m / m.mean()


def corner_samples(rgb, depth, n, rng, exact=False, cluster=0.0):
    """(rows, cols, truth, measured) of the n strongest corners with a ground-truth depth: measured is the
    truth with SfM-like errors by the corner's distance to a depth edge (BANDS), or the truth if exact.
    cluster > 0 modulates each band's outlier share by a smooth random field of that strength
    (cluster_field), rescaled so that the keyframe's expected outlier share stays the bands' (no share
    above 1), so outliers come in patches as real ones do; 0 draws them independently."""
    to_edge = edge_distance(depth)
    picked = [(r, c) for r, c in corners(rgb, n) if depth[r, c] > 0]
    bands = [next(b for b in BANDS if to_edge[r, c] < b[0]) for r, c in picked]
    share = np.array([b[1] for b in bands])
    if cluster > 0 and not exact and picked:
        field = cluster_field(depth.shape, rng, cluster)
        raw = share * np.array([field[r, c] for r, c in picked])
        lo, hi = 0.0, 1.0 / max(raw.min(), 1e-12)
        for _ in range(60):  # the scale that keeps the mean share: mean(min(1, s raw)) grows with s
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.minimum(1.0, mid * raw).mean() < share.mean() else (lo, mid)
        share = np.minimum(1.0, lo * raw)
    rows, cols, truth, measured = [], [], [], []
    for (r, c), (_, _, median), outliers in zip(picked, bands, share):
        z = depth[r, c]
        if exact:
            rel = 0.0
        elif rng.random() < outliers:
            rel = rng.uniform(0.05, 0.36) * (1.0 if rng.random() < 0.91 else -1.0)
        else:
            rel = rng.normal(0.0, median / 0.6745)
        rows.append(r)
        cols.append(c)
        truth.append(z)
        measured.append(z * (1.0 + rel))
    return np.array(rows, int), np.array(cols, int), np.array(truth, float), np.array(measured, float)


def outlier_clustering(rows, cols, truth, measured):
    """(share of points more than 5 % off, share of those whose nearest other point is also one): DESIGN.md's
    measure of how outliers cluster (real SfM: 17 % and 55 %)."""
    off = np.abs(measured / truth - 1.0) > 0.05
    if len(rows) < 2 or not off.any():
        return float(off.mean()) if len(rows) else 0.0, 0.0
    p = np.stack([rows, cols], 1).astype(float)
    d = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.argmin(1)
    return float(off.mean()), float(off[nearest[off]].mean())


def corner_depths(rgb, depth, n, rng, exact, cluster=0.0):
    """Sparse depth image (H, W) float64 metres: the ground truth at n corners, with SfM-like errors unless
    exact (their outliers clustered with cluster > 0: corner_samples)."""
    rows, cols, _, measured = corner_samples(rgb, depth, n, rng, exact, cluster)
    sparse = np.zeros_like(depth)
    sparse[rows, cols] = measured
    return sparse


def arguments(doc):
    """The probes' shared command line: DATA, the split, the corner depths' seed, count and errors."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--split", default="test-xd")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--colmap-points", type=int, help="the dataset's Pcds_N to read [default: --points]")
    ap.add_argument("--exact", action="store_true", help="the ground truth at the corners, no error, and the dataset's noiseless points")
    ap.add_argument("--cluster", type=float, default=0.0,
                    help="cluster the outliers in patches of this strength (cluster_field; corner_dataset.py's 2.0 matches the real 55 %%) [default: 0, independent]")
    ap.add_argument("--depth-scale", type=float, default=100.0)
    ap.add_argument("--passes", type=int, help="the refiner's passes [default: the library's, 2]")
    ap.add_argument("--consensus", choices=("mirror", "half-turn", "off"), default="mirror",
                    help="the refiner's consensus (off: one forward a pass and one pass unless --passes) [default: mirror]")
    return ap


def corner_keyframes(args, rng):
    """(rgb, depth, camera, COLMAP's sparse depths, corner depths) of every keyframe of args.split, the
    corner depths drawn from rng in keyframe order; keyframes with under 50 corners with a depth or no
    registered SfM pose (under 3 COLMAP points) left out."""
    for seq in tm.Dataset(args.data, args.depth_scale).sequences(args.split):
        for fid in seq.ids():
            # With --exact the dataset's points are its noiseless ones too (the ground truth at COLMAP's pixels).
            kf = seq.keyframe(fid, points=args.colmap_points or args.points, noisy=not args.exact)
            rgb, depth, cam, colmap = kf["rgb"], kf["depth"], kf["camera"], kf["sparse"]
            sparse = corner_depths(rgb, depth, args.points, rng, args.exact, args.cluster)
            if np.count_nonzero(sparse) >= 50 and np.count_nonzero(colmap) >= 3:
                yield rgb, depth, cam, colmap, sparse


def main():
    args = arguments(__doc__).parse_args()
    rng = np.random.default_rng(args.seed)
    gated = tm.Refiner(device="cpu", passes=args.passes, consensus=args.consensus)
    rows = []
    for rgb, depth, cam, colmap, sparse in corner_keyframes(args, rng):
        l2 = lambda v, f: tm.l2(v, f, cam, depth)[0]
        v0, f = tm.initialize(sparse, cam, grid=gated.grid)
        vs, fs = tm.sd_tri(sparse, cam)
        w0, _ = tm.initialize(colmap, cam, grid=gated.grid)
        v, report = gated.refine_with_report(rgb, sparse, cam, v0)
        rows.append([
            l2(v0, f), l2(v, f), l2(report["ungated"], f), l2(vs, fs),
            l2(w0, f), l2(gated.refine(rgb, colmap, cam, w0), f), report["gate"]["mean_weight"],
        ])
    r = np.array(rows)
    m = r.mean(0)
    pct = lambda a, b: 100.0 * (a / b - 1.0)
    summary = {
        "keyframes": len(r), "split": args.split, "seed": args.seed, "exact": args.exact, "cluster": args.cluster, "precision": gated.backbone_precision, "passes": gated.passes, "consensus": args.consensus,
        "init": m[0], "refined_gated": m[1], "refined_ungated": m[2], "sdtri": m[3],
        "harmed_gated": float(np.mean(r[:, 1] > 1.05 * r[:, 0])), "harmed_ungated": float(np.mean(r[:, 2] > 1.05 * r[:, 0])),
        "better_gated": int(np.sum(r[:, 1] < r[:, 0])), "kept": m[6], "colmap_init": m[4], "colmap_refined_gated": m[5],
    }
    print(
        f"{len(r)} keyframes, corner depths{' (exact)' if args.exact else ''}: init {m[0]:.3f}, refined {m[1]:.3f} ({pct(m[1], m[0]):+.1f} %), "
        f"ungated {m[2]:.3f} ({pct(m[2], m[0]):+.1f} %), SD-tri {m[3]:.3f}; harmed {100 * summary['harmed_gated']:.1f} % "
        f"(ungated {100 * summary['harmed_ungated']:.1f} %), better than init {summary['better_gated']} of {len(r)}, "
        f"offsets kept {100 * m[6]:.0f} % | "
        f"COLMAP points: init {m[4]:.3f}, refined {m[5]:.3f} ({pct(m[5], m[4]):+.1f} %)"
    )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
