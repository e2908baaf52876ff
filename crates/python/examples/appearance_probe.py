"""Does the refiner's gain survive real capture's appearance? Every keyframe of a split, with sparse depths
made as issue 19's real-data check makes them (image corners with structured SfM-like errors:
corner_probe.py), refined from its own image and from the same image changed towards the statistics of
real aerial images (DESIGN.md "Real data": more cast shadow, more fine texture and hard edges, saturation
that varies widely between captures, JPEG): darker shadows (a tone curve on the HSV value), brighter,
half and 1.6 times the saturation, sharpened, sensor noise, JPEG, all of these at once in moderate
strength (`real`), and an all-black image (no image to use). The sparse depths are the same for every
variant (corners of the original image, one seeded draw per keyframe), so only the image the refiner
sees changes. For each variant: the image statistics DESIGN.md compares (dark share, median /
90th-percentile grey-level gradient, mean absolute Laplacian, saturation; the mean over keyframes), the
mean l2 of the default path (robust initialiser, mirror consensus, gate) and of the refiner ungated, the
change against the initial mesh, the share of the offsets the gate kept, the share of keyframes harmed
(> 5 % worse than their initial mesh) and, for the original and `real` images, the same with the image
mirrored left-right (image use). Usage:

    python crates/python/examples/appearance_probe.py DATASET_ROOT [--split test-xd] [--seed 0]
        [--points 1000] [--colmap-points N] [--exact] [--cluster K] [--depth-scale 100] [--variants none,shadow,...]

Prints a table (markdown) and one JSON line.
"""

import io
import json
import os
import sys

import numpy as np
import terramesh as tm
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from corner_probe import arguments, corner_depths  # noqa: E402

GREY = np.array([0.299, 0.587, 0.114])


def shadow(x, gamma):
    """A tone curve on the HSV value v -> v^gamma, hue and saturation kept (gamma > 1: darker darks)."""
    v = x.max(axis=2, keepdims=True)
    return x * np.where(v > 0, np.power(np.maximum(v, 1e-6), gamma - 1.0), 0.0)


def saturate(x, s):
    g = (x @ GREY)[..., None]
    return g + s * (x - g)


def blur3(x):
    p = np.pad(x, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return sum(p[r:r + x.shape[0], c:c + x.shape[1]] for r in range(3) for c in range(3)) / 9.0


def jpeg(x, quality):
    buf = io.BytesIO()
    Image.fromarray(to_u8(x)).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), dtype=np.float64) / 255.0


def to_u8(x):
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def variant(name, rgb, rng):
    """The keyframe's image (uint8) changed by `name`; pixels without data (black) stay black."""
    x = rgb.astype(np.float64) / 255.0
    if name == "none":
        y = x
    elif name == "shadow":
        y = shadow(x, 1.6)
    elif name == "bright":
        y = x * 1.3
    elif name == "desat":
        y = saturate(x, 0.5)
    elif name == "sat":
        y = saturate(x, 1.6)
    elif name == "sharp":
        y = x + 1.0 * (x - blur3(x))
    elif name == "noise":
        y = x + rng.normal(0.0, 0.02, x.shape)
    elif name == "jpeg":
        y = jpeg(x, 60)
    elif name == "black":
        return np.zeros_like(rgb)
    elif name == "real":
        y = jpeg(shadow(saturate(x + 0.8 * (x - blur3(x)), 0.7), 1.3), 80)
    else:
        raise SystemExit(f"unknown variant {name!r}")
    y = to_u8(y)
    y[rgb.max(axis=2) == 0] = 0
    return np.ascontiguousarray(y)


def image_stats(rgb):
    """DESIGN.md's statistics over pixels with data: dark share, median / p90 gradient, |Laplacian|, saturation."""
    x = rgb.astype(np.float64) / 255.0
    ok = rgb.max(axis=2) > 0
    if not ok.any():
        return [np.nan] * 5
    mx, mn = x.max(axis=2), x.min(axis=2)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-12), 0.0)
    g = x @ GREY
    inner = np.zeros_like(ok)
    inner[1:-1, 1:-1] = ok[1:-1, 1:-1] & ok[:-2, 1:-1] & ok[2:, 1:-1] & ok[1:-1, :-2] & ok[1:-1, 2:]
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[1:-1, 1:-1] = 0.5 * (g[1:-1, 2:] - g[1:-1, :-2])
    gy[1:-1, 1:-1] = 0.5 * (g[2:, 1:-1] - g[:-2, 1:-1])
    lap = np.zeros_like(g)
    lap[1:-1, 1:-1] = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4 * g[1:-1, 1:-1]
    grad = np.hypot(gx, gy)[inner]
    return [np.mean(mx[ok] < 0.2), np.median(grad), np.quantile(grad, 0.9), np.mean(np.abs(lap[inner])), np.mean(sat[ok])]


