//! One inspection end to end: design model (or baseline scan) + scan file → registration →
//! per-point deviation → report, `points.json` and images, each stage timed.
//!
//! The caller (the `eds inspect scan` command) turns its TOML into an [`InspectConfig`] and
//! supplies the timestamp; this module reads the files the configuration names and writes the
//! outputs into [`OutputConfig::dir`] (each written to a temporary name and renamed, so a
//! crash never leaves a half-written report beside a previous good one).

use crate::baseline::{self, BaselineIndex, BaselineOptions, Detection};
use crate::distance::DesignIndex;
use crate::geom::{SurfaceQuery, V3};
use crate::model::{Filter, Model, Unmeshed};
use crate::register::{self, ControlPair, IcpOptions, Transform};
use crate::render::{self, RenderOptions};
use crate::report::{
    self, IcpReport, Metadata, PointAccounting, PointResult, RegistrationReport, Report,
    ReportOptions, TransformReport, Warning,
};
use crate::{frame, ifc, scan, visibility};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What the scan is compared against.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// The IFC design (`ifc_path`): exact point-to-mesh distance.
    Ifc,
    /// A previous scan: change detection (the IFC, when given, only attributes points to
    /// elements). ICP (when on) registers the scan to the baseline, and the comparison is
    /// refused when the alignment residual exceeds `max_residual_m` (see [`baseline`]).
    Baseline {
        /// The baseline scan file.
        path: PathBuf,
        /// Neighbour search and sign settings.
        options: BaselineOptions,
    },
}

/// Registration settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RegistrationConfig {
    /// Control-point / fiducial file (scan ↔ design pairs); `None` = the scan is already in
    /// the design frame.
    pub control_points: Option<PathBuf>,
    /// Estimate a scale too (Umeyama) instead of a rigid fit (Kabsch).
    pub with_scale: bool,
    /// Refine by ICP point-to-plane against the reference: the design in IFC mode, the
    /// baseline cloud (PCA normals) in baseline mode.
    pub icp: bool,
    /// ICP settings.
    pub icp_options: IcpOptions,
    /// Refuse to report deviations when the registration residual (control-point RMS, or
    /// ICP RMS after refinement; in baseline mode also the alignment residual
    /// `1.4826 × median |d|` of the comparison) exceeds this, metres.
    pub max_residual_m: f64,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        RegistrationConfig {
            control_points: None,
            with_scale: false,
            icp: false,
            icp_options: IcpOptions::default(),
            max_residual_m: 0.002,
        }
    }
}

/// Which outputs to write, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputConfig {
    /// Output directory (created).
    pub dir: PathBuf,
    /// Write `heatmap.png`.
    pub heatmap: bool,
    /// Write `plan.png`.
    pub plan: bool,
    /// Write `points.json` with at most this many points (0 = do not write it).
    pub points_json_max: usize,
    /// Write `points.json` in the seed's shape (`scan_points: [{x, y, z, deviation_mm}]`,
    /// `detections: [{x, y, z}]`) instead of the compact one.
    pub seed_points: bool,
    /// Image settings.
    pub render: RenderOptions,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            dir: PathBuf::from("out"),
            heatmap: true,
            plan: true,
            points_json_max: 200_000,
            seed_points: false,
            render: RenderOptions::default(),
        }
    }
}

/// A whole inspection.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectConfig {
    /// Design model; required in IFC mode.
    pub ifc_path: Option<PathBuf>,
    /// How the design is meshed (chord tolerance of curved profiles).
    pub ifc_options: ifc::LoadOptions,
    /// The scan to inspect.
    pub scan_path: PathBuf,
    /// Reference mode.
    pub reference: Reference,
    /// Part of the model to inspect.
    pub filter: Filter,
    /// Registration.
    pub registration: RegistrationConfig,
    /// Statistics, tolerances, coverage and clusters.
    pub report: ReportOptions,
    /// Points farther than this from every design surface are clutter (not attributed), metres.
    pub attribution_max_m: f64,
    /// Outputs.
    pub output: OutputConfig,
    /// Sensor serial number for the metadata.
    pub sensor_serial: String,
    /// Timestamp for the metadata (RFC 3339), supplied by the caller.
    pub timestamp: String,
    /// Software version for the metadata.
    pub software_version: String,
    /// Scanner stations in the design frame; empty = the ones the scan file's header records
    /// (moved by the registration). Used to tell a missing element from an unscanned one.
    pub stations: Vec<V3>,
    /// The scanner's range, metres (for what the stations could have seen).
    pub max_range_m: f64,
}

/// Why an inspection did not produce a report.
#[derive(Debug)]
pub enum InspectError {
    /// An input could not be read or parsed (names the file and position).
    Input(String),
    /// The registration residual is over the bound: no deviations are reported.
    RegistrationRefused(String),
    /// The scan is not in the design's frame or unit (see [`crate::frame`]): no deviations
    /// are reported; the message names the likely cause.
    FrameMismatch(String),
    /// Writing an output failed.
    Output(String),
    /// The perception step (depth/height maps through a detector) failed: backend
    /// unavailable, endpoint unreachable or a malformed answer (names the backend).
    Inference(String),
}

