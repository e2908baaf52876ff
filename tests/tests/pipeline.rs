//! End to end on a tiny generated sequence (structure from motion off, so it takes seconds): the
//! `terramesh` binary's reconstruct (every method, every format), eval, map and figure; the map's DSM
//! beats a flat plane; the GeoTIFF reads back in an independent reader (tifffile in the project's Python
//! environment); bad input fails with one line naming the file and leaves no output.
//!
//! The binary is built (or found up to date) with `cargo build -p terramesh` in the profile of this test.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use terramesh_synth::{GenConfig, NoProgress, Preset, generate_dataset};

/// The workspace root.
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The `terramesh` binary of this test's profile, built once.
fn terramesh_bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let exe = std::env::current_exe().unwrap();
        // target/<profile>/deps/<test> -> target/<profile>
        let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
        let release = profile_dir.file_name().unwrap() == "release";
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(root()).args(["build", "--quiet", "-p", "terramesh"]);
        if release {
            cmd.arg("--release");
        }
        cmd.env("CARGO_TARGET_DIR", profile_dir.parent().unwrap());
        let status = cmd.status().unwrap();
        assert!(status.success(), "cargo build -p terramesh failed");
        profile_dir.join("terramesh")
    })
}

/// A tiny generated dataset (one test sequence of 3 x 3 keyframes, noiseless sparse depth), made once.
fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::Builder::new().prefix("terramesh-pipeline-").tempdir().unwrap().keep();
        let mut config = GenConfig::preset(Preset::Tiny);
        config.splits.retain(|s| s.name == "test");
        config.sfm = None;
        config.sparse_counts = vec![1000];
        generate_dataset(&config, &dir, &NoProgress).unwrap();
        dir
    })
}

fn sequence() -> PathBuf {
    let test = dataset().join("test");
    std::fs::read_dir(&test).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap()
}

