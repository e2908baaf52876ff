//! The `terramesh` binary end to end: reconstruct and eval on a plane with known depth, and every bad
//! input the CLI promises to reject with a one-line error, exit code 1 and no output file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use terramesh_data::image_io::write_u16_png;

const W: u32 = 64;
const H: u32 = 48;
const SCALE: f64 = 100.0;
const INTRINSICS: &str = "80,80,32,24";

/// A tilted plane: inverse depth affine in the pixel coordinates, about 50 m away.
fn plane_depth(u: f64, v: f64) -> f64 {
    50.0 / (1.0 + 0.004 * (u - 32.0) - 0.003 * (v - 24.0))
}

fn quantise(d: f64) -> u16 {
    (d * SCALE).round() as u16
}

struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        let f = Self { dir: tempfile::tempdir().unwrap() };
        let dense: Vec<u16> = (0..W * H)
            .map(|i| quantise(plane_depth((i % W) as f64 + 0.5, (i / W) as f64 + 0.5)))
            .collect();
        write_u16_png(&f.path("depth.png"), W, H, &dense).unwrap();
        // Sparse: every 5th pixel of every 4th row, the rest 0.
        let sparse: Vec<u16> =
            (0..W * H).map(|i| if (i / W) % 4 == 1 && (i % W) % 5 == 2 { dense[i as usize] } else { 0 }).collect();
        write_u16_png(&f.path("sparse.png"), W, H, &sparse).unwrap();
        write_u16_png(&f.path("empty.png"), W, H, &vec![0u16; (W * H) as usize]).unwrap();
        let grey8 = image::GrayImage::from_pixel(W, H, image::Luma([7u8]));
        grey8.save(f.path("grey8.png")).unwrap();
        std::fs::write(
            f.path("cams.txt"),
            "intrinsic\n80 32 24 64 48\n\nextrinsic\n1 0 0 0\n0 -1 0 0\n0 0 -1 100\n0 0 0 1\n",
        )
        .unwrap();
        f
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }
}

fn terramesh(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_terramesh")).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn reconstruct(f: &Fixture, method: &str, out: &Path, camera: &[&str]) -> Output {
    let sparse = f.path("sparse.png");
    let mut args = vec!["reconstruct", "--sparse", s(&sparse), "--depth-scale", "100", "--method", method, "--out", s(out)];
    args.extend_from_slice(camera);
    terramesh(&args)
}

fn eval_json(f: &Fixture, mesh: &Path) -> serde_json::Map<String, serde_json::Value> {
    let depth = f.path("depth.png");
    let out = terramesh(&[
        "eval", "--mesh", s(mesh), "--gt-depth", s(&depth), "--depth-scale", "100", "--intrinsics", INTRINSICS, "--json",
    ]);
    assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v.as_object().unwrap().clone()
}

