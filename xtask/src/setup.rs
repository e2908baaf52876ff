//! `cargo xtask setup`: the Python virtual environment (torch for libtorch, pycolmap for SfM), cached per
//! user and keyed by the pinned versions, linked into the workspace as `.terramesh/`.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

use crate::{run_checked, workspace_root};

/// libtorch version tch 0.26 is built against; its build script rejects any other.
pub const TORCH_VERSION: &str = "2.13.0";
/// COLMAP's Python bindings used for the structure-from-motion sparse depths.
pub const PYCOLMAP_VERSION: &str = "4.2.1";
/// tifffile: the independent GeoTIFF reader the map tests check the DSM export with.
pub const TIFFFILE_VERSION: &str = "2026.3.3";
/// rasterio (GDAL): the GIS reader the georeferencing tests check EPSG codes, bounds and overviews with,
/// and the independent reference of the UTM projection (cp311 manylinux wheels bundle GDAL and PROJ).
pub const RASTERIO_VERSION: &str = "1.4.4";
/// Pillow: writes the JPEG EXIF GPS fixtures of the ingest tests (cp311 manylinux wheels).
pub const PILLOW_VERSION: &str = "13.0.0";
/// maturin: builds the `terramesh` wheel (crates/python).
pub const MATURIN_VERSION: &str = "1.16.0";
/// pytest: runs the Python package's tests.
pub const PYTEST_VERSION: &str = "9.2.0";
/// ray: `terramesh.distributed` and its local multi-node cluster tests (cp311 manylinux wheels).
pub const RAY_VERSION: &str = "2.52.1";

pub const HELP: &str = "\
cargo xtask setup [--force]

Creates the Python virtual environment with torch==2.13.0 (whose bundled libtorch tch links against),
pycolmap==4.2.1 (COLMAP, for the dataset generator's sparse depths), tifffile==2026.3.3 (the
independent GeoTIFF reader of the map tests), rasterio==1.4.4 (GDAL: EPSG codes, bounds, overviews
and the UTM reference of the georeferencing tests), pillow==13.0.0 (the EXIF GPS fixtures), maturin==1.16.0,
pytest==9.2.0 (the Python package's build and tests) and ray==2.52.1 (terramesh.distributed) in
  $TERRAMESH_CACHE/venv-torch2.13.0-pycolmap4.2.1   (TERRAMESH_CACHE default: $XDG_CACHE_HOME/terramesh
                                                     or ~/.cache/terramesh)
or uses $TERRAMESH_VENV when set, then links the workspace to it:
  .terramesh/libtorch -> <venv>/.../site-packages/torch   (read by .cargo/config.toml as LIBTORCH)
  .terramesh/python   a script that execs <venv>/bin/python (exported as TERRAMESH_PYTHON by xtask)
then builds the `terramesh` wheel (crates/python, maturin, into target/wheels) and installs it into the
environment, so `import terramesh` works there (the build is incremental: seconds when nothing changed).
The download is ~4.7 GB once per machine; a clean clone reuses the cached environment, and a second run
takes seconds. --force reinstalls the packages into the environment.
";

/// What the rest of xtask needs from the environment.
pub struct Env {
    /// The environment's interpreter.
    pub python: PathBuf,
}

/// `LIBTORCH` as every cargo command in the workspace sees it: `.cargo/config.toml` names
/// `.terramesh/libtorch` relative to the workspace, and xtask exports the same path (the link, not its
/// target), because torch-sys rebuilds (minutes) whenever the value changes.
pub fn libtorch_env() -> PathBuf {
    workspace_root().join(".terramesh/libtorch")
}

impl Env {
    /// Exports the environment to a child command.
    pub fn apply(&self, cmd: &mut Command) {
        cmd.env("TERRAMESH_PYTHON", &self.python)
            .env("LIBTORCH", libtorch_env())
            .env("LIBTORCH_CXX11_ABI", "1")
            .env_remove("LIBTORCH_USE_PYTORCH");
    }
}

const MARKER: &str = ".terramesh-setup-ok";

/// The marker names every pinned package, so an environment made before a package was added is topped
/// up (pip skips what is already there) instead of being trusted.
fn marker_text() -> String {
    format!(
        "torch=={TORCH_VERSION} pycolmap=={PYCOLMAP_VERSION} tifffile=={TIFFFILE_VERSION} rasterio=={RASTERIO_VERSION} pillow=={PILLOW_VERSION} maturin=={MATURIN_VERSION} pytest=={PYTEST_VERSION} ray=={RAY_VERSION}\n"
    )
}

fn venv_dir() -> Result<PathBuf> {
    if let Some(v) = std::env::var_os("TERRAMESH_VENV").filter(|v| !v.is_empty()) {
        return Ok(PathBuf::from(v));
    }
    let cache = if let Some(c) = std::env::var_os("TERRAMESH_CACHE").filter(|v| !v.is_empty()) {
        PathBuf::from(c)
    } else if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
        PathBuf::from(x).join("terramesh")
    } else if let Some(h) = std::env::var_os("HOME").filter(|v| !v.is_empty()) {
        PathBuf::from(h).join(".cache/terramesh")
    } else {
        bail!("cannot find a cache folder: set TERRAMESH_CACHE (or HOME)");
    };
    Ok(cache.join(format!("venv-torch{TORCH_VERSION}-pycolmap{PYCOLMAP_VERSION}")))
}

