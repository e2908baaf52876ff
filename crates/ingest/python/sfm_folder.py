#!/usr/bin/env python3
"""Structure from motion of a folder of drone images: COLMAP through pycolmap 4.2.1, features, sequential
or exhaustive matching, incremental mapping, the largest model written to WORK_DIR/sparse/0.

Usage: sfm_folder.py SPEC.json      (or: sfm_folder.py --version)

SPEC.json:
    {"image_dir": str, "work_dir": str, "images": [names, in flight order],
     "matching": "sequential" | "exhaustive", "overlap": int, "camera_model": str,
     "camera_params": str ("" = from EXIF / COLMAP's default), "single_camera": bool,
     "fix_intrinsics": bool, "peak_threshold": float, "init_min_tri_angle_deg": float,
     "max_num_features": int, "seed": int, "num_threads": int}

Each stage writes into a temporary name and renames it into place when it is complete, and the final
name is the stage's done-marker, so a killed run resumes at the first unfinished stage:
    features.db   SIFT features of every image (extracted in batches into features.db.partial,
                  so a killed extraction keeps the batches it finished; sqlite commits are atomic)
    database.db   features.db copied to database.db.partial, matched and verified, renamed
    sparse/0      incremental mapping into sparse.partial/, the model with most registered images
                  written to sparse.partial/0 (binary), the folder renamed to sparse/
A stage whose output exists is skipped (and reported with "resumed": true).

Progress goes to stdout, one JSON object per line:
    {"event": "stage", "stage": "features"|"matching"|"mapping", "total": int, "resumed": bool}
    {"event": "progress", "stage": ..., "done": int, "total": int}
    {"event": "finished", "stage": ..., "seconds": float, ...}
and at the end {"event": "model", "registered": int, "images": int, "points": int}.
Errors: exit status 1 with one line "error: ..." on stderr.
"""

import json
import os
import shutil
import sqlite3
import sys
import time


def emit(**event):
    print(json.dumps(event), flush=True)


def fail(message):
    print(f"error: {message}", file=sys.stderr, flush=True)
    return 1


def extracted_names(db):
    """Names of the images whose keypoints are in `db` (empty when it does not exist yet)."""
    if not os.path.exists(db):
        return set()
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT images.name FROM images JOIN keypoints ON images.image_id = keypoints.image_id").fetchall()
    except sqlite3.Error:
        rows = []
    finally:
        con.close()
    return {r[0] for r in rows}


