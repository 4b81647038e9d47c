//! Per-element statistics, coverage, verdicts and anomaly clusters → `report.json`.
//!
//! [`build`] takes the per-point results of the distance stage and returns the [`Report`]:
//!
//! * **Seed fields** over the attributed points (every point when the model has no elements,
//!   i.e. change-detection mode): `compliant_pct` = share with `|signed| <= threshold`,
//!   `max_deviation_mm` / `mean_deviation_mm` of `|signed|`, `point_count`, `threshold_mm`.
//! * **Per element**: point count, mean / p95 / max of signed and absolute deviation (p95 exact,
//!   nearest rank, see [`stats`]), compliant % against the element's tolerance
//!   ([`Tolerances::for_class`]), coverage ([`coverage`]) and a verdict:
//!   `not_scanned` when no point is attributed; else `fail` when a reported anomaly cluster
//!   lies on it (its dominant element, or `cluster_min_points` of its points), however little
//!   of it was covered; else `not_scanned` when coverage < `min_coverage`; else `fail` when
//!   fewer than [`PASS_COMPLIANT_PCT`] % of its points are within tolerance (the same as "p95
//!   of |dev| > tolerance" for the nearest-rank p95); else `pass`. Single noisy
//!   points never fail an element: σ = 2 mm noise against a 5 mm column puts ~1.2 % of points
//!   over and still passes.
//! * **Clusters** ([`cluster`]): connected regions over tolerance with a density-independent
//!   area and centroid, largest area first.
//!
//! `report.json` is [`to_json`]: serde's field order, which is the declaration order here.
//!
//! Bad input (options, tolerances, out-of-range element or triangle indices, NaN, broken
//! meshes) is a [`ReportError`] from [`try_build`] naming what and where; [`build`] panics
//! with that message. [`try_build_with_coverage`] also returns the [`CoverageGrid`] (cells and
//! covered flags) for renderers.
//!
//! Cost: one parallel pass over the results (home cell, counts, candidates), coverage marked
//! once per home cell, one grouped copy of the signed values for exact per-element p95s, and
//! clustering of the candidates only. The `report_s` stage of `eds inspect scan --json`
//! times it (10 M points: docs/benchmarks.md, UC-1 unit).

pub mod cluster;
pub mod coverage;
mod error;
pub mod meta;
pub mod spacing;
pub mod stats;
#[cfg(test)]
mod tests;

pub use cluster::{MIN_CLUSTER_AREA_M2, MIN_CORE_SHARE};
pub use coverage::{CoverageCell, CoverageGrid, MAX_CELLS};
pub use error::ReportError;
pub use meta::{
    ControlPointResidual, IcpReport, Metadata, PointAccounting, RegistrationReport,
    TransformReport, Warning,
};

use crate::geom::V3;
use crate::model::Model;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU32, Ordering::Relaxed};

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

impl Tolerances {
    /// The tolerance for an IFC class, metres. A key matches the class itself and its
    /// `…StandardCase` / `…ElementedCase` subtypes, case-insensitively; the longest matching
    /// key wins (so an `IfcWallStandardCase` entry beats `IfcWall`); no match → `default_m`.
    /// Plain prefixes do not match: `IfcStair` is not `IfcStairFlight`.
    pub fn for_class(&self, class: &str) -> f64 {
        let class = class.to_ascii_lowercase();
        let mut best: Option<(usize, f64)> = None;
        for (k, &v) in &self.by_class {
            let key = k.to_ascii_lowercase();
            let hit = class == key
                || class
                    .strip_prefix(key.as_str())
                    .is_some_and(|rest| rest == "standardcase" || rest == "elementedcase");
            if hit && best.is_none_or(|(len, _)| key.len() > len) {
                best = Some((key.len(), v));
            }
        }
        best.map_or(self.default_m, |(_, v)| v)
    }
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
            coverage_cell_m: 0.02,
            coverage_radius_m: 0.01,
            cluster_link_m: 0.05,
            cluster_min_points: 20,
            min_coverage: 0.10,
        }
    }
}

