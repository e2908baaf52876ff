//! `cargo xtask fuzz`: every cargo-fuzz target of `fuzz/` for a while, one after the other.
//!
//! cargo fuzz needs a nightly compiler (sanitizer and coverage flags are unstable). Where rustup lists a
//! nightly toolchain it is used; otherwise the default (stable) toolchain is told to accept those flags
//! with `RUSTC_BOOTSTRAP=1`. cargo-fuzz itself is installed from crates.io when missing.

use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};

use crate::{flag_value, run_checked, workspace_root};

pub const HELP: &str = "\
cargo xtask fuzz [--secs N] [--target T] [--no-refine] [--sanitizer address|none] [--seed S]

Builds the cargo-fuzz targets of fuzz/ (debug assertions on) and runs each for N seconds (default 60),
one after the other, or only target T. New inputs go to fuzz/corpus/<target>, seeded from the committed
fuzz/seeds/<target>; a crash, a timeout (10 s per input) or an input using more than 2 GiB stops the run,
leaves the input in fuzz/artifacts/<target> and fails. Prints per target the executions, seconds and
libFuzzer's final coverage (cov, ft).

Targets: depth_png, sparse_png, cams, obj, ply, glb, manifest, colmap_bin, colmap_text, opensfm,
refiner_config. refiner_config links
libtorch (through terramesh-refine), whose build takes longer than all the others together; --no-refine
leaves it out.

Uses the nightly toolchain when rustup has one, else the default toolchain with RUSTC_BOOTSTRAP=1;
installs cargo-fuzz with `cargo install cargo-fuzz` when it is missing. --sanitizer none builds without
AddressSanitizer (faster; for toolchains without its runtime). --seed S fixes libFuzzer's random seed
(default: a new one per run). `cargo xtask test` runs every target but refiner_config for
TERRAMESH_FUZZ_SECS seconds (default 15) with seed 1 unless TERRAMESH_SKIP_FUZZ=1.
";

/// Every target of `fuzz/Cargo.toml`, in the order they run.
pub const TARGETS: [&str; 11] = ["depth_png", "sparse_png", "cams", "obj", "ply", "glb", "manifest", "colmap_bin", "colmap_text", "opensfm", "refiner_config"];

/// The target that needs the fuzz crate's `refine` feature (libtorch).
const REFINE_TARGET: &str = "refiner_config";

/// The targets of the smoke in `cargo xtask test`: all but the one that links libtorch.
pub fn smoke_targets() -> Vec<&'static str> {
    TARGETS.iter().copied().filter(|t| *t != REFINE_TARGET).collect()
}

/// What one target's run measured, from libFuzzer's last lines.
struct Outcome {
    target: &'static str,
    runs: Option<u64>,
    seconds: f64,
    cov: Option<u64>,
    ft: Option<u64>,
}

/// `cargo xtask fuzz` with its command-line arguments.
pub fn fuzz(args: &[String]) -> Result<()> {
    let secs: u64 = match flag_value(args, "--secs") {
        Some(s) => s.parse().with_context(|| format!("--secs {s} is not a whole number of seconds"))?,
        None => 60,
    };
    let targets: Vec<&'static str> = match flag_value(args, "--target") {
        Some(t) => vec![*TARGETS.iter().find(|k| **k == t).with_context(|| format!("unknown fuzz target `{t}` (one of {TARGETS:?})"))?],
        None if args.iter().any(|a| a == "--no-refine") => smoke_targets(),
        None => TARGETS.to_vec(),
    };
    let sanitizer = flag_value(args, "--sanitizer").unwrap_or("address");
    if !["address", "none"].contains(&sanitizer) {
        bail!("--sanitizer {sanitizer}: expected `address` or `none`");
    }
    let seed: Option<u64> = match flag_value(args, "--seed") {
        Some(s) => Some(s.parse().with_context(|| format!("--seed {s} is not a whole number"))?),
        None => None,
    };
    run_targets(&targets, secs, sanitizer, seed)
}

