//! Registration of a scan into the design frame: a control-point / fiducial file (≥ 3 pairs,
//! Kabsch or Umeyama with scale) with per-pair residuals, then ICP point-to-plane
//! refinement against a [`SurfaceQuery`].

use crate::geom::{SurfaceQuery, V3};
use std::fmt;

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

/// Parses a control-point file (see docs/formats.md).
pub fn parse_control_points(text: &str, file: &str) -> Result<Vec<ControlPair>, RegisterError> {
    let _ = (text, file);
    todo!()
}

/// Least-squares fit of scan → design from ≥ 3 non-collinear pairs (Kabsch; Umeyama with
/// `with_scale`).
pub fn fit_control_points(pairs: &[ControlPair], with_scale: bool) -> Result<Fit, RegisterError> {
    let _ = (pairs, with_scale);
    todo!()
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
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            max_iterations: 30,
            max_correspondence_m: 0.05,
            convergence_m: 1e-5,
            max_points: 50_000,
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
    /// RMS point-to-plane distance of the inliers before, metres.
    pub rms_before_m: f64,
    /// RMS point-to-plane distance of the inliers after, metres.
    pub rms_after_m: f64,
    /// Share of the used points that had a correspondence at the end.
    pub inlier_fraction: f64,
    /// True when the update fell below `convergence_m`.
    pub converged: bool,
}

/// Refines `init` by point-to-plane ICP of `points` (scan frame) against `target`.
pub fn icp_point_to_plane(
    points: &[V3],
    target: &dyn SurfaceQuery,
    init: &Transform,
    opts: &IcpOptions,
) -> Result<IcpResult, RegisterError> {
    let _ = (points, target, init, opts);
    todo!()
}