impl InspectError {
    /// Machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            InspectError::Input(_) => "bad_input",
            InspectError::RegistrationRefused(_) => "registration_refused",
            InspectError::FrameMismatch(_) => "frame_mismatch",
            InspectError::Output(_) => "output_failed",
            InspectError::Inference(_) => "inference_failed",
        }
    }
}

impl fmt::Display for InspectError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InspectError::Input(m) | InspectError::Output(m) => write!(f, "{m}"),
            InspectError::Inference(m) => write!(f, "inference: {m}"),
            InspectError::RegistrationRefused(m) => write!(f, "registration refused: {m}"),
            InspectError::FrameMismatch(m) => {
                write!(f, "the scan is not in the design's frame or unit: {m}")
            }
        }
    }
}

impl std::error::Error for InspectError {}

/// Seconds spent per stage.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Timings {
    /// IFC parse + meshing.
    pub load_model_s: f64,
    /// Scan file read (and baseline read).
    pub read_scan_s: f64,
    /// BVH / k-d tree build.
    pub index_s: f64,
    /// Control-point fit + ICP + applying the transform.
    pub registration_s: f64,
    /// Per-point deviation.
    pub deviation_s: f64,
    /// Statistics, coverage, clusters.
    pub report_s: f64,
    /// Perception: projection to maps, inference, unprojection (0 when off).
    pub perception_s: f64,
    /// PNGs and JSON files.
    pub write_s: f64,
    /// Everything.
    pub total_s: f64,
}

/// A finished inspection.
#[derive(Debug)]
pub struct Outcome {
    /// The report as written to `report.json`.
    pub report: Report,
    /// Files written, in order.
    pub written: Vec<PathBuf>,
    /// Stage timings.
    pub timings: Timings,
    /// Points read from the scan.
    pub scan_points: u64,
    /// Points with no design surface within the attribution distance.
    pub unattributed: u64,
    /// Points nearest an element outside the filter's selection (not reported).
    pub outside_selection: u64,
    /// Elements inspected.
    pub elements: usize,
    /// Triangles indexed.
    pub triangles: usize,
}

/// Reads a whole scan file's coordinates.
pub fn read_points(path: &Path) -> Result<Vec<V3>, InspectError> {
    read_scan(path).map(|s| s.points)
}

/// A whole scan file in memory.
#[derive(Debug, Clone, Default)]
pub struct ScanData {
    /// Coordinates of the finite points, in file order.
    pub points: Vec<V3>,
    /// Scanner stations the header records.
    pub stations: Vec<V3>,
    /// What the reader counted (points dropped by reason).
    pub stats: scan::ScanStats,
}

/// Reads a whole scan file: its coordinates, the scanner stations its header records and the
/// reader's counts.
pub fn read_scan(path: &Path) -> Result<ScanData, InspectError> {
    let mut reader = scan::open(path).map_err(|e| InspectError::Input(e.to_string()))?;
    let stations = reader.header().stations.clone();
    let mut out: Vec<V3> = Vec::with_capacity(
        reader
            .header()
            .declared_points
            .unwrap_or(0)
            .min(200_000_000) as usize,
    );
    let mut chunk = Vec::with_capacity(65_536);
    loop {
        chunk.clear();
        let n = reader
            .next_chunk(&mut chunk, 65_536)
            .map_err(|e| InspectError::Input(e.to_string()))?;
        if n == 0 {
            break;
        }
        out.extend(chunk.iter().map(|p| [p.x, p.y, p.z]));
    }
    Ok(ScanData {
        points: out,
        stations,
        stats: reader.stats(),
    })
}

pub use crate::visibility::expected_visibility;

/// BLAKE3 of a file, lowercase hex.
pub fn file_blake3(path: &Path) -> Result<String, InspectError> {
    let f = std::fs::File::open(path)
        .map_err(|e| InspectError::Input(format!("{}: {e}", path.display())))?;
    let mut h = blake3::Hasher::new();
    h.update_reader(f)
        .map_err(|e| InspectError::Input(format!("{}: {e}", path.display())))?;
    Ok(h.finalize().to_hex().to_string())
}

/// The whole design model and the part of it under inspection. Points are attributed against
/// the whole model (so a scanned ceiling of the storey above is not read as a deviation of
/// the wall below it); only the selected elements are reported.
#[derive(Debug)]
pub struct Design {
    /// Every element of the file.
    pub full: Model,
    /// The elements the filter selects, in file order.
    pub selected: Model,
    /// For each element of `full`, its index in `selected`.
    pub to_selected: Vec<Option<u32>>,
    /// For each element of `selected`, its index in `full`.
    pub to_full: Vec<usize>,
}

/// Loads the design and applies the filter; an empty selection is an error naming what exists.
pub fn load_design(path: &Path, filter: &Filter) -> Result<Design, InspectError> {
    load_design_with(path, filter, &ifc::LoadOptions::default())
}