/// Asserts the one-line error contract: exit code 1, a single `error:` line mentioning `needle`.
fn assert_rejected(out: &Output, needle: &str) {
    assert_eq!(out.status.code(), Some(1), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got {err:?}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(err.contains(needle), "error should mention {needle:?}: {err}");
}

#[test]
fn init_reconstructs_a_plane_and_eval_scores_it() {
    let f = Fixture::new();
    for (method, ext) in [("init", "obj"), ("init", "ply"), ("sdtri", "glb"), ("init-ls", "obj")] {
        let mesh = f.path(&format!("{method}.{ext}"));
        let out = reconstruct(&f, method, &mesh, &["--intrinsics", INTRINSICS]);
        assert!(out.status.success(), "{method}: {}", String::from_utf8_lossy(&out.stderr));
        let m = eval_json(&f, &mesh);
        let keys: Vec<&str> = m.keys().map(String::as_str).collect();
        assert_eq!(keys, ["coverage", "l2", "l3"], "eval --json prints exactly l2, l3, coverage");
        let (l2, l3, coverage) = (m["l2"].as_f64().unwrap(), m["l3"].as_f64().unwrap(), m["coverage"].as_f64().unwrap());
        // A plane is reproduced to 1e-3 relative (50 m -> 5 cm): beyond the 1 cm depth quantisation, the
        // uniform Laplacian's border rows do not vanish on affine functions and bend the mesh margin a
        // little. l3 is then the sampling floor (10 000 samples over ~40 m x 30 m), well under a metre.
        assert!(l2 < 0.05, "{method}: l2 = {l2}");
        assert!(l3 > 0.0 && l3 < 0.5, "{method}: l3 = {l3}");
        if method.starts_with("init") {
            // The grid spans the whole image with a margin: every valid pixel is covered.
            assert!((coverage - 1.0).abs() < 1e-12, "{method}: coverage = {coverage}");
        } else {
            // SD-tri covers only the convex hull of the sparse pixels.
            assert!(coverage > 0.6 && coverage < 1.0, "sdtri: coverage = {coverage}");
        }
    }
}

#[test]
fn camera_file_and_intrinsics_give_the_same_mesh() {
    let f = Fixture::new();
    let (a, b) = (f.path("a.obj"), f.path("b.obj"));
    assert!(reconstruct(&f, "init", &a, &["--intrinsics", INTRINSICS]).status.success());
    let cams = f.path("cams.txt");
    assert!(reconstruct(&f, "init", &b, &["--camera", s(&cams)]).status.success());
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn eval_scores_a_mesh_written_by_another_tool() {
    let f = Fixture::new();
    // Two triangles of the plane z = 50 m covering the whole view, as a minimal foreign OBJ (quad face).
    let corner = |u: f64, v: f64| format!("v {} {} 50\n", (u - 32.0) / 80.0 * 50.0, (v - 24.0) / 80.0 * 50.0);
    let obj = format!("# exported elsewhere\n{}{}{}{}f 1 4 3 2\n", corner(-5.0, -5.0), corner(70.0, -5.0), corner(70.0, 55.0), corner(-5.0, 55.0));
    let mesh = f.path("foreign.obj");
    std::fs::write(&mesh, obj).unwrap();
    let m = eval_json(&f, &mesh);
    // Mean |50 - plane depth| over the image, computed here in closed form by summation.
    let mut sum = 0.0;
    for i in 0..W * H {
        let d = quantise(plane_depth((i % W) as f64 + 0.5, (i / W) as f64 + 0.5)) as f64 / SCALE;
        sum += (50.0 - d).abs();
    }
    let expect = sum / (W * H) as f64;
    assert!((m["l2"].as_f64().unwrap() - expect).abs() < 1e-9, "l2 {} vs {expect}", m["l2"]);
    assert_eq!(m["coverage"].as_f64().unwrap(), 1.0);
}

#[test]
fn bad_inputs_fail_with_one_line_and_write_nothing() {
    let f = Fixture::new();
    let cam = ["--intrinsics", INTRINSICS];
    let out = f.path("out.obj");
    let missing = f.path("missing.png");
    let missing_mesh = f.path("missing.obj");
    let grey8 = f.path("grey8.png");
    let empty = f.path("empty.png");
    let sparse = f.path("sparse.png");
    let base = |sparse: &Path, out: &Path| -> Vec<String> {
        ["reconstruct", "--sparse", s(sparse), "--depth-scale", "100", "--out", s(out), "--intrinsics", INTRINSICS]
            .map(String::from)
            .to_vec()
    };
    let run = |args: Vec<String>| terramesh(&args.iter().map(String::as_str).collect::<Vec<_>>());

    assert_rejected(&run(base(&missing, &out)), "missing.png");
    assert_rejected(&run(base(&grey8, &out)), "grey8.png");
    assert_rejected(&run(base(&empty, &out)), "measurement");
    assert_rejected(&run(base(&sparse, &f.path("out.stl"))), "stl");
    let mut bad_scale = base(&sparse, &out);
    bad_scale[4] = "0".into();
    assert_rejected(&run(bad_scale), "depth-scale");
    let mut bad_intr = base(&sparse, &out);
    bad_intr[8] = "80,80,32".into();
    assert_rejected(&run(bad_intr), "four numbers");
    let wrong_size = f.path("wrong.txt");
    std::fs::write(&wrong_size, "intrinsic\n80 32 24 640 480\n\nextrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let out2 = reconstruct(&f, "init", &out, &["--camera", s(&wrong_size)]);
    assert_rejected(&out2, "640 x 480");
    assert!(!out.exists(), "no partial output file may be left");
    assert!(!f.path("out.stl").exists());
    let leftovers: Vec<_> = std::fs::read_dir(f.dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");

    // eval: a depth PNG of 8 bits and a mesh that does not exist.
    let depth = f.path("depth.png");
    let e = terramesh(&["eval", "--mesh", s(&missing_mesh), "--gt-depth", s(&depth), "--depth-scale", "100", cam[0], cam[1]]);
    assert_rejected(&e, "missing.obj");
    let good = f.path("good.obj");
    assert!(reconstruct(&f, "init", &good, &cam).status.success());
    let e = terramesh(&["eval", "--mesh", s(&good), "--gt-depth", s(&grey8), "--depth-scale", "100", cam[0], cam[1]]);
    assert_rejected(&e, "grey8.png");
}

/// The bundled refiner end to end on the held-out fixture keyframes: `--image` without `--method` picks
/// refine and says so, and the meshes it writes score a lower mean l2 than the initialiser's (a single
/// keyframe may go either way; the mean over both cameras' test sequences is what the model promises).
#[test]
fn reconstruct_with_an_image_refines_with_the_bundled_model() {
    let f = Fixture::new();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../refine/test_data/keyframes/test");
    let mut seqs: Vec<PathBuf> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    seqs.sort();
    let (mut refined, mut initial, mut frames) = (0.0, 0.0, 0);
    for seq in &seqs {
        for id in ["0000", "0006"] {
            let file = |dir: &str, ext: &str| seq.join(dir).join(format!("{id}.{ext}"));
            let image = ["png", "jpg"].iter().map(|e| file("Images", e)).find(|p| p.exists()).unwrap();
            let cams = file("Cams", "txt");
            let (sparse, depth) = (file("Pcds_1000", "png"), file("Depths", "png"));
            for method in [None, Some("init")] {
                let out = f.path(&format!("{}.ply", method.unwrap_or("default")));
                let mut args = vec!["reconstruct", "--sparse", s(&sparse), "--depth-scale", "100", "--camera", s(&cams)];
                args.extend(["--image", s(&image), "--out", s(&out), "--device", "cpu"]);
                if let Some(m) = method {
                    args.extend(["--method", m]);
                }
                let o = terramesh(&args);
                let stderr = String::from_utf8_lossy(&o.stderr);
                assert!(o.status.success(), "{stderr}");
                assert!(stderr.starts_with(if method.is_none() { "refine:" } else { "init:" }), "{stderr}");
                // The refiner says what its mirror consensus and its gate kept.
                assert_eq!(method.is_none(), stderr.contains("mirror consensus: kept") && stderr.contains("gate per-vertex: kept"), "{stderr}");
                let e = terramesh(&["eval", "--mesh", s(&out), "--gt-depth", s(&depth), "--depth-scale", "100", "--camera", s(&cams), "--json"]);
                assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
                let v: serde_json::Value = serde_json::from_slice(&e.stdout).unwrap();
                let l2 = v["l2"].as_f64().unwrap();
                if method.is_none() { refined += l2 } else { initial += l2 }
            }
            frames += 1;
        }
    }
    assert_eq!(frames, 8);
    assert!(refined < initial, "mean refined l2 {} m vs initial {} m", refined / 8.0, initial / 8.0);
    // Asking for the refiner without an image is a one-line error, and nothing is written.
    let seq = &seqs[0];
    let (sparse, cams) = (seq.join("Pcds_1000/0000.png"), seq.join("Cams/0000.txt"));
    let o = terramesh(&["reconstruct", "--sparse", s(&sparse), "--depth-scale", "100", "--camera", s(&cams), "--method", "refine", "--out", s(&f.path("x.ply"))]);
    assert_eq!(o.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--image") && stderr.lines().count() == 1, "{stderr}");
    assert!(!f.path("x.ply").exists());
    // The gate's tolerance reaches the model: a tight one leaves another mesh than the default, `off`
    // another again; one that is not positive is refused in one line before anything is written.
    let image = seq.join("Images/0000.png");
    let gated = |extra: &[&str], name: &str| {
        let out = f.path(name);
        let mut args = vec!["reconstruct", "--sparse", s(&sparse), "--depth-scale", "100", "--camera", s(&cams), "--image", s(&image)];
        args.extend(["--device", "cpu", "--out", s(&out)]);
        args.extend_from_slice(extra);
        (terramesh(&args), out)
    };
    let (o, default) = gated(&[], "t-default.ply");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, tight) = gated(&["--gate-tolerance", "0.01"], "t-tight.ply");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, off) = gated(&["--gate", "off"], "t-off.ply");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let read = |p: &Path| std::fs::read(p).unwrap();
    assert_ne!(read(&default), read(&tight), "--gate-tolerance changed nothing");
    assert_ne!(read(&default), read(&off));
    let (o, bad) = gated(&["--gate-tolerance", "0"], "t-bad.ply");
    assert_eq!(o.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("tolerance") && stderr.lines().count() == 1, "{stderr}");
    assert!(!bad.exists());
    // The backbone's arithmetic: the note names it, f32 and bf16 give different meshes, the default is
    // whichever of them this CPU runs (`auto`), and a name that is not one is refused.
    let (o32, f32) = gated(&["--precision", "f32"], "p-f32.ply");
    let (o16, bf16) = gated(&["--precision", "bf16"], "p-bf16.ply");
    for (o, name) in [(&o32, "f32"), (&o16, "bf16")] {
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success() && stderr.contains(&format!("({name} backbone)")), "{stderr}");
    }
    assert_ne!(read(&f32), read(&bf16));
    let auto = if terramesh_refine::compute::cpu_has_native_bf16() { &bf16 } else { &f32 };
    assert_eq!(read(&default), read(auto));
    let (o, bad) = gated(&["--precision", "half"], "p-bad.ply");
    assert_eq!(o.status.code(), Some(2), "clap refuses an unknown value");
    assert!(String::from_utf8_lossy(&o.stderr).contains("auto, f32, bf16"), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!bad.exists());
    // The passes: two by default (the note says what the second kept), one another mesh; 0 is refused.
    let stderr = String::from_utf8_lossy(&o32.stderr).to_string();
    assert!(stderr.contains("1 more pass(es), gate kept"), "{stderr}");
    let (o, once) = gated(&["--passes", "1"], "n-1.ply");
    assert!(o.status.success() && !String::from_utf8_lossy(&o.stderr).contains("more pass"), "{}", String::from_utf8_lossy(&o.stderr));
    assert_ne!(read(&default), read(&once));
    let (o, twice) = gated(&["--passes", "2"], "n-2.ply");
    assert!(o.status.success());
    assert_eq!(read(&default), read(&twice));
    let (o, bad) = gated(&["--passes", "0"], "n-0.ply");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("from 1 to 8"), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!bad.exists());
}

/// Every error names its cause once: no library message repeats the error it wraps, and the CLI's
/// `{:#}` adds only its own context. The exact stderr of a few failures of each kind (missing file,
/// undecodable image, malformed mesh, unwritable output, a grid too large for the solver).
#[test]
fn each_cause_is_said_once() {
    let f = Fixture::new();
    let d = f.dir.path().display().to_string();
    let sparse = f.path("sparse.png");
    let truncated = f.path("truncated.png");
    let bytes = std::fs::read(&sparse).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let bad_ply = f.path("bad.ply");
    std::fs::write(&bad_ply, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n").unwrap();
    let depth = f.path("depth.png");
    let reconstruct_args = |sparse: &Path, out: &Path, extra: &[&str]| {
        let mut args = vec!["reconstruct", "--sparse", s(sparse), "--depth-scale", "100", "--intrinsics", INTRINSICS, "--method", "init", "--out", s(out)];
        args.extend_from_slice(extra);
        terramesh(&args)
    };
    let eval = |mesh: &Path| terramesh(&["eval", "--mesh", s(mesh), "--gt-depth", s(&depth), "--depth-scale", "100", "--intrinsics", INTRINSICS]);
    let cases: Vec<(&str, Output, String)> = vec![
        ("missing mesh", eval(&f.path("o9.obj")), format!("error: {d}/o9.obj: No such file or directory (os error 2)\n")),
        (
            "truncated PNG",
            reconstruct_args(&truncated, &f.path("t.obj"), &[]),
            format!("error: {d}/truncated.png: cannot decode/encode image: unexpected end of file\n"),
        ),
        ("malformed PLY", eval(&bad_ply), format!("error: {d}/bad.ply:3: vertex element has no scalar `y`\n")),
        (
            "unwritable output",
            reconstruct_args(&sparse, &f.path("no/such/dir/m.obj"), &[]),
            format!("error: {d}/no/such/dir/m.obj: No such file or directory (os error 2)\n"),
        ),
        (
            "grid too large",
            reconstruct_args(&sparse, &f.path("g.obj"), &["--grid", "3000"]),
            "error: a 3000 x 3000 grid is too large for the initialiser: its sparse Cholesky factor would need more \
             entries than 32-bit indices address; the largest grid is 2876 x 2876 vertices\n"
                .to_string(),
        ),
    ];
    for (what, out, expected) in cases {
        assert_eq!(out.status.code(), Some(1), "{what}");
        assert_eq!(String::from_utf8_lossy(&out.stderr), expected, "{what}");
    }
}

/// `bench --drop-roofs` scores the refiner checks on keyframes with one roof's sparse depths removed:
/// recorded in the report, on a subset of the keyframes, with a higher initial-mesh error than the
/// same keyframes get with every depth.
#[test]
fn bench_drop_roofs_scores_keyframes_that_lost_a_roof() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../refine/test_data/keyframes");
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec!["bench", "--data", s(&fixtures), "--depth-scale", "100", "--split", "test", "--points", "1000"];
        args.extend(["--skip-accuracy", "--skip-map", "--skip-timing", "--device", "cpu", "--out", s(&out)]);
        args.extend(extra);
        let o = terramesh(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
        let md = std::fs::read_to_string(out.join("results.md")).unwrap();
        (r["refiner_checks"].clone(), md)
    };
    let all = |c: &serde_json::Value| c["rows"].as_array().unwrap().iter().find(|r| r[0] == "all").unwrap()[1].clone();
    let (plain, _) = run("plain", &[]);
    let (dropped, md) = run("dropped", &["--drop-roofs"]);
    assert_eq!((plain["dropped_roofs"].as_bool(), dropped["dropped_roofs"].as_bool()), (Some(false), Some(true)));
    assert!(md.contains("`--drop-roofs`"), "{md}");
    assert!(md.contains("transplanted, gated (initial; harmed)") && md.contains("| refined | consensus | gated | gated (global) | passes |"), "{md}");
    let (p, d) = (all(&plain), all(&dropped));
    // The mirror consensus by default; `--consensus off` gates the refiner's own mesh (the same refined
    // column, no consensus column, another gated one).
    let (single, single_md) = run("single", &["--consensus", "off"]);
    let q = all(&single);
    assert!(p["consensus"].as_f64().is_some_and(|c| c > 0.0) && q["consensus"].is_null(), "{p} / {q}");
    assert!(single_md.contains("| – |"), "{single_md}");
    assert_eq!(p["refined"], q["refined"]);
    assert_ne!(p["gated"], q["gated"]);
    // The default path's column: two passes with the consensus, one (the gated column) without.
    assert!(p["passes"].as_f64().is_some_and(|x| x > 0.0) && p["passes"] != p["gated"], "{p}");
    assert_eq!(q["passes"], q["gated"]);
    // The transplant check: every keyframe after the first carries the previous one's offsets.
    assert_eq!(p["transplant_keyframes"].as_u64().unwrap() + 1, p["keyframes"].as_u64().unwrap(), "{p}");
    assert!(p["transplanted"].as_f64().unwrap() > 0.0 && p["transplant_initial"].as_f64().unwrap() > 0.0, "{p}");
    let n = d["keyframes"].as_u64().unwrap();
    assert!(n >= 4 && n <= p["keyframes"].as_u64().unwrap(), "{d}");
    // The SensatUrban-like fixtures all have a roof: the same keyframes, each initial mesh now sags one.
    let sensat = |c: &serde_json::Value| c["rows"].as_array().unwrap().iter().find(|r| r[0].as_str().unwrap().starts_with("SensatUrban")).unwrap()[1].clone();
    let (ps, ds) = (sensat(&plain), sensat(&dropped));
    assert_eq!(ps["keyframes"], ds["keyframes"]);
    assert!(ds["initial"].as_f64().unwrap() > 1.05 * ps["initial"].as_f64().unwrap(), "{ps} vs {ds}");
}

/// Copies the fixture sequence `name` into `root/split/name`.
fn copy_sequence(name: &str, root: &Path, split: &str) {
    let from = Path::new(env!("CARGO_MANIFEST_DIR")).join("../refine/test_data/keyframes/test").join(name);
    for entry in walk(&from) {
        let to = root.join(split).join(name).join(entry.strip_prefix(&from).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &to).unwrap();
    }
    std::fs::write(root.join("manifest.json"), br#"{"generator_version": 4, "depth_scale": 100.0}"#).unwrap();
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { files.extend(walk(&p)) } else { files.push(p) }
    }
    files
}

#[test]
fn train_reads_every_data_root() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, v) = (dir.path().join("ours"), dir.path().join("more"), dir.path().join("held-out"));
    copy_sequence("035_campus", &a, "train");
    copy_sequence("036_campus", &a, "val-xd");
    copy_sequence("037_campus", &b, "train");
    copy_sequence("038_campus", &v, "val-xd");
    let run = dir.path().join("run");
    let o = terramesh(&["train", "--data", s(&a), "--data", s(&b), "--data", s(&v), "--out", s(&run), "--preset", "cpu", "--epochs", "1", "--device", "cpu"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    // Training keyframes from both roots with a train split, validation from both roots with val-xd.
    assert!(err.contains("4 training and 4 validation keyframes (checkpoints chosen on `val-xd`)"), "{err}");
    let best: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("best.json")).unwrap()).unwrap();
    let data = best["training"]["data"].as_str().unwrap();
    assert_eq!(data, "ours (terramesh-gen-dataset, generator version 4) + more (terramesh-gen-dataset, generator version 4) + held-out (terramesh-gen-dataset, generator version 4), validated on val-xd", "{best}");
    // Thinned together: 3 of the 4 training keyframes, 1 of the validation ones.
    let thin = dir.path().join("thin");
    let o = terramesh(&["train", "--data", s(&a), "--data", s(&b), "--out", s(&thin), "--preset", "cpu", "--epochs", "1", "--device", "cpu", "--max-train-frames", "3", "--max-val-frames", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("3 training and 1 validation keyframes"), "{err}");
    // One root alone is thinned the same way.
    let one = dir.path().join("one");
    let o = terramesh(&["train", "--data", s(&a), "--out", s(&one), "--preset", "cpu", "--epochs", "1", "--device", "cpu", "--max-train-frames", "1", "--max-val-frames", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("1 training and 1 validation keyframes"), "{err}");
    // No root with the validation split, or none with a train split: one line each, nothing written.
    for (data, needle) in [(vec![&b], "no --data root has a `val` split"), (vec![&v], "no --data root has a `train` split")] {
        let out = dir.path().join("none");
        let mut args = vec!["train"];
        for d in &data {
            args.extend(["--data", s(d)]);
        }
        args.extend(["--out", s(&out), "--preset", "cpu", "--epochs", "1", "--device", "cpu"]);
        let o = terramesh(&args);
        assert_rejected(&o, needle);
        assert!(!out.join("best.json").exists());
    }
}

#[test]
fn points_give_the_mesh_of_the_depth_image_that_holds_them() {
    // `--points` with every measurement of sparse.png at its pixel centre (a header and a comment
    // included) reconstructs the same mesh, byte for byte; sub-pixel positions move it; a bad line, a
    // missing image size or --sparse without its scale is one error line and no file.
    let f = Fixture::new();
    let mut text = String::from("u,v,depth_m  # what a tracker writes\n");
    for i in 0..W * H {
        if (i / W) % 4 == 1 && (i % W) % 5 == 2 {
            let (u, v) = ((i % W) as f64 + 0.5, (i / W) as f64 + 0.5);
            text.push_str(&format!("{u},{v},{}\n", quantise(plane_depth(u, v)) as f64 / SCALE));
        }
    }
    std::fs::write(f.path("points.csv"), &text).unwrap();
    let (png, csv, sized, moved) = (f.path("png.obj"), f.path("csv.obj"), f.path("sized.obj"), f.path("moved.obj"));
    let cams = f.path("cams.txt");
    let points = f.path("points.csv");
    assert!(reconstruct(&f, "init", &png, &["--camera", s(&cams)]).status.success());
    let run = |pts: &Path, out: &Path, camera: &[&str]| {
        let mut args = vec!["reconstruct", "--points", s(pts), "--method", "init", "--out", s(out)];
        args.extend_from_slice(camera);
        terramesh(&args)
    };
    let o = run(&points, &csv, &["--camera", s(&cams)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&png).unwrap(), std::fs::read(&csv).unwrap());
    let o = run(&points, &sized, &["--intrinsics", INTRINSICS, "--size", "64,48"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&png).unwrap(), std::fs::read(&sized).unwrap());
    // An image the method does not look at gives the size too.
    let imaged = f.path("imaged.obj");
    let o = run(&points, &imaged, &["--intrinsics", INTRINSICS, "--image", s(&f.path("grey8.png"))]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&png).unwrap(), std::fs::read(&imaged).unwrap());
    let shifted: String = text.lines().skip(1).map(|l| {
        let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
        format!("{} {} {}\n", v[0] + 0.4, v[1] - 0.3, v[2])
    }).collect();
    std::fs::write(f.path("shifted.txt"), shifted).unwrap();
    assert!(run(&f.path("shifted.txt"), &moved, &["--camera", s(&cams)]).status.success());
    assert_ne!(std::fs::read(&png).unwrap(), std::fs::read(&moved).unwrap());
    std::fs::write(f.path("bad.csv"), "u,v,depth_m\n1.5,2.5,50\n3.5,4.5\n").unwrap();
    let out = f.path("bad.obj");
    assert_rejected(&run(&f.path("bad.csv"), &out, &["--camera", s(&cams)]), "line 3");
    assert_rejected(&run(&points, &out, &["--intrinsics", INTRINSICS]), "--size");
    assert_rejected(&terramesh(&["reconstruct", "--sparse", s(&f.path("sparse.png")), "--intrinsics", INTRINSICS, "--out", s(&out)]), "depth-scale");
    assert!(!out.exists());
}
