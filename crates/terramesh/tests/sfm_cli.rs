//! `terramesh sfm --map` end to end on a generated flight made to look like a real one: the frames of a
//! generated sequence written as JPEG with EXIF GPS (the generator's metres placed around a chosen
//! UTM origin by the inverse projection), structure from motion killed once and resumed, then mapped.
//! rasterio reads the DSM's EPSG code and bounds; its error against the generator's ground-truth DSM,
//! moved by the known transform, is compared with the same sequence mapped from its known poses.
//! Skipped with a message when `TERRAMESH_PYTHON` names no interpreter with pycolmap.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use terramesh_data::layout::Sequence;
use terramesh_ingest::utm::{UtmZone, from_utm};
use terramesh_synth::generate::{CameraSpec, GenConfig, Preset, SplitSpec};
use terramesh_synth::trajectory::TrajectorySpec;
use terramesh_synth::{NoProgress, generate_dataset};

/// UTM 32N coordinates of the generator's world origin (near Munich), and its height above the datum.
const ORIGIN: [f64; 3] = [691_500.0, 5_334_500.0, 520.0];

fn terramesh(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_terramesh")).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

const WRITE_JPEGS: &str = r#"
import json, sys
from fractions import Fraction
from PIL import Image
def dms(v):
    v = abs(v); d = int(v); m = int((v - d) * 60); s = (v - d - m / 60) * 3600
    return (Fraction(d), Fraction(m), Fraction(s).limit_denominator(100000000))
for src, dst, lat, lon, alt, f35 in json.loads(sys.argv[1]):
    img = Image.open(src).convert("RGB")
    exif = Image.Exif()
    exif[0x010F] = "TerraMesh"
    exif[0x8825] = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
                    5: b"\x00", 6: Fraction(alt).limit_denominator(100000)}
    exif.get_ifd(0x8769)[0xA405] = int(round(f35))
    img.save(dst, exif=exif.tobytes(), quality=95)
"#;

/// Reads DSMs with rasterio and scores each at every ground-truth cell centre that all of them cover:
/// a map whose world is the generator's moved by (e0, n0, h0) at (e0 + x, n0 + y), heights less h0.
const SCORE: &str = r#"
import json, sys
import numpy as np, rasterio
from PIL import Image
gt_dir, maps = sys.argv[1], json.loads(sys.argv[2])
meta = json.load(open(f"{gt_dir}/dsm.json"))
gt = np.asarray(Image.open(f"{gt_dir}/{meta['png']}"), dtype=np.float64)
valid = gt > 0
gt = meta["height_offset_m"] + gt / meta["height_scale"]
rows, cols = np.nonzero(valid)
x = meta["min_x"] + (cols + 0.5) * meta["resolution_m"]
y = meta["max_y"] - (rows + 0.5) * meta["resolution_m"]
t = gt[valid]
out, heights = {"gt_cells": int(valid.sum())}, {}
for name, path, e0, n0, h0 in maps:
    with rasterio.open(path) as d:
        z = d.read(1).astype(np.float64)
        r, c = rasterio.transform.rowcol(d.transform, x + e0, y + n0)
        r, c = np.asarray(r), np.asarray(c)
        inside = (r >= 0) & (c >= 0) & (r < d.height) & (c < d.width)
        h = np.full(len(x), np.nan)
        h[inside] = z[r[inside], c[inside]]
        if d.nodata is not None:
            h[h == d.nodata] = np.nan
        heights[name] = h - h0
        out[name] = {"epsg": d.crs.to_epsg() if d.crs else None, "bounds": list(d.bounds),
                     "coverage": float(np.isfinite(h).mean())}
common = np.logical_and.reduce([np.isfinite(h) for h in heights.values()])
out["cells"] = int(common.sum())
for name, h in heights.items():
    e = (h - t)[common]
    out[name].update(mae_m=float(np.abs(e).mean()), rmse_m=float(np.sqrt((e ** 2).mean())), median_m=float(np.median(e)))
print(json.dumps(out))
"#;

