//! Registration of a scan into the design frame: a control-point / fiducial file (≥ 3 pairs,
//! Kabsch or Umeyama with scale) with per-pair residuals, then ICP point-to-plane
//! refinement against a [`SurfaceQuery`](crate::geom::SurfaceQuery), and the refusal policy ([`check_residual`]).
//!
//! | file | what |
//! |---|---|
//! | `parse.rs` | the control-point file format and [`parse_control_points`] |
//! | `fit.rs` | [`fit_control_points`]: Kabsch / Umeyama by SVD, residuals |
//! | `icp.rs` | [`icp_point_to_plane`]: linearised point-to-plane ICP, robust weights, degeneracy |
//! | `check.rs` | [`check_residual`], [`IcpResult::require_well_constrained`] |
//! | `transform.rs` | [`Transform`] algebra: compose, inverse, angle, translation norm |
//!
//! Error codes ([`RegisterError::code`]): `wrong_field_count`, `empty_name`, `not_a_number`,
//! `non_finite`, `duplicate_name`, `too_few_control_points`, `degenerate_control_points`,
//! `residual_exceeded`, `invalid_bound`, `mismatched_pairs`, `invalid_options`,
//! `invalid_transform`, `no_points`, `no_overlap`, `degenerate_geometry`.

use crate::geom::V3;
use std::fmt;

mod check;
mod fit;
mod icp;
mod parse;
#[cfg(test)]
mod tests;
mod transform;

pub use check::check_residual;
pub use fit::{fit_control_points, fit_with, COLLINEAR_RATIO};
pub use icp::{icp_point_to_plane, MAX_CONDITION};
pub use parse::{parse_control_points, MIN_CONTROL_POINTS};

/// One control point measured in the scan and known in the design.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlPair {
    /// Marker name.
    pub name: String,
    /// Position in the scan frame.
    pub scan: V3,
    /// Position in the design frame.
    pub design: V3,
}

/// A similarity transform `x ↦ scale · R x + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Rotation matrix, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation, metres.
    pub translation: V3,
    /// Scale (1 for a rigid transform).
    pub scale: f64,
}

impl Transform {
    /// The identity.
    pub fn identity() -> Self {
        Transform {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            scale: 1.0,
        }
    }
    /// Applies the transform to a point.
    pub fn apply(&self, p: V3) -> V3 {
        let r = &self.rotation;
        let mut o = [0.0; 3];
        for (i, row) in r.iter().enumerate() {
            o[i] =
                self.scale * (row[0] * p[0] + row[1] * p[1] + row[2] * p[2]) + self.translation[i];
        }
        o
    }
}

/// What went wrong registering.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisterError {
    /// Machine-readable code, e.g. `too_few_control_points`, `residual_exceeded`.
    pub code: &'static str,
    /// Human-readable message naming the file / line / marker.
    pub message: String,
}

impl fmt::Display for RegisterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for RegisterError {}

/// Result of a control-point fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// Scan → design.
    pub transform: Transform,
    /// Residual per pair, metres, in input order.
    pub residuals_m: Vec<f64>,
    /// RMS residual, metres.
    pub rms_m: f64,
    /// Largest residual, metres.
    pub max_m: f64,
}

/// How ICP weights its residuals (robustness to clutter, defects and stray points).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Robust {
    /// Every correspondence counts fully (plain least squares).
    None,
    /// Each iteration drops the worst `fraction` of the correspondences by |residual|
    /// (0.1 = worst 10 %).
    Trim {
        /// Share dropped, in `[0, 0.9)`.
        fraction: f64,
    },
    /// Huber weight: 1 up to `k_m`, then `k_m / |r|`.
    Huber {
        /// Threshold, metres.
        k_m: f64,
    },
    /// Tukey biweight `(1 − (r/c)²)²`, 0 beyond `c_m`.
    Tukey {
        /// Cut-off, metres.
        c_m: f64,
    },
}

impl Default for Robust {
    fn default() -> Self {
        Robust::Trim { fraction: 0.1 }
    }
}

/// ICP settings.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpOptions {
    /// Iteration limit.
    pub max_iterations: usize,
    /// Pairs farther apart than this are ignored, metres.
    pub max_correspondence_m: f64,
    /// Stop when the update moves points less than this, metres.
    pub convergence_m: f64,
    /// Use at most this many scan points (evenly strided).
    pub max_points: usize,
    /// Residual weighting (default: trim the worst 10 %).
    pub robust: Robust,
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            max_iterations: 30,
            max_correspondence_m: 0.05,
            convergence_m: 1e-5,
            max_points: 50_000,
            robust: Robust::default(),
        }
    }
}

/// Result of ICP.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// Scan → design, including the initial transform.
    pub transform: Transform,
    /// Iterations run.
    pub iterations: usize,
    /// RMS point-to-plane distance of the inliers before, metres. Inliers are the sampled
    /// points with a correspondence within `max_correspondence_m` that the robust rule keeps
    /// (weight > 0: not trimmed, not beyond the Tukey cut-off).
    pub rms_before_m: f64,
    /// RMS point-to-plane distance of the inliers after, metres.
    pub rms_after_m: f64,
    /// Share of the used points that were inliers at the end.
    pub inlier_fraction: f64,
    /// True when the update fell below `convergence_m`.
    pub converged: bool,
    /// True when the scene left some direction unconstrained at the end (one plane, parallel
    /// walls, a corridor): that part of the transform is the initial one, not a measurement.
    /// See [`IcpResult::require_well_constrained`].
    pub degenerate: bool,
    /// Condition number of the (lever-arm scaled, unit-free) 6×6 normal matrix at the end;
    /// `degenerate` is set when it exceeds [`MAX_CONDITION`].
    pub condition_number: f64,
    /// How many of the 6 degrees of freedom were unconstrained (0 when not degenerate).
    pub unconstrained_dofs: usize,
    /// Scan points used (after the strided subsample).
    pub points_used: usize,
}
