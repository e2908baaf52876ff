//! `--intrinsics FX,FY,CX,CY` or `--camera Cams/NNNN.txt`: the camera of a command.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use terramesh_mesh::{Camera, CamsFile};

/// The camera options shared by the subcommands; exactly one of the two is required.
#[derive(clap::Args, Debug, Clone)]
#[group(required = true, multiple = false)]
pub struct CameraArgs {
    /// Pinhole intrinsics in pixels, `FX,FY,CX,CY` (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5)).
    #[arg(long, value_name = "FX,FY,CX,CY")]
    intrinsics: Option<String>,
    /// A TerrainMesh `Cams/NNNN.txt` file (intrinsic `f cx cy width height` and a 4 x 4 extrinsic).
    #[arg(long, value_name = "Cams/NNNN.txt")]
    camera: Option<PathBuf>,
}

impl CameraArgs {
    /// The camera for an image of `width` x `height` (the size of the PNG the command reads).
    pub fn resolve(&self, width: u32, height: u32) -> Result<Camera> {
        self.resolve_or(Some((width, height)), || Ok((width, height)))
    }

    /// The camera for an image of `size`; without one, of the `--camera` file's size, else of the size
    /// `otherwise` gives (with `--intrinsics`). The file is read once.
    pub fn resolve_or(&self, size: Option<(u32, u32)>, otherwise: impl FnOnce() -> Result<(u32, u32)>) -> Result<Camera> {
        if let Some(path) = &self.camera {
            let c = CamsFile::read(path)?.camera;
            if let Some((width, height)) = size
                && (c.width, c.height) != (width, height)
            {
                bail!(
                    "{} describes a {} x {} image, but the PNG is {width} x {height}",
                    path.display(),
                    c.width,
                    c.height
                );
            }
            return Ok(c);
        }
        let (width, height) = match size {
            Some(s) => s,
            None => otherwise()?,
        };
        let text = self.intrinsics.as_deref().context("give --intrinsics or --camera")?;
        let values: Vec<f64> = text
            .split(',')
            .map(|t| t.trim().parse::<f64>().with_context(|| format!("--intrinsics: `{t}` is not a number")))
            .collect::<Result<_>>()?;
        let [fx, fy, cx, cy] = values[..] else {
            bail!("--intrinsics needs four numbers FX,FY,CX,CY, got {}", values.len());
        };
        Ok(Camera::new(fx, fy, cx, cy, width, height)?)
    }
}
