"""Writes COLMAP models with pycolmap for the ingest tests, and what pycolmap itself says about them.

usage: colmap_fixtures.py OUT_DIR

For each supported camera model, OUT_DIR/<MODEL>/{txt,bin}/ holds one reconstruction (4 registered
images seeing 60 points, of which some have track length 2 and one a large reprojection error, and
one image without a pose), and OUT_DIR/<MODEL>/truth.json pycolmap's values: camera parameters, each
image's cam_from_world, every point, and projections (img_from_cam) and unprojections (cam_from_img)
of test points. OUT_DIR/{OPENCV,RADIAL}/odm is the same reconstruction as an OpenDroneMap project
(opensfm/reconstruction.json with a `brown` or `perspective` camera, opensfm/tracks.csv). OUT_DIR/mixed/txt is a model whose two registered images have different sizes.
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
    "FULL_OPENCV": [418.0, 425.0, 322.0, 237.0, -0.08, 0.015, 0.0012, -0.0009, 0.004, 0.01, -0.002, 0.001],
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
        # A 2 x 2 block of views, so the camera centres span a plane (a GPS alignment is unique).
        poses.append(pycolmap.Rigid3d(rot, np.array([-0.8 * (i % 2), -0.6 * (i // 2), 0.3 + 0.05 * i])))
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


def rotation_vector(r):
    """The angle-axis vector of a rotation matrix (the log map; angles here are far from 0 and pi)."""
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return (axis * angle).tolist()


def write_opensfm(rec, d):
    """The reconstruction in OpenSfM's documented layout: reconstruction.json and tracks.csv, with
    camera parameters and feature positions normalised by max(width, height)."""
    os.makedirs(d, exist_ok=True)
    cam = rec.cameras[1]
    w, h = cam.width, cam.height
    size = max(w, h)
    p = list(cam.params)
    if cam.model_name == "RADIAL":
        c = {"projection_type": "perspective", "width": w, "height": h, "focal": p[0] / size, "k1": p[3], "k2": p[4]}
    else:
        c = {"projection_type": "brown", "width": w, "height": h, "focal_x": p[0] / size, "focal_y": p[1] / size,
             "c_x": (p[2] - w / 2) / size, "c_y": (p[3] - h / 2) / size, "k1": p[4], "k2": p[5], "p1": p[6], "p2": p[7], "k3": 0.0}
    shots = {}
    lines = ["OPENSFM_TRACKS_VERSION_v2"]
    for i, im in rec.images.items():
        if not im.has_pose:
            continue
        cfw = im.cam_from_world()
        shots[im.name] = {"camera": "v2 test camera", "rotation": rotation_vector(cfw.rotation.matrix()), "translation": list(cfw.translation)}
        for k, p2 in enumerate(im.points2D):
            x = (p2.xy[0] - w / 2) / size
            y = (p2.xy[1] - h / 2) / size
            track = p2.point3D_id if p2.has_point3D() else 100000 + k
            lines.append(f"{im.name}\t{track}\t{k}\t{float(x)!r}\t{float(y)!r}\t0.01\t10\t20\t30\t-1\t-1")
    points = {str(k): {"coordinates": list(pt.xyz), "color": [float(c) for c in pt.color]} for k, pt in rec.points3D.items()}
    with open(os.path.join(d, "reconstruction.json"), "w") as f:
        json.dump([{"cameras": {"v2 test camera": c}, "shots": shots, "points": points}], f)
    with open(os.path.join(d, "tracks.csv"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    out = sys.argv[1]
    rng = np.random.default_rng(7)
    for model, params in MODELS.items():
        rec = build(model, params, rng)
        for form in ["txt", "bin"]:
            d = os.path.join(out, model, form)
            os.makedirs(d, exist_ok=True)
            (rec.write_text if form == "txt" else rec.write_binary)(d)
        if model in ("OPENCV", "RADIAL"):
            write_opensfm(rec, os.path.join(out, model, "odm", "opensfm"))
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
