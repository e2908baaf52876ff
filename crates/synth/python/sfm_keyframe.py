#!/usr/bin/env python3
"""Structure from motion for TerraMesh keyframes: COLMAP (through pycolmap 4.2.1) on each keyframe and
its grid neighbours, the way the TerrainMesh paper ran OpenSfM on five images per keyframe.

Usage: sfm_keyframe.py JOBS.json      (or: sfm_keyframe.py --version)

JOBS.json:
    {"image_dir": str, "work_dir": str,
     "camera": {"f": float, "cx": float, "cy": float, "width": int, "height": int},
     "seed": int, "num_threads": int, "max_num_features": int, "peak_threshold": float,
     "init_min_tri_angle_deg": float, "max_attempts": int, "min_points": int,
     "jobs": [{"id": str, "keyframe": "0005.png", "images": ["0005.png", ...], "output": "/abs/0005.json"}]}

SIFT features (known intrinsics: SIMPLE_PINHOLE, one shared camera, CPU) are extracted once per image
and matched once per image pair that some job needs (every pair within each job's image set, exactly the
pairs exhaustive matching of that set would match), into one database. Each job then runs incremental
mapping restricted to its own images, with focal length, principal point and extra parameters held
fixed and relaxed initial-pair constraints (nadir views with little parallax). A job is retried with the
keyframe forced into the initial pair and with other seeds when the keyframe ends up unregistered or
with fewer than `min_points` triangulated points.

Each job's output JSON holds the reconstruction's camera poses (cam_from_world, in COLMAP's arbitrary
similarity frame) and, for every keypoint of the keyframe with a triangulated 3-D point, its image
position and that point:
    {"ok": bool, "error": str|null, "pycolmap": str, "keyframe": str, "attempts": int,
     "registered": [names], "cam_from_world": {name: {"rotation": 3x3 rows, "translation": [3]}},
     "points": [[u, v, X, Y, Z, reprojection_error_px, track_length], ...], "num_points3d": int}
Image positions follow COLMAP's convention, which is TerraMesh's: the centre of the top-left pixel is at
(0.5, 0.5). Alignment to the reference poses and projection into depth happen in the caller.

Progress goes to stdout, one JSON object per line: {"event": "extracted", ...}, {"event": "matched",
...}, then {"event": "job", "id": str, "ok": bool, "error": str|null, "seconds": float} per job.
"""

import itertools
import json
import os
import shutil
import sys
import time


