//! Images: `heatmap.png` (deviation colours with a legend: green ≤ threshold, yellow ≤ 2×,
//! red ≥ 4×) and a top-down plan PNG with element outlines, verdicts and clusters.

use crate::model::Model;
use crate::report::{PointResult, Report};

/// Image settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Longest image side, pixels.
    pub max_side_px: u32,
    /// Colour-scale threshold, metres.
    pub threshold_m: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            max_side_px: 1600,
            threshold_m: 0.010,
        }
    }
}

/// `heatmap.png`: PNG bytes.
pub fn heatmap_png(
    model: &Model,
    results: &[PointResult],
    report: &Report,
    opts: &RenderOptions,
) -> Vec<u8> {
    let _ = (model, results, report, opts);
    todo!()
}

/// The top-down plan: PNG bytes.
pub fn plan_png(
    model: &Model,
    results: &[PointResult],
    report: &Report,
    opts: &RenderOptions,
) -> Vec<u8> {
    let _ = (model, results, report, opts);
    todo!()
}
