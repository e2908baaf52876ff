//! The GeoTIFF writer read by rasterio (GDAL), the reader GIS users have: with an EPSG code the CRS is
//! that code alone (`crs.to_epsg()`), not a compound CRS with an unknown vertical datum; without one it
//! is a local frame; bounds, nodata and values come back. Skipped with a message when
//! `TERRAMESH_PYTHON` names no interpreter with rasterio (`cargo xtask setup` installs it).

use std::process::Command;

use terramesh_map::geotiff::{GeoReference, geotiff_bytes};

const READ: &str = r#"
import json, sys, rasterio
with rasterio.open(sys.argv[1]) as r:
    a = r.read(1)
    print(json.dumps({"epsg": r.crs.to_epsg() if r.crs else None, "wkt": r.crs.to_wkt() if r.crs else "",
                      "bounds": list(r.bounds), "nodata": r.nodata, "shape": list(a.shape),
                      "v": float(a[2, 3]), "nd": float(a[0, 1])}))
"#;

fn read(python: &str, path: &std::path::Path) -> Option<serde_json::Value> {
    let out = Command::new(python).args(["-c", READ]).arg(path).output().unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("No module named 'rasterio'"), "rasterio failed: {err}");
        println!("skipped: no rasterio in {python}; run `cargo xtask setup`");
        return None;
    }
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

#[test]
fn rasterio_reads_the_utm_epsg_code_and_the_bounds() {
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with rasterio");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (300u32, 20u32);
    let values: Vec<f32> = (0..w * h).map(|i| if i == 1 { f32::NAN } else { i as f32 * 0.25 }).collect();
    for epsg in [Some(32632u16), Some(32734), None] {
        let geo = GeoReference { min_x: 691_000.0, max_y: 5_334_100.0, resolution_m: 0.5, epsg };
        let path = dir.path().join(format!("dsm-{epsg:?}.tif"));
        std::fs::write(&path, geotiff_bytes(w, h, &values, &geo)).unwrap();
        let Some(r) = read(&python, &path) else { return };
        match epsg {
            Some(code) => assert_eq!(r["epsg"], code as u64, "{r}"),
            None => {
                assert!(r["epsg"].is_null(), "{r}");
                assert!(r["wkt"].as_str().unwrap().starts_with("LOCAL_CS") || r["wkt"].as_str().unwrap().contains("unknown"), "{r}");
            }
        }
        assert!(!r["wkt"].as_str().unwrap().starts_with("COMPD_CS"), "{r}");
        let b: Vec<f64> = r["bounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(b, [691_000.0, 5_334_100.0 - 10.0, 691_150.0, 5_334_100.0]);
        assert_eq!(r["nodata"], -9999.0);
        assert_eq!(r["shape"], serde_json::json!([20, 300]));
        assert_eq!(r["v"], (2 * 300 + 3) as f64 * 0.25);
        assert_eq!(r["nd"], -9999.0);
    }
}

const READ_COG: &str = r#"
import json, sys, rasterio
with rasterio.open(sys.argv[1]) as r:
    ov = r.overviews(1)
    blocks = r.block_shapes
    crs = r.crs.to_epsg()
with rasterio.open(sys.argv[1], overview_level=0) as o:
    a = o.read(1)
    print(json.dumps({"overviews": ov, "blocks": blocks, "epsg": crs, "shape0": list(a.shape),
                      "v": float(a[10, 20]), "tiled": True}))
"#;

fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().unwrap())
}

/// (IFD offset, first tile offset) of every IFD of a little-endian classic TIFF, in file order of IFDs.
fn layout(b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut ifd = u32_at(b, 4) as usize;
    while ifd != 0 {
        let n = u16::from_le_bytes([b[ifd], b[ifd + 1]]) as usize;
        let e = (0..n).map(|i| ifd + 2 + 12 * i).find(|&e| u16::from_le_bytes([b[e], b[e + 1]]) == 324).unwrap();
        let count = u32_at(b, e + 4);
        let first = if count == 1 { u32_at(b, e + 8) } else { u32_at(b, u32_at(b, e + 8) as usize) };
        out.push((ifd, first as usize));
        ifd = u32_at(b, ifd + 2 + 12 * n) as usize;
    }
    out
}

