//! The UTM projection against PROJ (through rasterio's `warp.transform`, the same library GDAL and QGIS
//! place rasters with), over many zones and both hemispheres. Skipped with a message when
//! `TERRAMESH_PYTHON` names no interpreter with rasterio (`cargo xtask setup` installs it).

use std::process::Command;

use terramesh_ingest::UtmZone;
use terramesh_ingest::utm::{from_utm, to_utm};

const PROJ: &str = r#"
import json, sys
from rasterio.warp import transform
pts = json.loads(sys.argv[1])
out = []
for lat, lon, epsg in pts:
    xs, ys = transform("EPSG:4326", f"EPSG:{epsg}", [lon], [lat])
    out.append([xs[0], ys[0]])
print(json.dumps(out))
"#;

#[test]
fn utm_agrees_with_proj_to_a_millimetre() {
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with rasterio");
        return;
    };
    // Cities and edge cases: zone borders (3 degrees from the central meridian), the Norway and
    // Svalbard exceptions, both hemispheres, near the UTM latitude limits.
    let places: [(f64, f64); 12] = [
        (48.137, 11.575),
        (-33.92, 18.42),
        (60.39, 5.32),
        (78.22, 15.65),
        (1.29, 103.85),
        (-54.8, -68.3),
        (40.7128, -74.0060),
        (35.6762, 139.6503),
        (-79.5, 0.1),
        (83.9, -30.0),
        (51.0, 5.999),
        (-12.05, -77.04),
    ];
    let pts: Vec<(f64, f64, u16)> = places.iter().map(|&(la, lo)| (la, lo, UtmZone::of(la, lo).unwrap().epsg())).collect();
    let arg = serde_json::to_string(&pts).unwrap();
    let out = Command::new(&python).args(["-c", PROJ, &arg]).output().unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("No module named 'rasterio'"), "{err}");
        println!("skipped: no rasterio in {python}; run `cargo xtask setup`");
        return;
    }
    let want: Vec<(f64, f64)> = serde_json::from_slice(&out.stdout).unwrap();
    for ((la, lo, epsg), (e_want, n_want)) in pts.iter().zip(want) {
        let zone = UtmZone::of(*la, *lo).unwrap();
        assert_eq!(zone.epsg(), *epsg);
        let (e, n) = to_utm(*la, *lo, zone).unwrap();
        assert!((e - e_want).abs() < 1e-3 && (n - n_want).abs() < 1e-3, "{la} {lo} EPSG:{epsg}: ({e}, {n}) vs PROJ ({e_want}, {n_want})");
        let (la2, lo2) = from_utm(e_want, n_want, zone);
        assert!((la2 - la).abs() < 1e-8 && (lo2 - lo).abs() < 1e-8, "inverse of PROJ's ({e_want}, {n_want}): {la2} {lo2}");
    }
}
