//! COLMAP models written by pycolmap (`tests/python/colmap_fixtures.py`), read back in both forms and
//! checked against pycolmap's own values: cameras, poses, points, projection and unprojection of every
//! supported camera model; then the keyframes made from them, and the bad inputs. Skipped with a
//! message when `TERRAMESH_PYTHON` names no interpreter with pycolmap.

use std::path::{Path, PathBuf};
use std::process::Command;

use terramesh_ingest::colmap::{ModelFormat, read_model, read_model_as};
use terramesh_ingest::keyframes::{depth_scale_for, working_camera};
use terramesh_ingest::{IngestError, KeyframeOptions, Reconstruction, keyframes, write_sequence};
use terramesh_mesh::glam::{DMat4, DVec2, DVec3};

const MODELS: [&str; 6] = ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"];

/// The fixtures folder, written once per test process; `None` (with a message) without pycolmap.
fn fixtures() -> Option<&'static Path> {
    static DIR: std::sync::OnceLock<Option<(tempfile::TempDir, PathBuf)>> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
            println!("skipped: set TERRAMESH_PYTHON to a Python with pycolmap 4.2.1 to run the COLMAP tests");
            return None;
        };
        let dir = tempfile::tempdir().unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/colmap_fixtures.py");
        let out = Command::new(&python).arg(&script).arg(dir.path()).output().unwrap();
        assert!(out.status.success(), "{script:?} failed: {}", String::from_utf8_lossy(&out.stderr));
        let p = dir.path().to_path_buf();
        Some((dir, p))
    })
    .as_ref()
    .map(|(_, p)| p.as_path())
}

fn truth(dir: &Path, model: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(model).join("truth.json")).unwrap()).unwrap()
}

