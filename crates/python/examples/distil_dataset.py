"""A copy of a dataset whose ground-truth depths are what the refiner's test-time turns make of each
keyframe, for distilling `--turns 4` (four times the default path's cost) into the one forward pass the
keyframe budget allows. Every keyframe of the chosen splits keeps its image, camera and sparse depths
(linked, not copied); its `Depths` image becomes the depth the teacher's mesh renders: the keyframe's
initial mesh refined by `Refiner(turns=N)` from its own noisy `Pcds_P` (`--exact`: `Pcds_P_gt`) (the default path under each turn,
the median per vertex), rendered where the ground truth is valid (elsewhere 0, as in the ground truth),
or `--blend` of it and the ground truth (1: the teacher's depth alone). Training on this copy next to
the dataset itself puts the turns' agreement into the targets. The teacher is `$TERRAMESH_MODEL` or the
bundled model. An existing complete keyframe is kept, so a stopped run resumes; files are written
atomically. Usage:

    python crates/python/examples/distil_dataset.py SRC DST [--splits train] [--turns 4] [--points 1000]
        [--exact] [--blend 1.0]

Prints one line per sequence: the mean l2 (metres) of the initial and the teacher's meshes against the
ground truth, so the teacher's targets can be checked against what they replace.
"""

import argparse
import json
import os

import numpy as np
import terramesh as tm

from corner_dataset import link, save_png


def write_depth(path, metres, scale):
    """A depth PNG in the dataset layout (16-bit, value = metres x scale, 0 = none), atomically."""
    save_png(path, np.where(metres > 0, np.clip(np.rint(metres * scale), 1, 65535), 0).astype(np.uint16))


def teacher_depth(refiner, kf, blend):
    """(target depth (H, W) metres, l2 of the initial mesh, l2 of the teacher's) of one keyframe."""
    cam, gt = kf["camera"], kf["depth"]
    v0, f = tm.initialize(kf["sparse"], cam, grid=refiner.grid)
    v = refiner.refine(kf["rgb"], kf["sparse"], cam, v0)
    rendered = tm.render_depth(v, f, cam)
    valid = gt > 0
    # A valid pixel the teacher's mesh does not reach keeps its ground truth.
    taught = np.where(rendered > 0, blend * rendered + (1.0 - blend) * gt, gt)
    return np.where(valid, taught, 0.0), tm.l2(v0, f, cam, gt)[0], tm.l2(v, f, cam, gt)[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--splits", default="train", help="comma-separated splits to copy [default: train]")
    ap.add_argument("--turns", type=int, default=4, choices=(1, 2, 4), help="the teacher's turns [default: 4]")
    ap.add_argument("--points", type=int, default=1000, help="the teacher's sparse depths, Pcds_P [default: 1000]")
    ap.add_argument("--exact", action="store_true", help="teach from the exact sparse depths, Pcds_P_gt")
    ap.add_argument("--blend", type=float, default=1.0,
                    help="share of the teacher's depth in the target, the rest the ground truth's [default: 1]")
    args = ap.parse_args()
    if os.path.abspath(args.src) == os.path.abspath(args.dst):
        raise SystemExit("distil_dataset: DST must differ from SRC")
    if not 0.0 <= args.blend <= 1.0:
        raise SystemExit(f"distil_dataset: --blend must be in [0, 1], not {args.blend}")
    with open(os.path.join(args.src, "manifest.json")) as f:
        manifest = json.load(f)
    scale = float(manifest["config"]["camera"]["depth_scale"])
    refiner = tm.Refiner(device="cpu", turns=args.turns)
    os.makedirs(args.dst, exist_ok=True)
    manifest["depths"] = {"kind": "teacher (distil_dataset.py)", "turns": args.turns, "points": args.points, "exact": args.exact,
                          "blend": args.blend, "model": os.environ.get("TERRAMESH_MODEL", "bundled"),
                          "source": os.path.abspath(args.src)}
    tmp = os.path.join(args.dst, f"manifest.json.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=2)
    os.replace(tmp, os.path.join(args.dst, "manifest.json"))
    dataset = tm.Dataset(args.src, scale)
    for split in args.splits.split(","):
        for seq in dataset.sequences(split):
            s, d = str(seq.path), os.path.join(args.dst, split, seq.name)
            os.makedirs(os.path.join(d, "Depths"), exist_ok=True)
            for name in os.listdir(s):
                if name != "Depths":
                    link(os.path.join(s, name), os.path.join(d, name))
            before, after, untaught = [], [], 0
            pcds = f"Pcds_{args.points}{'_gt' if args.exact else ''}"
            for fid in seq.ids():
                target = os.path.join(d, "Depths", f"{fid}.png")
                if os.path.exists(target):
                    continue
                if not os.path.exists(os.path.join(s, pcds, f"{fid}.png")):
                    # No sparse depths to teach from (structure from motion failed): the ground truth stays.
                    link(os.path.join(s, "Depths", f"{fid}.png"), target)
                    untaught += 1
                    continue
                kf = seq.keyframe(fid, points=args.points, noisy=not args.exact)
                depth, l2_init, l2_teacher = teacher_depth(refiner, kf, args.blend)
                write_depth(target, depth, scale)
                before.append(l2_init)
                after.append(l2_teacher)
            line = f"init {np.mean(before):.3f} m, teacher {np.mean(after):.3f} m over {len(before)} keyframes" if before else "kept"
            if untaught:
                line += f"; {untaught} without {pcds} keep their ground truth"
            print(f"{split}/{seq.name}: {line}", flush=True)


if __name__ == "__main__":
    main()