#[test]
fn cloud_optimised_geotiff_has_overviews_in_the_cog_layout() {
    let (w, h) = (1200u32, 700u32);
    let values: Vec<f32> = (0..w * h).map(|i| if (i / w) % 97 == 5 { f32::NAN } else { ((i % w) as f32 * 0.01).sin() * 10.0 + (i / w) as f32 * 0.02 }).collect();
    let geo = GeoReference { min_x: 691_000.0, max_y: 5_334_100.0, resolution_m: 0.25, epsg: Some(32632) };
    let bytes = terramesh_map::geotiff::cog_bytes(w, h, &values, &geo);
    // GDAL's COG rules: main IFD right after the header, IFDs ascending and before any tile, tiles of
    // smaller overviews before those of larger ones and the full resolution last.
    let l = layout(&bytes);
    assert_eq!(l.len(), 4, "full resolution and overviews 600, 300, 150 px wide");
    assert_eq!(l[0].0, 8);
    assert!(l.windows(2).all(|p| p[0].0 < p[1].0));
    let first_tile = l.iter().map(|x| x.1).min().unwrap();
    assert!(l.iter().all(|x| x.0 < first_tile));
    assert!(l.windows(2).all(|p| p[1].1 < p[0].1), "{l:?}");
    let (_, _, half) = terramesh_map::geotiff::reduce_by_two(w, h, &values);
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped the rasterio read: set TERRAMESH_PYTHON");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cog.tif");
    std::fs::write(&path, &bytes).unwrap();
    let out = Command::new(&python).args(["-c", READ_COG]).arg(&path).output().unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("No module named 'rasterio'"), "rasterio failed: {err}");
        println!("skipped: no rasterio in {python}");
        return;
    }
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["overviews"], serde_json::json!([2, 4, 8]));
    assert_eq!(r["epsg"], 32632);
    assert_eq!(r["blocks"], serde_json::json!([[256, 256]]));
    assert_eq!(r["shape0"], serde_json::json!([350, 600]));
    assert_eq!(r["v"].as_f64().unwrap() as f32, half[10 * 600 + 20]);
}

#[test]
fn a_georeferenced_map_is_placed_in_utm_by_rasterio() {
    use terramesh_map::{ExportOptions, Map, MapConfig, NoProgress, write_outputs};
    use terramesh_mesh::glam::{DMat3, DVec3};
    use terramesh_mesh::{Camera, GridMesh, Pose};
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with rasterio");
        return;
    };
    // One nadir keyframe 50 m above flat ground at z = 500 m, in a local frame whose origin is UTM
    // (691 000, 5 334 000) of zone 32N.
    let camera = Camera::new(100.0, 100.0, 50.0, 50.0, 100, 100).unwrap();
    let grid = GridMesh::new(8, 100, 100).unwrap();
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let pose = Pose::new(down, DVec3::new(120.0, 340.0, 550.0)).unwrap();
    let mesh = grid.flat(&camera, 50.0).unwrap();
    let config = MapConfig { resolution_m: 1.0, epsg: Some(32632), crs_origin_m: [691_000.0, 5_334_000.0], alignment_rms_m: Some(0.42), keep_merged_mesh: false, ..MapConfig::default() };
    let mut map = Map::new(config).unwrap();
    map.insert(&mesh, &pose).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report = write_outputs(&map, dir.path(), &ExportOptions { cog: true, ..ExportOptions::default() }, &NoProgress).unwrap();
    assert_eq!(report.sidecar.crs.as_deref(), Some("EPSG:32632"));
    assert_eq!(report.sidecar.alignment_rms_m, Some(0.42));
    assert!(report.sidecar.cog);
    let sidecar: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("dsm.json")).unwrap()).unwrap();
    assert_eq!(sidecar["crs_origin_m"], serde_json::json!([691_000.0, 5_334_000.0]));
    let Some(r) = read(&python, &dir.path().join("dsm.tif")) else { return };
    assert_eq!(r["epsg"], 32632);
    let b: Vec<f64> = r["bounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    // The footprint is 50 m wide around the camera at UTM (691 120, 5 334 340).
    assert!(b[0] < 691_096.0 && b[0] > 691_090.0 && b[2] > 691_144.0 && b[2] < 691_150.0, "{b:?}");
    assert!(b[1] < 5_334_316.0 && b[1] > 5_334_310.0 && b[3] > 5_334_364.0 && b[3] < 5_334_370.0, "{b:?}");
}