fn vec3(v: &serde_json::Value) -> DVec3 {
    DVec3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

#[test]
fn text_and_binary_models_read_back_as_pycolmap_wrote_them() {
    let Some(dir) = fixtures() else { return };
    for model in MODELS {
        let txt = read_model_as(&dir.join(model).join("txt"), ModelFormat::Text).unwrap();
        let bin = read_model(&dir.join(model).join("bin")).unwrap();
        assert_eq!(txt, bin, "{model}: text and binary differ");
        let t = truth(dir, model);
        let cam = &txt.cameras[&1];
        assert_eq!(cam.model.name(), model);
        assert_eq!((cam.width, cam.height), (640, 480));
        let params: Vec<f64> = t["params"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(cam.model.params(), params);
        // Registered images: the four with a pose, each world_from_camera the inverse of pycolmap's.
        assert_eq!(txt.registered().len(), 4);
        for (id, im) in t["images"].as_object().unwrap() {
            let Some(m) = im["cam_from_world"].as_array() else {
                assert!(txt.images.get(&id.parse().unwrap()).is_none_or(|i| i.world_from_camera.is_none()));
                continue;
            };
            let ours = &txt.images[&id.parse().unwrap()];
            assert_eq!(ours.name, im["name"].as_str().unwrap());
            let cam_from_world = ours.world_from_camera.unwrap().inverse().to_matrix();
            for (r, row) in m.iter().take(3).enumerate() {
                for c in 0..4 {
                    let want = row[c].as_f64().unwrap();
                    let got = cam_from_world.col(c)[r];
                    assert!((got - want).abs() < 1e-12, "{model} image {id} [{r}][{c}]: {got} vs {want}");
                }
            }
        }
        let points = t["points"].as_object().unwrap();
        assert_eq!(points.len(), txt.points.len());
        for (id, p) in points {
            let ours = &txt.points[&id.parse().unwrap()];
            assert_eq!(ours.xyz, vec3(&p["xyz"]));
            assert_eq!(ours.error_px, p["error"].as_f64().unwrap());
            assert_eq!(ours.track.len() as u64, p["track"].as_u64().unwrap());
        }
    }
}

#[test]
fn projection_and_undistortion_agree_with_pycolmap_for_every_model() {
    let Some(dir) = fixtures() else { return };
    for model in MODELS {
        let rec = read_model(&dir.join(model).join("bin")).unwrap();
        let cam = rec.cameras[&1].model;
        let t = truth(dir, model);
        let (fx, fy) = cam.focal();
        let mut worst_proj = 0.0f64;
        for (p, want) in t["cam_points"].as_array().unwrap().iter().zip(t["projected"].as_array().unwrap()) {
            let got = cam.project(vec3(p)).unwrap();
            let want = DVec2::new(want[0].as_f64().unwrap(), want[1].as_f64().unwrap());
            worst_proj = worst_proj.max((got - want).length());
        }
        let mut worst_unproj = 0.0f64;
        for (px, want) in t["pixels"].as_array().unwrap().iter().zip(t["unprojected"].as_array().unwrap()) {
            let got = cam.undistort(DVec2::new(px[0].as_f64().unwrap(), px[1].as_f64().unwrap())).unwrap();
            let want = DVec2::new(want[0].as_f64().unwrap(), want[1].as_f64().unwrap());
            // In pixels of the undistorted image.
            worst_unproj = worst_unproj.max(((got.x - want.x) * fx).hypot((got.y - want.y) * fy));
        }
        println!("{model}: projection within {worst_proj:.2e} px, undistortion within {worst_unproj:.2e} px of pycolmap");
        assert!(worst_proj < 0.01 && worst_unproj < 0.01, "{model}: {worst_proj} / {worst_unproj} px");
    }
}

#[test]
fn keyframes_hold_the_filtered_points_at_their_pinhole_positions() {
    let Some(dir) = fixtures() else { return };
    for model in MODELS {
        let path = dir.join(model).join("bin");
        let rec = read_model(&path).unwrap();
        let options = KeyframeOptions { width: Some(320), ..KeyframeOptions::default() };
        let frames = keyframes(&rec, &path, None, &options).unwrap();
        assert_eq!(frames.iter().map(|k| k.name.as_str()).collect::<Vec<_>>(), ["DJI_0000.JPG", "DJI_0001.JPG", "DJI_0002.JPG", "DJI_0003.JPG"]);
        for k in &frames {
            assert_eq!((k.camera.width, k.camera.height), (320, 240));
            assert_eq!(k.camera.fx, k.camera.fy);
            // Every depth is a point of track >= 3 and error <= 2 px: its pinhole projection in the
            // working camera lands in the pixel, at the point's depth.
            let camera_from_world = k.world_from_camera.inverse();
            let expected: Vec<DVec3> = rec
                .points
                .values()
                .filter(|p| p.track.len() >= 3 && p.error_px <= 2.0)
                .map(|p| camera_from_world.transform_point(p.xyz))
                .filter(|q| k.camera.project(*q).is_some_and(|uv| k.camera.contains(uv)))
                .collect();
            assert!(expected.len() > 20, "{model}: {} points", expected.len());
            assert!(k.sparse.len() <= expected.len() && k.sparse.len() + 3 >= expected.len(), "{model} {}: {} of {}", k.name, k.sparse.len(), expected.len());
            for s in &k.sparse.points {
                let q = expected.iter().find(|q| (q.z - s.depth_m).abs() < 1e-9).unwrap_or_else(|| panic!("{model}: depth {} is no filtered point", s.depth_m));
                let uv = k.camera.project(*q).unwrap();
                assert_eq!((uv.y as u32, uv.x as u32), (s.row, s.col), "{model}: pixel of depth {}", s.depth_m);
            }
        }
        // The filters do what they say: track length 2 and the perturbed point are out of every frame.
        let short: Vec<f64> = rec.points.values().filter(|p| p.track.len() < 3 || p.error_px > 2.0).map(|p| p.xyz.z).collect();
        assert!(short.len() >= 6);
    }
}

#[test]
fn a_sequence_is_written_in_the_terrainmesh_layout() {
    let Some(dir) = fixtures() else { return };
    let path = dir.join("OPENCV").join("txt");
    let rec = read_model(&path).unwrap();
    let frames = keyframes(&rec, &path, None, &KeyframeOptions::default()).unwrap();
    let max_depth = frames.iter().flat_map(|k| k.sparse.points.iter().map(|p| p.depth_m)).fold(0.0, f64::max);
    let scale = depth_scale_for(max_depth).unwrap();
    assert_eq!(scale, 2000.0); // depths below 26 m: 65535 / (1.25 * 26) = 2016
    let out = tempfile::tempdir().unwrap();
    let seq_dir = write_sequence(&frames, out.path(), "flights", "opencv", 1000, scale).unwrap();
    let seq = terramesh_data::Sequence::open(&seq_dir, scale).unwrap();
    let cams = seq.read_cams("0002").unwrap();
    assert_eq!(cams.camera, frames[2].camera);
    let back = cams.world_from_camera.to_matrix();
    let want: DMat4 = frames[2].world_from_camera.to_matrix();
    assert!(back.abs_diff_eq(want, 1e-12));
    let sparse = seq.read_sparse("0002", 1000, true).unwrap();
    assert_eq!(sparse.len(), frames[2].sparse.len());
    for (a, b) in sparse.points.iter().zip(&frames[2].sparse.points) {
        assert_eq!((a.row, a.col), (b.row, b.col));
        assert!((a.depth_m - b.depth_m).abs() <= 0.5 / scale + 1e-12);
    }
    let manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.path().join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["depth_scale"], 2000.0);
    assert_eq!(manifest["frames"][3], "DJI_0003.JPG");
}

/// A copy of a fixture model that a test may break.
fn copy_model(from: &Path) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
    }
    dir
}