/// [`load_design`] with meshing options.
pub fn load_design_with(
    path: &Path,
    filter: &Filter,
    opts: &ifc::LoadOptions,
) -> Result<Design, InspectError> {
    let full = ifc::load_with(path, opts).map_err(|e| InspectError::Input(e.to_string()))?;
    let selected = load_model_from(full.clone(), path, filter)?;
    let mut to_selected = vec![None; full.elements.len()];
    let mut to_full = Vec::with_capacity(selected.elements.len());
    for (i, e) in full.elements.iter().enumerate() {
        if filter.accepts(e) {
            to_selected[i] = Some(to_full.len() as u32);
            to_full.push(i);
        }
    }
    Ok(Design {
        full,
        selected,
        to_selected,
        to_full,
    })
}

/// Loads and filters the design model; an empty selection is an error naming what exists.
pub fn load_model(path: &Path, filter: &Filter) -> Result<Model, InspectError> {
    let model = ifc::load(path).map_err(|e| InspectError::Input(e.to_string()))?;
    load_model_from(model, path, filter)
}

fn load_model_from(mut model: Model, path: &Path, filter: &Filter) -> Result<Model, InspectError> {
    let all_storeys: Vec<String> = {
        let mut s: Vec<String> = model
            .elements
            .iter()
            .filter_map(|e| e.storey.clone())
            .collect();
        s.sort();
        s.dedup();
        s
    };
    model.retain(filter);
    if model.elements.is_empty() {
        let unmeshed = if model.unmeshed.is_empty() {
            String::new()
        } else {
            format!("; {}", not_meshed_summary(&model.unmeshed))
        };
        return Err(InspectError::Input(format!(
            "{}: the filter (storeys {:?}, classes {:?}, global_ids {:?}) selects no element with geometry; storeys in the file: {:?}{unmeshed}",
            path.display(),
            filter.storeys,
            filter.classes,
            filter.global_ids,
            all_storeys
        )));
    }
    Ok(model)
}

/// "N elements could not be meshed: class GlobalId (#id): reason; …" (the first five).
pub fn not_meshed_summary(list: &[Unmeshed]) -> String {
    let mut s = format!(
        "{} element{} with a body could not be meshed and {} not inspected: ",
        list.len(),
        if list.len() == 1 { "" } else { "s" },
        if list.len() == 1 { "is" } else { "are" }
    );
    for (i, e) in list.iter().take(5).enumerate() {
        if i > 0 {
            s.push_str("; ");
        }
        s.push_str(&format!(
            "{} {} (#{}): {}",
            e.class, e.global_id, e.express_id, e.reason
        ));
    }
    if list.len() > 5 {
        s.push_str(&format!(
            "; and {} more (report.json not_meshed)",
            list.len() - 5
        ));
    }
    s
}

/// Runs one inspection.
/// The perception step, supplied by the caller (the `eds` command builds it from
/// `[camera]` and `[inference]` with `eds-perceive`): depth and height maps from the
/// registered scan, a detector, detections unprojected to the design frame. The pipeline then
/// attributes each located detection to the nearest design element and to a confirming
/// deviation cluster, and writes the maps it returns beside the report.
pub trait Perception: Sync {
    /// Runs on the registered scan. An `Err` stops the inspection (exit 2, nothing written).
    fn perceive(&self, input: &PerceptionInput<'_>) -> Result<PerceptionOutput, String>;
}

/// What the perception step is given.
#[derive(Debug)]
pub struct PerceptionInput<'a> {
    /// Every finite scan point, registered (design frame), clutter included.
    pub points: &'a [V3],
    /// Per-point results (attribution to the selected elements, deviation).
    pub results: &'a [PointResult],
    /// The selected design elements (empty in baseline mode without a model).
    pub model: &'a Model,
    /// Scanner stations, design frame.
    pub stations: &'a [V3],
}

