//! A dataset split's keyframes with their sparse depths and initial meshes, as the examples score them
//! (1000 sparse depths; keyframes with fewer than 10 usable are left out; the refiner's own initialiser,
//! one per camera).

use std::collections::HashMap;
use std::path::Path;

use terramesh_data::{Dataset, Sample};
use terramesh_init::DepthMeasurement;
use terramesh_mesh::TriMesh;
use terramesh_refine::Refiner;

/// One keyframe, ready to refine.
pub struct Keyframe {
    /// The dataset sample (image, ground-truth depth, sparse depths, camera).
    pub sample: Sample,
    /// Its sparse depths as measurements.
    pub sparse: Vec<DepthMeasurement>,
    /// The initial mesh the refiner starts from.
    pub initial: TriMesh,
}

/// Every keyframe of `split` under `data` (depth PNGs scaled by `depth_scale`), noisy or exact depths.
pub fn keyframes(refiner: &Refiner, data: &Path, split: &str, depth_scale: f64, noisy: bool) -> Result<Vec<Keyframe>, Box<dyn std::error::Error>> {
    let dataset = Dataset::open(data, depth_scale)?;
    let mut inits = HashMap::new();
    let mut out = Vec::new();
    for seq in dataset.sequences(split)? {
        for id in seq.frame_ids()? {
            let Ok(sample) = seq.sample(&id, 1000, noisy) else { continue };
            if sample.sparse.len() < 10 {
                continue;
            }
            let sparse: Vec<DepthMeasurement> = sample.sparse.points.iter().map(|p| DepthMeasurement::new(p.uv().x, p.uv().y, p.depth_m)).collect();
            let initial = terramesh_refine::train::initial_mesh(refiner.config(), &sample, &mut inits)?;
            out.push(Keyframe { sample, sparse, initial });
        }
    }
    Ok(out)
}