fn read_all(dir: &Path) -> Result<Vec<terramesh_ingest::Keyframe>, IngestError> {
    let rec: Reconstruction = read_model(dir)?;
    keyframes(&rec, dir, None, &KeyframeOptions::default())
}

#[test]
fn bad_models_give_one_clear_error() {
    let Some(dir) = fixtures() else { return };
    // A model folder missing a file.
    let m = copy_model(&dir.join("RADIAL/bin"));
    std::fs::remove_file(m.path().join("points3D.bin")).unwrap();
    let e = read_all(m.path()).unwrap_err().to_string();
    assert_eq!(e, format!("{}: not a COLMAP model, it has no points3D (.bin or .txt)", m.path().display()));
    // A truncated binary model.
    let m = copy_model(&dir.join("RADIAL/bin"));
    let images = m.path().join("images.bin");
    let bytes = std::fs::read(&images).unwrap();
    std::fs::write(&images, &bytes[..bytes.len() / 2]).unwrap();
    let e = read_all(m.path()).unwrap_err().to_string();
    assert!(e.starts_with(&format!("{}: truncated at byte {}, expected", images.display(), bytes.len() / 2)), "{e}");
    // Points referring to missing images.
    let m = copy_model(&dir.join("RADIAL/txt"));
    let pts = m.path().join("points3D.txt");
    let text = std::fs::read_to_string(&pts).unwrap();
    let line = text.lines().find(|l| !l.starts_with('#')).unwrap().to_string();
    let mut fields: Vec<&str> = line.split_whitespace().collect();
    fields[8] = "77";
    std::fs::write(&pts, text.replace(&line, &fields.join(" "))).unwrap();
    let e = read_all(m.path()).unwrap_err().to_string();
    assert_eq!(e, format!("{}: point {} refers to image 77, which the model does not have", m.path().display(), fields[0]));
    // Images of mixed sizes.
    let e = read_all(&dir.join("mixed/txt")).unwrap_err().to_string();
    assert_eq!(e, "images of mixed sizes: DJI_0000.JPG is 640 x 480 but DJI_0001.JPG is 480 x 640; ingest one size at a time");
    // No registered images.
    let m = copy_model(&dir.join("RADIAL/txt"));
    std::fs::write(m.path().join("images.txt"), "# no images\n").unwrap();
    std::fs::write(m.path().join("points3D.txt"), "").unwrap();
    let e = read_all(m.path()).unwrap_err().to_string();
    assert_eq!(e, format!("{}: no registered images", m.path().display()));
    // An image folder whose files are not the camera's size.
    let m = copy_model(&dir.join("RADIAL/txt"));
    let imgs = tempfile::tempdir().unwrap();
    for i in 0..4 {
        image::RgbImage::new(320, 240).save_with_format(imgs.path().join(format!("DJI_{i:04}.JPG")), image::ImageFormat::Jpeg).unwrap();
    }
    let rec = read_model(m.path()).unwrap();
    let e = keyframes(&rec, m.path(), Some(imgs.path()), &KeyframeOptions::default()).unwrap_err().to_string();
    assert_eq!(e, format!("{}: image is 320 x 240, its camera says 640 x 480", imgs.path().join("DJI_0000.JPG").display()));
    // A sequence written from keyframes is all or nothing: nothing is left when a write fails.
    let frames = read_all(&dir.join("RADIAL/txt")).unwrap();
    let out = tempfile::tempdir().unwrap();
    std::fs::write(out.path().join("flights"), "a file where the split folder goes").unwrap();
    assert!(write_sequence(&frames, out.path(), "flights", "s", 1000, 100.0).is_err());
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), 1);
    let _ = working_camera;
}

