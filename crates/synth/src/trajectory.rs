//! Camera trajectories as in the paper: a sweeping grid (lawn-mower) pattern of near-nadir keyframes,
//! `per_row` keyframes per row and `rows` rows, with a fixed overlap between consecutive keyframes of a
//! row and between neighbouring rows, and small seeded attitude and position noise.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_mesh::glam::{DMat3, DVec2, DVec3};
use terramesh_mesh::{Camera, Pose};

use crate::world::Rect;
use crate::{SynthError, Result};

/// Shape and noise of a sweep.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectorySpec {
    /// Keyframes per row (the paper: 10).
    pub per_row: usize,
    /// Rows (the paper: 20 keyframes per column).
    pub rows: usize,
    /// Fraction of the image footprint shared by consecutive keyframes of a row (the paper: 0.75).
    pub row_overlap: f64,
    /// Fraction of the footprint shared by the keyframes of neighbouring rows (the paper: 0.8).
    pub column_overlap: f64,
    /// Standard deviation of roll, pitch and yaw noise, degrees.
    pub attitude_noise_deg: f64,
    /// Standard deviation of horizontal position noise, metres.
    pub position_noise_m: f64,
    /// Standard deviation of altitude noise, metres.
    pub altitude_noise_m: f64,
}

impl TrajectorySpec {
    /// The paper's sweep: 10 keyframes per row, 20 rows, 75 % row and 80 % column overlap.
    pub fn paper() -> Self {
        Self {
            per_row: 10,
            rows: 20,
            row_overlap: 0.75,
            column_overlap: 0.8,
            attitude_noise_deg: 1.0,
            position_noise_m: 0.5,
            altitude_noise_m: 2.0,
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.per_row < 1 || self.rows < 1 || self.per_row * self.rows < 2 {
            return Err(SynthError::bad_parameter("trajectory", format!("{} x {}", self.per_row, self.rows), "needs at least two keyframes"));
        }
        for (name, v) in [("row_overlap", self.row_overlap), ("column_overlap", self.column_overlap)] {
            if !(0.0..0.99).contains(&v) {
                return Err(SynthError::bad_parameter(name, v, "overlap must be in [0, 0.99)"));
            }
        }
        for (name, v) in [
            ("attitude_noise_deg", self.attitude_noise_deg),
            ("position_noise_m", self.position_noise_m),
            ("altitude_noise_m", self.altitude_noise_m),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(SynthError::bad_parameter(name, v, "noise must be finite and >= 0"));
            }
        }
        if self.attitude_noise_deg > 10.0 {
            return Err(SynthError::bad_parameter("attitude_noise_deg", self.attitude_noise_deg, "near-nadir views need <= 10 degrees"));
        }
        Ok(())
    }
}

/// One keyframe of a sweep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keyframe {
    /// Position in flight order (its frame id is `NNNN` of this).
    pub index: usize,
    /// Row of the grid.
    pub row: usize,
    /// Column of the grid (west to east).
    pub col: usize,
    /// Nominal (noise-free) camera centre.
    pub nominal_centre: DVec3,
    /// The camera pose.
    pub world_from_camera: Pose,
}

/// A sweep of keyframes.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Keyframes in flight order.
    pub keyframes: Vec<Keyframe>,
    /// Distance between consecutive keyframes of a row, metres.
    pub row_step_m: f64,
    /// Distance between rows, metres.
    pub row_spacing_m: f64,
}

