//! Averages checkpoints of one model in weight space (`checkpoint::average`):
//! `cargo run --release -p terramesh-refine --example average -- OUT A[=SHARE] B[=SHARE] ...`
//! (equal shares unless given; OUT is an f32 checkpoint, `ship` makes it the half-precision one TerraMesh
//! ships). How the bundled model's JSON records it: `training.averaged`, every member with its share.

use std::path::{Path, PathBuf};

use terramesh_refine::checkpoint::save_average;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some((out, members)) = args.split_first().filter(|(_, m)| !m.is_empty()) else {
        return Err("usage: average OUT CHECKPOINT[=SHARE] CHECKPOINT[=SHARE] ...".into());
    };
    let mut paths = Vec::new();
    let mut shares = Vec::new();
    for m in members {
        let (path, share) = match m.rsplit_once('=') {
            Some((p, s)) => (p, s.parse::<f64>().map_err(|e| format!("share of `{m}`: {e}"))?),
            None => (m.as_str(), 1.0),
        };
        paths.push(PathBuf::from(path));
        shares.push(share);
    }
    let refs: Vec<&Path> = paths.iter().map(PathBuf::as_path).collect();
    let meta = save_average(&refs, &shares, Path::new(out))?;
    let kept = meta.training.map(|t| t.averaged).unwrap_or_default();
    for (p, m) in paths.iter().zip(&kept) {
        eprintln!("{:.3} x {}", m.share, p.display());
    }
    eprintln!("-> {out} (f32)");
    Ok(())
}