#[test]
fn an_opendronemap_project_reads_as_the_same_reconstruction() {
    let Some(dir) = fixtures() else { return };
    for model in ["OPENCV", "RADIAL"] {
        let colmap = read_model(&dir.join(model).join("bin")).unwrap();
        let odm_dir = dir.join(model).join("odm");
        let odm = terramesh_ingest::opensfm::read_opensfm(&odm_dir).unwrap();
        let (a, b) = (colmap.cameras[&1], odm.cameras[&1]);
        assert_eq!((a.width, a.height), (b.width, b.height));
        for (x, y) in a.model.params().iter().zip(b.model.params()) {
            assert!((x - y).abs() < 1e-9, "{model}: {:?} vs {:?}", a.model, b.model);
        }
        assert_eq!(b.model.name(), model, "brown with k3 = 0 is OPENCV, perspective is RADIAL");
        // Same images (by name), same poses, same points with the same tracks and errors.
        let by_name = |r: &Reconstruction| -> Vec<(String, DMat4)> {
            r.registered().iter().map(|id| (r.images[id].name.clone(), r.images[id].world_from_camera.unwrap().to_matrix())).collect()
        };
        for ((na, ma), (nb, mb)) in by_name(&colmap).iter().zip(by_name(&odm)) {
            assert_eq!(*na, nb);
            assert!(ma.abs_diff_eq(mb, 1e-12), "{model} {na}");
        }
        assert_eq!(colmap.points.len(), odm.points.len());
        for (id, p) in &colmap.points {
            let q = &odm.points[id];
            assert_eq!(p.xyz, q.xyz);
            assert_eq!(p.track.len(), q.track.len());
            assert!((p.error_px - q.error_px).abs() < 1e-6, "{model} point {id}: error {} vs {}", p.error_px, q.error_px);
        }
        // And the same keyframes.
        let ka = keyframes(&colmap, &dir.join(model), None, &KeyframeOptions::default()).unwrap();
        let kb = keyframes(&odm, &odm_dir, None, &KeyframeOptions::default()).unwrap();
        assert_eq!(ka.len(), kb.len());
        for (x, y) in ka.iter().zip(&kb) {
            assert_eq!(x.name, y.name);
            assert_eq!(x.sparse.points.iter().map(|p| (p.row, p.col)).collect::<Vec<_>>(), y.sparse.points.iter().map(|p| (p.row, p.col)).collect::<Vec<_>>());
        }
    }
    // A folder that is not a project, and a project without its observations.
    let e = terramesh_ingest::opensfm::read_opensfm(&dir.join("OPENCV/bin")).unwrap_err().to_string();
    assert!(e.contains("not an OpenSfM / OpenDroneMap project: no reconstruction.json"), "{e}");
    let m = copy_model(&dir.join("OPENCV/odm/opensfm"));
    std::fs::remove_file(m.path().join("tracks.csv")).unwrap();
    let e = terramesh_ingest::opensfm::read_opensfm(m.path()).unwrap_err().to_string();
    assert_eq!(e, format!("{}: the observations (tracks.csv) are missing", m.path().join("tracks.csv").display()));
}