fn venv_python(venv: &Path) -> PathBuf {
    venv.join("bin/python")
}

/// Ensures the environment exists and is linked into the workspace; returns where things are.
pub fn setup(args: &[String]) -> Result<Env> {
    let force = args.iter().any(|a| a == "--force");
    let venv = venv_dir()?;
    let python = venv_python(&venv);
    let ready = !force
        && python.exists()
        && std::fs::read_to_string(venv.join(MARKER)).is_ok_and(|m| m == marker_text());
    if !ready {
        install(&venv, &python)?;
    }
    let libtorch = locate_torch(&python, &venv)?;
    link_workspace(&libtorch, &python)?;
    Ok(Env { python })
}

/// [`setup`], then builds the `terramesh` wheel with maturin and installs it into the environment.
pub fn setup_with_wheel(args: &[String]) -> Result<Env> {
    let env = setup(args)?;
    install_wheel(&env)?;
    Ok(env)
}

/// Builds crates/python into target/wheels (release, abi3) and installs it, replacing an older one.
fn install_wheel(env: &Env) -> Result<()> {
    let root = workspace_root();
    let wheels = root.join("target/wheels");
    // Only this build's wheel may be installed: an older one would be picked up otherwise.
    let _ = std::fs::remove_dir_all(&wheels);
    let mut build = Command::new(&env.python);
    build
        .current_dir(&root)
        .args(["-m", "maturin", "build", "--release", "--quiet", "--manifest-path", "crates/python/Cargo.toml", "--out"])
        .arg(&wheels)
        .arg("--interpreter")
        .arg(&env.python);
    env.apply(&mut build);
    run_checked(&mut build, "maturin build (the terramesh wheel)")?;
    let wheel = std::fs::read_dir(&wheels)
        .with_context(|| format!("cannot read {}", wheels.display()))?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "whl"))
        .with_context(|| format!("maturin left no wheel in {}", wheels.display()))?;
    run_checked(
        Command::new(&env.python)
            .args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-input", "--no-deps", "--force-reinstall"])
            .arg(&wheel),
        "pip install (the terramesh wheel)",
    )?;
    eprintln!("xtask setup: installed {}", wheel.display());
    Ok(())
}

fn install(venv: &Path, python: &Path) -> Result<()> {
    if !python.exists() {
        let base = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
        check_base_python(&base)?;
        eprintln!("xtask setup: creating the virtual environment {}", venv.display());
        if let Some(parent) = venv.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
        }
        run_checked(Command::new(&base).args(["-m", "venv"]).arg(venv), "creating the virtual environment").context(
            "`python3 -m venv` failed; on Debian/Ubuntu install the venv module (`apt-get install python3-venv`) \
             or point PYTHON at another interpreter (3.10 to 3.13)",
        )?;
    }
    eprintln!(
        "xtask setup: installing torch=={TORCH_VERSION}, pycolmap=={PYCOLMAP_VERSION}, tifffile=={TIFFFILE_VERSION}, rasterio=={RASTERIO_VERSION} and pillow=={PILLOW_VERSION} (~4.8 GB, once per machine)"
    );
    run_checked(
        Command::new(python).args([
            "-m",
            "pip",
            "install",
            "--disable-pip-version-check",
            "--no-input",
            &format!("torch=={TORCH_VERSION}"),
            &format!("pycolmap=={PYCOLMAP_VERSION}"),
            &format!("tifffile=={TIFFFILE_VERSION}"),
            &format!("rasterio=={RASTERIO_VERSION}"),
            &format!("pillow=={PILLOW_VERSION}"),
            &format!("maturin=={MATURIN_VERSION}"),
            &format!("pytest=={PYTEST_VERSION}"),
            &format!("ray=={RAY_VERSION}"),
            "numpy",
        ]),
        "pip install",
    )
    .context(
        "installing the Python packages failed: check that PyPI is reachable and that the disk has ~6 GB free; \
         a partial environment is repaired by running `cargo xtask setup` again",
    )?;
    let check = Command::new(python)
        .args(["-c", "import torch, pycolmap, tifffile, rasterio, PIL; print(torch.__version__.split('+')[0], pycolmap.__version__, tifffile.__version__, rasterio.__version__, PIL.__version__)"])
        .output()
        .context("cannot run the environment's python")?;
    let got = String::from_utf8_lossy(&check.stdout).trim().to_string();
    let want = format!("{TORCH_VERSION} {PYCOLMAP_VERSION} {TIFFFILE_VERSION} {RASTERIO_VERSION} {PILLOW_VERSION}");
    if !check.status.success() || got != want {
        bail!(
            "the environment {} does not import torch, pycolmap, tifffile, rasterio and Pillow at the pinned versions (got `{got}`, want `{want}`): {}",
            venv.display(),
            String::from_utf8_lossy(&check.stderr).trim()
        );
    }
    std::fs::write(venv.join(MARKER), marker_text()).context("cannot write the set-up marker")?;
    eprintln!("xtask setup: environment ready");
    Ok(())
}

