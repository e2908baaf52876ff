//! Area-uniform surface samples held in barycentric form, so that gradients reach the vertices.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::DVec3;

use crate::{LossError, Result};

/// Points drawn uniformly by area on a mesh surface, stored as (face, barycentric weights).
///
/// The sample positions are fixed barycentric combinations of their face's vertices, so
/// `points(mesh)` is linear in the vertices and [`SurfaceSamples::scatter`] is its exact adjoint. The
/// face choice depends on the face areas at drawing time and is held fixed afterwards, as PyTorch3D's
/// `sample_points_from_meshes` does (areas are computed without gradient there too).
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceSamples {
    faces: Vec<u32>,
    barycentric: Vec<[f64; 3]>,
}

impl SurfaceSamples {
    /// Draws `count` samples with a ChaCha8 generator seeded by `seed`.
    pub fn draw(mesh: &TriMesh, count: usize, seed: u64) -> Result<Self> {
        Self::draw_with_rng(mesh, count, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    /// Draws `count` samples from the given generator: a face with probability proportional to its
    /// area, then a uniform point in it (w = (1 - √r1, √r1 (1 - r2), √r1 r2)).
    pub fn draw_with_rng(mesh: &TriMesh, count: usize, rng: &mut impl Rng) -> Result<Self> {
        mesh.validate()?;
        Self::draw_valid(mesh, count, rng)
    }

    /// [`SurfaceSamples::draw_with_rng`] for a mesh known to be valid (skips the O(size) check).
    pub(crate) fn draw_valid(mesh: &TriMesh, count: usize, rng: &mut impl Rng) -> Result<Self> {
        if count == 0 {
            return Err(LossError::ZeroSamples(count));
        }
        let mut cdf = Vec::with_capacity(mesh.faces.len());
        let mut total = 0.0;
        let mut last_positive = None;
        for f in 0..mesh.faces.len() {
            let [a, b, c] = mesh.face_vertices(f);
            let area = 0.5 * (b - a).cross(c - a).length();
            if area > 0.0 {
                total += area;
                last_positive = Some(f);
            }
            cdf.push(total);
        }
        let last_positive = match last_positive {
            Some(f) if total.is_finite() => f,
            _ => {
                return Err(LossError::EmptySurface { what: "surface sampling", faces: mesh.faces.len(), area: total });
            }
        };
        // Grouping the samples by face (a counting sort, O(count + faces)) makes consecutive chamfer
        // queries land near each other in the kd-trees: measured ~8% faster than random order.
        let mut faces: Vec<u32> = (0..count)
            .map(|_| {
                let r = rng.random::<f64>() * total;
                // First face whose cumulative area exceeds r; zero-area faces can never be chosen.
                cdf.partition_point(|&c| c <= r).min(last_positive) as u32
            })
            .collect();
        counting_sort(&mut faces, mesh.faces.len());
        let barycentric = (0..count)
            .map(|_| {
                let s = rng.random::<f64>().sqrt();
                let r2 = rng.random::<f64>();
                [1.0 - s, s * (1.0 - r2), s * r2]
            })
            .collect();
        Ok(Self { faces, barycentric })
    }

    /// Samples from explicit (face, barycentric) pairs, e.g. to evaluate a loss at chosen points.
    pub fn from_parts(faces: Vec<u32>, barycentric: Vec<[f64; 3]>) -> Result<Self> {
        if faces.len() != barycentric.len() {
            return Err(LossError::SamplePartsLength { faces: faces.len(), weights: barycentric.len() });
        }
        if faces.is_empty() {
            return Err(LossError::ZeroSamples(0));
        }
        if let Some(sample) = barycentric.iter().position(|w| !w.iter().all(|x| x.is_finite())) {
            return Err(LossError::NonFinitePoint {
                what: "barycentric weight",
                index: sample,
                value: barycentric[sample],
            });
        }
        Ok(Self { faces, barycentric })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.faces.len()
    }

    /// Whether there are no samples (never true for a value built by this type's constructors).
    pub fn is_empty(&self) -> bool {
        self.faces.is_empty()
    }

    /// The face of every sample.
    pub fn faces(&self) -> &[u32] {
        &self.faces
    }

    /// The barycentric weights of every sample.
    pub fn barycentric(&self) -> &[[f64; 3]] {
        &self.barycentric
    }

    /// Checks that every sample's face exists in `mesh`.
    pub fn check_mesh(&self, mesh: &TriMesh) -> Result<()> {
        let n_faces = mesh.faces.len();
        match self.faces.iter().position(|&f| f as usize >= n_faces) {
            Some(sample) => Err(LossError::SampleFaceOutOfRange { sample, face: self.faces[sample], n_faces }),
            None => Ok(()),
        }
    }

    /// The sample positions on `mesh` (its faces must include every sample's face).
    pub fn points(&self, mesh: &TriMesh) -> Result<Vec<DVec3>> {
        self.check_mesh(mesh)?;
        mesh.validate()?;
        Ok(self.points_valid(mesh))
    }

    /// [`SurfaceSamples::points`] for a valid mesh that has every sample's face.
    pub(crate) fn points_valid(&self, mesh: &TriMesh) -> Vec<DVec3> {
        self.faces
            .iter()
            .zip(&self.barycentric)
            .map(|(&f, w)| {
                let [a, b, c] = mesh.face_vertices(f as usize);
                a * w[0] + b * w[1] + c * w[2]
            })
            .collect()
    }

    /// Pushes per-sample gradients back to the vertices (the adjoint of [`SurfaceSamples::points`]).
    pub fn scatter(&self, mesh: &TriMesh, grad_points: &[DVec3]) -> Result<Vec<DVec3>> {
        self.check_mesh(mesh)?;
        let mut grad = vec![DVec3::ZERO; mesh.vertices.len()];
        for ((&f, w), &g) in self.faces.iter().zip(&self.barycentric).zip(grad_points) {
            let face = mesh.faces[f as usize];
            for k in 0..3 {
                grad[face[k] as usize] += g * w[k];
            }
        }
        Ok(grad)
    }
}

/// Sorts integer keys below `range` in O(n + range).
fn counting_sort(keys: &mut [u32], range: usize) {
    let mut counts = vec![0u32; range];
    for &k in keys.iter() {
        counts[k as usize] += 1;
    }
    let mut out = 0;
    for (k, &c) in counts.iter().enumerate() {
        keys[out..out + c as usize].fill(k as u32);
        out += c as usize;
    }
}
