"""A copy of a dataset whose sparse depths are image corners, made the way issue 19's real-data check (and
`corner_probe.py`) makes them, instead of COLMAP's points: for training the refiner on the sparse-depth
pattern of the real photographs. Every keyframe of the chosen splits keeps its image, camera and ground
truth (linked, not copied); its `Pcds_N` hold the N strongest Shi-Tomasi corners of the image (at least 5 px
apart) with DESIGN.md's structured SfM-like errors at the ground-truth depth
(`corner_probe.corner_samples`), their outliers in patches (`--cluster`; 0 gives the probe's independent
draws), `Pcds_N_gt` the same corners without error, for N = 500, 1000 and 2000 (the 1000 and 500 the
strongest of the 2000, as a real tracker keeps its best features). One seeded draw per keyframe (the seed,
the sequence and the frame), so the copy is the same on every run; an existing complete copy of a keyframe
is kept, so a stopped run resumes. Usage:

    python crates/python/examples/corner_dataset.py SRC DST [--splits train] [--seed 0] [--cluster 2.0]

Prints one line per sequence and the share of corner depths more than 5 % off.
"""

import argparse
import json
import os
import zlib

import numpy as np
from PIL import Image

from corner_probe import corner_samples

SIZES = (500, 1000, 2000)
# Outliers cluster as real ones do: with it the nearest corner of an outlier is one ~56 % of the time at a
# ~20 % outlier share (campus worlds at 512 px; 25 % with independent draws), DESIGN.md's real keyframe 55 %.
CLUSTER = 2.0


def save_png(path, img):
    """An image written atomically (a stopped run leaves no partial file under `path`)."""
    tmp = f"{path}.{os.getpid()}.tmp.png"
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)


def write_png(path, shape, rows, cols, metres, scale):
    """A sparse depth PNG in the dataset layout (16-bit, value = metres x scale, 0 = no depth), atomically."""
    img = np.zeros(shape, np.uint16)
    img[rows, cols] = np.clip(np.rint(metres * scale), 1, 65535).astype(np.uint16)
    save_png(path, img)


def link(src, dst):
    if not os.path.lexists(dst):
        os.symlink(os.path.abspath(src), dst)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--splits", default="train", help="comma-separated splits to copy [default: train]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cluster", type=float, default=CLUSTER,
                    help=f"strength of the outliers' clustering (corner_probe.cluster_field; 0: independent) [default: {CLUSTER}]")
    args = ap.parse_args()
    if os.path.abspath(args.src) == os.path.abspath(args.dst):
        raise SystemExit("corner_dataset: DST must differ from SRC")
    with open(os.path.join(args.src, "manifest.json")) as f:
        manifest = json.load(f)
    scale = float(manifest["config"]["camera"]["depth_scale"])
    os.makedirs(args.dst, exist_ok=True)
    manifest["sparse_depths"] = {"kind": "image corners (corner_dataset.py)", "seed": args.seed, "cluster": args.cluster, "source": os.path.abspath(args.src)}
    with open(os.path.join(args.dst, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    for split in args.splits.split(","):
        for seq in sorted(os.listdir(os.path.join(args.src, split))):
            s, d = os.path.join(args.src, split, seq), os.path.join(args.dst, split, seq)
            if not os.path.isdir(s):
                continue
            os.makedirs(d, exist_ok=True)
            for name in os.listdir(s):
                if not name.startswith("Pcds_"):
                    link(os.path.join(s, name), os.path.join(d, name))
            for n in SIZES:
                for suffix in ("", "_gt"):
                    os.makedirs(os.path.join(d, f"Pcds_{n}{suffix}"), exist_ok=True)
            off, total = 0, 0
            for png in sorted(os.listdir(os.path.join(s, "Images"))):
                targets = [os.path.join(d, f"Pcds_{n}{x}", png) for n in SIZES for x in ("", "_gt")]
                if all(os.path.exists(t) for t in targets):
                    continue
                rgb = np.array(Image.open(os.path.join(s, "Images", png)).convert("RGB"))
                depth = np.array(Image.open(os.path.join(s, "Depths", png))).astype(np.float64) / scale
                rng = np.random.default_rng([args.seed, zlib.crc32(f"{split}/{seq}/{png}".encode())])
                rows, cols, exact, noisy = corner_samples(rgb, depth, max(SIZES), rng, cluster=args.cluster)
                off += int(np.sum(np.abs(noisy / exact - 1.0) > 0.05))
                total += len(rows)
                for n in SIZES:
                    k = min(n, len(rows))
                    write_png(os.path.join(d, f"Pcds_{n}_gt", png), depth.shape, rows[:k], cols[:k], exact[:k], scale)
                    write_png(os.path.join(d, f"Pcds_{n}", png), depth.shape, rows[:k], cols[:k], noisy[:k], scale)
            share = f"{100.0 * off / total:.1f} % of {total} corner depths > 5 % off" if total else "kept"
            print(f"{split}/{seq}: {share}", flush=True)


if __name__ == "__main__":
    main()