/// What the perception step returns.
#[derive(Debug, Default)]
pub struct PerceptionOutput {
    /// Detections with their positions; `element`, `element_distance_mm` and `cluster` are
    /// filled in by the pipeline.
    pub detections: Vec<report::Detected>,
    /// `report.json`'s `perception` block.
    pub summary: serde_json::Value,
    /// Files to write into the output directory (maps as PNG), name and bytes.
    pub files: Vec<(String, Vec<u8>)>,
    /// Warnings for the report and stderr (code, message).
    pub warnings: Vec<(&'static str, String)>,
}

/// [`run_with`] without a perception step.
pub fn run(cfg: &InspectConfig) -> Result<Outcome, InspectError> {
    run_with(cfg, None)
}

/// The reference of an inspection, loaded and indexed once ([`prepare`]): `eds inspect scan`
/// uses it for one scan, a mission (`eds mission run`) for every sweep of the route.
#[derive(Debug)]
pub struct Prepared {
    /// The design model and the selection (required in IFC mode).
    pub design: Option<Design>,
    /// The whole model's triangles, indexed.
    pub design_index: Option<DesignIndex>,
    /// The baseline cloud, indexed (baseline mode).
    pub baseline_index: Option<BaselineIndex>,
    /// The selection's coverage cells, built once ([`prepare_coverage`]) for reports of many
    /// scans; `None`: each report builds its own.
    pub coverage: Option<std::sync::Mutex<report::CoverageGrid>>,
}

/// Builds the coverage grid of the selection once, for a [`Prepared`] reference that will
/// inspect many scans (a mission's sweeps).
pub fn prepare_coverage(cfg: &InspectConfig, prepared: &mut Prepared) -> Result<(), InspectError> {
    if let Some(d) = &prepared.design {
        let grid = report::CoverageGrid::build(
            &d.selected,
            cfg.report.coverage_cell_m,
            cfg.report.coverage_radius_m,
        )
        .map_err(|e| InspectError::Input(e.to_string()))?;
        prepared.coverage = Some(std::sync::Mutex::new(grid));
    }
    Ok(())
}

/// Loads and indexes what `cfg` compares scans against: the IFC design (parse, mesh, filter,
/// BVH) and, in baseline mode, the baseline cloud. Records `load_model_s` and `index_s`.
pub fn prepare(cfg: &InspectConfig, timings: &mut Timings) -> Result<Prepared, InspectError> {
    let t = Instant::now();
    let design = match (&cfg.reference, &cfg.ifc_path) {
        (_, Some(p)) => Some(load_design_with(p, &cfg.filter, &cfg.ifc_options)?),
        (Reference::Ifc, None) => {
            return Err(InspectError::Input(
                "ifc_path is required when reference mode is \"ifc\"".into(),
            ))
        }
        (Reference::Baseline { .. }, None) => None,
    };
    timings.load_model_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let design_index = design.as_ref().map(|d| DesignIndex::build(&d.full));
    let baseline_index = match &cfg.reference {
        Reference::Baseline { options, path } => {
            let b = read_points(path)?;
            if b.is_empty() {
                return Err(InspectError::Input(format!(
                    "{}: the baseline scan holds no point",
                    path.display()
                )));
            }
            Some(
                BaselineIndex::try_build(&b, options.clone())
                    .map_err(|e| InspectError::Input(format!("{}: {e}", path.display())))?,
            )
        }
        Reference::Ifc => None,
    };
    timings.index_s = t.elapsed().as_secs_f64();
    Ok(Prepared {
        design,
        design_index,
        baseline_index,
        coverage: None,
    })
}

/// Which scan is inspected, for messages and the report's metadata.
#[derive(Debug, Clone)]
pub struct ScanLabel {
    /// Path or name shown in messages.
    pub path: PathBuf,
    /// BLAKE3 of the scan's bytes, lowercase hex.
    pub blake3: String,
}

/// One inspection's results before anything is written.
#[derive(Debug)]
pub struct Inspected {
    /// The report.
    pub report: Report,
    /// Per-point results (the selection's element indices).
    pub results: Vec<PointResult>,
    /// Maps and other files from the perception step, name and bytes.
    pub extra_files: Vec<(String, Vec<u8>)>,
    /// Points of the scan (finite).
    pub scan_points: u64,
    /// Points with no design surface within the attribution distance.
    pub unattributed: u64,
    /// Points nearest an element outside the selection.
    pub outside_selection: u64,
    /// The registration's transform (scan frame → design frame).
    pub transform: Transform,
}

/// One inspection end to end, with the perception step when given.
pub fn run_with(
    cfg: &InspectConfig,
    perception: Option<&dyn Perception>,
) -> Result<Outcome, InspectError> {
    let t_all = Instant::now();
    let mut timings = Timings::default();
    let prepared = prepare(cfg, &mut timings)?;

    let t = Instant::now();
    let scan = read_scan(&cfg.scan_path)?;
    let label = ScanLabel {
        path: cfg.scan_path.clone(),
        blake3: file_blake3(&cfg.scan_path)?,
    };
    timings.read_scan_s = t.elapsed().as_secs_f64();

    let ins = inspect(cfg, &prepared, scan, &label, perception, &mut timings)?;
    let empty = Model::default();
    let m = prepared.design.as_ref().map_or(&empty, |d| &d.selected);
    let t = Instant::now();
    let mut written = write_outputs(cfg, m, &ins.results, &ins.report)?;
    for (name, bytes) in &ins.extra_files {
        written.push(write_atomic(&cfg.output.dir, name, bytes)?);
    }
    timings.write_s = t.elapsed().as_secs_f64();
    timings.total_s = t_all.elapsed().as_secs_f64();

    Ok(Outcome {
        report: ins.report,
        written,
        timings,
        scan_points: ins.scan_points,
        unattributed: ins.unattributed,
        outside_selection: ins.outside_selection,
        elements: m.elements.len(),
        triangles: prepared
            .design_index
            .as_ref()
            .map_or(0, |d| d.triangle_count()),
    })
}

/// Inspects one scan already in memory against a [`Prepared`] reference: registration,
/// per-point deviation (or change detection), the report, visibility, perception. Writes
/// nothing. Records `registration_s`, `deviation_s`, `report_s` and `perception_s`.
pub fn inspect(
    cfg: &InspectConfig,
    prepared: &Prepared,
    scan: ScanData,
    label: &ScanLabel,
    perception: Option<&dyn Perception>,
    timings: &mut Timings,
) -> Result<Inspected, InspectError> {
    let ScanData {
        mut points,
        stations: header_stations,
        stats: scan_stats,
    } = scan;
    if points.is_empty() {
        return Err(InspectError::Input(format!(
            "{}: the scan holds no point with finite coordinates ({} NaN, {} infinite dropped)",
            label.path.display(),
            scan_stats.skipped_nan,
            scan_stats.skipped_infinite
        )));
    }
    let design = prepared.design.as_ref();
    let design_index = prepared.design_index.as_ref();
    let baseline_index = prepared.baseline_index.as_ref();
    let mut warnings = Vec::new();

    let t = Instant::now();
    let ifc_mode = cfg.reference == Reference::Ifc;
    // ICP registers to the reference: the baseline cloud in baseline mode, else the design.
    let target: Option<&dyn SurfaceQuery> = match baseline_index {
        Some(b) => Some(b),
        None => design_index.map(|d| d as &dyn SurfaceQuery),
    };
    let (registration, transform) = register_scan(
        cfg,
        &mut points,
        target,
        design.filter(|_| ifc_mode).map(|d| &d.full),
        &mut warnings,
    )?;
    let stations: Vec<V3> = if cfg.stations.is_empty() {
        header_stations
            .iter()
            .map(|s| transform.apply(*s))
            .collect()
    } else {
        cfg.stations.clone()
    };
    timings.registration_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let (mut results, mut detection) = match (&cfg.reference, baseline_index) {
        (Reference::Baseline { path, .. }, Some(b)) => {
            let (r, d) = compare_baseline(cfg, path, &points, design_index, b)?;
            (r, Some(d))
        }
        _ => (deviations(cfg, &points, design_index), None),
    };
    if let Some(d) = design {
        let near = results.iter().filter(|r| r.element.is_some()).count() as u64;
        let finding = frame::check_near_share(
            near,
            results.len() as u64,
            cfg.attribution_max_m,
            &points,
            &d.full,
        );
        note_finding(finding, ifc_mode, "few_points_near_design", &mut warnings)?;
    }
    // Baseline mode leaves out the points it could not compare (too few neighbours).
    let not_compared = (points.len() - results.len()) as u64;
    let mut outside_selection = 0u64;
    if let Some(d) = design {
        // Full-model element indices → the selection's; points on unselected elements drop out.
        for r in &mut results {
            if let Some(e) = r.element {
                r.element = d.to_selected[e as usize];
                if r.element.is_none() {
                    outside_selection += 1;
                    r.triangle = u32::MAX;
                }
            }
        }
        if outside_selection > 0 {
            if let Some((_, changed)) = detection.as_mut() {
                let mut kept = results.iter().map(|r| r.triangle != u32::MAX);
                changed.retain(|_| kept.next().unwrap_or(false));
            }
            results.retain(|r| r.triangle != u32::MAX);
        }
    }
    timings.deviation_s = t.elapsed().as_secs_f64();
    let unattributed = results.iter().filter(|r| r.element.is_none()).count() as u64;

    let t = Instant::now();
    let empty = Model::default();
    let m = design.map_or(&empty, |d| &d.selected);
    let mut report = match &prepared.coverage {
        Some(grid) => {
            let grid = grid.lock().unwrap_or_else(|e| e.into_inner());
            report::try_build_on(m, &results, &cfg.report, &grid)
                .map_err(|e| InspectError::Input(e.to_string()))?
        }
        None => report::build(m, &results, &cfg.report),
    };
    report.registration = registration;
    let dropped = scan_stats.skipped_nan + scan_stats.skipped_infinite;
    report.points = Some(PointAccounting {
        read: points.len() as u64 + dropped,
        dropped_nan: scan_stats.skipped_nan,
        dropped_infinite: scan_stats.skipped_infinite,
        not_compared,
        outside_selection,
        clutter: if design.is_some() { unattributed } else { 0 },
        compared: report.point_count,
    });
    if dropped > 0 {
        warnings.push(Warning {
            code: "points_dropped",
            message: format!(
                "{}: {dropped} of {} points dropped for a non-finite coordinate ({} NaN, {} infinite)",
                file_name(&label.path),
                points.len() as u64 + dropped,
                scan_stats.skipped_nan,
                scan_stats.skipped_infinite
            ),
        });
    }
    if let Some(d) = design.filter(|d| !d.selected.unmeshed.is_empty()) {
        report.not_meshed = d.selected.unmeshed.clone();
        warnings.push(Warning {
            code: "elements_not_meshed",
            message: not_meshed_summary(&d.selected.unmeshed),
        });
    }
    // The report's own (coverage cells) come last: the input's come first.
    warnings.append(&mut report.warnings);
    report.warnings = warnings;
    if let Some((det, changed)) = &detection {
        // Clusters of the points that changed beyond their level of detection only.
        report.clusters = baseline::changed_clusters(m, &results, changed, &cfg.report);
        report.baseline = Some(det.report(
            cfg.report.threshold_m,
            cfg.registration.max_residual_m,
            report.clusters.len(),
        ));
    }
    if let (Some(index), Some(d)) = (design_index, design) {
        visibility::mark_missing(
            &mut report,
            index,
            &d.full,
            &d.to_full,
            &points,
            &stations,
            cfg.max_range_m,
        );
    }
    report.metadata = Some(Metadata {
        timestamp: cfg.timestamp.clone(),
        sensor_serial: cfg.sensor_serial.clone(),
        ifc_file: cfg
            .ifc_path
            .as_ref()
            .map(|p| file_name(p))
            .unwrap_or_default(),
        ifc_blake3: design
            .map(|d| d.full.file_blake3.clone())
            .unwrap_or_default(),
        scan_file: file_name(&label.path),
        scan_blake3: label.blake3.clone(),
        software_version: cfg.software_version.clone(),
        mode: match cfg.reference {
            Reference::Ifc => "ifc".to_string(),
            Reference::Baseline { .. } => "baseline".to_string(),
        },
    });
    timings.report_s = t.elapsed().as_secs_f64();

    let mut extra_files = Vec::new();
    if let Some(p) = perception {
        let t = Instant::now();
        let out = p
            .perceive(&PerceptionInput {
                points: &points,
                results: &results,
                model: m,
                stations: &stations,
            })
            .map_err(InspectError::Inference)?;
        let nearest = |q: V3| -> Option<(String, f64)> {
            let (index, d) = (design_index?, design?);
            let c = index.closest(q, cfg.attribution_max_m)?;
            let e = d.to_selected[c.element as usize]?;
            Some((m.elements[e as usize].global_id.clone(), c.signed_m.abs()))
        };
        report.detections = out
            .detections
            .into_iter()
            .map(|mut det| {
                if let Some(q) = det.position {
                    if let Some((gid, dist)) = nearest(q) {
                        det.element = Some(gid);
                        det.element_distance_mm = Some(round(dist * 1000.0, 10.0));
                    }
                    det.cluster = confirming_cluster(&report.clusters, q, report.cluster_link_mm);
                }
                det
            })
            .collect();
        report.perception = Some(out.summary);
        for (code, message) in out.warnings {
            report.warnings.push(Warning { code, message });
        }
        extra_files = out.files;
        timings.perception_s = t.elapsed().as_secs_f64();
    }

    Ok(Inspected {
        report,
        results,
        extra_files,
        scan_points: points.len() as u64,
        unattributed,
        outside_selection,
        transform,
    })
}

/// The 1-based number of the first cluster whose box, grown by the link distance, holds `q`.
fn confirming_cluster(clusters: &[report::Cluster], q: V3, link_mm: f64) -> Option<usize> {
    let grow = link_mm.max(0.0) / 1000.0;
    clusters
        .iter()
        .position(|c| (0..3).all(|k| q[k] >= c.bbox_min[k] - grow && q[k] <= c.bbox_max[k] + grow))
        .map(|i| i + 1)
}

/// Control-point fit, optional ICP against `target` (the design or the baseline), the
/// residual bound; transforms `points` in place.
fn register_scan(
    cfg: &InspectConfig,
    points: &mut [V3],
    target: Option<&dyn SurfaceQuery>,
    check_against: Option<&Model>,
    warnings: &mut Vec<Warning>,
) -> Result<(Option<RegistrationReport>, Transform), InspectError> {
    let rc = &cfg.registration;
    // What a refused baseline registration should tell the user to do.
    let hint = match (&cfg.reference, &rc.control_points) {
        (Reference::Baseline { .. }, None) => {
            "; the scan and the baseline are probably not in one frame: give control points \
             ([registration] control_points, ≥ 3 markers measured in both) for a first \
             alignment that ICP can refine"
        }
        (Reference::Baseline { .. }, Some(_)) => {
            "; the control points leave the scan too far from the baseline for ICP: check \
             them (a swapped or mismeasured marker) or raise [registration] icp_max_iterations"
        }
        (Reference::Ifc, _) => "",
    };
    let mut transform = Transform::identity();
    let mut rep: Option<RegistrationReport> = None;
    if let Some(path) = &rc.control_points {
        let text = std::fs::read_to_string(path)
            .map_err(|e| InspectError::Input(format!("{}: {e}", path.display())))?;
        let pairs: Vec<ControlPair> =
            register::parse_control_points(&text, &path.display().to_string())
                .map_err(|e| InspectError::Input(e.to_string()))?;
        let fit = register::fit_control_points(&pairs, rc.with_scale)
            .map_err(|e| InspectError::Input(e.to_string()))?;
        let r = RegistrationReport {
            method: if rc.with_scale { "umeyama" } else { "kabsch" }.to_string(),
            control_points: pairs
                .iter()
                .zip(&fit.residuals_m)
                .map(|(p, r)| report::ControlPointResidual {
                    name: p.name.clone(),
                    residual_mm: r * 1000.0,
                })
                .collect(),
            rms_mm: fit.rms_m * 1000.0,
            max_mm: fit.max_m * 1000.0,
            icp: None,
            bound_mm: rc.max_residual_m * 1000.0,
            accepted: fit.rms_m <= rc.max_residual_m,
            transform: None,
        };
        if let Err(e) = register::check_residual(&fit, &pairs, rc.max_residual_m) {
            return Err(InspectError::RegistrationRefused(format!(
                "{}: {e}",
                path.display()
            )));
        }
        transform = fit.transform;
        rep = Some(r);
    }
    if let Some(model) = check_against {
        // Before ICP, which would only fail to converge on a scan in the wrong unit.
        let moved: Vec<V3> = if transform == Transform::identity() {
            Vec::new()
        } else {
            points
                .iter()
                .step_by(points.len().div_ceil(20_000).max(1))
                .map(|p| transform.apply(*p))
                .collect()
        };
        let sample = if moved.is_empty() { &*points } else { &moved };
        note_finding(
            frame::check_bounds(sample, model),
            true,
            "scan_outside_model",
            warnings,
        )?;
    }
    if rc.icp {
        let Some(target) = target else {
            return Err(InspectError::Input(
                "registration.icp needs the design model (ifc_path) or a baseline scan".into(),
            ));
        };
        let icp = register::icp_point_to_plane(points, target, &transform, &rc.icp_options)
            .map_err(|e| InspectError::RegistrationRefused(format!("{e}{hint}")))?;
        let icp_rep = IcpReport {
            iterations: icp.iterations as u32,
            rms_before_mm: icp.rms_before_m * 1000.0,
            rms_after_mm: icp.rms_after_m * 1000.0,
            inlier_pct: icp.inlier_fraction * 100.0,
            converged: icp.converged,
        };
        transform = icp.transform;
        let r = rep.get_or_insert_with(|| RegistrationReport {
            method: "icp".to_string(),
            control_points: Vec::new(),
            rms_mm: icp.rms_after_m * 1000.0,
            max_mm: icp.rms_after_m * 1000.0,
            icp: None,
            bound_mm: rc.max_residual_m * 1000.0,
            accepted: true,
            transform: None,
        });
        r.icp = Some(icp_rep);
        if !icp.converged {
            r.accepted = false;
            return Err(InspectError::RegistrationRefused(format!(
                "ICP did not converge in {} iterations (RMS {:.2} mm){hint}",
                icp.iterations,
                icp.rms_after_m * 1000.0
            )));
        }
    }
    if transform != Transform::identity() {
        points.par_iter_mut().for_each(|p| *p = transform.apply(*p));
    }
    if let Some(r) = rep.as_mut() {
        r.transform = Some(TransformReport {
            rotation: transform.rotation,
            translation: transform.translation,
            scale: transform.scale,
        });
    }
    Ok((rep, transform))
}

/// A frame check's finding: a refusal (when `refuse`, else downgraded to a warning) or a
/// warning with `code`.
fn note_finding(
    finding: Option<frame::Finding>,
    refuse: bool,
    code: &'static str,
    warnings: &mut Vec<Warning>,
) -> Result<(), InspectError> {
    match finding {
        Some(frame::Finding::Refuse(m)) if refuse => Err(InspectError::FrameMismatch(m)),
        Some(frame::Finding::Refuse(message) | frame::Finding::Warn(message)) => {
            warnings.push(Warning { code, message });
            Ok(())
        }
        None => Ok(()),
    }
}

/// Per-point deviation against the design (IFC mode).
fn deviations(
    cfg: &InspectConfig,
    points: &[V3],
    design: Option<&DesignIndex>,
) -> Vec<PointResult> {
    let closest = design
        .map(|d| d.closest_many(points, cfg.attribution_max_m))
        .unwrap_or_default();
    points
        .par_iter()
        .zip(closest.par_iter())
        .map(|(p, c)| match c {
            Some(c) => PointResult {
                point: *p,
                element: Some(c.element),
                triangle: c.triangle,
                surface: c.point,
                signed_m: c.signed_m,
            },
            None => PointResult {
                point: *p,
                element: None,
                triangle: 0,
                surface: *p,
                signed_m: 0.0,
            },
        })
        .collect()
}

/// A baseline comparison and, for each compared point (in report order), whether it changed.
type Compared = (Detection, Vec<bool>);

/// Baseline mode: change detection at every scan point ([`baseline::detect`]), the alignment
/// check (refused when the scan and the baseline are not in one frame), and the compared
/// points as report input with, for each, whether it changed.
fn compare_baseline(
    cfg: &InspectConfig,
    path: &Path,
    points: &[V3],
    design: Option<&DesignIndex>,
    b: &BaselineIndex,
) -> Result<(Vec<PointResult>, Compared), InspectError> {
    let det = baseline::detect(b, points)
        .map_err(|e| InspectError::Input(format!("baseline {}: {e}", path.display())))?;
    det.check_alignment(cfg.registration.max_residual_m)
        .map_err(|e| InspectError::RegistrationRefused(e.to_string()))?;
    let attributed = design.map(|d| d.closest_many(points, cfg.attribution_max_m));
    let (results, changed) =
        det.point_results(points, attributed.as_deref(), cfg.report.threshold_m);
    Ok((results, (det, changed)))
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Writes `bytes` to `dir/name` through a temporary file and a rename.
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<PathBuf, InspectError> {
    let path = dir.join(name);
    let tmp = dir.join(format!(".{name}.tmp"));
    let err = |e: std::io::Error| InspectError::Output(format!("{}: {e}", path.display()));
    let mut f = std::fs::File::create(&tmp).map_err(err)?;
    f.write_all(bytes).map_err(err)?;
    f.sync_all().map_err(err)?;
    std::fs::rename(&tmp, &path).map_err(err)?;
    Ok(path)
}

#[derive(Serialize)]
struct PointsFile<'a> {
    /// Points in the scan.
    total: u64,
    /// Every `stride`-th point is listed.
    stride: u64,
    elements: Vec<&'a str>,
    /// `[x, y, z, deviation_mm, element index or -1]`, metres.
    points: Vec<(f64, f64, f64, f64, i64)>,
    /// The located detections (the seed's list, with class and confidence).
    detections: Vec<PointsDetection<'a>>,
}

/// A located detection in `points.json` (the seed's `{x, y, z}`, plus class and confidence).
#[derive(Serialize)]
struct PointsDetection<'a> {
    x: f64,
    y: f64,
    z: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    class: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    confidence: Option<f64>,
}