#[test]
fn a_flight_without_gps_becomes_a_levelled_local_sequence_that_the_map_reads() {
    use terramesh_ingest::{CrsChoice, FlightOptions, GeorefSidecar, Source, ingest_flight};
    let Some(dir) = fixtures() else { return };
    let model = dir.join("OPENCV/bin");
    let imgs = tempfile::tempdir().unwrap();
    for i in 0..4 {
        let img = image::RgbImage::from_fn(640, 480, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, (i * 40) as u8]));
        img.save_with_format(imgs.path().join(format!("DJI_{i:04}.JPG")), image::ImageFormat::Jpeg).unwrap();
    }
    let out = tempfile::tempdir().unwrap();
    let options = FlightOptions { keyframes: KeyframeOptions { width: Some(256), ..KeyframeOptions::default() }, crs: CrsChoice::Auto, ..FlightOptions::default() };
    let report = ingest_flight(&Source::Colmap(model.clone()), Some(imgs.path()), out.path(), "f1", &options).unwrap();
    assert_eq!(report.frames, 4);
    let g = GeorefSidecar::read(&report.sequence_dir).unwrap().unwrap();
    assert_eq!(g.frame, "local");
    assert_eq!(g.note.as_deref(), Some(format!("0 of 4 registered images in {} have EXIF GPS (3 needed): mapped in the reconstruction's local frame", imgs.path().display()).as_str()));
    // What `terramesh map` reads of it: every frame with image, camera, pose, sparse depth; the
    // levelled frame looks down.
    let seq = terramesh_data::Sequence::open(&report.sequence_dir, report.depth_scale).unwrap();
    assert_eq!(seq.frame_ids().unwrap(), ["0000", "0001", "0002", "0003"]);
    for id in seq.frame_ids().unwrap() {
        let s = seq.sample(&id, 1000, true).unwrap();
        assert_eq!((s.rgb.width, s.rgb.height), (256, 192));
        assert!(s.sparse.len() > 20);
        assert_eq!(s.depth.valid_count(), 0);
        assert!((s.world_from_camera.rotation * DVec3::Z).z < -0.99);
    }
    // `--crs local` says so; a model folder that does not exist is named.
    let local = FlightOptions { crs: CrsChoice::Local, ..options };
    let r = ingest_flight(&Source::Colmap(model), Some(imgs.path()), out.path(), "f2", &local).unwrap();
    assert_eq!(r.georef.note.as_deref(), Some("local frame asked for (--crs local)"));
    let e = ingest_flight(&Source::Colmap(dir.join("nope")), None, out.path(), "f3", &local).unwrap_err().to_string();
    assert_eq!(e, format!("{}: no such model folder", dir.join("nope").display()));
    assert!(!out.path().join("flights/f3").exists());
}

const WRITE_GPS: &str = r#"
import json, sys
from fractions import Fraction
from PIL import Image
def dms(v):
    v = abs(v); d = int(v); m = int((v - d) * 60); s = (v - d - m / 60) * 3600
    return (Fraction(d), Fraction(m), Fraction(s).limit_denominator(100000000))