fn terramesh(args: &[&str]) -> Output {
    Command::new(terramesh_bin()).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ok(out: &Output, what: &str) -> String {
    assert!(out.status.success(), "{what} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The one-line error contract: exit code 1, a single `error:` line mentioning `needle`.
fn assert_rejected(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(err.contains(needle), "error should mention {needle:?}: {err}");
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn reconstruct_every_method_and_format_then_eval() {
    let seq = sequence();
    let sparse = seq.join("Pcds_1000_gt/0004.png");
    let cams = seq.join("Cams/0004.txt");
    let depth = seq.join("Depths/0004.png");
    let dir = tempfile::tempdir().unwrap();
    let image = seq.join("Images/0004.png");
    for method in ["sdtri", "init", "init-ls", "init-original", "init-huber", "refine"] {
        for ext in ["obj", "ply", "glb"] {
            let mesh = dir.path().join(format!("{method}.{ext}"));
            let mut args = vec!["reconstruct", "--sparse", s(&sparse), "--depth-scale", "64", "--camera", s(&cams), "--method", method, "--out", s(&mesh)];
            // The refiner (bundled model) also needs the keyframe's image.
            args.extend(["--image", s(&image), "--device", "cpu"]);
            let out = terramesh(&args);
            ok(&out, &format!("reconstruct {method} {ext}"));
            let out = terramesh(&["eval", "--mesh", s(&mesh), "--gt-depth", s(&depth), "--depth-scale", "64", "--camera", s(&cams), "--json", "--samples", "2000"]);
            ok(&out, &format!("eval {method} {ext}"));
            let m: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            let (l2, coverage) = (m["l2"].as_f64().unwrap(), m["coverage"].as_f64().unwrap());
            // Noiseless sparse depth at 500 m: a mesh within metres of the truth over most of the image.
            assert!(l2.is_finite() && l2 < 10.0, "{method} {ext}: l2 {l2}");
            assert!(coverage > 0.5, "{method} {ext}: coverage {coverage}");
        }
    }
}

#[test]
fn map_beats_a_flat_plane_and_writes_every_product() {
    let seq = sequence();
    let dir = tempfile::tempdir().unwrap();
    for fusion in ["robust", "kalman"] {
        let out_dir = dir.path().join(format!("map-{fusion}"));
        let out = terramesh(&["map", s(&seq), "--out", s(&out_dir), "--clean", "--fusion", fusion, "--preview"]);
        let log = ok(&out, "map");
        assert!(log.contains("MAE"), "the log line reports the DSM error: {log}");
        let report = read_json(&out_dir.join("report.json"));
        assert_eq!(report["frames"], 9);
        assert_eq!(report["fusion"], fusion);
        assert_eq!(report["resolution_m"], 0.5);
        let e = &report["dsm_error"];
        let (mae, rmse, coverage, flat) = (e["mae_m"].as_f64().unwrap(), e["rmse_m"].as_f64().unwrap(), e["coverage"].as_f64().unwrap(), e["flat_mae_m"].as_f64().unwrap());
        assert!(mae.is_finite() && rmse >= mae, "{fusion}: MAE {mae}, RMSE {rmse}");
        assert!(mae < flat, "{fusion}: map MAE {mae} m is no better than a flat plane's {flat} m");
        assert!(coverage > 0.5, "{fusion}: coverage {coverage}");
        // The default method with images and the bundled model is the refiner: the report says how much
        // of it the gate let through, per keyframe and over the sequence.
        assert_eq!(report["method"], "refine");
        let r = &report["refiner"];
        let per: Vec<f64> = r["per_keyframe"].as_array().unwrap().iter().map(|k| k["kept"].as_f64().unwrap()).collect();
        assert_eq!((r["keyframes"].as_u64(), per.len()), (Some(9), 9));
        assert!(per.iter().all(|k| (0.0..=1.0).contains(k)), "{per:?}");
        let mean = per.iter().sum::<f64>() / 9.0;
        assert!((r["mean_kept"].as_f64().unwrap() - mean).abs() < 1e-12);
        assert_eq!(r["mostly_rejected"].as_array().unwrap().len(), per.iter().filter(|k| **k < 0.5).count());
        assert!(r["per_keyframe"][0]["id"].is_string() && r["per_keyframe"][0]["sigma"].as_f64().unwrap() > 0.0);
        assert!(log.contains("refiner's offsets kept"), "{log}");
        for f in ["dsm.tif", "variance.tif", "dsm.json", "dsm.glb", "merged.glb", "orthophoto.png", "hillshade.png", "report.json"] {
            assert!(out_dir.join(f).is_file(), "{fusion}: {f} missing");
        }
        let terrain = terramesh_mesh::io::read_glb(&out_dir.join("dsm.glb")).unwrap();
        assert!(terrain.mesh.faces.len() > 1000 && terrain.mesh.colors.is_some());
        let merged = terramesh_mesh::io::read_glb(&out_dir.join("merged.glb")).unwrap();
        // Nine keyframes of the initialiser's 32 x 32 grid.
        assert_eq!(merged.mesh.vertices.len(), 9 * 32 * 32);
        let ortho = image::open(out_dir.join("orthophoto.png")).unwrap().to_rgb8();
        let sidecar = read_json(&out_dir.join("dsm.json"));
        assert_eq!(ortho.width() as u64, sidecar["width"].as_u64().unwrap());
        // Nothing else is left next to the output.
        let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).filter(|n| n.to_string_lossy().starts_with('.')).collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        if fusion == "robust" {
            check_geotiff(&out_dir);
        }
    }
}

/// The interpreter of the project's Python environment: `$TERRAMESH_PYTHON`, else `.terramesh/python`.
fn python() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("TERRAMESH_PYTHON").map(PathBuf::from) {
        return Some(p);
    }
    let p = root().join(".terramesh/python");
    p.exists().then_some(p)
}

const READ_TIFF: &str = r#"
import json, sys
import numpy as np
import tifffile
with tifffile.TiffFile(sys.argv[1]) as t:
    page = t.pages[0]
    a = page.asarray()
    geo = page.geotiff_tags or {}
    print(json.dumps({
        "shape": list(a.shape), "dtype": str(a.dtype), "tiled": bool(page.is_tiled),
        "tile": [int(page.tilelength), int(page.tilewidth)], "compression": int(page.compression),
        "nodata": page.tags["GDAL_NODATA"].value, "scale": list(page.tags["ModelPixelScaleTag"].value),
        "tiepoint": list(page.tags["ModelTiepointTag"].value),
        "model_type": int(geo.get("GTModelTypeGeoKey", 0)), "raster_type": int(geo.get("GTRasterTypeGeoKey", 0)),
        "nodata_cells": int((a == -9999).sum()), "nan_cells": int(np.isnan(a).sum()),
        "values": [float(v) for v in a.ravel()],
    }))
"#;

/// Reads a GeoTIFF with tifffile; `None` (with a message) where no project Python is set up.
fn read_tiff(path: &Path) -> Option<serde_json::Value> {
    let Some(python) = python() else {
        println!("skipped the tifffile read-back: run `cargo xtask setup` or set TERRAMESH_PYTHON");
        return None;
    };
    let out = Command::new(&python).args(["-c", READ_TIFF, s(path)]).output().unwrap();
    assert!(out.status.success(), "{} could not read {}: {}", python.display(), path.display(), String::from_utf8_lossy(&out.stderr));
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

fn check_geotiff(out_dir: &Path) {
    let sidecar = read_json(&out_dir.join("dsm.json"));
    let Some(t) = read_tiff(&out_dir.join("dsm.tif")) else { return };
    let (w, h) = (sidecar["width"].as_u64().unwrap(), sidecar["height"].as_u64().unwrap());
    assert_eq!(t["shape"], serde_json::json!([h, w]));
    assert_eq!(t["dtype"], "float32");
    assert_eq!(t["tiled"], true);
    assert_eq!(t["tile"], serde_json::json!([256, 256]));
    assert_eq!(t["compression"], 8, "Deflate");
    assert_eq!(t["nodata"], "-9999");
    let res = sidecar["resolution_m"].as_f64().unwrap();
    assert_eq!(t["scale"], serde_json::json!([res, res, 0.0]));
    assert_eq!(t["tiepoint"], serde_json::json!([0.0, 0.0, 0.0, sidecar["origin_x"], sidecar["origin_y"], 0.0]));
    assert_eq!((t["model_type"].as_u64(), t["raster_type"].as_u64()), (Some(1), Some(1)));
    assert_eq!(t["nan_cells"], 0);
    let valid = sidecar["valid_cells"].as_u64().unwrap();
    assert_eq!(t["nodata_cells"].as_u64().unwrap(), w * h - valid);
}

#[test]
fn geotiff_values_round_trip_through_an_independent_reader() {
    use terramesh_map::{ExportOptions, Map, MapConfig, NoProgress as Quiet, write_outputs};
    use terramesh_mesh::glam::{DMat3, DVec3};
    use terramesh_mesh::{Pose, TriMesh};
    // A plane z = 0.25 x - 0.5 y + 3 (camera frame: x right, y down, z forward, looking straight down
    // from 50 m), 21 x 13 m with a missing corner triangle, at 0.5 m cells.
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let world_from_camera = Pose::new(down, DVec3::new(100.0, 200.0, 50.0)).unwrap();
    let camera_from_world = world_from_camera.inverse();
    let corner = |x: f64, y: f64| camera_from_world.transform_point(DVec3::new(100.0 + x, 200.0 + y, 0.25 * x - 0.5 * y + 3.0));
    let v = vec![corner(-10.0, -6.0), corner(11.0, -6.0), corner(11.0, 7.0), corner(-10.0, 7.0), corner(0.0, 0.0)];
    let mesh = TriMesh::new(v, vec![[0, 1, 4], [1, 2, 4], [2, 3, 4]]).unwrap();
    let mut map = Map::new(MapConfig { resolution_m: 0.5, ..MapConfig::default() }).unwrap();
    map.insert(&mesh, &world_from_camera).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_outputs(&map, dir.path(), &ExportOptions::default(), &Quiet).unwrap();
    let dsm = map.dsm().unwrap();
    let Some(t) = read_tiff(&dir.path().join("dsm.tif")) else { return };
    assert_eq!(t["shape"], serde_json::json!([dsm.height, dsm.width]));
    assert_eq!(t["tiepoint"], serde_json::json!([0.0, 0.0, 0.0, dsm.min_x, dsm.max_y, 0.0]));
    let values: Vec<f64> = t["values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let mut nodata = 0;
    for (k, (&got, &want)) in values.iter().zip(&dsm.heights).enumerate() {
        if want.is_nan() {
            assert_eq!(got, -9999.0, "cell {k}");
            nodata += 1;
        } else {
            assert_eq!(got, f64::from(want), "cell {k}");
            // And the value is the plane at the cell centre (the georeferencing is right).
            let (row, col) = (k / dsm.width as usize, k % dsm.width as usize);
            let x = dsm.min_x + (col as f64 + 0.5) * 0.5 - 100.0;
            let y = dsm.max_y - (row as f64 + 0.5) * 0.5 - 200.0;
            assert!((got - (0.25 * x - 0.5 * y + 3.0)).abs() < 1e-4, "cell {k} at ({x}, {y}): {got}");
        }
    }
    // The missing triangle [0, 3, 4] left cells without data.
    assert!(nodata > 20, "{nodata}");
}

#[test]
fn figure_draws_one_column_per_keyframe() {
    let seq = sequence();
    let dir = tempfile::tempdir().unwrap();
    let sheet = dir.path().join("sheet.png");
    ok(&terramesh(&["figure", s(&seq), "--frames", "0,4,8", "--clean", "--out", s(&sheet)]), "figure");
    let img = image::open(&sheet).unwrap().to_rgb8();
    // 120 px of labels, three 256 px columns with 6 px gaps; five rows of 256 px under a 24 px header.
    assert_eq!(img.width(), 120 + 3 * (256 + 6) + 6);
    assert!(img.height() > 24 + 5 * (256 + 6));
    // Colour-mapped depth is colourful; text is black.
    let colourful = img.pixels().filter(|p| p.0.iter().max().unwrap() - p.0.iter().min().unwrap() > 100).count();
    assert!(colourful > 100_000, "{colourful}");
    assert!(img.pixels().any(|p| p.0 == [0, 0, 0]));
    let out = terramesh(&["figure", s(&seq), "--frames", "0,99", "--clean", "--out", s(&sheet)]);
    assert_rejected(&out, "0099.txt");
}

/// A copy of the sequence (and the manifest two folders up, for its depth scale).
fn copy_sequence(to: &Path) -> PathBuf {
    let seq = sequence();
    let dst = to.join("data/test").join(seq.file_name().unwrap());
    std::fs::copy(dataset().join("manifest.json"), {
        std::fs::create_dir_all(&dst).unwrap();
        to.join("data/manifest.json")
    })
    .unwrap();
    copy_dir(&seq, &dst);
    dst
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let q = to.join(p.file_name().unwrap());
        if p.is_dir() { copy_dir(&p, &q) } else { std::fs::copy(&p, &q).map(|_| ()).unwrap() }
    }
}

#[test]
fn bad_input_gives_one_line_naming_the_file_and_no_output() {
    // (what, how to spoil a copy of the sequence, returning the path the error must name)
    type Spoil = fn(&Path) -> String;
    let cases: [(&str, Spoil); 5] = [
        ("missing frame", |seq| {
            std::fs::remove_file(seq.join("Pcds_1000_gt/0003.png")).unwrap();
            "Pcds_1000_gt/0003.png".into()
        }),
        ("corrupt frame", |seq| {
            std::fs::write(seq.join("Images/0005.png"), b"not a png").unwrap();
            "Images/0005.png".into()
        }),
        ("image and depth sizes differ", |seq| {
            let small = image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(100, 80, image::Luma([32000u16]));
            small.save(seq.join("Depths/0002.png")).unwrap();
            "Depths/0002.png".into()
        }),
        ("pose is not a rotation", |seq| {
            let p = seq.join("Cams/0001.txt");
            let text = std::fs::read_to_string(&p).unwrap();
            let mut lines: Vec<String> = text.lines().map(String::from).collect();
            let at = lines.iter().position(|l| l.trim() == "extrinsic").unwrap() + 1;
            // Scale the first row of the rotation by 2.
            let row: Vec<f64> = lines[at].split_whitespace().map(|v| v.parse().unwrap()).collect();
            lines[at] = format!("{} {} {} {}", 2.0 * row[0], 2.0 * row[1], 2.0 * row[2], row[3]);
            std::fs::write(&p, lines.join("\n") + "\n").unwrap();
            "Cams/0001.txt".into()
        }),
        ("empty sequence", |seq| {
            for e in std::fs::read_dir(seq.join("Images")).unwrap() {
                std::fs::remove_file(e.unwrap().path()).unwrap();
            }
            "Images".into()
        }),
    ];
    for (what, spoil) in cases {
        let dir = tempfile::tempdir().unwrap();
        let seq = copy_sequence(dir.path());
        let needle = spoil(&seq);
        let out_dir = dir.path().join("out/map");
        let out = terramesh(&["map", s(&seq), "--out", s(&out_dir), "--clean"]);
        assert_rejected(&out, &needle);
        assert!(!out_dir.exists(), "{what}: partial output left at {}", out_dir.display());
        let left: Vec<_> = std::fs::read_dir(dir.path().join("out")).map(|r| r.map(|e| e.unwrap().file_name()).collect()).unwrap_or_default();
        assert!(left.is_empty(), "{what}: left {left:?}");
    }
}

/// The bundled model copied under the name of one of the paper's variants.
fn models_with_one_variant(dir: &Path) -> PathBuf {
    let models = dir.join("models");
    let variant = models.join("v1024-rgb-rd-edt");
    std::fs::create_dir_all(&variant).unwrap();
    for ext in ["safetensors", "json"] {
        std::fs::copy(root().join(format!("crates/refine/models/refiner.{ext}")), variant.join(format!("best.{ext}"))).unwrap();
    }
    models
}

#[test]
fn bench_scores_every_column_and_map_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let models = models_with_one_variant(dir.path());
    let run = |out: &Path| {
        let args = ["bench", "--data", s(dataset()), "--models", s(&models), "--out", s(out), "--points", "1000", "--max-frames", "4", "--skip-timing", "--device", "cpu"];
        ok(&terramesh(&args), "bench");
        read_json(&out.join("results.json"))
    };
    let (a, b) = (run(&dir.path().join("a")), run(&dir.path().join("b")));
    // Seeded evaluation: two runs give the same Table I (all but the times) and map rows.
    let scores = |r: &serde_json::Value| {
        let mut t = r["table1"].clone();
        t.as_array_mut().unwrap().iter_mut().for_each(|s| drop(s.as_object_mut().unwrap().remove("millis_median")));
        t
    };
    assert_eq!(scores(&a), scores(&b));
    assert!(!scores(&a).as_array().unwrap().is_empty());
    assert_eq!(a["map"], b["map"]);
    let table = a["table1"].as_array().unwrap();
    let score = |method: &str, noisy: bool| {
        table.iter().find(|s| s["method"] == method && s["noisy"] == noisy).unwrap_or_else(|| panic!("no {method} row"))
    };
    // This dataset has noiseless sparse depths only (no structure from motion).
    assert!(table.iter().all(|s| s["noisy"] == false));
    let noisy = false;
    // The variant folder holds the shipped model, so its column must equal ours exactly ...
    assert_eq!(score("v1024-rgb-rd-edt", noisy)["l2"], score("ours-refine", noisy)["l2"]);
    // ... and every column is a real mesh of this data (4 keyframes of 500 m, metres of error).
    for method in ["sdtri", "init576", "init1024", "ours-init", "ours-refine"] {
        let s = score(method, noisy);
        assert_eq!(s["keyframes"], 4, "{method}");
        let (l2, cov) = (s["l2"].as_f64().unwrap(), s["coverage"].as_f64().unwrap());
        assert!(l2 > 0.01 && l2 < 20.0 && cov > 0.5, "{method} noisy={noisy}: l2 {l2} coverage {cov}");
    }
    // The five variants without a model are named, not silently dropped.
    let notes = a["notes"].as_array().unwrap();
    assert_eq!(notes.iter().filter(|n| n.as_str().unwrap().contains("has no trained model")).count(), 5, "{notes:?}");
    // Map rows: every picked method, all three fusions; ours beats a flat plane.
    let map = a["map"].as_array().unwrap();
    assert_eq!(map.len(), 4, "{map:?}");
    for row in map.iter().filter(|r| r["method"].as_str().unwrap().starts_with("ours")) {
        assert_eq!(row["keyframes"], 4, "{row}");
        let (mae, flat) = (row["robust"]["mae_m"].as_f64().unwrap(), row["robust"]["flat_mae_m"].as_f64().unwrap());
        assert!(mae < flat, "{row}");
        assert!(row["merged_mesh"]["coverage"].as_f64().unwrap() > 0.3, "{row}");
    }
    // The refiner checks: every keyframe (noiseless here), shares in [0, 1], deterministic.
    assert_eq!(a["refiner_checks"], b["refiner_checks"]);
    let all = a["refiner_checks"]["rows"].as_array().unwrap().iter().find(|r| r[0] == "all").unwrap()[1].clone();
    assert_eq!(all["keyframes"], 4, "{all}");
    for key in ["harmed", "harmed_gated", "harmed_gated_global", "kept"] {
        let v = all[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    let md = std::fs::read_to_string(dir.path().join("a/results.md")).unwrap();
    assert!(md.contains("## Table I") && md.contains("## The global map") && md.contains("## Refiner checks"), "{md}");
    let plot = image::open(dir.path().join("a/l2-vs-points.png")).unwrap();
    assert!(plot.width() > 500 && plot.height() > 300);
}

#[test]
fn bench_times_every_stage_and_the_references() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    let args = ["bench", "--skip-accuracy", "--skip-map", "--stage-secs", "0", "--out", s(&out), "--device", "cpu"];
    ok(&terramesh(&args), "bench timing");
    let r = read_json(&out.join("results.json"));
    let stages = r["timings"].as_array().unwrap();
    for key in [
        "sdtri", "init_least_squares", "init_original", "init_robust", "init_robust_dof", "ref_dense_lstsq", "ref_adam_100", "render_depth",
        "render_backward", "chamfer_10k", "edt", "refine_forward_cpu", "refine_forward_paper_cpu", "map_update", "keyframe_total",
    ] {
        let st = stages.iter().find(|s| s["key"] == key).unwrap_or_else(|| panic!("no stage {key}"));
        let ms = st["median_ms"].as_f64().unwrap();
        assert!(ms.is_finite() && ms > 0.0 && st["runs"].as_u64().unwrap() >= 5, "{st}");
    }
    assert_eq!(r["ratios"].as_array().unwrap().len(), 5, "{}", r["ratios"]);
    assert!(r["table1"].as_array().unwrap().is_empty());
    assert!(image::open(out.join("timings.png")).is_ok());
}

/// Every file under `dir` (relative path -> bytes).
fn snapshot(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut std::collections::BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// The products of one map run, without report.json (it records wall-clock seconds).
fn products(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut files = snapshot(dir);
    assert!(files.remove(Path::new("report.json")).is_some(), "{} has no report.json", dir.display());
    files
}

/// `terramesh map` killed (SIGKILL) at several points of its run: before the first run completes there
/// is no output at all; once there is one, every kill leaves it exactly as it was; a rerun then
/// completes with the products of an uninterrupted run and nothing else beside them.
#[test]
fn a_killed_map_never_leaves_a_corrupt_output_and_a_rerun_completes() {
    let seq = sequence();
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference");
    let args = |out: &Path| vec!["map".to_string(), s(&seq).into(), "--out".into(), s(out).into(), "--clean".into(), "--method".into(), "init".into()];
    let bin = terramesh_bin();
    let t = std::time::Instant::now();
    ok(&Command::new(bin).args(args(&reference)).output().unwrap(), "map");
    let run_s = t.elapsed().as_secs_f64();
    let expected = products(&reference);
    // The initialiser alone: no refiner to report on.
    assert!(read_json(&reference.join("report.json")).get("refiner").is_none());

    let out = dir.path().join("out/map");
    let kill_after = |fraction: f64| {
        let mut child = Command::new(terramesh_bin()).args(args(&out)).stderr(std::process::Stdio::null()).spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_secs_f64(fraction * run_s));
        let killed = child.try_wait().unwrap().is_none();
        child.kill().unwrap();
        child.wait().unwrap();
        killed
    };
    // No output yet: a killed first run leaves none (at most its hidden temporary folder).
    let mut kills = 0;
    for fraction in [0.3, 0.6] {
        if kill_after(fraction) {
            kills += 1;
            // Alive is not unfinished: a run may have renamed its whole output into place and still be
            // tearing down (libtorch) when the kill comes. What must never exist is a partial output.
            assert!(
                !out.exists() || products(&out) == expected,
                "a run killed after {:.0} % of its time left a partial {}",
                100.0 * fraction,
                out.display()
            );
        }
    }
    ok(&Command::new(terramesh_bin()).args(args(&out)).output().unwrap(), "map after kills");
    assert_eq!(products(&out), expected);
    let previous = snapshot(&out);
    // With an output in place, a killed run leaves it as it was, whenever the kill comes.
    for fraction in [0.1, 0.3, 0.5, 0.7, 0.9] {
        if kill_after(fraction) {
            kills += 1;
            let at = 100.0 * fraction;
            if out.is_dir() {
                assert!(snapshot(&out) == previous || products(&out) == expected, "a run killed after {at:.0} % left a mixed output");
            } else {
                // Killed between moving the old output aside and renaming the new one in: the old one is
                // whole beside it, and the next run puts it back.
                let aside: Vec<PathBuf> = std::fs::read_dir(dir.path().join("out")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.to_string_lossy().contains(".map.old-")).collect();
                assert!(aside.len() == 1 && snapshot(&aside[0]) == previous, "a run killed after {at:.0} % lost the previous output");
            }
        }
    }
    assert!(kills >= 3, "only {kills} of 7 runs were still going when killed");
    ok(&Command::new(terramesh_bin()).args(args(&out)).output().unwrap(), "map rerun");
    assert_eq!(products(&out), expected);
    // The rerun tidied what the killed runs left beside the output.
    let beside: Vec<_> = std::fs::read_dir(dir.path().join("out")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(beside, vec![std::ffi::OsString::from("map")]);
}
