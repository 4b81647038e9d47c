//! Scan simulator: sample a realistic terrestrial-scanner scan of a design model (sensor
//! stations, occlusion, range noise, density falling off with range and incidence) and
//! inject known defects, with the ground truth the accuracy tests compare against.

use crate::geom::{RayCast, V3};
use crate::model::Model;

/// A defect injected into the as-built surface.
#[derive(Debug, Clone, PartialEq)]
pub enum Defect {
    /// A flat-bottomed circular depression of `depth_m` over `area_m2`, centred at the point
    /// of the element's surface nearest `center`.
    Depression {
        element: String,
        center: V3,
        area_m2: f64,
        depth_m: f64,
    },
    /// The same shape raised by `height_m`.
    Bulge {
        element: String,
        center: V3,
        area_m2: f64,
        height_m: f64,
    },
    /// The element rotated by `angle_deg` about a horizontal axis through the bottom of its
    /// bounding box (its base), `axis` giving the horizontal rotation axis direction.
    Tilt {
        element: String,
        angle_deg: f64,
        axis: V3,
    },
    /// The element is absent from the as-built scene.
    Missing { element: String },
}

/// Simulator settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Scanner stations (world frame, metres).
    pub stations: Vec<V3>,
    /// Angular step between rays, degrees, horizontally and vertically.
    pub angular_step_deg: f64,
    /// Returns closer than this are dropped, metres.
    pub min_range_m: f64,
    /// Returns farther than this are dropped, metres.
    pub max_range_m: f64,
    /// 1-σ range noise, metres.
    pub noise_sigma_m: f64,
    /// Returns at grazing incidence above this angle are dropped, degrees.
    pub max_incidence_deg: f64,
    /// RNG seed (the simulator is deterministic for a seed).
    pub seed: u64,
}

/// What the simulator knows to be true.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Per element of the design model (same order): share of its design surface that is
    /// visible from at least one station within range, 0..1.
    pub coverage: Vec<f64>,
    /// The injected defects as realised.
    pub defects: Vec<DefectTruth>,
}

/// One realised defect.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectTruth {
    /// GlobalId of the element.
    pub element: String,
    /// Kind: `depression`, `bulge`, `tilt`, `missing`.
    pub kind: &'static str,
    /// Centroid of the affected surface, world frame.
    pub centroid: V3,
    /// Signed magnitude, metres (depth negative, bulge positive; tilt: displacement of the top).
    pub magnitude_m: f64,
    /// Affected area, m².
    pub area_m2: f64,
}

/// A simulated scan.
#[derive(Debug, Clone, PartialEq)]
pub struct SimScan {
    /// Points, world frame.
    pub points: Vec<V3>,
    /// Ground truth.
    pub truth: GroundTruth,
}

/// The as-built model: `design` with tilts applied and missing elements removed (surface
/// displacements are applied to the returns by [`simulate`]).
pub fn as_built(design: &Model, defects: &[Defect]) -> Model {
    let _ = (design, defects);
    todo!()
}

/// Simulates a scan. `scene` casts rays against the as-built model ([`as_built`]); `design`
/// is the model the ground-truth coverage is computed for.
pub fn simulate(
    design: &Model,
    scene: &dyn RayCast,
    cfg: &SimConfig,
    defects: &[Defect],
) -> SimScan {
    let _ = (design, scene, cfg, defects);
    todo!()
}
