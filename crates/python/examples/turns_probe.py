"""Quarter-turn averaging at test time: does the default path gain from refining each keyframe four times,
turned by 0, 90, 180 and 270 degrees (image, sparse depths and camera alike; the refiner was trained with
these symmetries in its augmentation), and combining the four meshes per vertex? Each turn runs the
library's whole default path (its own initial mesh fitted to the turned sparse depths, refiner with the
mirror consensus and the gate, two passes); the turned meshes are turned back into the keyframe's camera
frame and onto its grid, and each vertex of the keyframe's initial mesh is moved along its ray to the mean
or the median (of four: the mean of the middle two) of the four depths. Beside: the initial mesh, the
four initial meshes averaged the same way (what averaging alone gives), the default path (turn 0) and the
half turn (turns 0 and 180). Sparse depths at image corners (corner_probe.py's) and the dataset's COLMAP
points. The median is what the library's `Refiner(turns=4)` / `--turns 4` returns, to the last bit
(tests/test_bindings.py). It costs four times the default path. Usage:

    python crates/python/examples/turns_probe.py DATASET_ROOT [--split test-xd] [--seed 0] [--points 1000]
        [--colmap-points N] [--exact] [--cluster K] [--depth-scale 100] [--passes N] [--consensus MODE]

Prints one line of mean l2 (metres) and one JSON line.
"""

import json

import numpy as np
import terramesh as tm

from corner_probe import arguments, corner_keyframes


def turn_camera(cam):
    """The camera of the image turned a quarter clockwise (np.rot90(image, -1)): pixel (u, v) moves to
    (H - v, u), the camera-frame point (x, y, z) to (-y, x, z)."""
    return tm.Camera(cam.fy, cam.fx, cam.height - cam.cy, cam.cx, cam.height, cam.width)


def turn_image(a):
    """An (H, W, ...) array turned a quarter clockwise, as turn_camera sees it."""
    return np.ascontiguousarray(np.rot90(a, -1))


def turned_back(v, q, grid):
    """Vertices (grid * grid, 3) of a mesh over the grid of the keyframe turned q quarters, in the keyframe's
    camera frame and in the order of its grid (vertex (r, c) of the turned grid is the keyframe's vertex
    (grid - 1 - c, r))."""
    p = np.asarray(v, float)
    for _ in range(q):
        p = np.stack([p[:, 1], -p[:, 0], p[:, 2]], 1)
    return np.rot90(p.reshape(grid, grid, 3), q).reshape(-1, 3)


def along_rays(v0, z):
    """The initial vertices v0 moved along their rays to depths z."""
    return v0 * (z / v0[:, 2])[:, None]


def turned_depths(refiner, rgb, sparse, cam, grid):
    """(initial, refined) vertex depths of the four turns, each (4, grid * grid), on the keyframe's grid."""
    inits, refined = [], []
    for q in range(4):
        if q:
            cam, rgb, sparse = turn_camera(cam), turn_image(rgb), turn_image(sparse)
        w0, _ = tm.initialize(sparse, cam, grid=grid)
        w = refiner.refine(rgb, sparse, cam, w0)
        inits.append(turned_back(w0, q, grid)[:, 2])
        refined.append(turned_back(w, q, grid)[:, 2])
    return np.array(inits), np.array(refined)


def main():
    args = arguments(__doc__).parse_args()
    rng = np.random.default_rng(args.seed)
    refiner = tm.Refiner(device="cpu", passes=args.passes, consensus=args.consensus)
    g = refiner.grid
    rows = []
    for rgb, depth, cam, colmap, sparse in corner_keyframes(args, rng):
        row = []
        for sp in (sparse, colmap):
            v0, f = tm.initialize(sp, cam, grid=g)
            z0, z = turned_depths(refiner, rgb, sp, cam, g)
            l2 = lambda zz: tm.l2(along_rays(v0, zz), f, cam, depth)[0]
            row += [tm.l2(v0, f, cam, depth)[0], l2(z0.mean(0)), l2(z[0]), l2(z[[0, 2]].mean(0)), l2(z.mean(0)), l2(np.median(z, 0))]
        rows.append(row)
    r = np.array(rows)
    m = r.mean(0)
    names = ["init", "init_turns", "default", "half_turn", "turns_mean", "turns_median"]
    summary = {"keyframes": len(r), "split": args.split, "seed": args.seed, "exact": args.exact, "cluster": args.cluster,
               "consensus": args.consensus, "passes": refiner.passes}
    summary.update({k: m[i] for i, k in enumerate(names)})
    summary.update({"colmap_" + k: m[6 + i] for i, k in enumerate(names)})
    summary["better_median"] = int(np.sum(r[:, 5] < r[:, 2]))
    # Keyframes the four turns' median leaves more than 5 % worse than their initial mesh (issue 19's harm).
    summary["harmed_median"] = float(np.mean(r[:, 5] > 1.05 * r[:, 0]))
    summary["colmap_harmed_median"] = float(np.mean(r[:, 11] > 1.05 * r[:, 6]))
    pct = lambda a, b: 100.0 * (a / b - 1.0)
    print(f"{len(r)} keyframes, corner depths: init {m[0]:.3f} (four turns {m[1]:.3f}), default {m[2]:.3f}, half turn {m[3]:.3f} "
          f"({pct(m[3], m[2]):+.1f} %), four turns mean {m[4]:.3f} ({pct(m[4], m[2]):+.1f} %), median {m[5]:.3f} ({pct(m[5], m[2]):+.1f} %; "
          f"better on {summary['better_median']} of {len(r)}) | COLMAP points: default {m[8]:.3f}, half turn {m[9]:.3f}, "
          f"four turns mean {m[10]:.3f}, median {m[11]:.3f} ({pct(m[11], m[8]):+.1f} %)")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
