//! The model shipped with TerraMesh, compiled into every binary that links this crate: an installed
//! `terramesh` binary or the Python wheel refines without the source tree it was built from. Loading
//! goes through files (the checkpoint loader reads a stem), so the first use outside the source tree
//! writes the two files once into the user's cache, atomically, under a name that changes with the
//! model.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::checkpoint::checkpoint_paths;

/// The bundled checkpoint's weights and metadata.
pub const WEIGHTS: &[u8] = include_bytes!("../models/refiner.safetensors");
/// The bundled checkpoint's JSON metadata.
pub const META: &[u8] = include_bytes!("../models/refiner.json");

/// Where the source tree keeps the bundled model (a checkpoint stem).
pub fn source_stem() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join("refiner")
}

/// The bundled model as a checkpoint stem: the source tree's files when they are the ones compiled in,
/// else a copy in the cache (`$TERRAMESH_CACHE_DIR`, else `$XDG_CACHE_HOME/terramesh`, else
/// `~/.cache/terramesh`, else the temporary folder), written on first use.
pub fn bundled_model() -> PathBuf {
    static STEM: OnceLock<PathBuf> = OnceLock::new();
    STEM.get_or_init(|| {
        let source = source_stem();
        if holds_bundled(&source) {
            return source;
        }
        cache_roots().into_iter().find_map(|root| materialise_in(&root).ok()).unwrap_or(source)
    })
    .clone()
}

fn cache_roots() -> Vec<PathBuf> {
    let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    let mut roots = Vec::new();
    if let Some(p) = env("TERRAMESH_CACHE_DIR") {
        roots.push(p);
    }
    if let Some(p) = env("XDG_CACHE_HOME") {
        roots.push(p.join("terramesh"));
    }
    if let Some(p) = env("HOME") {
        roots.push(p.join(".cache").join("terramesh"));
    }
    roots.push(std::env::temp_dir().join("terramesh"));
    roots
}

/// A name that changes with the bundled model: FNV-1a over the metadata, the weights' length and their
/// first and last 64 KiB (hashing all 23 MB on every start would cost more than it protects).
fn key() -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    let n = WEIGHTS.len();
    eat(META);
    eat(&(n as u64).to_le_bytes());
    eat(&WEIGHTS[..n.min(1 << 16)]);
    eat(&WEIGHTS[n.saturating_sub(1 << 16)..]);
    format!("{h:016x}")
}

/// Whether `stem` names files equal to the bundled ones (the metadata byte for byte, the weights by length).
fn holds_bundled(stem: &Path) -> bool {
    let (weights, meta) = checkpoint_paths(stem);
    std::fs::metadata(&weights).is_ok_and(|m| m.len() == WEIGHTS.len() as u64)
        && std::fs::read(&meta).is_ok_and(|m| m == META)
}

/// Writes the bundled model under `root/models/KEY/` unless it is there already; returns its stem.
pub fn materialise_in(root: &Path) -> std::io::Result<PathBuf> {
    let dir = root.join("models").join(key());
    let stem = dir.join("refiner");
    if holds_bundled(&stem) {
        return Ok(stem);
    }
    std::fs::create_dir_all(&dir)?;
    let (weights, meta) = checkpoint_paths(&stem);
    // Weights first, metadata last: a reader that finds the metadata finds whole weights.
    for (path, bytes) in [(weights, WEIGHTS), (meta, META)] {
        let tmp = dir.join(format!(".{}.{}.tmp", path.file_name().unwrap().to_string_lossy(), std::process::id()));
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, &path)?;
    }
    Ok(stem)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_source_tree_holds_the_compiled_in_model() {
        assert!(holds_bundled(&source_stem()));
        assert_eq!(bundled_model(), source_stem());
    }

    #[test]
    fn outside_the_source_tree_the_model_is_written_once_and_loads() {
        let root = tempfile::tempdir().unwrap();
        let stem = materialise_in(root.path()).unwrap();
        let (weights, meta) = checkpoint_paths(&stem);
        assert_eq!(std::fs::read(&weights).unwrap(), WEIGHTS);
        assert_eq!(std::fs::read(&meta).unwrap(), META);
        let written = std::fs::metadata(&weights).unwrap().modified().unwrap();
        assert_eq!(materialise_in(root.path()).unwrap(), stem);
        assert_eq!(std::fs::metadata(&weights).unwrap().modified().unwrap(), written, "rewritten");
        // A cut-short copy (a crash mid-write of an older version) is replaced.
        std::fs::write(&weights, &WEIGHTS[..1000]).unwrap();
        assert_eq!(materialise_in(root.path()).unwrap(), stem);
        assert_eq!(std::fs::read(&weights).unwrap(), WEIGHTS);
        let r = crate::Refiner::load(&stem, tch::Device::Cpu).unwrap();
        let from_source = crate::Refiner::load(&source_stem(), tch::Device::Cpu).unwrap();
        assert_eq!(r.config(), from_source.config());
        // Nothing but the two files is left behind.
        assert_eq!(std::fs::read_dir(stem.parent().unwrap()).unwrap().count(), 2);
    }
}
