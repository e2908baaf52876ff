//! The drone capture model in the generator: byte-identical from the seed with every artefact on
//! (also after the binary is killed mid-run and resumed), RGB and depth holes that coincide, and
//! noiseless sparse depth that never samples a hole.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use terramesh_synth::capture::CaptureSpec;
use terramesh_synth::generate::{GenConfig, Preset, read_manifest};
use terramesh_data::layout::Dataset;
use terramesh_synth::{NoProgress, generate_dataset};

use common::files;


/// The options of a small SfM-free `sensat-tiny` run: 2 sequences of 3 x 2 keyframes at 96 x 96.
const ARGS: [&str; 14] =
    ["--preset", "sensat-tiny", "--seed", "5", "--size", "96", "--per-row", "3", "--rows", "2", "--counts", "50,200", "--no-sfm", "--meshes"];

fn config() -> GenConfig {
    let mut c = GenConfig::preset(Preset::SensatTiny);
    c.seed = 5;
    c.camera = c.camera.resized(96, 96);
    c.trajectory.per_row = 3;
    c.trajectory.rows = 2;
    c.sparse_counts = vec![50, 200];
    c.sfm = None;
    c.write_meshes = true;
    c
}

#[test]
fn holes_in_rgb_and_depth_coincide_and_ground_truth_sparse_depth_avoids_them() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config();
    assert!(cfg.capture.holes.is_some() && cfg.capture.jpeg_quality == Some(90));
    let report = generate_dataset(&cfg, dir.path(), &NoProgress).unwrap();
    let ds = Dataset::open(dir.path(), report.manifest.dataset_depth_scale()).unwrap();
    let (mut holes, mut pixels) = (0usize, 0usize);
    for seq in ds.all_sequences().unwrap() {
        for id in seq.frame_ids().unwrap() {
            let rgb = seq.read_image(&id).unwrap();
            let depth = seq.read_depth(&id).unwrap();
            for (p, d) in rgb.pixels.iter().zip(&depth.depth_m) {
                assert_eq!(*p == [0, 0, 0], *d == 0.0, "{} {id}: black RGB and zero depth must coincide", seq.name());
            }
            holes += depth.depth_m.len() - depth.valid_count();
            pixels += depth.depth_m.len();
            for n in [50, 200] {
                let gt = seq.read_sparse(&id, n, false).unwrap();
                assert_eq!(gt.len(), n);
                for q in &gt.points {
                    let d = depth.get(q.row, q.col);
                    assert!(d > 0.0, "Pcds_{n}_gt samples the hole at ({}, {})", q.row, q.col);
                    assert_eq!(q.depth_m, d);
                }
            }
        }
    }
    let fraction = holes as f64 / pixels as f64;
    assert!((0.01..0.15).contains(&fraction), "{:.2} % of the pixels are holes", 100.0 * fraction);
    assert!((report.manifest.hole_fraction - fraction).abs() < 1e-12);

    // The same world captured cleanly has no holes and other pixels.
    let clean_dir = tempfile::tempdir().unwrap();
    let clean = GenConfig { capture: CaptureSpec::clean(), ..cfg.clone() };
    let r = generate_dataset(&clean, clean_dir.path(), &NoProgress).unwrap();
    assert_eq!(r.manifest.hole_fraction, 0.0);
    let img = Path::new("train/000_campus/Images/0000.png");
    assert_ne!(std::fs::read(dir.path().join(img)).unwrap(), std::fs::read(clean_dir.path().join(img)).unwrap());
}

#[test]
fn killed_and_resumed_generation_gives_the_bytes_of_an_uninterrupted_one() {
    let bin = env!("CARGO_BIN_EXE_terramesh-gen-dataset");
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let run = |out: &Path| {
        let st = Command::new(bin).args(ARGS).arg("--out").arg(out).output().unwrap();
        assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    };
    run(a.path());
    // The binary and the library agree on the configuration.
    assert_eq!(read_manifest(a.path()).unwrap().config, GenConfig { sfm: None, ..config() });

    // Kill a run as soon as the second sequence has begun, then resume it.
    let mut child = Command::new(bin).args(ARGS).arg("--out").arg(b.path()).spawn().unwrap();
    let marker = b.path().join("test/001_urban/Images/0000.png");
    let start = Instant::now();
    while !marker.is_file() && start.elapsed() < Duration::from_secs(120) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let killed = child.try_wait().unwrap().is_none();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(killed, "the run finished before it could be killed");
    assert_ne!(files(b.path()).len(), files(a.path()).len(), "the killed run left a partial dataset");
    run(b.path());
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{} differs between an uninterrupted and a resumed run", k.display());
    }
}
