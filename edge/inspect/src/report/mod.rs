//! Per-element statistics, coverage, verdicts and anomaly clusters → `report.json`.

use crate::geom::V3;
use crate::model::Model;
use serde::Serialize;
use std::collections::BTreeMap;

/// One scan point after registration and distance computation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointResult {
    /// Point in the design frame.
    pub point: V3,
    /// Element it is attributed to (index into [`Model::elements`]); `None` = no design
    /// surface within the attribution distance (clutter, or baseline mode).
    pub element: Option<u32>,
    /// Triangle within the element's mesh (meaningless when `element` is `None`).
    pub triangle: u32,
    /// Closest reference surface point (design surface, or baseline point).
    pub surface: V3,
    /// Signed deviation, metres (`+` protrusion, `-` depression).
    pub signed_m: f64,
}

/// Tolerance per IFC class, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Tolerances {
    /// Used for classes not in `by_class`.
    pub default_m: f64,
    /// Class (case-insensitive, `IfcWall` covers `IfcWallStandardCase`) → tolerance.
    pub by_class: BTreeMap<String, f64>,
}

impl Default for Tolerances {
    fn default() -> Self {
        let mut by_class = BTreeMap::new();
        by_class.insert("IfcWall".to_string(), 0.010);
        by_class.insert("IfcSlab".to_string(), 0.010);
        by_class.insert("IfcColumn".to_string(), 0.005);
        Tolerances {
            default_m: 0.010,
            by_class,
        }
    }
}

/// Report settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Global threshold for the seed fields (`threshold_mm`, `compliant_pct`), metres.
    pub threshold_m: f64,
    /// Per-class tolerances for verdicts and clusters.
    pub tolerances: Tolerances,
    /// Coverage cell size on the design surface, metres.
    pub coverage_cell_m: f64,
    /// A point covers the cells within this distance of its closest surface point, metres.
    pub coverage_radius_m: f64,
    /// Points over tolerance closer than this are one cluster, metres.
    pub cluster_link_m: f64,
    /// Clusters with fewer points are dropped as noise.
    pub cluster_min_points: usize,
    /// An element needs this share of its surface covered for a pass/fail verdict (else
    /// `not_scanned`), 0..1.
    pub min_coverage: f64,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            threshold_m: 0.010,
            tolerances: Tolerances::default(),
            coverage_cell_m: 0.05,
            coverage_radius_m: 0.05,
            cluster_link_m: 0.05,
            cluster_min_points: 20,
            min_coverage: 0.10,
        }
    }
}

/// `report.json`. The first five fields are the seed's and keep their meaning.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    /// Share of attributed points within `threshold_mm`, percent.
    pub compliant_pct: f64,
    /// Largest absolute deviation, mm.
    pub max_deviation_mm: f64,
    /// Mean absolute deviation, mm.
    pub mean_deviation_mm: f64,
    /// Points compared.
    pub point_count: u64,
    /// The global threshold, mm.
    pub threshold_mm: f64,
    /// Share of the selected design surface scanned, percent.
    pub coverage_pct: f64,
    /// Per element, in model order.
    pub elements: Vec<ElementReport>,
    /// Anomaly clusters, largest area first.
    pub clusters: Vec<Cluster>,
}

/// One element's result.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ElementReport {
    /// IFC GlobalId.
    pub global_id: String,
    /// IFC class.
    pub class: String,
    /// Name.
    pub name: String,
    /// Storey.
    pub storey: Option<String>,
    /// Points attributed.
    pub point_count: u64,
    /// Tolerance applied, mm.
    pub tolerance_mm: f64,
    /// Mean / p95 / max of the signed deviation, mm.
    pub signed_mm: Stats,
    /// Mean / p95 / max of the absolute deviation, mm.
    pub abs_mm: Stats,
    /// Share of points within tolerance, percent.
    pub compliant_pct: f64,
    /// Share of the design surface scanned, percent.
    pub coverage_pct: f64,
    /// Design surface area, m².
    pub design_area_m2: f64,
    /// `pass`, `fail` or `not_scanned`.
    pub verdict: &'static str,
}

/// Summary statistics, mm.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Default)]
pub struct Stats {
    /// Mean.
    pub mean: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Maximum (for signed: the value of largest magnitude, with its sign).
    pub max: f64,
}

/// A connected region of points over their element's tolerance.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Cluster {
    /// Element GlobalId (the one most of its points belong to), if any.
    pub element: Option<String>,
    /// Points in the cluster.
    pub point_count: u64,
    /// Centroid of the affected design surface, metres.
    pub centroid: V3,
    /// Bounding-box extent, metres.
    pub extent_m: V3,
    /// Affected surface area, m².
    pub area_m2: f64,
    /// Median signed deviation, mm (the defect's depth or height).
    pub median_mm: f64,
    /// Signed deviation of largest magnitude, mm.
    pub peak_mm: f64,
}

/// Builds the report from per-point results.
pub fn build(model: &Model, results: &[PointResult], opts: &ReportOptions) -> Report {
    let _ = (model, results, opts);
    todo!()
}
