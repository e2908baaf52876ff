//! Rigid poses, named `a_from_b`: `world_from_camera * point_in_camera = point_in_world`.

use glam::{DMat3, DMat4, DVec3, DVec4};

use crate::{MeshError, Result};

/// A rigid transform p_a = R p_b + t, stored as a rotation matrix and a translation.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    /// Rotation part R (orthonormal, det +1).
    pub rotation: DMat3,
    /// Translation part t (metres): the origin of frame b expressed in frame a.
    pub translation: DVec3,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Self = Self { rotation: DMat3::IDENTITY, translation: DVec3::ZERO };

    /// A pose from a rotation (checked to be a rotation within 1e-6) and a translation.
    pub fn new(rotation: DMat3, translation: DVec3) -> Result<Self> {
        let err = (rotation.transpose() * rotation - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let det = rotation.determinant();
        // Written so that NaN entries fail the check.
        let is_rotation = err < 1e-6 && (det - 1.0).abs() < 1e-6;
        if !is_rotation || !translation.is_finite() {
            return Err(MeshError::NotARotation(err.max((det - 1.0).abs())));
        }
        Ok(Self { rotation, translation })
    }

    /// A pose from a homogeneous 4 x 4 matrix (column-major glam matrix).
    pub fn from_matrix(m: DMat4) -> Result<Self> {
        let rotation = DMat3::from_cols(m.x_axis.truncate(), m.y_axis.truncate(), m.z_axis.truncate());
        Self::new(rotation, m.w_axis.truncate())
    }

    /// The homogeneous 4 x 4 matrix.
    pub fn to_matrix(&self) -> DMat4 {
        DMat4::from_cols(
            self.rotation.x_axis.extend(0.0),
            self.rotation.y_axis.extend(0.0),
            self.rotation.z_axis.extend(0.0),
            DVec4::new(self.translation.x, self.translation.y, self.translation.z, 1.0),
        )
    }

    /// `self * other`: with `self = a_from_b` and `other = b_from_c` this is `a_from_c`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose { rotation: self.rotation * other.rotation, translation: self.rotation * other.translation + self.translation }
    }

    /// The inverse transform (`b_from_a` for `a_from_b`).
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose { rotation: rt, translation: -(rt * self.translation) }
    }

    /// Maps a point of frame b into frame a.
    #[inline]
    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Maps a direction (no translation).
    #[inline]
    pub fn transform_vector(&self, v: DVec3) -> DVec3 {
        self.rotation * v
    }

    /// Maps many points.
    pub fn transform_points(&self, points: &[DVec3]) -> Vec<DVec3> {
        points.iter().map(|&p| self.transform_point(p)).collect()
    }
}

impl std::ops::Mul for Pose {
    type Output = Pose;
    fn mul(self, rhs: Pose) -> Pose {
        self.compose(&rhs)
    }
}