/// `points.json` in the seed's shape (`[output] points = "seed"`).
#[derive(Serialize)]
struct SeedPointsFile<'a> {
    scan_points: Vec<SeedPoint>,
    detections: Vec<PointsDetection<'a>>,
}

/// One scan point of the seed's `points.json`.
#[derive(Serialize)]
struct SeedPoint {
    x: f64,
    y: f64,
    z: f64,
    deviation_mm: f64,
}

fn points_detections(report: &Report) -> Vec<PointsDetection<'_>> {
    report
        .detections
        .iter()
        .filter_map(|d| {
            let p = d.position?;
            Some(PointsDetection {
                x: round(p[0], 1e4),
                y: round(p[1], 1e4),
                z: round(p[2], 1e4),
                class: d.class.as_deref(),
                confidence: d.confidence,
            })
        })
        .collect()
}

/// Writes `report.json`, `points.json` and the images `cfg.output` asks for into its directory
/// (each through a temporary file and a rename); returns the paths in order.
pub fn write_outputs(
    cfg: &InspectConfig,
    model: &Model,
    results: &[PointResult],
    report: &Report,
) -> Result<Vec<PathBuf>, InspectError> {
    let out = &cfg.output;
    std::fs::create_dir_all(&out.dir)
        .map_err(|e| InspectError::Output(format!("{}: {e}", out.dir.display())))?;
    let mut written = Vec::new();
    if out.points_json_max > 0 {
        let stride = results.len().div_ceil(out.points_json_max).max(1);
        let sampled = results.iter().step_by(stride);
        let json = if out.seed_points {
            serde_json::to_vec(&SeedPointsFile {
                scan_points: sampled
                    .map(|r| SeedPoint {
                        x: round(r.point[0], 1e4),
                        y: round(r.point[1], 1e4),
                        z: round(r.point[2], 1e4),
                        deviation_mm: round(r.signed_m * 1000.0, 100.0),
                    })
                    .collect(),
                detections: points_detections(report),
            })
        } else {
            serde_json::to_vec(&PointsFile {
                total: results.len() as u64,
                stride: stride as u64,
                elements: model
                    .elements
                    .iter()
                    .map(|e| e.global_id.as_str())
                    .collect(),
                points: sampled
                    .map(|r| {
                        (
                            round(r.point[0], 1e4),
                            round(r.point[1], 1e4),
                            round(r.point[2], 1e4),
                            round(r.signed_m * 1000.0, 100.0),
                            r.element.map_or(-1, i64::from),
                        )
                    })
                    .collect(),
                detections: points_detections(report),
            })
        }
        .map_err(|e| InspectError::Output(e.to_string()))?;
        written.push(write_atomic(&out.dir, "points.json", &json)?);
    }
    let mut render_opts = out.render.clone();
    render_opts.threshold_m = cfg.report.threshold_m;
    if out.heatmap {
        let png = render::heatmap_png(model, results, report, &render_opts);
        written.push(write_atomic(&out.dir, "heatmap.png", &png)?);
    }
    if out.plan && !model.elements.is_empty() {
        let png = render::plan_png(model, results, report, &render_opts);
        written.push(write_atomic(&out.dir, "plan.png", &png)?);
    }
    written.push(write_atomic(
        &out.dir,
        "report.json",
        report::to_json(report).as_bytes(),
    )?);
    Ok(written)
}

fn round(v: f64, k: f64) -> f64 {
    (v * k).round() / k
}