/// `report.json`. The first five fields are the seed's and keep their meaning.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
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
    /// How the scan was registered (set by the pipeline after [`build`]).
    pub registration: Option<RegistrationReport>,
    /// Provenance (set by the pipeline after [`build`]).
    pub metadata: Option<Metadata>,
    /// Things the inspector must know to trust the figures (also printed on stderr by
    /// `eds inspect scan`); empty when there is nothing to say.
    pub warnings: Vec<Warning>,
    /// Where every scan point went (set by the pipeline).
    pub points: Option<PointAccounting>,
    /// Selected elements that could not be meshed and were not inspected (set by the
    /// pipeline), with the reason.
    pub not_meshed: Vec<crate::model::Unmeshed>,
    /// Coverage cell side used, mm: `[coverage] cell_mm`, or coarser when the model's
    /// surface would need more than [`MAX_CELLS`] cells (then also a warning).
    pub coverage_cell_mm: f64,
    /// Point spacing measured around the anomaly candidates, median, mm (`None` when no
    /// point exceeded its tolerance); cluster linking follows it (see [`cluster`]).
    pub point_spacing_mm: Option<f64>,
    /// Cluster link distance used, mm: `[clusters] link_mm`, or the larger spacing-based
    /// link where the scan is sparser (the largest used).
    pub cluster_link_mm: f64,
    /// Change detection against a baseline scan (set by the pipeline in baseline mode).
    pub baseline: Option<crate::baseline::BaselineReport>,
    /// Defects found by the perception step (depth and height maps through a detector),
    /// located in 3D; empty when `[inference] mode = "off"`.
    pub detections: Vec<Detected>,
    /// What the perception step did (backend, views and their poses, projection counts, maps
    /// written); `None` when it did not run.
    pub perception: Option<serde_json::Value>,
}

/// One detection of the perception step, located in the design frame (formats.md §14).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Detected {
    /// Class label (`surface_void`, `misalignment`, `rebar_exposure`, or what an HTTP backend
    /// returned), when the detector gave one.
    pub class: Option<String>,
    /// Detector confidence in [0, 1], when given.
    pub confidence: Option<f64>,
    /// The map the box is on: `depth` (a view's depth map) or `height` (the height map).
    pub map: String,
    /// The view (index into `perception.views`) for a depth-map detection.
    pub view: Option<usize>,
    /// Pixel box `[x, y, w, h]` on that map (x, y the top-left corner).
    pub pixel_box: [f64; 4],
    /// World (design-frame) position, metres; `None` when the box holds no valid depth
    /// (unlocated: never placed at a fallback depth).
    pub position: Option<V3>,
    /// How the position was found, as the perception step reports it (median depth and
    /// spread of the valid pixels in the box, their count).
    pub location: serde_json::Value,
    /// GlobalId of the nearest design element within the attribution distance.
    pub element: Option<String>,
    /// Distance from the position to that element's surface, mm.
    pub element_distance_mm: Option<f64>,
    /// Number (1-based, as on the images) of the deviation cluster that confirms the
    /// detection: the position lies within the cluster's box grown by the link distance.
    pub cluster: Option<usize>,
    /// The pose lookup of the view the box was found on (`kind`: `given`, `exact`,
    /// `interpolated`, `out_of_tolerance`, ...).
    pub pose: serde_json::Value,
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
    /// Scanned part of the design surface, m².
    pub covered_area_m2: f64,
    /// Reported anomaly clusters on this element.
    pub cluster_count: u64,
    /// `pass`, `fail`, `not_scanned`, or `missing` (set by the pipeline on line-of-sight
    /// evidence: see [`crate::visibility`]).
    pub verdict: &'static str,
    /// Share of the design surface the stations would have seen, percent (pipeline; for every
    /// element when the stations are known).
    pub expected_visible_pct: Option<f64>,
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
    /// Bounding-box extent of the cluster's reference surface points, metres.
    pub extent_m: V3,
    /// Low corner of that box, metres.
    pub bbox_min: V3,
    /// High corner of that box, metres.
    pub bbox_max: V3,
    /// Affected surface area, m².
    pub area_m2: f64,
    /// Median signed deviation, mm (the defect's depth or height).
    pub median_mm: f64,
    /// Signed deviation of largest magnitude, mm.
    pub peak_mm: f64,
}