for path, lat, lon, alt in json.loads(sys.argv[1]):
    img = Image.new("RGB", (640, 480), (90, 120, 60))
    exif = Image.Exif()
    exif[0x8825] = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
                    5: b"\x00", 6: Fraction(alt).limit_denominator(100000)}
    img.save(path, exif=exif.tobytes(), quality=90)
"#;

#[test]
fn a_flight_with_exif_gps_is_put_into_its_utm_zone() {
    use terramesh_ingest::utm::{UtmZone, from_utm};
    use terramesh_ingest::{CrsChoice, FlightOptions, Source, ingest_flight};
    let Some(dir) = fixtures() else { return };
    let python = std::env::var("TERRAMESH_PYTHON").unwrap();
    let model = dir.join("SIMPLE_RADIAL/bin");
    let rec = read_model(&model).unwrap();
    // Each camera centre moved by a known similarity (5 m per model unit, turned 30 degrees about
    // the vertical, into zone 32N near Munich) gives the image's GPS fix.
    let zone = UtmZone { number: 32, north: true };
    let rot = terramesh_mesh::glam::DMat3::from_rotation_z(std::f64::consts::FRAC_PI_6) * terramesh_mesh::glam::DMat3::from_rotation_x(std::f64::consts::PI);
    let to_utm = |p: DVec3| rot * p * 5.0 + DVec3::new(691_420.0, 5_334_870.0, 650.0);
    let imgs = tempfile::tempdir().unwrap();
    let mut list = Vec::new();
    for id in rec.registered() {
        let im = &rec.images[&id];
        let u = to_utm(im.centre().unwrap());
        let (lat, lon) = from_utm(u.x, u.y, zone);
        list.push((imgs.path().join(&im.name).to_str().unwrap().to_string(), lat, lon, u.z));
    }
    let out = Command::new(&python).args(["-c", WRITE_GPS, &serde_json::to_string(&list).unwrap()]).output().unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("No module named 'PIL'"), "{err}");
        println!("skipped: no Pillow in {python}; run `cargo xtask setup`");
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let options = FlightOptions { keyframes: KeyframeOptions { width: Some(160), ..KeyframeOptions::default() }, crs: CrsChoice::Auto, ..FlightOptions::default() };
    let report = ingest_flight(&Source::Colmap(model), Some(imgs.path()), root.path(), "munich", &options).unwrap();
    let g = &report.georef;
    assert_eq!((g.frame.as_str(), g.epsg), ("utm", Some(32632)));
    assert_eq!(g.crs_origin_m, [691_000.0, 5_334_000.0]);
    assert_eq!((g.images_with_gps, g.images), (4, 4));
    assert!(g.alignment_rms_m.unwrap() < 0.01, "{g:?}");
    assert!((g.alignment_scale.unwrap() - 5.0).abs() < 1e-3, "{g:?}");
    // The written poses are the UTM positions less the origin, and depths are in metres (5 x).
    let seq = terramesh_data::Sequence::open(&report.sequence_dir, report.depth_scale).unwrap();
    let frames = keyframes(&rec, Path::new("m"), None, &KeyframeOptions { width: Some(160), ..KeyframeOptions::default() }).unwrap();
    for (i, (id, k)) in rec.registered().iter().zip(&frames).enumerate() {
        let cams = seq.read_cams(&format!("{i:04}")).unwrap();
        let want = to_utm(rec.images[id].centre().unwrap()) - DVec3::new(691_000.0, 5_334_000.0, 0.0);
        assert!((cams.world_from_camera.translation - want).length() < 0.01, "{i}: {} vs {want}", cams.world_from_camera.translation);
        assert!((cams.world_from_camera.rotation * DVec3::Z).z < -0.9, "looks down");
        let sparse = seq.read_sparse(&format!("{i:04}"), 1000, true).unwrap();
        assert_eq!(sparse.len(), k.sparse.len());
        for (a, b) in sparse.points.iter().zip(&k.sparse.points) {
            assert!((a.depth_m - 5.0 * b.depth_m).abs() < 0.01, "{} vs 5 x {}", a.depth_m, b.depth_m);
        }
    }
    // Put into another flight's frame (an origin 1 km west and south, as a second flight's would
    // be), the same cameras land on the same UTM positions, less that origin.
    let shared = terramesh_ingest::UtmFrame { zone, origin_m: [690_000.0, 5_333_000.0] };
    let other = FlightOptions { frame: Some(shared), ..options };
    let r = ingest_flight(&Source::Colmap(dir.join("SIMPLE_RADIAL/bin")), Some(imgs.path()), root.path(), "munich-2", &other).unwrap();
    assert_eq!((r.georef.epsg, r.georef.crs_origin_m), (Some(32632), [690_000.0, 5_333_000.0]));
    let seq2 = terramesh_data::Sequence::open(&r.sequence_dir, r.depth_scale).unwrap();
    for i in 0..frames.len() {
        let (a, b) = (seq.read_cams(&format!("{i:04}")).unwrap(), seq2.read_cams(&format!("{i:04}")).unwrap());
        let d = b.world_from_camera.translation - a.world_from_camera.translation;
        assert!((d - DVec3::new(1000.0, 1000.0, 0.0)).length() < 1e-6, "{i}: moved by {d}");
        assert!(b.world_from_camera.rotation.abs_diff_eq(a.world_from_camera.rotation, 1e-9));
    }
    // A flight that cannot be georeferenced cannot join: one error, nothing written.
    let plain = tempfile::tempdir().unwrap();
    for id in rec.registered() {
        image::RgbImage::new(640, 480).save_with_format(plain.path().join(&rec.images[&id].name), image::ImageFormat::Jpeg).unwrap();
    }
    let e = ingest_flight(&Source::Colmap(dir.join("SIMPLE_RADIAL/bin")), Some(plain.path()), root.path(), "no-gps", &other).unwrap_err().to_string();
    assert!(e.contains("cannot be put into the other flights' UTM frame: 0 of its 4 registered images have EXIF GPS (3 needed)"), "{e}");
    assert!(!root.path().join("flights/no-gps").exists());
}

