//! Project automation: `cargo xtask <command>`. Boring on purpose: it only orchestrates cargo and the
//! Python virtual environment, has one dependency (anyhow) and never links libtorch.

mod fuzz;
mod setup;

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

const HELP: &str = "\
cargo xtask <command> [options]

Commands:
  setup         create (or reuse) the Python virtual environment with torch and pycolmap and wire
                libtorch into the workspace (idempotent; a second run takes seconds)
  test          setup when needed, then run every test of the workspace and compile the benchmarks
  gen-dataset   generate a synthetic aerial dataset in the TerrainMesh layout (see --help)
  train         generate the `train-cpu` dataset when missing, then train the refiner on it (see --help)
  demo          end to end on a tiny generated sequence: reconstruct every keyframe with SD-tri and the
                fast initialiser, evaluate against ground truth (l2 / l3 table), fuse the test sequence
                into the map (DSM, GeoTIFF, GLB, orthophoto, hillshade) and draw the Fig. 4 sheet
  bench         the paper's Table I with every trained variant, the global map and per-stage timings
                against the references, as docs/results.md / .json and plots (see --help)
  fuzz          run every cargo-fuzz target of fuzz/ for a while (see --help)

Run `cargo xtask <command> --help` for the options of one command.

Environment:
  TERRAMESH_CACHE   folder for the cached virtual environment (default: $XDG_CACHE_HOME/terramesh or
                    ~/.cache/terramesh)
  TERRAMESH_VENV    use this virtual environment instead (must have torch==2.13.0 and pycolmap==4.2.1)
  PYTHON            the interpreter that creates the environment (default: python3; needs 3.10 to 3.13)
";

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() {
        print!("{HELP}");
        return Ok(());
    }
    let command = args.remove(0);
    let wants_help = args.iter().any(|a| a == "--help" || a == "-h");
    match command.as_str() {
        "help" | "--help" | "-h" => {
            print!("{HELP}");
            Ok(())
        }
        "setup" if wants_help => {
            print!("{}", setup::HELP);
            Ok(())
        }
        "setup" => setup::setup_with_wheel(&args).map(|_| ()),
        "test" if wants_help => {
            print!("{TEST_HELP}");
            Ok(())
        }
        "test" => test(&args),
        "gen-dataset" => gen_dataset(&args),
        "train" if wants_help => {
            print!("{TRAIN_HELP}");
            Ok(())
        }
        "train" => train(&args),
        "demo" if wants_help => {
            print!("{DEMO_HELP}");
            Ok(())
        }
        "demo" => demo(&args),
        "bench" if wants_help => {
            print!("{BENCH_HELP}");
            Ok(())
        }
        "bench" => bench(&args),
        "fuzz" if wants_help => {
            print!("{}", fuzz::HELP);
            Ok(())
        }
        "fuzz" => fuzz::fuzz(&args),
        other => bail!("unknown command `{other}`\n\n{HELP}"),
    }
}

/// The workspace root (the parent of this crate's folder).
pub(crate) fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("xtask lives inside the workspace").to_path_buf()
}

/// A `cargo` command in the workspace root with the virtual environment's interpreter exported.
fn cargo(env: &setup::Env) -> Command {
    let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    cmd.current_dir(workspace_root());
    env.apply(&mut cmd);
    cmd
}

/// Runs a command, failing with its description when it does not exit 0.
pub(crate) fn run_checked(cmd: &mut Command, what: &str) -> Result<()> {
    let status = cmd.status().with_context(|| format!("could not start {what}"))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(())
}

const TEST_HELP: &str = "\
cargo xtask test [-- <extra cargo test args>]

Runs `cargo xtask setup` (creates the Python environment on a new machine, builds and installs the
`terramesh` wheel), then
`cargo test --workspace --release` with the environment's interpreter in TERRAMESH_PYTHON (the dataset tests run
real COLMAP through it), then `cargo bench --workspace --no-run` so the benchmarks keep compiling, then the
Python package's pytest suite (crates/python/tests, against the `terramesh` binary just built), then a
fuzz smoke: every target of `cargo xtask fuzz` but the one that links libtorch, for TERRAMESH_FUZZ_SECS
seconds each with libFuzzer seed 1 (default 15; set TERRAMESH_SKIP_FUZZ=1 to leave it out locally, CI always runs it).
";

