//! Project automation: `cargo xtask <command>`. Boring on purpose: it only orchestrates cargo and the
//! Python virtual environment, has one dependency (anyhow) and never links libtorch.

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
  demo          end to end on a tiny generated sequence: reconstruct every keyframe with SD-tri and the
                fast initialiser, evaluate against ground truth, print the l2 / l3 table
  bench         criterion benchmarks of every crate, then the dataset-scale table (see --help)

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
        "setup" => setup::setup(&args).map(|_| ()),
        "test" if wants_help => {
            print!("{TEST_HELP}");
            Ok(())
        }
        "test" => test(&args),
        "gen-dataset" => gen_dataset(&args),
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

Runs `cargo xtask setup` when needed (creates the Python environment on a new machine), then
`cargo test --workspace --release` with the environment's interpreter in TERRAMESH_PYTHON (the dataset tests run
real COLMAP through it), then `cargo bench --workspace --no-run` so the benchmarks keep compiling.
";

fn test(args: &[String]) -> Result<()> {
    let env = setup::setup(&[])?;
    let extra: Vec<&String> = args.iter().skip_while(|a| *a != "--").skip(1).collect();
    let started = std::time::Instant::now();
    // `--release` runs the tests under the bench profile, so the benchmark build below reuses every artifact.
    run_checked(cargo(&env).args(["test", "--workspace", "--release", "--"]).args(extra), "cargo test")?;
    run_checked(cargo(&env).args(["bench", "--workspace", "--no-run"]), "cargo bench --no-run")?;
    eprintln!("xtask test: all tests passed and benchmarks compile ({:.0} s)", started.elapsed().as_secs_f64());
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

const DEMO_HELP: &str = "\
cargo xtask demo [--out DIR]

Generates the `tiny` synthetic sequence (real COLMAP sparse depth) into DIR/data, reconstructs every
test keyframe with SD-tri and the fast initialiser, evaluates each mesh against the ground-truth depth
and prints the l2 / l3 / coverage table. Meshes go to DIR/meshes, the table to DIR/table.md.
Default DIR: out/demo in the workspace.
";

fn demo(args: &[String]) -> Result<()> {
    let out = flag_value(args, "--out").map(PathBuf::from).unwrap_or_else(|| workspace_root().join("out/demo"));
    let env = setup::setup(&[])?;
    let data = out.join("data");
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh-synth", "--bin", "terramesh-gen-dataset", "--"])
            .args(["--preset", "tiny", "--out"])
            .arg(&data),
        "terramesh-gen-dataset --preset tiny",
    )?;
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh", "--", "evaluate", "--data"])
            .arg(&data)
            .args(["--split", "test", "--methods", "sdtri,init", "--meshes"])
            .arg(out.join("meshes"))
            .arg("--table")
            .arg(out.join("table.md")),
        "terramesh evaluate",
    )?;
    println!("demo outputs: dataset {}, meshes {}, table {}", data.display(), out.join("meshes").display(), out.join("table.md").display());
    Ok(())
}

const BENCH_HELP: &str = "\
cargo xtask bench [--preset small|paper] [--data DIR] [--skip-criterion]

1. Runs every crate's criterion benchmarks (`cargo bench --workspace`); medians land in target/criterion.
2. Generates (or reuses) a dataset of the preset (default: small) and writes the Table I reproduction
   (SD-tri, the initialiser and, where a trained checkpoint exists, the refiner; l2 and l3 for 500 / 1000 /
   2000 sparse points, noiseless and noisy) to docs/table1-<preset>.md (docs/BENCHMARKS.md summarises).
";

fn bench(args: &[String]) -> Result<()> {
    let env = setup::setup(&[])?;
    if !args.iter().any(|a| a == "--skip-criterion") {
        run_checked(cargo(&env).args(["bench", "--workspace"]), "cargo bench")?;
    }
    let preset = flag_value(args, "--preset").unwrap_or("small").to_string();
    let data = flag_value(args, "--data")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("out/datasets").join(&preset));
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh-synth", "--bin", "terramesh-gen-dataset", "--"])
            .args(["--preset", &preset, "--out"])
            .arg(&data),
        "terramesh-gen-dataset",
    )?;
    run_checked(
        cargo(&env)
            .args(["run", "--quiet", "--release", "-p", "terramesh", "--", "evaluate", "--data"])
            .arg(&data)
            .args(["--split", "test", "--methods", "sdtri,init,init-ls,init-original", "--points", "500,1000,2000"])
            .args(["--noise", "both"])
            .arg("--table")
            .arg(workspace_root().join(format!("docs/table1-{preset}.md"))),
        "terramesh evaluate",
    )
}

/// The value after `--name` in `args`.
fn flag_value<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map(String::as_str)
}