/// The nadir orientation: camera x = world east (+x), camera y = world south (-y), camera z = down.
pub fn nadir_rotation() -> DMat3 {
    DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z)
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; 1 - u keeps the logarithm finite.
    let u: f64 = rng.random();
    let v: f64 = rng.random();
    (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

impl Trajectory {
    /// A sweep centred on `centre` at `altitude_m` above z = 0: rows run west to east and east to west in
    /// turn, stepping north. Overlaps are measured on the footprint at `altitude_m` depth.
    pub fn sweep(spec: &TrajectorySpec, camera: &Camera, centre: DVec2, altitude_m: f64, seed: u64) -> Result<Self> {
        spec.validate()?;
        camera.validate().map_err(|e| SynthError::mesh("<camera>", e))?;
        if !(altitude_m > 0.0 && altitude_m.is_finite()) {
            return Err(SynthError::bad_parameter("altitude_m", altitude_m, "must be finite and > 0"));
        }
        let footprint = DVec2::new(camera.width as f64 / camera.fx, camera.height as f64 / camera.fy) * altitude_m;
        let row_step_m = (1.0 - spec.row_overlap) * footprint.x;
        let row_spacing_m = (1.0 - spec.column_overlap) * footprint.y;
        let origin = centre
            - DVec2::new((spec.per_row - 1) as f64 * row_step_m, (spec.rows - 1) as f64 * row_spacing_m) * 0.5;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sigma = spec.attitude_noise_deg.to_radians();
        let mut keyframes = Vec::with_capacity(spec.per_row * spec.rows);
        for row in 0..spec.rows {
            for k in 0..spec.per_row {
                let col = if row % 2 == 0 { k } else { spec.per_row - 1 - k };
                let nominal = origin + DVec2::new(col as f64 * row_step_m, row as f64 * row_spacing_m);
                let nominal_centre = DVec3::new(nominal.x, nominal.y, altitude_m);
                let omega = DVec3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * sigma;
                let jitter = DVec3::new(
                    gaussian(&mut rng) * spec.position_noise_m,
                    gaussian(&mut rng) * spec.position_noise_m,
                    gaussian(&mut rng) * spec.altitude_noise_m,
                );
                let noise = if omega.length() > 0.0 {
                    DMat3::from_axis_angle(omega.normalize(), omega.length())
                } else {
                    DMat3::IDENTITY
                };
                let world_from_camera = Pose::new(nadir_rotation() * noise, nominal_centre + jitter)
                    .map_err(|e| SynthError::mesh("<trajectory>", e))?;
                keyframes.push(Keyframe { index: keyframes.len(), row, col, nominal_centre, world_from_camera });
            }
        }
        Ok(Self { keyframes, row_step_m, row_spacing_m })
    }

    /// The `count` keyframes nearest to keyframe `index` by nominal position (ties by flight order):
    /// for an inner keyframe its four grid neighbours (left, right, previous and next row).
    pub fn neighbours(&self, index: usize, count: usize) -> Vec<usize> {
        let Some(me) = self.keyframes.get(index) else { return Vec::new() };
        let mut others: Vec<(f64, usize)> = self
            .keyframes
            .iter()
            .filter(|k| k.index != index)
            .map(|k| (k.nominal_centre.distance_squared(me.nominal_centre), k.index))
            .collect();
        others.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        others.into_iter().take(count).map(|(_, i)| i).collect()
    }

    /// Union of the keyframes' ground footprints on the plane z = `ground_z` (where their image corner
    /// rays meet it).
    pub fn ground_extent(&self, camera: &Camera, ground_z: f64) -> Result<Rect> {
        let mut r = Rect::EMPTY;
        for k in &self.keyframes {
            r = r.union(footprint(camera, &k.world_from_camera, ground_z, ground_z)?);
        }
        Ok(r)
    }
}

/// The ground rectangle a camera can see of a world whose surface lies between heights `z_lo` and
/// `z_hi`: the bounds of where its four image-corner rays cross both planes.
pub fn footprint(camera: &Camera, world_from_camera: &Pose, z_lo: f64, z_hi: f64) -> Result<Rect> {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let centre = world_from_camera.translation;
    let mut pts = Vec::with_capacity(8);
    for uv in [DVec2::ZERO, DVec2::new(w, 0.0), DVec2::new(0.0, h), DVec2::new(w, h)] {
        let dir = world_from_camera.transform_vector(camera.ray(uv));
        for z in [z_lo, z_hi] {
            let t = (z - centre.z) / dir.z;
            if !(dir.z < 0.0 && t > 0.0 && t.is_finite()) {
                return Err(SynthError::bad_parameter(
                    "camera pose",
                    format!("centre {centre}, corner ray {dir}"),
                    "every image corner ray must point down at the ground, from above it",
                ));
            }
            pts.push((centre + dir * t).truncate());
        }
    }
    Ok(Rect::around(pts))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera::new(2560.0, 2560.0, 256.0, 256.0, 512, 512).unwrap()
    }

    #[test]
    fn paper_sweep_has_the_stated_overlaps() {
        let spec = TrajectorySpec { attitude_noise_deg: 0.0, position_noise_m: 0.0, altitude_noise_m: 0.0, ..TrajectorySpec::paper() };
        let t = Trajectory::sweep(&spec, &camera(), DVec2::ZERO, 500.0, 1).unwrap();
        assert_eq!(t.keyframes.len(), 200);
        // Footprint 100 m: 25 m along rows, 20 m between rows.
        assert!((t.row_step_m - 25.0).abs() < 1e-9 && (t.row_spacing_m - 20.0).abs() < 1e-9);
        let a = footprint(&camera(), &t.keyframes[0].world_from_camera, 0.0, 0.0).unwrap();
        let b = footprint(&camera(), &t.keyframes[1].world_from_camera, 0.0, 0.0).unwrap();
        let shared = (a.max.x.min(b.max.x) - a.min.x.max(b.min.x)) / (a.max.x - a.min.x);
        assert!((shared - 0.75).abs() < 1e-9, "{shared}");
        // Boustrophedon order: row 1 flies back east to west.
        assert_eq!((t.keyframes[9].row, t.keyframes[9].col), (0, 9));
        assert_eq!((t.keyframes[10].row, t.keyframes[10].col), (1, 9));
        let c = footprint(&camera(), &t.keyframes[19].world_from_camera, 0.0, 0.0).unwrap();
        let shared = (a.max.y.min(c.max.y) - a.min.y.max(c.min.y)) / (a.max.y - a.min.y);
        assert!((shared - 0.8).abs() < 1e-9, "{shared}");
        // An inner keyframe's neighbours are left, right, previous-row and next-row.
        let inner = t.keyframes.iter().find(|k| k.row == 5 && k.col == 4).unwrap();
        let mut cells: Vec<(usize, usize)> = t.neighbours(inner.index, 4).iter().map(|&i| (t.keyframes[i].row, t.keyframes[i].col)).collect();
        cells.sort();
        assert_eq!(cells, vec![(4, 4), (5, 3), (5, 5), (6, 4)]);
        assert_eq!(t.neighbours(0, 4).len(), 4);
    }

    #[test]
    fn noise_is_seeded_and_small() {
        let spec = TrajectorySpec::paper();
        let a = Trajectory::sweep(&spec, &camera(), DVec2::ZERO, 500.0, 7).unwrap();
        let b = Trajectory::sweep(&spec, &camera(), DVec2::ZERO, 500.0, 7).unwrap();
        let c = Trajectory::sweep(&spec, &camera(), DVec2::ZERO, 500.0, 8).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        for k in &a.keyframes {
            let down = k.world_from_camera.transform_vector(DVec3::Z);
            let tilt = down.dot(-DVec3::Z).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(tilt < 6.0, "tilt {tilt} degrees");
        }
    }

    #[test]
    fn upward_rays_are_rejected() {
        let up = Pose::new(DMat3::IDENTITY, DVec3::new(0.0, 0.0, 100.0)).unwrap();
        assert!(matches!(footprint(&camera(), &up, 0.0, 10.0), Err(SynthError::BadParameter { .. })));
    }
}
