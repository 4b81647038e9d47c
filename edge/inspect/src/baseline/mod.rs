//! Change detection against a previous (baseline) scan: nearest neighbour through a `kiddo`
//! k-d tree, optionally signed along a normal fitted to the baseline's neighbourhood.

use crate::geom::V3;

/// How deviations against the baseline are measured.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineOptions {
    /// Fit a local plane to this many baseline neighbours and measure along its normal
    /// (signed); `None` = plain nearest-neighbour distance (unsigned).
    pub plane_fit_k: Option<usize>,
    /// Where the baseline sensor stood: plane normals are turned toward it, so `+` means the
    /// surface moved toward the sensor. `None` = toward the baseline's centroid's outside.
    pub viewpoint: Option<V3>,
}

impl Default for BaselineOptions {
    fn default() -> Self {
        BaselineOptions {
            plane_fit_k: Some(12),
            viewpoint: None,
        }
    }
}

/// Deviation of one point against the baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaselineHit {
    /// Index of the nearest baseline point.
    pub nearest: u32,
    /// Distance to it, metres.
    pub distance_m: f64,
    /// Signed deviation, metres (plane distance with plane fit, else `distance_m`).
    pub signed_m: f64,
}

/// k-d tree over the baseline points.
#[derive(Debug)]
pub struct BaselineIndex {}

impl BaselineIndex {
    /// Builds the tree.
    pub fn build(points: &[V3], opts: BaselineOptions) -> Self {
        let _ = (points, opts);
        todo!()
    }
    /// Deviation of one point.
    pub fn deviation(&self, p: V3) -> Option<BaselineHit> {
        let _ = p;
        todo!()
    }
    /// Deviations of many points, in parallel, same order.
    pub fn deviations(&self, points: &[V3]) -> Vec<Option<BaselineHit>> {
        let _ = points;
        todo!()
    }
}
