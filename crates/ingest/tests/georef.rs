//! Georeferencing: GPS read from JPEG EXIF written by Pillow (skipped with a message without it), and a
//! reconstruction in an arbitrary similarity frame put back onto its UTM positions despite bad fixes.

use std::collections::BTreeMap;
use std::process::Command;

use terramesh_ingest::align::RobustOptions;
use terramesh_ingest::utm::{UtmZone, from_utm};
use terramesh_ingest::{GpsFix, ModelCamera, ModelImage, Reconstruction, georeference, read_gps, CameraModel};
use terramesh_mesh::Pose;
use terramesh_mesh::glam::{DMat3, DQuat, DVec3, EulerRot};

const WRITE: &str = r#"
import sys
from fractions import Fraction
from PIL import Image
def dms(v):
    v = abs(v); d = int(v); m = int((v - d) * 60); s = (v - d - m / 60) * 3600
    return (Fraction(d), Fraction(m), Fraction(s).limit_denominator(1000000))
def save(path, lat, lon, alt):
    img = Image.new("RGB", (64, 48), (90, 120, 60))
    exif = Image.Exif()
    gps = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
           5: b"\x00" if alt >= 0 else b"\x01", 6: Fraction(abs(alt)).limit_denominator(1000)}
    exif[0x8825] = gps
    img.save(path, exif=exif.tobytes(), quality=90)
d = sys.argv[1]
save(d + "/north.jpg", 48.137154, 11.576124, 612.5)
save(d + "/south.jpg", -33.924869, -18.424055, -3.25)
Image.new("RGB", (8, 8)).save(d + "/plain.jpg")
"#;

#[test]
fn gps_is_read_from_exif_written_by_pillow() {
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with Pillow");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(&python).args(["-c", WRITE]).arg(dir.path()).output().unwrap();
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("No module named 'PIL'"), "{err}");
        println!("skipped: no Pillow in {python}; run `cargo xtask setup`");
        return;
    }
    let n = read_gps(&dir.path().join("north.jpg")).unwrap().unwrap();
    assert!((n.lat_deg - 48.137154).abs() < 1e-8 && (n.lon_deg - 11.576124).abs() < 1e-8, "{n:?}");
    assert_eq!(n.alt_m, 612.5);
    let s = read_gps(&dir.path().join("south.jpg")).unwrap().unwrap();
    assert!((s.lat_deg + 33.924869).abs() < 1e-8 && (s.lon_deg + 18.424055).abs() < 1e-8, "{s:?}");
    assert_eq!(s.alt_m, -3.25);
    // No EXIF: no fix, no error. A missing file: an error naming it.
    assert_eq!(read_gps(&dir.path().join("plain.jpg")).unwrap(), None);
    let e = read_gps(&dir.path().join("nope.jpg")).unwrap_err().to_string();
    assert!(e.starts_with(&dir.path().join("nope.jpg").display().to_string()), "{e}");
}

#[test]
fn a_reconstruction_goes_back_onto_its_utm_positions() {
    // A 5 x 6 lawnmower flight at 80 m over Munich (zone 32N), in UTM.
    let zone = UtmZone { number: 32, north: true };
    let (e0, n0) = (691_250.0, 5_334_720.0);
    let centres_utm: Vec<DVec3> = (0..30).map(|i| DVec3::new(e0 + 20.0 * (i % 6) as f64, n0 + 25.0 * (i / 6) as f64, 600.0 + 0.3 * (i % 4) as f64)).collect();
    // The reconstruction's frame: an arbitrary similarity of that (SfM's gauge).
    let to_model = |p: DVec3| DMat3::from_quat(DQuat::from_euler(EulerRot::ZYX, 0.7, 0.2, -2.9)) * (p - DVec3::new(e0, n0, 600.0)) * 0.021 + DVec3::new(1.0, -2.0, 3.0);
    let mut rec = Reconstruction::default();
    rec.cameras.insert(1, ModelCamera { model: CameraModel::SimplePinhole { f: 1000.0, cx: 500.0, cy: 400.0 }, width: 1000, height: 800 });
    let mut fixes = BTreeMap::new();
    for (i, c) in centres_utm.iter().enumerate() {
        let name = format!("DJI_{i:04}.JPG");
        let pose = Pose { rotation: DMat3::IDENTITY, translation: to_model(*c) };
        rec.images.insert(i as u32 + 1, ModelImage { name: name.clone(), camera_id: 1, world_from_camera: Some(pose), points2d: Vec::new() });
        let (lat_deg, lon_deg) = from_utm(c.x, c.y, zone);
        // Three bad fixes (multipath), the rest exact to the PROJ-checked projection.
        let bad = [4, 13, 27].contains(&i);
        let (lat_deg, lon_deg, alt_m) = if bad { (lat_deg + 0.0004, lon_deg - 0.0003, c.z + 25.0) } else { (lat_deg, lon_deg, c.z) };
        if i != 9 {
            fixes.insert(name, GpsFix { lat_deg, lon_deg, alt_m });
        }
    }
    let (moved, geo) = georeference(&rec, &fixes, &RobustOptions::default()).unwrap();
    assert_eq!(geo.epsg, 32632);
    assert_eq!(geo.origin_m, [691_000.0, 5_334_000.0]);
    assert_eq!((geo.images_with_gps, geo.images), (29, 30));
    assert_eq!(geo.alignment.inliers.iter().filter(|k| !**k).count(), 3);
    assert!(geo.alignment.rms_m < 1e-6, "{}", geo.alignment.rms_m);
    for (i, c) in centres_utm.iter().enumerate() {
        let got = moved.images[&(i as u32 + 1)].centre().unwrap() + DVec3::new(geo.origin_m[0], geo.origin_m[1], 0.0);
        assert!((got - *c).length() < 1e-6, "image {i}: {got} vs {c}");
    }
    // Too few fixes is one clear error.
    let few: BTreeMap<String, GpsFix> = fixes.into_iter().take(2).collect();
    let e = georeference(&rec, &few, &RobustOptions::default()).unwrap_err().to_string();
    assert_eq!(e, "cannot align the reconstruction to GPS: 2 of 30 registered images have a GPS fix, at least 3 are needed");
}
