"""Writes COLMAP models with pycolmap for the ingest tests, and what pycolmap itself says about them.

usage: colmap_fixtures.py OUT_DIR

For each supported camera model, OUT_DIR/<MODEL>/{txt,bin}/ holds one reconstruction (4 registered
images seeing 60 points, of which some have track length 2 and one a large reprojection error, and
one image without a pose), and OUT_DIR/<MODEL>/truth.json pycolmap's values: camera parameters, each
image's cam_from_world, every point, and projections (img_from_cam) and unprojections (cam_from_img)
of test points. OUT_DIR/mixed/txt is a model whose two registered images have different sizes.
"""
import json
import os
import sys

import numpy as np
import pycolmap

MODELS = {
    "SIMPLE_PINHOLE": [420.0, 321.5, 239.0],
    "PINHOLE": [420.0, 432.0, 318.0, 242.5],
    "SIMPLE_RADIAL": [420.0, 320.0, 240.0, -0.07],
    "RADIAL": [420.0, 320.0, 240.0, -0.09, 0.02],
    "OPENCV": [418.0, 425.0, 322.0, 237.0, -0.08, 0.015, 0.0012, -0.0009],
}
W, H = 640, 480


def build(model, params, rng, sizes=None):
    rec = pycolmap.Reconstruction()
    sizes = sizes or [(W, H)]
    for cid, (w, h) in enumerate(sizes, start=1):
        cam = pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=cid)
        rec.add_camera_with_trivial_rig(cam)
    pts = rng.uniform([-6, -4, 18], [6, 4, 24], (60, 3))
    poses = []
    for i in range(4):
        rot = pycolmap.Rotation3d(np.array([0.02 * i, -0.01 * i, 0.005]))
        poses.append(pycolmap.Rigid3d(rot, np.array([-0.8 * i, 0.1 * i, 0.3])))
    n_img = 4 if len(sizes) == 1 else 2
    for i in range(n_img):
        cid = 1 if len(sizes) == 1 else i + 1
        cam = rec.cameras[cid]
        kp = np.array([cam.img_from_cam(poses[i] * p, check_cheirality=False) for p in pts])
        if i == 1:
            kp[5] += [10.0, -8.0]  # point 6: 12.8 px off in one of four views, mean error 3.2 px
        img = pycolmap.Image(name=f"DJI_{i:04d}.JPG", keypoints=kp, camera_id=cid, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, poses[i])
    # An image the mapper did not register.
    img = pycolmap.Image(name="DJI_9999.JPG", keypoints=np.zeros((0, 2)), camera_id=1, image_id=10)
    rec.add_image_with_trivial_frame(img)
    for j, p in enumerate(pts):
        track = pycolmap.Track()
        views = range(n_img) if j % 10 != 3 else range(2)  # every tenth point seen twice only
        for i in views:
            track.add_element(i + 1, j)
        rec.add_point3D(p, track, np.array([j, 2 * j, 3 * j], dtype=np.uint8))
    rec.update_point_3d_errors()
    return rec


def main():
    out = sys.argv[1]
    rng = np.random.default_rng(7)
    for model, params in MODELS.items():
        rec = build(model, params, rng)
        for form in ["txt", "bin"]:
            d = os.path.join(out, model, form)
            os.makedirs(d, exist_ok=True)
            (rec.write_text if form == "txt" else rec.write_binary)(d)
        cam = rec.cameras[1]
        cam_pts = np.concatenate([rng.uniform([-0.7, -0.5, 1], [0.7, 0.5, 1], (200, 3)) * rng.uniform(1, 50, (200, 1))])
        pixels = rng.uniform([0, 0], [W, H], (200, 2))
        truth = {
            "params": list(cam.params),
            "images": {
                str(i): {
                    "name": im.name,
                    "registered": im.has_pose,
                    "cam_from_world": im.cam_from_world().matrix().tolist() if im.has_pose else None,
                }
                for i, im in rec.images.items()
            },
            "points": {str(k): {"xyz": list(p.xyz), "error": p.error, "track": len(p.track.elements)} for k, p in rec.points3D.items()},
            "cam_points": cam_pts.tolist(),
            "projected": cam.img_from_cam(cam_pts).tolist(),
            "pixels": pixels.tolist(),
            "unprojected": cam.cam_from_img(pixels).tolist(),
        }
        with open(os.path.join(out, model, "truth.json"), "w") as f:
            json.dump(truth, f)
    rec = build("SIMPLE_RADIAL", MODELS["SIMPLE_RADIAL"], rng, sizes=[(W, H), (480, 640)])
    d = os.path.join(out, "mixed", "txt")
    os.makedirs(d, exist_ok=True)
    rec.write_text(d)


main()