/// An element passes only with at least this share of its points within tolerance, percent.
pub const PASS_COMPLIANT_PCT: f64 = 95.0;
/// A point covers surface only when `|signed|` is within this many tolerances (farther points
/// are clutter or gross defects, not evidence that the design surface was seen).
pub const COVERAGE_PLAUSIBLE_FACTOR: f64 = 10.0;

/// Builds the report from per-point results.
///
/// # Panics
/// On invalid input (see [`ReportError`]); [`try_build`] returns the error instead.
pub fn build(model: &Model, results: &[PointResult], opts: &ReportOptions) -> Report {
    match try_build(model, results, opts) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

/// [`build`], returning bad input as an error.
pub fn try_build(
    model: &Model,
    results: &[PointResult],
    opts: &ReportOptions,
) -> Result<Report, ReportError> {
    try_build_with_coverage(model, results, opts).map(|(r, _)| r)
}

/// [`try_build`], also returning the coverage grid (cells and their covered flags) for
/// renderers.
pub fn try_build_with_coverage(
    model: &Model,
    results: &[PointResult],
    opts: &ReportOptions,
) -> Result<(Report, CoverageGrid), ReportError> {
    error::check_options(opts)?;
    let grid = CoverageGrid::build(model, opts.coverage_cell_m, opts.coverage_radius_m)?;
    let report = try_build_on(model, results, opts, &grid)?;
    Ok((report, grid))
}

/// [`try_build`] on a coverage grid built once for `model` and `opts` (its covered flags are
/// cleared first): a mission reports every sweep against the same surfaces, and building the
/// grid is most of a small scan's report time.
pub fn try_build_on(
    model: &Model,
    results: &[PointResult],
    opts: &ReportOptions,
    grid: &CoverageGrid,
) -> Result<Report, ReportError> {
    error::check_options(opts)?;
    if grid.element_count() != model.elements.len() {
        return Err(ReportError::BadOption {
            name: "coverage grid",
            value: grid.element_count() as f64,
            expected: "a grid built for this model (one entry per element)",
        });
    }
    grid.reset();
    error::check_results(model, results)?;
    let ne = model.elements.len();
    let tol: Vec<f64> = model
        .elements
        .iter()
        .map(|e| opts.tolerances.for_class(&e.class))
        .collect();
    let ncell = grid.cells().len();
    let cell_all: Vec<AtomicU32> = (0..ncell).map(|_| AtomicU32::new(0)).collect();
    let cell_over: Vec<AtomicU32> = (0..ncell).map(|_| AtomicU32::new(0)).collect();

    // Pass 1, parallel: home cells, per-cell counts, candidates, group sizes.
    let homes: Vec<u32> = results
        .par_iter()
        .map(|r| {
            r.element
                .and_then(|e| grid.home_cell(e, r.triangle, r.surface))
                .unwrap_or(u32::MAX)
        })
        .collect();
    let plausible =
        |r: &PointResult, e: u32| r.signed_m.abs() <= COVERAGE_PLAUSIBLE_FACTOR * tol[e as usize];
    let cell_seen: Vec<AtomicU32> = (0..ncell).map(|_| AtomicU32::new(0)).collect();
    const CHUNK: usize = 1 << 14;
    let parts = results
        .par_chunks(CHUNK)
        .zip(homes.par_chunks(CHUNK))
        .map(|(chunk, hs)| {
            let mut n = vec![0u64; ne + 1];
            let mut cands = Vec::new();
            for (r, &h) in chunk.iter().zip(hs) {
                let a = r.signed_m.abs();
                let home = (h != u32::MAX).then_some(h);
                match r.element {
                    Some(e) => {
                        n[e as usize] += 1;
                        let t = tol[e as usize];
                        if let Some(h) = home {
                            cell_all[h as usize].fetch_add(1, Relaxed);
                            if a > t {
                                cell_over[h as usize].fetch_add(1, Relaxed);
                            }
                            if plausible(r, e) {
                                cell_seen[h as usize].fetch_add(1, Relaxed);
                            }
                        }
                        if a > t {
                            cands.push(cluster::Candidate::new(
                                r.point, r.surface, r.signed_m, r.element, home,
                            ));
                        }
                    }
                    None => {
                        n[ne] += 1;
                        if a > opts.threshold_m {
                            cands.push(cluster::Candidate::new(
                                r.point, r.surface, r.signed_m, None, None,
                            ));
                        }
                    }
                }
            }
            (n, cands)
        })
        .collect::<Vec<_>>();
    let mut group_n = vec![0u64; ne + 1];
    let mut cands = Vec::with_capacity(parts.iter().map(|p| p.1.len()).sum());
    for (n, c) in parts {
        group_n.iter_mut().zip(n).for_each(|(a, b)| *a += b);
        cands.extend(c);
    }

    // Coverage: the plausible surface points grouped by home cell, then marked cell by cell.
    let mut offsets = Vec::with_capacity(ncell + 1);
    offsets.push(0usize);
    for c in cell_seen {
        offsets.push(offsets.last().copied().unwrap_or(0) + c.into_inner() as usize);
    }
    let mut surfaces = vec![[0.0f64; 3]; offsets[ncell]];
    let mut fill = offsets.clone();
    for (r, &h) in results.iter().zip(&homes) {
        if h != u32::MAX && r.element.is_some_and(|e| plausible(r, e)) {
            surfaces[fill[h as usize]] = r.surface;
            fill[h as usize] += 1;
        }
    }
    drop(homes);
    grid.mark_grouped(&offsets, &surfaces);
    drop(surfaces);

    // Pass 2: signed values grouped by element (last group: unattributed), in input order.
    let mut start = Vec::with_capacity(ne + 2);
    start.push(0usize);
    for &n in &group_n {
        start.push(start.last().copied().unwrap_or(0) + n as usize);
    }
    let mut buf = vec![0.0f64; results.len()];
    let mut pos = start.clone();
    for r in results {
        let g = r.element.map_or(ne, |e| e as usize);
        buf[pos[g]] = r.signed_m;
        pos[g] += 1;
    }
    let mut slices: Vec<&mut [f64]> = Vec::with_capacity(ne + 1);
    let mut rest = buf.as_mut_slice();
    for &n in &group_n {
        let (a, b) = rest.split_at_mut(n as usize);
        slices.push(a);
        rest = b;
    }
    let group: Vec<stats::GroupStats> = slices
        .into_par_iter()
        .enumerate()
        .map(|(g, s)| {
            let t = tol.get(g).copied().unwrap_or(opts.threshold_m);
            stats::group_stats(s, t, opts.threshold_m)
        })
        .collect();

    // Clusters.
    let all: Vec<u32> = cell_all.into_iter().map(AtomicU32::into_inner).collect();
    let over: Vec<u32> = cell_over.into_iter().map(AtomicU32::into_inner).collect();
    let counts = cluster::CellCounts {
        all: &all,
        over: &over,
    };
    let at: Vec<V3> = cands.iter().map(|c| c.point).collect();
    let spacing = spacing::spacing_among(results, |r| r.point, &at);
    drop(at);
    let measured: Vec<f64> = spacing.iter().flatten().copied().collect();
    let point_spacing_mm = (!measured.is_empty()).then(|| {
        let mut m = measured.clone();
        stats::median(&mut m) * 1000.0
    });
    let cluster_link_mm = spacing
        .iter()
        .map(|&h| cluster::link_at(h, opts.cluster_link_m))
        .fold(opts.cluster_link_m, f64::max)
        * 1000.0;
    let found = cluster::find(
        model,
        grid,
        &counts,
        &cands,
        &spacing,
        opts.cluster_link_m,
        opts.cluster_min_points,
    );
    let mut cluster_count = vec![0u64; ne];
    for f in &found {
        let dominant = f.cluster.element.as_deref();
        for &(e, n) in &f.per_element {
            let el = &model.elements[e as usize];
            if n as usize >= opts.cluster_min_points || dominant == Some(el.global_id.as_str()) {
                cluster_count[e as usize] += 1;
            }
        }
    }

    // Per element.
    let mm = |m: f64| m * 1000.0;
    let pct = |k: u64, n: u64| {
        if n == 0 {
            0.0
        } else {
            100.0 * k as f64 / n as f64
        }
    };
    let (mut design_total, mut covered_total) = (0.0, 0.0);
    let mut elements = Vec::with_capacity(ne);
    for (i, e) in model.elements.iter().enumerate() {
        let s = &group[i];
        let design = e.area();
        let covered = grid.covered_area(i);
        design_total += design;
        covered_total += covered;
        let coverage = if design > 0.0 { covered / design } else { 0.0 };
        let compliant_pct = pct(s.within_tol, s.n);
        // A defect found on it fails an element however little of it was scanned (a sparse
        // scan covers few cells yet finds the defect).
        let verdict = if s.n == 0 || design <= 0.0 {
            "not_scanned"
        } else if cluster_count[i] > 0 {
            "fail"
        } else if coverage < opts.min_coverage {
            "not_scanned"
        } else if compliant_pct < PASS_COMPLIANT_PCT {
            "fail"
        } else {
            "pass"
        };
        let nf = s.n.max(1) as f64;
        elements.push(ElementReport {
            global_id: e.global_id.clone(),
            class: e.class.clone(),
            name: e.name.clone(),
            storey: e.storey.clone(),
            point_count: s.n,
            tolerance_mm: mm(tol[i]),
            signed_mm: Stats {
                mean: mm(s.sum_signed / nf),
                p95: mm(s.p95_signed),
                max: mm(s.peak_signed),
            },
            abs_mm: Stats {
                mean: mm(s.sum_abs / nf),
                p95: mm(s.p95_abs),
                max: mm(s.max_abs),
            },
            compliant_pct,
            coverage_pct: 100.0 * coverage,
            design_area_m2: design,
            covered_area_m2: covered,
            cluster_count: cluster_count[i],
            verdict,
            expected_visible_pct: None,
        });
    }

    // Seed fields.
    let seed: &[stats::GroupStats] = if ne == 0 { &group[ne..] } else { &group[..ne] };
    let n: u64 = seed.iter().map(|s| s.n).sum();
    let sum_abs: f64 = seed.iter().map(|s| s.sum_abs).sum();
    let max_abs = seed.iter().map(|s| s.max_abs).fold(0.0, f64::max);
    let within: u64 = seed.iter().map(|s| s.within_threshold).sum();
    let report = Report {
        compliant_pct: pct(within, n),
        max_deviation_mm: mm(max_abs),
        mean_deviation_mm: if n == 0 { 0.0 } else { mm(sum_abs / n as f64) },
        point_count: n,
        threshold_mm: mm(opts.threshold_m),
        coverage_pct: if design_total > 0.0 {
            100.0 * covered_total / design_total
        } else {
            0.0
        },
        elements,
        clusters: found.into_iter().map(|f| f.cluster).collect(),
        registration: None,
        metadata: None,
        warnings: coarsened_warning(grid, opts),
        points: None,
        not_meshed: Vec::new(),
        coverage_cell_mm: mm(grid.cell_m()),
        point_spacing_mm,
        cluster_link_mm,
        baseline: None,
        detections: Vec::new(),
        perception: None,
    };
    Ok(report)
}

/// The warning for cells coarser than asked ([`MAX_CELLS`]), if they are.
fn coarsened_warning(grid: &CoverageGrid, opts: &ReportOptions) -> Vec<Warning> {
    if grid.cell_m() <= opts.coverage_cell_m * (1.0 + 1e-9) {
        return Vec::new();
    }
    vec![Warning {
        code: "coverage_cells_coarsened",
        message: format!(
            "coverage cells are {:.0} mm, not the {:.0} mm asked ([coverage] cell_mm): the selection's surface needs more than {MAX_CELLS} cells; gaps smaller than a cell are not seen (inspect fewer storeys or elements at once for finer cells)",
            grid.cell_m() * 1000.0,
            opts.coverage_cell_m * 1000.0
        ),
    }]
}

/// `report.json`: pretty-printed, fields in declaration order.
pub fn to_json(report: &Report) -> String {
    // Serialising these plain structs cannot fail (non-finite floats become null).
    serde_json::to_string_pretty(report).unwrap_or_default()
}