fn test(args: &[String]) -> Result<()> {
    let env = setup::setup_with_wheel(&[])?;
    let extra: Vec<&String> = args.iter().skip_while(|a| *a != "--").skip(1).collect();
    let started = std::time::Instant::now();
    // `--release` runs the tests under the bench profile, so the benchmark build below reuses every artifact.
    run_checked(cargo(&env).args(["test", "--workspace", "--release", "--"]).args(extra), "cargo test")?;
    run_checked(cargo(&env).args(["bench", "--workspace", "--no-run"]), "cargo bench --no-run")?;
    // The Python package against the Rust paths it wraps (the `terramesh` binary the tests above built).
    let mut pytest = Command::new(&env.python);
    pytest.current_dir(workspace_root()).args(["-m", "pytest", "-q", "crates/python/tests"]);
    pytest.env("TERRAMESH_BIN", workspace_root().join("target/release/terramesh"));
    env.apply(&mut pytest);
    run_checked(&mut pytest, "pytest crates/python/tests")?;
    if std::env::var("TERRAMESH_SKIP_FUZZ").is_ok_and(|v| v == "1") {
        eprintln!("xtask test: fuzz smoke skipped (TERRAMESH_SKIP_FUZZ=1)");
    } else {
        let secs = match std::env::var("TERRAMESH_FUZZ_SECS") {
            Ok(s) => s.parse().with_context(|| format!("TERRAMESH_FUZZ_SECS={s} is not a whole number of seconds"))?,
            Err(_) => 15,
        };
        fuzz::run_targets(&fuzz::smoke_targets(), secs, "address", Some(1))?;
    }
    eprintln!("xtask test: all tests passed, benchmarks compile, fuzz targets ran clean ({:.0} s)", started.elapsed().as_secs_f64());
    Ok(())
}

fn gen_dataset(args: &[String]) -> Result<()> {
    let env = setup::setup(&[])?;
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh-synth", "--bin", "terramesh-gen-dataset", "--"])
            .args(args),
        "terramesh-gen-dataset",
    )
}

const TRAIN_HELP: &str = "\
cargo xtask train [--preset cpu|paper] [--data DIR] [--out DIR] [--ship] [--resume] [-- <terramesh train args>]

Trains the learned refiner with `terramesh train`. The `cpu` preset (default) trains on the `train-cpu`
dataset (generated into out/datasets/train-cpu when --data is not given and it is missing; resumable)
on two CPU cores; `paper` expects a GPU and the `paper` dataset. The run folder (default
out/train/<preset>) gets best.* / last.* checkpoints, state.* and train.jsonl; --resume continues a
killed run. --ship writes the best checkpoint in half precision as the bundled model
(crates/refine/models/refiner.*).
";