def main():
    ap = arguments(__doc__)
    ap.add_argument("--variants", default="none,shadow,bright,desat,sat,sharp,noise,jpeg,real,black")
    args = ap.parse_args()
    names = args.variants.split(",")
    mirrored = [n for n in names if n in ("none", "real")]
    refiner = tm.Refiner(device="cpu")
    rows, stats = [], {n: [] for n in names}
    for seq in tm.Dataset(args.data, args.depth_scale).sequences(args.split):
        for fid in seq.ids():
            kf = seq.keyframe(fid, points=args.colmap_points or args.points, noisy=True)
            rgb, depth, cam = kf["rgb"], kf["depth"], kf["camera"]
            # One seeded draw per keyframe: the same sparse depths for every variant.
            rng = np.random.default_rng([args.seed, len(rows)])
            sparse = corner_depths(rgb, depth, args.points, rng, args.exact, args.cluster)
            if np.count_nonzero(sparse) < 50:
                continue
            l2 = lambda v, f: tm.l2(v, f, cam, depth)[0]
            v0, f = tm.initialize(sparse, cam, grid=refiner.grid)

            def run(img):
                """(gated l2, ungated l2, share of the offsets the gate kept) from one refinement."""
                v, report = refiner.refine_with_report(img, sparse, cam, v0)
                return l2(v, f), l2(report["ungated"], f), report["gate"]["mean_weight"]

            row = {"init": l2(v0, f), "sdtri": l2(*tm.sd_tri(sparse, cam))}
            for n in names:
                img = variant(n, rgb, np.random.default_rng([args.seed, len(rows), 1]))
                stats[n].append(image_stats(img))
                row[n] = run(img)
                if n in mirrored:
                    m = np.ascontiguousarray(img[:, ::-1])
                    row[n + "/mirrored"] = run(m)
            rows.append(row)
    if not rows:
        raise SystemExit("no keyframe with enough corner depths")
    init = np.array([r["init"] for r in rows])
    out = {"keyframes": len(rows), "split": args.split, "seed": args.seed, "exact": args.exact, "points": args.points,
           "precision": refiner.backbone_precision, "init": init.mean(), "sdtri": float(np.mean([r["sdtri"] for r in rows])),
           "variants": {}}
    pct = lambda a, b: 100.0 * (a / b - 1.0)
    print(f"{len(rows)} keyframes of {args.split}, corner depths{' (exact)' if args.exact else ''}: "
          f"init {init.mean():.3f}, SD-tri {out['sdtri']:.3f}")
    print("| image | dark | gradient median / p90 | abs Laplacian | saturation | gated (vs init) | kept | harmed | ungated (vs init) | harmed |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for key in [k for n in names for k in ([n] + ([n + "/mirrored"] if n in mirrored else []))]:
        v = np.array([r[key] for r in rows])
        g, u, kept = v[:, 0], v[:, 1], v[:, 2]
        s = np.mean(stats[key.split("/")[0]], axis=0)
        out["variants"][key] = {"gated": g.mean(), "ungated": u.mean(), "kept": kept.mean(), "harmed_gated": float(np.mean(g > 1.05 * init)),
                                "harmed_ungated": float(np.mean(u > 1.05 * init)), "better_gated": int(np.sum(g < init)),
                                **{k: (None if np.isnan(x) else x) for k, x in zip(
                                    ["dark", "gradient_median", "gradient_p90", "abs_laplacian", "saturation"], s)}}
        stat = f"{100 * s[0]:.1f} % | {s[1]:.3f} / {s[2]:.3f} | {s[3]:.3f} | {s[4]:.2f}"
        print(f"| {key} | {stat} | {g.mean():.3f} ({pct(g.mean(), init.mean()):+.1f} %) | {100 * kept.mean():.0f} % | {100 * np.mean(g > 1.05 * init):.1f} % "
              f"| {u.mean():.3f} ({pct(u.mean(), init.mean()):+.1f} %) | {100 * np.mean(u > 1.05 * init):.1f} % |")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
