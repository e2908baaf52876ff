"""Writes the committed seeds of the ingest fuzz targets (fuzz/seeds/{colmap_bin,colmap_text,opensfm}):
small pycolmap models (2 registered images, 6 points) in the targets' framing.

usage: fuzz_seeds.py FUZZ_SEEDS_DIR

- colmap_bin: u32 LE length of cameras.bin, u32 LE length of images.bin, then cameras.bin, images.bin,
  points3D.bin.
- colmap_text: cameras.txt, NUL, images.txt, NUL, points3D.txt.
- opensfm: reconstruction.json, NUL, tracks.csv.
"""
import os
import struct
import sys
import tempfile

import numpy as np
import pycolmap

sys.path.insert(0, os.path.dirname(__file__))
from colmap_fixtures import write_opensfm  # noqa: E402


def tiny(model, params):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=64, height=48, params=params, camera_id=1))
    rng = np.random.default_rng(3)
    pts = rng.uniform([-2, -1, 8], [2, 1, 10], (6, 3))
    for i in range(2):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.01 * i, 0.0, 0.02])), np.array([-0.5 * i, 0.1, 0.0]))
        kp = np.array([rec.cameras[1].img_from_cam(pose * p, check_cheirality=False) for p in pts])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"IMG_{i}.JPG", keypoints=kp, camera_id=1, image_id=i + 1), pose)
    rec.add_image_with_trivial_frame(pycolmap.Image(name="IMG_9.JPG", keypoints=np.zeros((0, 2)), camera_id=1, image_id=9))
    for j, p in enumerate(pts):
        track = pycolmap.Track()
        for i in range(2):
            track.add_element(i + 1, j)
        rec.add_point3D(p, track, np.array([j, j, j], dtype=np.uint8))
    rec.update_point_3d_errors()
    return rec


def main():
    out = sys.argv[1]
    for model, params in [("SIMPLE_RADIAL", [50.0, 32.0, 24.0, -0.05]), ("OPENCV", [50.0, 51.0, 32.0, 24.0, -0.05, 0.01, 0.001, -0.001])]:
        rec = tiny(model, params)
        with tempfile.TemporaryDirectory() as d:
            rec.write_binary(d)
            cams, imgs, pts = (open(os.path.join(d, f), "rb").read() for f in ("cameras.bin", "images.bin", "points3D.bin"))
            with open(os.path.join(out, "colmap_bin", f"{model.lower()}.bin"), "wb") as f:
                f.write(struct.pack("<II", len(cams), len(imgs)) + cams + imgs + pts)
            rec.write_text(d)
            cams, imgs, pts = (open(os.path.join(d, f), "rb").read() for f in ("cameras.txt", "images.txt", "points3D.txt"))
            with open(os.path.join(out, "colmap_text", f"{model.lower()}.txt"), "wb") as f:
                f.write(cams + b"\0" + imgs + b"\0" + pts)
            if model == "OPENCV":
                write_opensfm(rec, os.path.join(d, "opensfm"))
                js, tr = (open(os.path.join(d, "opensfm", f), "rb").read() for f in ("reconstruction.json", "tracks.csv"))
                with open(os.path.join(out, "opensfm", "brown.txt"), "wb") as f:
                    f.write(js + b"\0" + tr)


if __name__ == "__main__":
    main()