fn train(args: &[String]) -> Result<()> {
    let env = setup::setup(&[])?;
    let preset = flag_value(args, "--preset").unwrap_or("cpu").to_string();
    let data_preset = if preset == "cpu" { "train-cpu" } else { preset.as_str() };
    let data = match flag_value(args, "--data") {
        Some(d) => PathBuf::from(d),
        None => generated_dataset(&env, data_preset)?,
    };
    let out = flag_value(args, "--out").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("out/train").join(&preset));
    let mut cmd = cargo(&env);
    cmd.args(["run", "--quiet", "--release", "-p", "terramesh", "--", "train", "--preset", &preset, "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out);
    if args.iter().any(|a| a == "--resume") {
        cmd.arg("--resume");
    }
    if args.iter().any(|a| a == "--ship") {
        cmd.arg("--ship").arg(workspace_root().join("crates/refine/models/refiner"));
    }
    cmd.args(args.iter().skip_while(|a| *a != "--").skip(1));
    run_checked(&mut cmd, "terramesh train")
}

const DEMO_HELP: &str = "\
cargo xtask demo [--out DIR]

Generates the `sensat-tiny` synthetic sequences (SensatUrban-like capture, real COLMAP sparse depth) into DIR/data, reconstructs every
test keyframe with SD-tri, the fast initialiser and the bundled learned refiner, evaluates each mesh against the ground-truth depth
and prints the l2 / l3 / coverage table. Then fuses the test sequence into the global map (refined meshes) with
`terramesh map --preview` (DSM GeoTIFF + variance + sidecar, GLB terrain, merged mesh, orthophoto,
hillshade, report.json with the DSM error against the generator's ground-truth DSM) and draws the
paper's Fig. 4 for three keyframes with `terramesh figure`. Meshes go to DIR/meshes, the table to
DIR/table.md, the map to DIR/map, the sheet to DIR/figure.png. Default DIR: out/demo in the workspace.
";

fn demo(args: &[String]) -> Result<()> {
    let out = flag_value(args, "--out").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("out/demo"));
    let env = setup::setup(&[])?;
    let data = out.join("data");
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh-synth", "--bin", "terramesh-gen-dataset", "--"])
            .args(["--preset", "sensat-tiny", "--out"])
            .arg(&data),
        "terramesh-gen-dataset --preset sensat-tiny",
    )?;
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh", "--", "evaluate", "--data"])
            .arg(&data)
            .args(["--split", "test", "--methods", "sdtri,init,refine", "--meshes"])
            .arg(out.join("meshes"))
            .arg("--table")
            .arg(out.join("table.md")),
        "terramesh evaluate",
    )?;
    let test = data.join("test");
    let mut seqs: Vec<PathBuf> = std::fs::read_dir(&test)
        .with_context(|| format!("cannot list {}", test.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("Images").is_dir())
        .collect();
    seqs.sort();
    let seq = seqs.first().with_context(|| format!("{} holds no sequence", test.display()))?;
    let map = out.join("map");
    run_checked(
        cargo(&env).args(["run", "--quiet", "--release", "-p", "terramesh", "--", "map"]).arg(seq).arg("--out").arg(&map).arg("--preview"),
        "terramesh map",
    )?;
    let figure = out.join("figure.png");
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh", "--", "figure"])
            .arg(seq)
            .args(["--frames", "0,4,8", "--out"])
            .arg(&figure),
        "terramesh figure",
    )?;
    let table = std::fs::read_to_string(out.join("table.md")).context("cannot read the evaluation table")?;
    let report = std::fs::read_to_string(map.join("report.json")).context("cannot read the map report")?;
    println!("demo outputs:");
    println!("  dataset  {}", data.display());
    println!("  meshes   {}", out.join("meshes").display());
    println!("  table    {}", out.join("table.md").display());
    println!("  map      {} (dsm.tif, variance.tif, dsm.json, dsm.glb, merged.glb, orthophoto.png, hillshade.png, report.json)", map.display());
    println!("  figure   {}", figure.display());
    println!("l2 per method (metres, from the table):");
    for line in table.lines().filter(|l| l.starts_with("| metric") || l.starts_with("| l2 ")) {
        println!("  {line}");
    }
    let number = |key: &str| json_number(&report, key).map_or_else(|| "?".to_string(), |v| format!("{v:.3}"));
    println!(
        "DSM error of the map vs the ground-truth DSM: MAE {} m, RMSE {} m, coverage {} (flat plane at the mean height: MAE {} m)",
        number("mae_m"),
        number("rmse_m"),
        number("coverage"),
        number("flat_mae_m")
    );
    Ok(())
}

/// The number after `"key":` in a JSON text (xtask has no JSON parser, on purpose).
fn json_number(text: &str, key: &str) -> Option<f64> {
    let at = text.find(&format!("\"{key}\""))? + key.len() + 2;
    let rest = text[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = rest.find(|c: char| !(c.is_ascii_digit() || "+-.eE".contains(c))).unwrap_or(rest.len());
    rest[..end].parse().ok()
}

const BENCH_HELP: &str = "\
cargo xtask bench [--preset small|paper] [--data DIR] [--micro] [--epochs N] [--max-frames K] [--out DIR]

Where TerraMesh stands, in one report (docs/results.md, docs/results.json, docs/l2-vs-points.png,
docs/timings.png):
1. With --micro, first every crate's criterion benchmarks (`cargo bench --workspace`); their medians are
   collected into the report.
2. The dataset of the preset (small: `train-cpu`, both camera models, two CPU cores; paper: `paper`) is
   generated into out/datasets/<name> when missing (resumable, with progress) and reused when present.
3. The paper's six trained variants (576 vertices RGB+RD and RGB+RD+EDT; 1024 vertices RGB, RGB+RD with
   the 3D-only loss, RGB+RD with 3D+2D, RGB+RD+EDT; all on the original initialiser's meshes, 1000 noisy
   points) are trained into out/bench/<preset>/models/<variant> when missing (small: the `cpu` training
   preset for --epochs 8 each; paper: the `paper` preset), resumed after a kill, reused when done.
4. `terramesh bench` scores Table I (SD-tri, the paper's columns, ours: robust init and the shipped
   refiner; 500 / 1000 / 2000 points, noiseless and noisy, per camera model) on every test keyframe (or
   the first K of each sequence with --max-frames K), the global map per test sequence over the same
   keyframes, and times every stage against the original dense solver and the paper's 100 Adam steps.
