//! Algebra on [`Transform`]: composition, inverse, size of a transform (rotation angle,
//! translation norm), construction from an axis and angle, and the nalgebra bridge the fits use.

use super::Transform;
use crate::geom::{norm, V3};
use nalgebra::{Matrix3, Vector3};

impl Transform {
    /// A rigid transform rotating by `angle_rad` about `axis` (any non-zero length; the zero
    /// vector means no rotation), then translating by `translation`.
    pub fn from_axis_angle(axis: V3, angle_rad: f64, translation: V3) -> Self {
        let n = norm(axis);
        let rotation = if n > 0.0 {
            rodrigues([
                axis[0] / n * angle_rad,
                axis[1] / n * angle_rad,
                axis[2] / n * angle_rad,
            ])
        } else {
            Transform::identity().rotation
        };
        Transform {
            rotation,
            translation,
            scale: 1.0,
        }
    }

    /// `self ∘ other`: the transform that applies `other` first, then `self`.
    pub fn compose(&self, other: &Transform) -> Transform {
        let ra = self.rotation_na();
        let rb = other.rotation_na();
        let tb = Vector3::from(other.translation);
        let t = self.scale * (ra * tb) + Vector3::from(self.translation);
        Transform {
            rotation: from_na(&(ra * rb)),
            translation: [t[0], t[1], t[2]],
            scale: self.scale * other.scale,
        }
    }

    /// The inverse transform (`x ↦ Rᵀ (x − t) / s`). The scale must be non-zero.
    pub fn inverse(&self) -> Transform {
        let rt = self.rotation_na().transpose();
        let t = -(rt * Vector3::from(self.translation)) / self.scale;
        Transform {
            rotation: from_na(&rt),
            translation: [t[0], t[1], t[2]],
            scale: 1.0 / self.scale,
        }
    }

    /// Rotates (and scales) a vector, without the translation.
    pub fn apply_vector(&self, v: V3) -> V3 {
        let r = self.rotation_na() * Vector3::from(v) * self.scale;
        [r[0], r[1], r[2]]
    }

    /// Angle of the rotation part, radians in `[0, π]`.
    pub fn rotation_angle_rad(&self) -> f64 {
        let r = &self.rotation;
        let c = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
        // Near 0 the arccos of the trace loses precision; the skew part is exact there.
        let s = 0.5 * norm([r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]]);
        s.atan2(c)
    }

    /// Angle of the rotation part, degrees in `[0, 180]`.
    pub fn rotation_angle_deg(&self) -> f64 {
        self.rotation_angle_rad().to_degrees()
    }

    /// Length of the translation, metres.
    pub fn translation_norm_m(&self) -> f64 {
        norm(self.translation)
    }

    /// Largest distance between `self.apply(p)` and `other.apply(p)` over the given points,
    /// metres (0 for no points). Compares two registrations where it matters: on the scan.
    pub fn max_displacement_m(&self, other: &Transform, points: &[V3]) -> f64 {
        points
            .iter()
            .map(|&p| norm(crate::geom::sub(self.apply(p), other.apply(p))))
            .fold(0.0, f64::max)
    }

    /// The rotation as an nalgebra matrix.
    pub(crate) fn rotation_na(&self) -> Matrix3<f64> {
        let r = &self.rotation;
        Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        )
    }
}

/// Row-major array from an nalgebra matrix.
pub(crate) fn from_na(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

/// The rotation matrix `exp([w]×)` of a rotation vector `w` (axis × angle, radians), by
/// Rodrigues' formula; exactly orthonormal up to rounding for any `w`.
pub(crate) fn rodrigues(w: V3) -> [[f64; 3]; 3] {
    let theta = norm(w);
    let k = Matrix3::new(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0);
    // sin θ / θ and (1 − cos θ) / θ², with their series near 0.
    let (a, b) = if theta < 1e-4 {
        let t2 = theta * theta;
        (1.0 - t2 / 6.0, 0.5 - t2 / 24.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / (theta * theta))
    };
    from_na(&(Matrix3::identity() + k * a + k * k * b))
}

/// The nearest rotation matrix (det +1) to `m`, by SVD: `U diag(1, 1, ±1) Vᵀ`.
pub(crate) fn orthonormalize(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Matrix3::identity();
    };
    let d = if (u * vt).determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt
}