fn check_base_python(base: &str) -> Result<()> {
    let out = Command::new(base)
        .args(["-c", "import sys; print(sys.version_info[0], sys.version_info[1])"])
        .output()
        .with_context(|| format!("cannot run `{base}`: install Python 3.10 to 3.13 or set PYTHON"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Vec<u32> = text.split_whitespace().filter_map(|t| t.parse().ok()).collect();
    match v.as_slice() {
        [3, minor] if (10..=13).contains(minor) => Ok(()),
        _ => bail!("`{base}` is Python {}, but torch=={TORCH_VERSION} needs 3.10 to 3.13; set PYTHON", text.trim()),
    }
}

fn locate_torch(python: &Path, venv: &Path) -> Result<PathBuf> {
    // Look on disk first: importing torch costs a second or two on every xtask call.
    let lib = venv.join("lib");
    if let Ok(entries) = std::fs::read_dir(&lib) {
        for e in entries.flatten() {
            let candidate = e.path().join("site-packages/torch");
            if candidate.join("lib").is_dir() && candidate.join("include").is_dir() {
                return Ok(candidate);
            }
        }
    }
    let out = Command::new(python)
        .args(["-c", "import os, torch; print(os.path.dirname(torch.__file__))"])
        .output()
        .context("cannot run the environment's python")?;
    if !out.status.success() {
        bail!(
            "torch is not importable from {}: run `cargo xtask setup --force`\n{}",
            python.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
}

fn link_workspace(libtorch: &Path, python: &Path) -> Result<()> {
    let dir = workspace_root().join(".terramesh");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let link = dir.join("libtorch");
    if !std::fs::read_link(&link).is_ok_and(|t| t == libtorch) {
        let tmp = dir.join(".libtorch.tmp");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(libtorch, &tmp).with_context(|| format!("cannot link {}", tmp.display()))?;
        std::fs::rename(&tmp, &link).with_context(|| format!("cannot replace {}", link.display()))?;
    }
    write_python_wrapper(&dir.join("python"), python)
}

/// `.terramesh/python` is a two-line script that execs the environment's interpreter, not a symlink to
/// it: run through a symlink in another folder, Python looks for `pyvenv.cfg` beside the link, misses the
/// environment and imports the system's packages (no torch, no pycolmap).
fn write_python_wrapper(path: &Path, python: &Path) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let quoted = format!("'{}'", python.display().to_string().replace('\'', "'\\''"));
    let text = format!("#!/bin/sh\nexec {quoted} \"$@\"\n");
    let is_file = std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_file());
    if is_file && std::fs::read_to_string(path).is_ok_and(|t| t == text) {
        return Ok(());
    }
    let tmp = path.with_file_name(".python.tmp");
    std::fs::write(&tmp, &text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o755)).with_context(|| format!("cannot make {} executable", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wrapper runs its target with every argument intact, whatever the target's path holds, and
    /// replaces an older symlink.
    #[test]
    fn the_python_wrapper_passes_its_arguments_to_the_interpreter() {
        let dir = std::env::temp_dir().join(format!("xtask-wrapper-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let odd = dir.join("it's a dir");
        std::fs::create_dir_all(&odd).unwrap();
        let target = odd.join("fake python");
        std::fs::write(&target, "#!/bin/sh\nprintf '%s|' \"$@\"\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&target, std::fs::Permissions::from_mode(0o755)).unwrap();
        let wrapper = dir.join("python");
        std::os::unix::fs::symlink(&target, &wrapper).unwrap();
        write_python_wrapper(&wrapper, &target).unwrap();
        assert!(std::fs::symlink_metadata(&wrapper).unwrap().file_type().is_file(), "the symlink is replaced by a script");
        let out = Command::new(&wrapper).args(["-c", "a b", "it's"]).output().unwrap();
        assert!(out.status.success());
        assert_eq!(String::from_utf8_lossy(&out.stdout), "-c|a b|it's|");
        // A second call leaves the file as it is.
        let before = std::fs::metadata(&wrapper).unwrap().modified().unwrap();
        write_python_wrapper(&wrapper, &target).unwrap();
        assert_eq!(std::fs::metadata(&wrapper).unwrap().modified().unwrap(), before);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