The small preset fits in two hours on two cores (data about 15 min, training about 45 min, scoring about
6 min).
";

/// The paper's trained variants: run-folder name, grid side, channels, loss.
const VARIANTS: [(&str, &str, &str, &str); 6] = [
    ("v576-rgb-rd", "24", "rgb-rd", "both"),
    ("v576-rgb-rd-edt", "24", "rgb-rd-edt", "both"),
    ("v1024-rgb", "32", "rgb", "both"),
    ("v1024-rgb-rd-3d", "32", "rgb-rd", "three-d"),
    ("v1024-rgb-rd", "32", "rgb-rd", "both"),
    ("v1024-rgb-rd-edt", "32", "rgb-rd-edt", "both"),
];

fn bench(args: &[String]) -> Result<()> {
    let started = std::time::Instant::now();
    let env = setup::setup(&[])?;
    let preset = flag_value(args, "--preset").unwrap_or("small").to_string();
    // The small preset fits data, six trainings of eight epochs and the evaluation of every test keyframe
    // in under two hours on two cores.
    let (data_preset, train_preset, default_epochs) = match preset.as_str() {
        "small" => ("train-cpu", "cpu", Some("8")),
        "paper" => ("paper", "paper", None),
        other => bail!("--preset {other}: expected small or paper"),
    };
    let root = workspace_root();
    let micro = args.iter().any(|a| a == "--micro");
    if micro {
        run_checked(cargo(&env).args(["bench", "--workspace"]), "cargo bench")?;
    }
    let data = match flag_value(args, "--data") {
        Some(d) => PathBuf::from(d),
        None => generated_dataset(&env, data_preset)?,
    };
    let models = root.join("out/bench").join(&preset).join("models");
    let epochs = flag_value(args, "--epochs").or(default_epochs);
    for (k, (name, grid, channels, loss)) in VARIANTS.iter().enumerate() {
        let dir = models.join(name);
        if dir.join("DONE").exists() {
            eprintln!("xtask bench: variant {name} is trained ({}), reused", dir.display());
            continue;
        }
        eprintln!("xtask bench: training variant {}/{} `{name}` into {}", k + 1, VARIANTS.len(), dir.display());
        let mut cmd = cargo(&env);
        cmd.args(["run", "--quiet", "--release", "-p", "terramesh", "--", "train", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&dir)
            .args(["--preset", train_preset, "--initialiser", "original", "--grid", grid, "--channels", channels, "--loss", loss, "--seed", "0"]);
        if let Some(e) = epochs {
            cmd.args(["--epochs", e]);
        }
        if dir.join("state.json").exists() {
            cmd.arg("--resume");
        }
        run_checked(&mut cmd, "terramesh train")?;
        std::fs::write(dir.join("DONE"), b"trained by cargo xtask bench\n").with_context(|| format!("cannot mark {} done", dir.display()))?;
    }
    let out = flag_value(args, "--out").map(PathBuf::from).unwrap_or_else(|| root.join("docs"));
    let mut cmd = cargo(&env);
    cmd.args(["run", "--quiet", "--release", "-p", "terramesh", "--", "bench", "--data"])
        .arg(&data)
        .arg("--models")
        .arg(&models)
        .arg("--out")
        .arg(&out)
        .args(["--preset", &preset, "--elapsed-before-secs", &format!("{:.0}", started.elapsed().as_secs_f64())]);
    if let Some(k) = flag_value(args, "--max-frames") {
        cmd.args(["--max-frames", k]);
    }
    if micro {
        cmd.arg("--criterion").arg(root.join("target/criterion"));
    }
    run_checked(&mut cmd, "terramesh bench")
}

/// out/datasets/<preset>, generated (or resumed, or reused when complete) by terramesh-gen-dataset.
fn generated_dataset(env: &setup::Env, preset: &str) -> Result<PathBuf> {
    let data = workspace_root().join("out/datasets").join(preset);
    eprintln!("xtask: dataset `{preset}` in {} (generated when missing, reused when present)", data.display());
    run_checked(
        cargo(env)
            .args(["run", "--quiet", "--release", "-p", "terramesh-synth", "--bin", "terramesh-gen-dataset", "--"])
            .args(["--preset", preset, "--out"])
            .arg(&data),
        "terramesh-gen-dataset",
    )?;
    Ok(data)
}

/// The value after `--name` in `args`.
fn flag_value<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map(String::as_str)
}
