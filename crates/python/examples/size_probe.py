"""The refiner on keyframes of other sizes than the 512 x 512 px it was trained at, as real cameras give
them: each keyframe of a split as it is, cropped to 512 x 384 and 384 x 512 (the camera's principal point
moved with the crop) and enlarged 2 and 4 times (each pixel a k x k block, the camera scaled, the same
corner depths moved to the block centres, so the initial mesh is the same surface). Sparse depths made as
issue 19's real-data check makes them (corner_probe.py). Per size: mean l2 of the initial mesh and of the
default path (mirror consensus and gate), the share of offsets the gate kept and the median time of
`Refiner.refine_with_report` (conversions of the NumPy arrays included). Usage:

    python crates/python/examples/size_probe.py DATASET_ROOT [--split test-xd] [--seed 0] [--points 1000]
        [--depth-scale 100] [--keyframes 6]

Prints one line per size and one JSON line.
"""

import json
import os
import sys
import time

import numpy as np
import terramesh as tm

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from corner_probe import arguments, corner_depths  # noqa: E402

SIZES = ["as is", "crop 512x384", "crop 384x512", "enlarged 2x", "enlarged 4x"]


def crop(rgb, depth, cam, w, h):
    """The centre w x h of a keyframe, its camera's principal point moved with it."""
    y0, x0 = (cam.height - h) // 2, (cam.width - w) // 2
    c = tm.Camera(cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, w, h)
    return rgb[y0:y0 + h, x0:x0 + w].copy(), depth[y0:y0 + h, x0:x0 + w].copy(), c


def enlarge(a, k):
    """Every pixel of an (H, W[, C]) array as a k x k block."""
    return np.repeat(np.repeat(a, k, axis=0), k, axis=1)


def main():
    ap = arguments(__doc__)
    ap.add_argument("--keyframes", type=int, default=6, help="keyframes per sequence")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    refiner = tm.Refiner(device="cpu")
    rows = {s: [] for s in SIZES}
    for seq in tm.Dataset(args.data, args.depth_scale).sequences(args.split):
        for fid in seq.ids()[: args.keyframes]:
            kf = seq.keyframe(fid, points=args.points, noisy=True)
            rgb, depth, cam = kf["rgb"], kf["depth"], kf["camera"]
            draw = rng.integers(1 << 30)
            base = corner_depths(rgb, depth, args.points, np.random.default_rng(draw), args.exact, args.cluster)
            for size in SIZES:
                if size.startswith("crop"):
                    w, h = (512, 384) if "512x384" in size else (384, 512)
                    r, d, c = crop(rgb, depth, cam, w, h)
                    sparse = corner_depths(r, d, args.points, np.random.default_rng(draw), args.exact, args.cluster)
                elif size.startswith("enlarged"):
                    k = int(size.split()[1][0])
                    r, d = enlarge(rgb, k), enlarge(depth, k)
                    c = tm.Camera(cam.fx * k, cam.fy * k, cam.cx * k, cam.cy * k, cam.width * k, cam.height * k)
                    sparse = np.zeros_like(d)
                    ys, xs = np.nonzero(base)
                    sparse[ys * k + k // 2, xs * k + k // 2] = base[ys, xs]
                else:
                    r, d, c, sparse = rgb, depth, cam, base
                v0, f = tm.initialize(sparse, c, grid=refiner.grid)
                t = time.perf_counter()
                v, report = refiner.refine_with_report(r, sparse, c, v0)
                seconds = time.perf_counter() - t
                rows[size].append([tm.l2(v0, f, c, d)[0], tm.l2(v, f, c, d)[0], report["gate"]["mean_weight"], seconds])
    summary = {}
    for size, r in rows.items():
        r = np.array(r)
        m = r.mean(0)
        summary[size] = {"keyframes": len(r), "init": m[0], "refined": m[1], "kept": m[2], "refine_ms_median": 1000 * float(np.median(r[:, 3]))}
        print(
            f"{size:13s} {len(r)} keyframes: init {m[0]:.3f}, refined {m[1]:.3f} ({100 * (m[1] / m[0] - 1):+.1f} %), "
            f"kept {100 * m[2]:.0f} %, refine {summary[size]['refine_ms_median']:.0f} ms (median)"
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