#[test]
fn corrupted_models_give_errors_never_panics() {
    use rand::{Rng, SeedableRng};
    use terramesh_ingest::colmap::{parse_binary, parse_text};
    let Some(dir) = fixtures() else { return };
    let m = dir.join("OPENCV/bin");
    let files: Vec<Vec<u8>> = ["cameras.bin", "images.bin", "points3D.bin"].iter().map(|f| std::fs::read(m.join(f)).unwrap()).collect();
    let t = dir.join("OPENCV/txt");
    let texts: Vec<String> = ["cameras.txt", "images.txt", "points3D.txt"].iter().map(|f| std::fs::read_to_string(t.join(f)).unwrap()).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut ok, mut err) = (0, 0);
    for _ in 0..3000 {
        let mut f = files.clone();
        let k = rng.random_range(0..3);
        match rng.random_range(0..3) {
            0 => {
                let n = rng.random_range(0..=f[k].len());
                f[k].truncate(n);
            }
            1 => {
                for _ in 0..rng.random_range(1..8) {
                    let i = rng.random_range(0..f[k].len());
                    f[k][i] = rng.random();
                }
            }
            _ => {
                let i = rng.random_range(0..f[k].len());
                f[k].insert(i, rng.random());
            }
        }
        match parse_binary(&f[0], &f[1], &f[2], &m) {
            Ok(rec) => {
                ok += 1;
                // Whatever is read resolves, and keyframes either come or say why.
                rec.validate(&m).unwrap();
                let _ = keyframes(&rec, &m, None, &KeyframeOptions::default());
            }
            Err(_) => err += 1,
        }
        let mut t2 = texts.clone();
        let k = rng.random_range(0..3);
        let mut b = t2[k].clone().into_bytes();
        let i = rng.random_range(0..b.len());
        b[i] = b" -0123456789.\nxe#"[rng.random_range(0..17)];
        t2[k] = String::from_utf8_lossy(&b).into_owned();
        let _ = parse_text(&t2[0], &t2[1], &t2[2], &t).map(|rec| keyframes(&rec, &t, None, &KeyframeOptions::default()));
    }
    assert!(err > 1000, "{ok} read, {err} rejected");
}