def write_json_atomic(path, value):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(value, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def emit(**event):
    print(json.dumps(event), flush=True)


def mapping_options(pycolmap, cfg, images, seed, init_image_id):
    opts = pycolmap.IncrementalPipelineOptions()
    opts.image_names = list(images)
    # Known intrinsics: never refine them.
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    # Five nadir views a few degrees apart: the default initial pair needs 16 degrees of triangulation
    # angle and 100 inliers, which such a set never offers.
    opts.mapper.init_min_tri_angle = float(cfg.get("init_min_tri_angle_deg", 1.0))
    opts.mapper.init_min_num_inliers = 50
    opts.mapper.init_max_forward_motion = 0.99
    if init_image_id is not None:
        opts.init_image_id1 = int(init_image_id)
    opts.min_model_size = 2
    opts.multiple_models = False
    opts.extract_colors = False
    # One thread and fixed seeds keep the reconstruction reproducible.
    opts.num_threads = 1
    opts.mapper.num_threads = 1
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    return opts


def empty_result(pycolmap, job, error, attempts=0):
    return {"ok": False, "error": error, "pycolmap": pycolmap.__version__, "keyframe": job["keyframe"],
            "attempts": attempts, "registered": [], "cam_from_world": {}, "points": [], "num_points3d": 0}


def reconstruct(pycolmap, cfg, db, job, image_ids, seed, init_image_id, out_dir):
    shutil.rmtree(out_dir, ignore_errors=True)
    os.makedirs(out_dir)
    opts = mapping_options(pycolmap, cfg, job["images"], seed, init_image_id)
    recs = pycolmap.incremental_mapping(db, cfg["image_dir"], out_dir, options=opts)
    best = None
    for rec in recs.values():
        names = {img.name for img in rec.images.values() if img.has_pose}
        if job["keyframe"] in names and (best is None or len(names) > best[1]):
            best = (rec, len(names))
    if best is None:
        return None, f"keyframe not registered ({len(recs)} reconstruction(s))"
    rec = best[0]
    result = empty_result(pycolmap, job, None)
    key_image = None
    for img in rec.images.values():
        if not img.has_pose:
            continue
        pose = img.cam_from_world()
        result["registered"].append(img.name)
        result["cam_from_world"][img.name] = {
            "rotation": pose.rotation.matrix().tolist(),
            "translation": [float(v) for v in pose.translation],
        }
        if img.name == job["keyframe"]:
            key_image = img
    result["registered"].sort()
    result["num_points3d"] = len(rec.points3D)
    for p2d in key_image.points2D:
        if not p2d.has_point3D():
            continue
        p3d = rec.points3D[p2d.point3D_id]
        x, y = (float(v) for v in p2d.xy)
        X, Y, Z = (float(v) for v in p3d.xyz)
        result["points"].append([x, y, X, Y, Z, float(p3d.error), int(p3d.track.length())])
    if len(result["registered"]) < 3:
        return None, f"only {len(result['registered'])} images registered (the alignment needs 3)"
    if len(result["points"]) < int(cfg.get("min_points", 50)):
        return None, f"only {len(result['points'])} points triangulated in the keyframe"
    result["ok"] = True
    return result, None


def run_job(pycolmap, cfg, db, job, image_ids):
    seed = int(cfg.get("seed", 0))
    work = os.path.join(cfg["work_dir"], "sparse_" + job["id"])
    errors = []
    # First with the keyframe in the initial pair (its points are the ones wanted), then COLMAP's own
    # choice, then both again with other seeds.
    plans = []
    for k in range(int(cfg.get("max_attempts", 3))):
        plans.append((seed + k, image_ids.get(job["keyframe"]) if k % 2 == 0 else None))
    for attempt, (s, init) in enumerate(plans, start=1):
        result, error = reconstruct(pycolmap, cfg, db, job, image_ids, s, init, work)
        if result is not None:
            result["attempts"] = attempt
            shutil.rmtree(work, ignore_errors=True)
            return result
        errors.append(error)
    shutil.rmtree(work, ignore_errors=True)
    return empty_result(pycolmap, job, "; ".join(errors), len(plans))


def main():
    if len(sys.argv) == 2 and sys.argv[1] == "--version":
        import pycolmap

        print(pycolmap.__version__)
        return 0
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    with open(sys.argv[1]) as f:
        cfg = json.load(f)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    pycolmap.set_random_seed(int(cfg.get("seed", 0)))
    work = cfg["work_dir"]
    os.makedirs(work, exist_ok=True)
    db = os.path.join(work, "database.db")
    if os.path.exists(db):
        os.remove(db)
    jobs = cfg["jobs"]
    images = sorted({name for job in jobs for name in job["images"]})
    threads = int(cfg.get("num_threads", -1))
    cam = cfg["camera"]

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    reader.camera_params = f"{cam['f']!r},{cam['cx']!r},{cam['cy']!r}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.sift.max_num_features = int(cfg.get("max_num_features", 8192))
    extraction.sift.peak_threshold = float(cfg.get("peak_threshold", 0.003))
    t = time.perf_counter()
    pycolmap.extract_features(db, cfg["image_dir"], image_names=images, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    emit(event="extracted", images=len(images), seconds=time.perf_counter() - t)

    pairs = sorted({pair for job in jobs for pair in itertools.combinations(sorted(set(job["images"])), 2)})
    pairs_path = os.path.join(work, "pairs.txt")
    with open(pairs_path, "w") as f:
        f.writelines(f"{a} {b}\n" for a, b in pairs)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(cfg.get("seed", 0))
    t = time.perf_counter()
    pycolmap.match_image_pairs(db, matching_options=matching,
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
                               verification_options=verification, device=pycolmap.Device.cpu)
    emit(event="matched", pairs=len(pairs), seconds=time.perf_counter() - t)

    handle = pycolmap.Database.open(db)
    image_ids = {img.name: img.image_id for img in handle.read_all_images()}
    handle.close()
    for job in jobs:
        t = time.perf_counter()
        try:
            result = run_job(pycolmap, cfg, db, job, image_ids)
        except Exception as e:  # a failed keyframe is recorded, never fatal for the others
            result = empty_result(pycolmap, job, f"{type(e).__name__}: {e}")
        write_json_atomic(job["output"], result)
        emit(event="job", id=job["id"], ok=result["ok"], error=result["error"], seconds=time.perf_counter() - t)
    os.remove(db)
    return 0


if __name__ == "__main__":
    sys.exit(main())