/// Builds and runs `targets` for `secs` seconds each; `seed` fixes libFuzzer's random choices (its
/// default draws one per run), so a smoke run explores the same inputs first on every machine.
pub fn run_targets(targets: &[&'static str], secs: u64, sanitizer: &str, seed: Option<u64>) -> Result<()> {
    let toolchain = Toolchain::detect();
    ensure_cargo_fuzz(&toolchain)?;
    let started = Instant::now();
    let features: &[&str] = if targets.contains(&REFINE_TARGET) { &["--features", "refine"] } else { &[] };
    let mut build = toolchain.cargo_fuzz();
    build.args(["build", "--debug-assertions", "--sanitizer", sanitizer]).args(features);
    // `cargo fuzz build` takes one target or none (every target its features allow).
    if let [only] = targets {
        build.arg(only);
    }
    run_checked(&mut build, "cargo fuzz build")?;
    eprintln!("xtask fuzz: targets built with {} ({:.0} s)", toolchain.describe(), started.elapsed().as_secs_f64());

    let fuzz_dir = workspace_root().join("fuzz");
    let logs = fuzz_dir.join("target/logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let mut outcomes = Vec::new();
    for &target in targets {
        let corpus = fuzz_dir.join("corpus").join(target);
        std::fs::create_dir_all(&corpus).with_context(|| format!("cannot create {}", corpus.display()))?;
        let log = logs.join(format!("{target}.log"));
        let log_file = std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let mut cmd = toolchain.cargo_fuzz();
        cmd.args(["run", "--debug-assertions", "--sanitizer", sanitizer]).args(features).arg(target)
            .arg(&corpus)
            .arg(fuzz_dir.join("seeds").join(target))
            .arg("--")
            .arg(format!("-max_total_time={secs}"))
            .args(["-timeout=10", "-rss_limit_mb=2048", "-print_final_stats=1"])
            .args(seed.map(|s| format!("-seed={s}")))
            .stdout(log_file.try_clone().context("cannot share the log file")?)
            .stderr(log_file);
        let t = Instant::now();
        let status = cmd.status().context("could not start cargo fuzz run")?;
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if !status.success() {
            let tail: Vec<&str> = text.lines().rev().take(40).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            bail!(
                "fuzz target `{target}` failed ({status}); the input is in {} and the log in {}:\n{}",
                fuzz_dir.join("artifacts").join(target).display(),
                log.display(),
                tail.join("\n")
            );
        }
        let outcome = parse_outcome(target, &text, t.elapsed().as_secs_f64());
        eprintln!("{}", outcome.line());
        outcomes.push(outcome);
    }
    eprintln!("xtask fuzz: {} targets ran clean ({:.0} s in all)", outcomes.len(), started.elapsed().as_secs_f64());
    for o in &outcomes {
        eprintln!("  {}", o.line());
    }
    Ok(())
}

impl Outcome {
    fn line(&self) -> String {
        let show = |v: Option<u64>| v.map_or_else(|| "?".to_string(), |v| v.to_string());
        format!(
            "{:<15} {:>10} executions in {:>5.0} s, cov {:>6}, ft {:>7}, no crash",
            self.target,
            show(self.runs),
            self.seconds,
            show(self.cov),
            show(self.ft)
        )
    }
}

/// Reads `Done N runs in S second(s)` and the last `cov: X ft: Y` of a libFuzzer log.
fn parse_outcome(target: &'static str, log: &str, wall_secs: f64) -> Outcome {
    let number_after = |line: &str, key: &str| -> Option<u64> {
        let rest = &line[line.find(key)? + key.len()..];
        rest.split_whitespace().next()?.parse().ok()
    };
    let mut outcome = Outcome { target, runs: None, seconds: wall_secs, cov: None, ft: None };
    for line in log.lines() {
        if line.starts_with('#') && line.contains("cov: ") {
            outcome.cov = number_after(line, "cov: ").or(outcome.cov);
            outcome.ft = number_after(line, "ft: ").or(outcome.ft);
        }
        if let Some(rest) = line.strip_prefix("Done ") {
            let mut words = rest.split_whitespace();
            outcome.runs = words.next().and_then(|n| n.parse().ok());
            outcome.seconds = words.nth(2).and_then(|s| s.parse().ok()).unwrap_or(wall_secs);
        }
    }
    outcome
}

/// The compiler cargo fuzz runs with.
enum Toolchain {
    /// rustup's nightly toolchain.
    Nightly,
    /// The default toolchain, unstable flags allowed with `RUSTC_BOOTSTRAP=1`.
    Bootstrapped,
}

impl Toolchain {
    fn detect() -> Self {
        let listed = Command::new("rustup").args(["toolchain", "list"]).output();
        match listed {
            Ok(out) if out.status.success() && String::from_utf8_lossy(&out.stdout).lines().any(|l| l.starts_with("nightly")) => {
                Self::Nightly
            }
            _ => Self::Bootstrapped,
        }
    }

    fn describe(&self) -> &'static str {
        match self {
            Self::Nightly => "the nightly toolchain",
            Self::Bootstrapped => "the default toolchain and RUSTC_BOOTSTRAP=1",
        }
    }

    /// A `cargo` of this toolchain in the workspace root.
    fn cargo(&self) -> Command {
        let mut cmd = match self {
            Self::Nightly => {
                let mut c = Command::new("rustup");
                c.args(["run", "nightly", "cargo"]);
                c
            }
            Self::Bootstrapped => {
                let mut c = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
                c.env("RUSTC_BOOTSTRAP", "1");
                c
            }
        };
        // The workspace's own toolchain choice must not leak into the fuzz build.
        cmd.env_remove("RUSTUP_TOOLCHAIN").env_remove("RUSTC").env_remove("RUSTFLAGS");
        cmd.current_dir(workspace_root());
        cmd
    }

    /// `cargo fuzz` of this toolchain.
    fn cargo_fuzz(&self) -> Command {
        let mut cmd = self.cargo();
        cmd.args(["fuzz"]);
        cmd
    }
}

/// Installs cargo-fuzz from crates.io when `cargo fuzz` is not there.
fn ensure_cargo_fuzz(toolchain: &Toolchain) -> Result<()> {
    let present = toolchain.cargo_fuzz().arg("--version").output().is_ok_and(|o| o.status.success());
    if present {
        return Ok(());
    }
    eprintln!("xtask fuzz: installing cargo-fuzz from crates.io");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    run_checked(Command::new(cargo).args(["install", "--locked", "cargo-fuzz"]), "cargo install cargo-fuzz")
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    use super::*;

    /// The committed seed folder of a target.
    fn seeds(target: &str) -> PathBuf {
        Path::new("fuzz/seeds").join(target)
    }

    #[test]
    fn reads_libfuzzer_final_lines() {
        let log = "INFO: Seed: 1\n#2\tINITED cov: 10 ft: 12 corp: 1/1b exec/s: 0 rss: 30Mb\n\
                   #4096\tpulse  cov: 51 ft: 77 corp: 9/90b lim: 40 exec/s: 2048 rss: 31Mb\n\
                   #8000\tDONE   cov: 55 ft: 80 corp: 10/99b lim: 43 exec/s: 3999 rss: 31Mb\n\
                   Done 8000 runs in 2 second(s)\nstat::number_of_executed_units: 8000\n";
        let o = parse_outcome("ply", log, 2.5);
        assert_eq!((o.runs, o.cov, o.ft), (Some(8000), Some(55), Some(80)));
        assert_eq!(o.seconds, 2.0);
    }

    #[test]
    fn every_target_has_seeds_and_a_source() {
        let root = workspace_root();
        let manifest = std::fs::read_to_string(root.join("fuzz/Cargo.toml")).unwrap();
        for t in TARGETS {
            assert!(manifest.contains(&format!("name = \"{t}\"")), "fuzz/Cargo.toml lacks target {t}");
            assert!(root.join(format!("fuzz/fuzz_targets/{t}.rs")).is_file(), "no source for {t}");
            let n = std::fs::read_dir(root.join(seeds(t))).map(|d| d.count()).unwrap_or(0);
            assert!(n > 0, "fuzz target {t} has no seed inputs in {}", seeds(t).display());
        }
        assert_eq!(manifest.matches("[[bin]]").count(), TARGETS.len(), "a target of fuzz/Cargo.toml is missing from TARGETS");
    }
}