#[test]
fn corrupted_opensfm_projects_give_errors_never_panics() {
    use rand::{Rng, SeedableRng};
    use terramesh_ingest::opensfm::parse_opensfm;
    let Some(dir) = fixtures() else { return };
    let d = dir.join("OPENCV/odm/opensfm");
    let json = std::fs::read_to_string(d.join("reconstruction.json")).unwrap();
    let tracks = std::fs::read_to_string(d.join("tracks.csv")).unwrap();
    assert!(parse_opensfm(&json, &tracks, &d).is_ok());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut rejected = 0;
    for _ in 0..2000 {
        let (mut j, mut t) = (json.clone().into_bytes(), tracks.clone().into_bytes());
        let target = if rng.random_bool(0.5) { &mut j } else { &mut t };
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..target.len());
            let alphabet = b"0123456789.-e,:[]{}\"\t\n x";
            target[i] = alphabet[rng.random_range(0..alphabet.len())];
        }
        if rng.random_bool(0.2) {
            let n = rng.random_range(0..target.len());
            target.truncate(n);
        }
        match parse_opensfm(&String::from_utf8_lossy(&j), &String::from_utf8_lossy(&t), &d) {
            Ok(rec) => {
                let _ = keyframes(&rec, &d, None, &KeyframeOptions::default());
            }
            Err(_) => rejected += 1,
        }
    }
    assert!(rejected > 200, "{rejected}");
}

/// The committed seeds of the fuzz targets (`fuzz/seeds/{colmap_bin,colmap_text,opensfm}`, framed as
/// the targets read them) are valid inputs, so fuzzing starts from the readers' accepting paths.
#[test]
fn the_fuzz_seeds_are_valid_models() {
    use terramesh_ingest::colmap::{parse_binary, parse_text};
    use terramesh_ingest::opensfm::parse_opensfm;
    let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds");
    let files = |t: &str| -> Vec<Vec<u8>> {
        let mut v: Vec<_> = std::fs::read_dir(seeds.join(t)).unwrap().map(|e| std::fs::read(e.unwrap().path()).unwrap()).collect();
        v.sort();
        v
    };
    let (bins, texts, odm) = (files("colmap_bin"), files("colmap_text"), files("opensfm"));
    assert_eq!((bins.len(), texts.len(), odm.len()), (2, 2, 1));
    let dir = Path::new("seed");
    for b in &bins {
        let a = u32::from_le_bytes(b[0..4].try_into().unwrap()) as usize;
        let n = u32::from_le_bytes(b[4..8].try_into().unwrap()) as usize;
        let rec = parse_binary(&b[8..8 + a], &b[8 + a..8 + a + n], &b[8 + a + n..], dir).unwrap();
        assert_eq!((rec.registered().len(), rec.images.len(), rec.points.len()), (2, 2, 6));
    }
    for t in &texts {
        let t = std::str::from_utf8(t).unwrap();
        let p: Vec<&str> = t.splitn(3, '\0').collect();
        let rec = parse_text(p[0], p[1], p[2], dir).unwrap();
        assert_eq!((rec.registered().len(), rec.points.len()), (2, 6));
    }
    let t = std::str::from_utf8(&odm[0]).unwrap();
    let (json, tracks) = t.split_once('\0').unwrap();
    let rec = parse_opensfm(json, tracks, dir).unwrap();
    assert_eq!((rec.registered().len(), rec.points.len()), (2, 6));
}
