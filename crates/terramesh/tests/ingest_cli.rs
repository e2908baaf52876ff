//! `terramesh map --colmap`: a pycolmap-written model and its images mapped in one command (local
//! frame: the images carry no GPS), and the real-flight inputs the CLI rejects with one line. Skipped
//! with a message when `TERRAMESH_PYTHON` names no interpreter with pycolmap.

use std::path::Path;
use std::process::{Command, Output};

fn terramesh(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_terramesh")).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn rejected(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure, got success: {err}");
    assert!(err.contains(needle), "stderr `{err}` does not contain `{needle}`");
    assert_eq!(err.trim().lines().count(), 1, "one line expected: {err}");
}

#[test]
fn a_colmap_model_and_its_images_map_in_one_command() {
    let dir = tempfile::tempdir().unwrap();
    // Inputs that are not there are named as such.
    let out = dir.path().join("m");
    rejected(&terramesh(&["map", "/no/such/folder", "--out", s(&out)]), "/no/such/folder: no such sequence folder");
    rejected(&terramesh(&["map", "--colmap", "/no/such/model", "--out", s(&out)]), "--colmap needs --images");
    rejected(&terramesh(&["map", "--colmap", "/no/such/model", "--images", s(dir.path()), "--out", s(&out)]), "/no/such/model: no such model folder");
    assert!(!out.exists());
    let Ok(python) = std::env::var("TERRAMESH_PYTHON") else {
        println!("skipped: set TERRAMESH_PYTHON to a Python with pycolmap 4.2.1");
        return;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../ingest/tests/python/colmap_fixtures.py");
    let fx = dir.path().join("fx");
    let st = Command::new(&python).arg(&script).arg(&fx).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..4 {
        let img = image::RgbImage::from_fn(640, 480, |x, y| image::Rgb([((x * 7 + y * 3) % 256) as u8, (y % 256) as u8, (i * 50) as u8]));
        img.save_with_format(images.join(format!("DJI_{i:04}.JPG")), image::ImageFormat::Jpeg).unwrap();
    }
    // What a killed run left (a process id that has ended) is tidied by the next.
    std::fs::create_dir_all(dir.path().join(".m.ingest-4000000000")).unwrap();
    let model = fx.join("OPENCV/txt");
    let run = terramesh(&["map", "--colmap", s(&model), "--images", s(&images), "--width", "128", "--method", "init", "--cog", "--out", s(&out)]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert!(err.contains("0 of 4 registered images"), "{err}");
    for f in ["dsm.tif", "variance.tif", "dsm.json", "report.json", "orthophoto.png"] {
        assert!(out.join(f).is_file(), "{f} missing: {err}");
    }
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["frames"], 4);
    assert_eq!(report["georeference"]["frame"], "local");
    let dsm: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("dsm.json")).unwrap()).unwrap();
    assert_eq!(dsm["crs"], serde_json::Value::Null);
    assert_eq!(dsm["cog"], true);
    // The converted sequence was only a step: nothing is left beside the output.
    let left: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(left.iter().all(|n| !n.contains("ingest")), "{left:?}");
}