# Parameters after the focal length of the models a focal-length prior from EXIF can seed: principal
# point at the image centre, no distortion.
PRIOR_MODELS = {"SIMPLE_PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2}


def exif_focal_prior(cfg):
    """COLMAP camera parameters from the first image's 35 mm equivalent focal length (EXIF 0xA405,
    f_px = f35 / 36 * max(width, height)), or None when there is none or Pillow is missing."""
    model = cfg.get("camera_model", "SIMPLE_RADIAL")
    if model not in PRIOR_MODELS or not cfg["images"]:
        return None
    try:
        from PIL import Image
    except ImportError:
        return None
    try:
        with Image.open(os.path.join(cfg["image_dir"], cfg["images"][0])) as img:
            f35 = img.getexif().get_ifd(0x8769).get(0xA405)
            w, h = img.size
    except OSError:
        return None
    if not f35 or float(f35) <= 0:
        return None
    f = float(f35) / 36.0 * max(w, h)
    return ",".join(repr(v) for v in [f, w / 2.0, h / 2.0] + [0.0] * PRIOR_MODELS[model])


def features(pycolmap, cfg, work):
    final = os.path.join(work, "features.db")
    names = cfg["images"]
    if os.path.exists(final):
        emit(event="stage", stage="features", total=len(names), resumed=True)
        return final
    partial = final + ".partial"
    done = extracted_names(partial)
    emit(event="stage", stage="features", total=len(names), resumed=bool(done))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.get("camera_model", "SIMPLE_RADIAL")
    params = cfg.get("camera_params") or exif_focal_prior(cfg)
    if params:
        reader.camera_params = params
    emit(event="camera", model=reader.camera_model, params=params or "")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = int(cfg.get("num_threads", -1))
    extraction.sift.max_num_features = int(cfg.get("max_num_features", 8192))
    mode = pycolmap.CameraMode.SINGLE if cfg.get("single_camera", True) else pycolmap.CameraMode.AUTO
    # Known-size nadir images: SIFT's default peak threshold finds too few features below ~1000 px.
    extraction.sift.peak_threshold = float(cfg.get("peak_threshold", 0.0067))
    t = time.perf_counter()
    todo = [n for n in names if n not in done]
    batch = max(1, min(16, len(names) // 10 or 1))
    emit(event="progress", stage="features", done=len(names) - len(todo), total=len(names))
    single = cfg.get("single_camera", True)
    for i in range(0, len(todo), batch):
        if single and (done or i > 0):
            # Later batches join the one camera of the first.
            con = sqlite3.connect(partial)
            first = con.execute("SELECT MIN(camera_id) FROM cameras").fetchone()[0]
            con.close()
            if first is not None:
                reader.existing_camera_id = int(first)
        pycolmap.extract_features(partial, cfg["image_dir"], image_names=todo[i:i + batch], camera_mode=mode,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        emit(event="progress", stage="features", done=len(names) - len(todo) + min(i + batch, len(todo)), total=len(names))
    missing = [n for n in names if n not in extracted_names(partial)]
    if missing:
        raise RuntimeError(f"COLMAP could not read {len(missing)} image(s), first {missing[0]}")
    os.replace(partial, final)
    emit(event="finished", stage="features", seconds=time.perf_counter() - t)
    return final


def matching(pycolmap, cfg, work, features_db):
    final = os.path.join(work, "database.db")
    n = len(cfg["images"])
    kind = cfg.get("matching", "sequential")
    if kind == "sequential":
        overlap = int(cfg.get("overlap", 10))
        pairs = sum(min(overlap, n - 1 - i) for i in range(n))
    else:
        pairs = n * (n - 1) // 2
    if os.path.exists(final):
        emit(event="stage", stage="matching", total=pairs, resumed=True)
        return final
    emit(event="stage", stage="matching", total=pairs, resumed=False)
    partial = final + ".partial"
    shutil.copyfile(features_db, partial)
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = int(cfg.get("num_threads", -1))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(cfg.get("seed", 0))
    t = time.perf_counter()
    if kind == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(cfg.get("overlap", 10))
        pairing.loop_detection = False
        pycolmap.match_sequential(partial, matching_options=opts, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    elif kind == "exhaustive":
        pycolmap.match_exhaustive(partial, matching_options=opts, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    else:
        raise ValueError(f"matching {kind!r}: expected sequential or exhaustive")
    emit(event="progress", stage="matching", done=pairs, total=pairs)
    os.replace(partial, final)
    emit(event="finished", stage="matching", seconds=time.perf_counter() - t)
    return final


def mapping(pycolmap, cfg, work, db):
    final = os.path.join(work, "sparse")
    n = len(cfg["images"])
    if os.path.isdir(os.path.join(final, "0")):
        emit(event="stage", stage="mapping", total=n, resumed=True)
        return os.path.join(final, "0")
    emit(event="stage", stage="mapping", total=n, resumed=False)
    partial = final + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(partial)
    seed = int(cfg.get("seed", 0))
    opts = pycolmap.IncrementalPipelineOptions()
    opts.multiple_models = True
    opts.extract_colors = False
    opts.num_threads = int(cfg.get("num_threads", -1))
    opts.random_seed = seed
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    # Nadir flights: neighbouring views are a few degrees apart, never COLMAP's 16 degrees.
    opts.mapper.init_min_tri_angle = float(cfg.get("init_min_tri_angle_deg", 4.0))
    opts.mapper.init_max_forward_motion = 0.99
    if cfg.get("fix_intrinsics", False):
        # A calibrated or EXIF-known camera: nadir flights over gentle relief leave the focal length
        # and the flying height nearly interchangeable, so bundle adjustment trades one for the other.
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
    registered = [0]
    t = time.perf_counter()

    def next_image():
        registered[0] += 1
        emit(event="progress", stage="mapping", done=min(registered[0] + 1, n), total=n)

    recs = pycolmap.incremental_mapping(db, cfg["image_dir"], partial, options=opts, next_image_callback=next_image)
    best = None
    for rec in recs.values():
        if best is None or rec.num_reg_images() > best.num_reg_images():
            best = rec
    if best is None or best.num_reg_images() < 2:
        raise RuntimeError("incremental mapping registered no image pair (too little overlap or texture)")
    for entry in os.listdir(partial):
        shutil.rmtree(os.path.join(partial, entry), ignore_errors=True)
    model = os.path.join(partial, "0")
    os.makedirs(model)
    best.write_binary(model)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(partial, final)
    emit(event="finished", stage="mapping", seconds=time.perf_counter() - t)
    emit(event="model", registered=best.num_reg_images(), images=n, points=len(best.points3D))
    return os.path.join(final, "0")


def die_with_parent():
    """Linux: this process is killed when its parent dies, so a killed `terramesh sfm` leaves no
    orphan writing into the work folder that the next run resumes from."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        pass


def main():
    die_with_parent()
    if len(sys.argv) == 2 and sys.argv[1] == "--version":
        import pycolmap

        print(pycolmap.__version__)
        return 0
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    with open(sys.argv[1]) as f:
        cfg = json.load(f)
    try:
        import pycolmap
    except ImportError as e:
        return fail(f"cannot import pycolmap: {e}")
    pycolmap.logging.minloglevel = 2
    pycolmap.set_random_seed(int(cfg.get("seed", 0)))
    work = cfg["work_dir"]
    os.makedirs(work, exist_ok=True)
    try:
        db = features(pycolmap, cfg, work)
        db = matching(pycolmap, cfg, work, db)
        mapping(pycolmap, cfg, work, db)
    except Exception as e:  # one line for the caller; the stage outputs already renamed stay valid
        return fail(f"{type(e).__name__}: {e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