/// The generated sequence: SensatUrban-like camera at 256 px (53 degrees field of view, 65 m), 3 x 3
/// keyframes, no SfM in the generator (the test runs its own).
fn generate(out: &Path) -> PathBuf {
    let mut c = GenConfig::preset(Preset::Tiny);
    c.seed = 5;
    c.splits = vec![SplitSpec::new("test", 1)];
    c.camera = CameraSpec::sensat().resized(256, 256);
    // TERRAMESH_SFM_TEST_GRID=PERxROWS flies a longer sweep (timings for the notes; the test uses 3 x 3).
    let (per_row, rows) = std::env::var("TERRAMESH_SFM_TEST_GRID")
        .ok()
        .and_then(|g| g.split_once('x').and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?))))
        .unwrap_or((3, 3));
    c.trajectory = TrajectorySpec { per_row, rows, ..c.trajectory };
    c.sparse_counts = vec![1000];
    c.sfm = None;
    generate_dataset(&c, out, &NoProgress).unwrap();
    let split = out.join("test");
    std::fs::read_dir(&split).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap()
}

#[test]
fn a_generated_flight_with_gps_goes_through_sfm_and_map_into_its_utm_zone() {
    let dir = tempfile::tempdir().unwrap();
    // TERRAMESH_KEEP_TEST_DIR=1 keeps the folder for a look at what went wrong.
    let (root, _guard) = if std::env::var_os("TERRAMESH_KEEP_TEST_DIR").is_some() {
        let p = dir.keep();
        println!("kept {}", p.display());
        (p, None)
    } else {
        (dir.path().to_path_buf(), Some(dir))
    };
    let root = root.as_path();
    // Bad inputs, one line each.
    let r = terramesh(&["sfm", "/no/such/images", "--out", s(&root.join("w"))]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("/no/such/images: no such images folder") && err.trim().lines().count() == 1, "{err}");
    let r = terramesh(&["sfm", s(root), "--out", s(&root.join("w")), "--", "--method", "init"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("give --map too"), "{err}");
    let r = terramesh(&["sfm", s(root), "--out", s(&root.join("w")), "--map", "--", "--no-such-option"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("map options:") && err.trim().lines().count() == 1, "{err}");
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with pycolmap 4.2.1");
        return;
    };
    let r = terramesh(&["sfm", s(root), "--out", s(&root.join("w"))]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("0 image(s)") && err.trim().lines().count() == 1, "{err}");

    let t = Instant::now();
    let seq_dir = generate(&root.join("data"));
    let seq = Sequence::open(&seq_dir, 100.0).unwrap();
    let ids = seq.frame_ids().unwrap();
    let zone = UtmZone::of(48.1, 11.6).unwrap();
    assert_eq!(zone.epsg(), 32632);
    let images = root.join("flight");
    std::fs::create_dir_all(&images).unwrap();
    let mut track = Vec::new();
    let mut jobs = Vec::new();
    for id in &ids {
        let cams = seq.read_cams(id).unwrap();
        let c = cams.world_from_camera.translation;
        let (e, n) = (ORIGIN[0] + c.x, ORIGIN[1] + c.y);
        let (lat, lon) = from_utm(e, n, zone);
        track.push([e, n]);
        let f35 = 36.0 * cams.camera.fx / cams.camera.width.max(cams.camera.height) as f64;
        jobs.push(serde_json::json!([seq.image_path(id), images.join(format!("IMG_{id}.JPG")), lat, lon, ORIGIN[2] + c.z, f35]));
    }
    let st = Command::new(&python).args(["-c", WRITE_JPEGS, &serde_json::to_string(&jobs).unwrap()]).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    println!("generated {} frames in {:.1} s", ids.len(), t.elapsed().as_secs_f64());

    // A run killed once its features are extracted resumes from them.
    let work = root.join("work");
    let t = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_terramesh"))
        .args(["sfm", s(&images), "--out", s(&work), "--threads", "2", "--fix-intrinsics", "--peak-threshold", "0.001"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    while !work.join("features.db").exists() && child.try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    println!("first sfm run, killed once features.db appeared: {:.1} s", t.elapsed().as_secs_f64());
    assert!(work.join("features.db").is_file(), "features were not written");
    std::thread::sleep(Duration::from_millis(200));

    let t = Instant::now();
    let run = terramesh(&["sfm", s(&images), "--out", s(&work), "--threads", "2", "--fix-intrinsics", "--peak-threshold", "0.001", "--map", "--", "--method", "init", "--width", "256", "--resolution", "0.2"]);
    let wall = t.elapsed().as_secs_f64();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert!(err.contains("features: resuming"), "{err}");
    assert!(err.contains("georeferenced to EPSG:32632"), "{err}");
    println!("{err}");
    println!("sfm --map (resumed after features) on {} images: {wall:.1} s", ids.len());
    assert!(work.join("sparse/0/images.bin").is_file());
    let map = work.join("map");
    for f in ["dsm.tif", "dsm.json", "report.json"] {
        assert!(map.join(f).is_file(), "{f} missing");
    }
    let leftovers: Vec<String> = std::fs::read_dir(&work).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).filter(|n| n.contains("partial")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // The same sequence from its known poses (noiseless sparse depth of the generator).
    let known = root.join("known");
    let run = terramesh(&["map", s(&seq_dir), "--out", s(&known), "--method", "init", "--clean", "--depth-scale", "100", "--resolution", "0.2"]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));

    // The same reconstruction put into the generator's world by its known poses (a similarity from
    // the model's camera centres to the true ones) instead of GPS and UTM: what georeferencing costs.
    let rec = terramesh_ingest::colmap::read_model(&work.join("sparse/0")).unwrap();
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for image in rec.images.values() {
        let Some(c) = image.centre() else { continue };
        let id = image.name.trim_start_matches("IMG_").trim_end_matches(".JPG");
        src.push(c);
        dst.push(seq.read_cams(id).unwrap().world_from_camera.translation);
    }
    let sim = terramesh_ingest::align::umeyama(&src, &dst).unwrap();
    let moved = rec.transformed(sim.scale, sim.rotation, sim.translation);
    let options = terramesh_ingest::KeyframeOptions { width: Some(256), ..Default::default() };
    let kf = terramesh_ingest::keyframes(&moved, &work.join("sparse/0"), Some(&images), &options).unwrap();
    let kp_seq = terramesh_ingest::write_sequence(&kf, &root.join("kp"), "test", "flight", 1000, 100.0).unwrap();
    // No ground-truth depth, as for the flight (0 = no data).
    let kp_sequence = Sequence::open(&kp_seq, 100.0).unwrap();
    for (i, k) in kf.iter().enumerate() {
        let zeros = terramesh_data::DepthImage::new(k.camera.width, k.camera.height, vec![0.0; (k.camera.width * k.camera.height) as usize]).unwrap();
        kp_sequence.write_depth(&terramesh_data::layout::frame_id(i), &zeros).unwrap();
    }
    let kp = root.join("known_poses_sfm");
    let run = terramesh(&["map", s(&kp_seq), "--out", s(&kp), "--method", "init", "--depth-scale", "100", "--resolution", "0.2"]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));

    // --keyframes auto maps the images that the baseline-and-overlap rule selects.
    let auto = root.join("auto");
    let run = terramesh(&["map", "--colmap", s(&work.join("sparse/0")), "--images", s(&images), "--keyframes", "auto", "--method", "init", "--width", "128", "--out", s(&auto)]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(auto.join("report.json")).unwrap()).unwrap();
    let selected = terramesh_ingest::select_keyframes(&rec, terramesh_ingest::Selection::auto()).unwrap();
    println!("--keyframes auto: {} of {} images", selected.len(), rec.registered().len());
    assert_eq!(report["frames"], selected.len());

    // The flight as two models (its first and its last two thirds of images: the first two and the
    // last two rows of the 3 x 3 sweep, one row shared), each reconstructed on its own in its own
    // arbitrary frame and fused by GPS into one map.
    let n = ids.len();
    let halves = [(0, 2 * n / 3), (n / 3, n)];
    let mut models = Vec::new();
    for (h, (from, to)) in halves.iter().enumerate() {
        let part = root.join(format!("part{h}"));
        std::fs::create_dir_all(&part).unwrap();
        for id in &ids[*from..*to] {
            let name = format!("IMG_{id}.JPG");
            std::fs::copy(images.join(&name), part.join(&name)).unwrap();
        }
        let w = root.join(format!("work{h}"));
        let run = terramesh(&["sfm", s(&part), "--out", s(&w), "--threads", "2", "--fix-intrinsics", "--peak-threshold", "0.001"]);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        models.push((w.join("sparse/0"), part));
    }
    let both = root.join("both");
    let run = terramesh(&[
        "map", "--colmap", s(&models[0].0), "--colmap", s(&models[1].0), "--images", s(&models[0].1), "--images", s(&models[1].1),
        "--method", "init", "--width", "256", "--resolution", "0.2", "--out", s(&both),
    ]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert_eq!(err.matches("georeferenced to EPSG:32632").count(), 2, "{err}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(both.join("report.json")).unwrap()).unwrap();
    let registered: usize = models.iter().map(|(m, _)| terramesh_ingest::colmap::read_model(m).unwrap().registered().len()).sum();
    assert_eq!(report["frames"], registered);
    assert_eq!(report["flights"].as_array().unwrap().len(), 2);
    assert_eq!(report["flights"][0]["crs_origin_m"], report["flights"][1]["crs_origin_m"]);
    // One --images for two models is fine (all in one folder); two for three is not.
    let run = terramesh(&["map", "--colmap", s(&models[0].0), "--colmap", s(&models[1].0), "--colmap", s(&models[1].0), "--images", s(&images), "--images", s(&images), "--out", s(&root.join("bad"))]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && err.contains("2 --images folders for 3 models") && err.trim().lines().count() == 1, "{err}");
    assert!(!root.join("bad").exists());

    let maps = serde_json::json!([
        ["gps", map.join("dsm.tif"), ORIGIN[0], ORIGIN[1], ORIGIN[2]],
        ["two_models", both.join("dsm.tif"), ORIGIN[0], ORIGIN[1], ORIGIN[2]],
        ["known_poses", kp.join("dsm.tif"), 0.0, 0.0, 0.0],
        ["known_poses_clean_depth", known.join("dsm.tif"), 0.0, 0.0, 0.0],
    ]);
    let st = Command::new(&python).args(["-c", SCORE, s(&seq_dir), &maps.to_string()]).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let score: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    println!("{score}");
    let (gps, known) = (&score["gps"], &score["known_poses"]);
    assert_eq!(gps["epsg"], 32632);
    assert_eq!(known["epsg"], serde_json::Value::Null);
    let b: Vec<f64> = gps["bounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    for [e, n] in &track {
        assert!(b[0] <= *e && *e <= b[2] && b[1] <= *n && *n <= b[3], "GPS track point ({e}, {n}) outside the DSM bounds {b:?}");
    }
    assert!(score["cells"].as_u64().unwrap() > 10_000, "{score}");
    let (sfm, known) = (gps["mae_m"].as_f64().unwrap(), known["mae_m"].as_f64().unwrap());
    assert!(sfm <= 1.25 * known, "DSM error of the GPS-aligned SfM map {sfm:.3} m is not within 25 % of the known-pose map's {known:.3} m");
    assert!(gps["median_m"].as_f64().unwrap().abs() < 0.5, "height bias: {score}");
    // The two models fused in one frame: the same place, about the same error (a misplaced second
    // model would double the surfaces and the error).
    let two = &score["two_models"];
    assert_eq!(two["epsg"], 32632);
    let b: Vec<f64> = two["bounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    for [e, n] in &track {
        assert!(b[0] <= *e && *e <= b[2] && b[1] <= *n && *n <= b[3], "GPS track point ({e}, {n}) outside the two-model DSM bounds {b:?}");
    }
    let two = two["mae_m"].as_f64().unwrap();
    assert!(two <= 1.25 * known, "DSM error of the two-model map {two:.3} m is not within 25 % of the known-pose map's {known:.3} m");
}
