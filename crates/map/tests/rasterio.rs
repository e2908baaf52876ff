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
