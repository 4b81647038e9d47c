//! `eds inspect scan` (scan vs IFC design or baseline scan → report.json, points.json,
//! heatmap.png, plan.png, optionally signed into the ledger) and `eds inspect simulate`
//! (a simulated terrestrial-scanner scan of an IFC model with injected defects).

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use serde::Deserialize;

use eds_edge::ledger::{Entry, Ledger, SOFTWARE_VERSION};
use eds_inspect::baseline::{BaselineOptions, M3c2Options, Method};
use eds_inspect::distance::DesignIndex;
use eds_inspect::model::Filter;
use eds_inspect::pipeline::{
    self, InspectConfig, InspectError, OutputConfig, Reference, RegistrationConfig,
};
use eds_inspect::register::IcpOptions;
use eds_inspect::render::{pct_1dp, RenderOptions};
use eds_inspect::report::{ReportOptions, Tolerances};
use eds_inspect::sim::{self, Defect, SimConfig};
use eds_proto::record::{DeviceId, RecordKind, ReferenceModel};
use eds_shared::keys;

use super::{EXIT_ERROR, EXIT_INVALID};

#[derive(Debug, Subcommand)]
pub enum InspectCommand {
    /// Compare a scan with the IFC design (or a baseline scan) and write report.json,
    /// points.json, heatmap.png and plan.png. Exit 0 every element passed (baseline mode:
    /// unchanged), 1 an element failed, a change was detected or registration was refused,
    /// 2 could not run.
    Scan(ScanArgs),
    /// Simulate a terrestrial-laser-scanner scan of an IFC model (stations, occlusion, range
    /// noise, density falloff) with injected defects; writes a binary PLY and the ground truth.
    Simulate(SimulateArgs),
}

#[derive(Debug, Args)]
pub struct ScanArgs {
    /// Inspection configuration (TOML; see docs/cli.md). Relative paths in it are relative to
    /// the file. `-c` is the seed's spelling.
    #[arg(short = 'c', long)]
    config: PathBuf,
    /// Output directory (overrides `[output] dir`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
    /// Sign the report into this ledger (needs --key and --device-id).
    #[arg(long)]
    ledger: Option<PathBuf>,
    /// Device secret key file.
    #[arg(long)]
    key: Option<PathBuf>,
    /// Device id.
    #[arg(long)]
    device_id: Option<String>,
}

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// IFC design model.
    #[arg(long)]
    ifc: PathBuf,
    /// PLY file to write (binary little-endian, double x y z).
    #[arg(long)]
    out: PathBuf,
    /// Ground truth JSON to write (coverage per element, realised defects).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Defects TOML (`[[defect]]` tables; see docs/cli.md).
    #[arg(long)]
    defects: Option<PathBuf>,
    /// Only this storey (name); repeatable.
    #[arg(long)]
    storey: Vec<String>,
    /// Scanner stations `x,y,z` (metres, design frame); repeatable. Default: a grid.
    #[arg(long, value_parser = parse_v3)]
    station: Vec<[f64; 3]>,
    /// Grid spacing of the default stations, metres.
    #[arg(long, default_value_t = 4.0)]
    station_spacing: f64,
    /// Angular step between rays, degrees.
    #[arg(long, default_value_t = 0.1)]
    step_deg: f64,
    /// Range noise, 1 σ, millimetres.
    #[arg(long, default_value_t = 2.0)]
    noise_mm: f64,
    /// Maximum range, metres.
    #[arg(long, default_value_t = 30.0)]
    max_range: f64,
    /// RNG seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

pub(super) fn parse_v3(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|e| format!("{s:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("{s:?}: expected three finite numbers x,y,z")),
    }
}

pub fn run(cmd: InspectCommand) -> Result<ExitCode> {
    match cmd {
        InspectCommand::Scan(a) => scan(a),
        InspectCommand::Simulate(a) => simulate(a),
    }
}

// ---------------------------------------------------------------- configuration file

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ConfigFile {
    ifc_path: Option<PathBuf>,
    scan_path: Option<PathBuf>,
    sensor_serial: Option<String>,
    /// Points farther than this from every design surface are clutter, mm.
    attribution_max_mm: Option<f64>,
    #[serde(default)]
    reference: ReferenceSection,
    #[serde(default)]
    model: ModelSection,
    #[serde(default)]
    filter: FilterSection,
    #[serde(default)]
    registration: RegistrationSection,
    /// Class → tolerance in mm; `default` for the rest.
    #[serde(default)]
    tolerances: BTreeMap<String, f64>,
    #[serde(default)]
    coverage: CoverageSection,
    #[serde(default)]
    clusters: ClusterSection,
    #[serde(default)]
    scan: ScanSection,
    #[serde(default)]
    camera: super::perception::CameraSection,
    #[serde(default)]
    inference: super::perception::InferenceSection,
    #[serde(default)]
    output: OutputSection,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ModelSection {
    /// Largest distance between a curved profile and its mesh, mm (default 0.5).
    chord_tolerance_mm: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ReferenceSection {
    /// `ifc` (default) or `baseline`.
    mode: Option<String>,
    baseline_path: Option<PathBuf>,
    /// `m3c2` (default), `plane_fit` or `nearest`.
    method: Option<String>,
    /// Neighbours of the plane fit (method `plane_fit`, and the baseline's normals as an ICP
    /// target); 0 = plain nearest neighbour (unsigned). Given without `method`, it selects
    /// the method it names, as before M3C2 was the default.
    plane_fit_k: Option<usize>,
    viewpoint: Option<[f64; 3]>,
    /// M3C2 scales; default from the measured point spacing.
    normal_radius_mm: Option<f64>,
    projection_radius_mm: Option<f64>,
    max_depth_mm: Option<f64>,
    /// Fewest points of each cloud in an M3C2 cylinder.
    min_cylinder_points: Option<usize>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct FilterSection {
    #[serde(default)]
    storeys: Vec<String>,
    #[serde(default)]
    classes: Vec<String>,
    #[serde(default)]
    global_ids: Vec<String>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RegistrationSection {
    control_points: Option<PathBuf>,
    with_scale: Option<bool>,
    icp: Option<bool>,
    max_residual_mm: Option<f64>,
    icp_max_iterations: Option<usize>,
    icp_max_correspondence_mm: Option<f64>,
    icp_max_points: Option<usize>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct CoverageSection {
    cell_mm: Option<f64>,
    radius_mm: Option<f64>,
    min_pct: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ClusterSection {
    link_mm: Option<f64>,
    min_points: Option<usize>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ScanSection {
    /// Scanner positions, design frame.
    stations: Option<Vec<[f64; 3]>>,
    max_range_m: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct OutputSection {
    dir: Option<PathBuf>,
    threshold_mm: Option<f64>,
    heatmap: Option<bool>,
    plan: Option<bool>,
    points_json_max: Option<usize>,
    /// `compact` (default) or `seed` (the seed's `scan_points` / `detections` shape).
    points_format: Option<String>,
    max_side_px: Option<u32>,
}

fn positive(v: Option<f64>, key: &str, file: &Path) -> Result<Option<f64>> {
    match v {
        Some(x) if !(x.is_finite() && x > 0.0) => {
            bail!("{}: {key} = {x}: must be a positive number", file.display())
        }
        v => Ok(v),
    }
}

/// An inspection configuration read: the pipeline's settings, notes for stderr, the
/// perception step (`None` with `[inference] mode = "off"`).
pub(super) type ReadConfig = (InspectConfig, Vec<String>, Option<eds_perceive::step::Step>);

/// Reads and checks an inspection configuration; relative paths are resolved against its folder.
fn read_config(path: &Path, out: Option<PathBuf>) -> Result<ReadConfig> {
    read_config_for(path, out, true)
}

/// [`read_config`]; `need_scan` false for a mission, whose sweeps come from its source.
pub(super) fn read_config_for(
    path: &Path,
    out: Option<PathBuf>,
    need_scan: bool,
) -> Result<ReadConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let f: ConfigFile = toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let mut notes = Vec::new();

    let scan_path = match (f.scan_path.as_deref(), need_scan) {
        (Some(p), true) => rel(p),
        (None, true) => bail!("{}: scan_path is missing", path.display()),
        (Some(_), false) => bail!(
            "{}: scan_path: a mission's sweeps come from its [source], not from the inspection configuration",
            path.display()
        ),
        (None, false) => PathBuf::new(),
    };
    if !need_scan && f.registration.control_points.is_some() {
        bail!("{}: [registration] control_points: each sweep of a mission carries its pose (refine it with icp = true)", path.display());
    }
    let ifc_path = f.ifc_path.as_deref().map(rel);
    let reference = match f.reference.mode.as_deref().unwrap_or("ifc") {
        "ifc" => {
            if ifc_path.is_none() {
                bail!(
                    "{}: ifc_path is missing (needed by reference mode \"ifc\")",
                    path.display()
                );
            }
            Reference::Ifc
        }
        "baseline" => {
            let b = f
                .reference
                .baseline_path
                .as_deref()
                .map(rel)
                .ok_or_else(|| {
                    anyhow!(
                        "{}: [reference] baseline_path is missing (mode = \"baseline\")",
                        path.display()
                    )
                })?;
            let r = &f.reference;
            if let Some(k @ (1 | 2)) = r.plane_fit_k {
                bail!("{}: [reference] plane_fit_k = {k}: a plane needs 3 or more neighbours (0 = unsigned)", path.display());
            }
            let method = match (r.method.as_deref(), r.plane_fit_k) {
                (Some("m3c2"), _) | (None, None) => Method::M3c2,
                (Some("plane_fit"), Some(0)) => bail!(
                    "{}: [reference] method = \"plane_fit\" needs plane_fit_k >= 3 (0 is method \"nearest\")",
                    path.display()
                ),
                (Some("plane_fit"), _) => Method::PlaneFit,
                (Some("nearest"), _) => Method::Nearest,
                (None, Some(k)) => {
                    let m = if k == 0 { Method::Nearest } else { Method::PlaneFit };
                    notes.push(format!(
                        "[reference] plane_fit_k = {k} without a method selects method {:?} (as before); the default method \"m3c2\" reads 0 on an unchanged surface whatever its roughness and has a level of detection",
                        m.name()
                    ));
                    m
                }
                (Some(other), _) => bail!(
                    "{}: [reference] method = {other:?}: expected \"m3c2\", \"plane_fit\" or \"nearest\"",
                    path.display()
                ),
            };
            let mm = |v: Option<f64>, key: &str| -> Result<Option<f64>> {
                Ok(positive(v, &format!("[reference] {key}"), path)?.map(|x| x / 1000.0))
            };
            let m3c2 = M3c2Options {
                normal_radius_m: mm(r.normal_radius_mm, "normal_radius_mm")?,
                projection_radius_m: mm(r.projection_radius_mm, "projection_radius_mm")?,
                max_depth_m: mm(r.max_depth_mm, "max_depth_mm")?,
                min_points: match r.min_cylinder_points {
                    Some(n) if n < 2 => bail!(
                        "{}: [reference] min_cylinder_points = {n}: a level of detection needs at least 2",
                        path.display()
                    ),
                    Some(n) => n,
                    None => M3c2Options::default().min_points,
                },
            };
            Reference::Baseline {
                path: b,
                options: BaselineOptions {
                    // The planes also serve as the ICP target's normals, so there always are
                    // some (method "nearest" does not read them).
                    plane_fit_k: Some(r.plane_fit_k.filter(|&k| k >= 3).unwrap_or(12)),
                    viewpoint: r.viewpoint,
                    method,
                    m3c2,
                },
            }
        }
        other => bail!(
            "{}: [reference] mode = {other:?}: expected \"ifc\" or \"baseline\"",
            path.display()
        ),
    };

    let mut tolerances = Tolerances::default();
    for (class, mm) in &f.tolerances {
        let mm = positive(Some(*mm), &format!("[tolerances] {class}"), path)?.unwrap_or(*mm);
        if class == "default" {
            tolerances.default_m = mm / 1000.0;
        } else if class.to_ascii_lowercase().starts_with("ifc") {
            tolerances.by_class.insert(class.clone(), mm / 1000.0);
        } else {
            bail!("{}: [tolerances] {class}: expected an IFC class (IfcWall, IfcColumn, ...) or \"default\"", path.display());
        }
    }
    let mut report = ReportOptions {
        tolerances,
        ..ReportOptions::default()
    };
    if let Some(t) = positive(f.output.threshold_mm, "[output] threshold_mm", path)? {
        report.threshold_m = t / 1000.0;
    }
    if let Some(c) = positive(f.coverage.cell_mm, "[coverage] cell_mm", path)? {
        report.coverage_cell_m = c / 1000.0;
    }
    if let Some(c) = positive(f.coverage.radius_mm, "[coverage] radius_mm", path)? {
        report.coverage_radius_m = c / 1000.0;
    }
    if let Some(p) = f.coverage.min_pct {
        if !(0.0..=100.0).contains(&p) {
            bail!(
                "{}: [coverage] min_pct = {p}: expected 0..100",
                path.display()
            );
        }
        report.min_coverage = p / 100.0;
    }
    if let Some(l) = positive(f.clusters.link_mm, "[clusters] link_mm", path)? {
        report.cluster_link_m = l / 1000.0;
    }
    if let Some(n) = f.clusters.min_points {
        report.cluster_min_points = n.max(1);
    }

    let mut registration = RegistrationConfig::default();
    registration.control_points = f.registration.control_points.as_deref().map(rel);
    registration.with_scale = f.registration.with_scale.unwrap_or(false);
    // ICP is on by default against a baseline: two scans are never in one frame by
    // themselves, unlike a scan already registered to the design by the scanner's software.
    registration.icp = f
        .registration
        .icp
        .unwrap_or(matches!(reference, Reference::Baseline { .. }));
    if let Some(r) = positive(
        f.registration.max_residual_mm,
        "[registration] max_residual_mm",
        path,
    )? {
        registration.max_residual_m = r / 1000.0;
    }
    let mut icp = IcpOptions::default();
    if let Some(n) = f.registration.icp_max_iterations {
        icp.max_iterations = n.max(1);
    }
    if let Some(c) = positive(
        f.registration.icp_max_correspondence_mm,
        "[registration] icp_max_correspondence_mm",
        path,
    )? {
        icp.max_correspondence_m = c / 1000.0;
    }
    if let Some(n) = f.registration.icp_max_points {
        icp.max_points = n.max(3);
    }
    registration.icp_options = icp;

    let mut output = OutputConfig {
        dir: out.unwrap_or_else(|| {
            f.output
                .dir
                .as_deref()
                .map(rel)
                .unwrap_or_else(|| base.join("out"))
        }),
        ..OutputConfig::default()
    };
    output.heatmap = f.output.heatmap.unwrap_or(true);
    output.plan = f.output.plan.unwrap_or(true);
    if let Some(n) = f.output.points_json_max {
        output.points_json_max = n;
    }
    output.render = RenderOptions {
        max_side_px: f.output.max_side_px.unwrap_or(1600).clamp(200, 8000),
        threshold_m: report.threshold_m,
    };

    output.seed_points = match f.output.points_format.as_deref().unwrap_or("compact") {
        "compact" => false,
        "seed" => true,
        other => bail!(
            "{}: [output] points_format = {other:?}: expected \"compact\" or \"seed\"",
            path.display()
        ),
    };
    let perception = super::perception::step(&f.camera, &f.inference, base, path)?;

    let attribution_max_m =
        positive(f.attribution_max_mm, "attribution_max_mm", path)?.unwrap_or(100.0) / 1000.0;
    let mut ifc_options = eds_inspect::ifc::LoadOptions::default();
    if let Some(t) = positive(
        f.model.chord_tolerance_mm,
        "[model] chord_tolerance_mm",
        path,
    )? {
        if !(0.001..=100.0).contains(&t) {
            bail!(
                "{}: [model] chord_tolerance_mm = {t}: expected 0.001..100",
                path.display()
            );
        }
        ifc_options.chord_tolerance_m = t / 1000.0;
    }
    let cfg = InspectConfig {
        ifc_path,
        ifc_options,
        scan_path,
        reference,
        filter: Filter {
            storeys: f.filter.storeys,
            classes: f.filter.classes,
            global_ids: f.filter.global_ids,
        },
        registration,
        report,
        attribution_max_m,
        output,
        sensor_serial: f.sensor_serial.or(f.camera.serial).unwrap_or_default(),
        timestamp: now_rfc3339(),
        software_version: SOFTWARE_VERSION.to_string(),
        stations: f.scan.stations.unwrap_or_default(),
        max_range_m: positive(f.scan.max_range_m, "[scan] max_range_m", path)?.unwrap_or(30.0),
    };
    Ok((cfg, notes, perception))
}

/// Current UTC time as RFC 3339 (seconds).
pub(super) fn now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil-from-days (Howard Hinnant), proleptic Gregorian.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

// ---------------------------------------------------------------- eds inspect scan

fn scan(a: ScanArgs) -> Result<ExitCode> {
    let signer = match (&a.ledger, &a.key, &a.device_id) {
        (None, None, None) => None,
        (Some(db), Some(key), Some(id)) => Some((
            db.clone(),
            keys::read_secret_key(key)?,
            DeviceId::new(id).with_context(|| format!("--device-id {id:?}"))?,
        )),
        _ => bail!("--ledger, --key and --device-id go together"),
    };
    let (cfg, notes, perception) = read_config(&a.config, a.out)?;
    for n in &notes {
        eprintln!("note: {n}");
    }
    let perception = perception.as_ref().map(|p| p as &dyn pipeline::Perception);
    let outcome = match pipeline::run_with(&cfg, perception) {
        Ok(o) => o,
        Err(e) => {
            if a.json {
                outln!(
                    "{}",
                    serde_json::json!({"ok": false, "code": e.code(), "error": e.to_string()})
                );
            } else {
                eprintln!("eds inspect scan: {e}");
            }
            // A refused registration is a verdict on the scan (1); anything else could not run (2).
            let code = match e {
                InspectError::RegistrationRefused(_) => EXIT_INVALID,
                _ => EXIT_ERROR,
            };
            return Ok(ExitCode::from(code));
        }
    };
    let r = &outcome.report;
    for w in &r.warnings {
        eprintln!("warning: {}", w.message);
    }
    // Baseline mode: a changed region fails the inspection as a failed element does.
    let changed = r.baseline.as_ref().is_some_and(|b| b.verdict == "changed");
    // An element that fails or is missing fails the inspection (exit 1).
    let failed: Vec<&str> = r
        .elements
        .iter()
        .filter(|e| matches!(e.verdict, "fail" | "missing"))
        .map(|e| e.global_id.as_str())
        .collect();
    let mut record = None;
    let mut flags = Vec::new();
    if let Some((db, key, device)) = signer {
        let (seq, f) = sign_report(&db, &key, device, &cfg, &outcome)?;
        record = Some(seq);
        flags = f;
    }
    if a.json {
        let v = serde_json::json!({
            "ok": true,
            "compliant_pct": r.compliant_pct,
            "coverage_pct": r.coverage_pct,
            "max_deviation_mm": r.max_deviation_mm,
            "mean_deviation_mm": r.mean_deviation_mm,
            "point_count": r.point_count,
            "scan_points": outcome.scan_points,
            "unattributed": outcome.unattributed,
            "outside_selection": outcome.outside_selection,
            "elements": outcome.elements,
            "failed": failed,
            "clusters": r.clusters.len(),
            "not_meshed": r.not_meshed.iter().map(|e| e.global_id.as_str()).collect::<Vec<_>>(),
            "warnings": r.warnings,
            "points": r.points,
            "baseline": r.baseline,
            "detections": r.detections,
            "timings": outcome.timings,
            "written": outcome.written,
            "ledger_sequence": record,
            "flag_sequences": flags,
        });
        outln!("{v}");
    } else {
        outln!(
            "inspected {} elements ({} triangles in the model) with {} scan points ({} on unselected elements, {} clutter) in {:.1} s",
            outcome.elements, outcome.triangles, outcome.scan_points, outcome.outside_selection, outcome.unattributed, outcome.timings.total_s
        );
        outln!(
            "compliant {} % within {} mm, coverage {} % (cells {:.0} mm), max {:.1} mm, mean {:.2} mm, {} anomaly clusters",
            pct_1dp(r.compliant_pct), r.threshold_mm, pct_1dp(r.coverage_pct), r.coverage_cell_mm, r.max_deviation_mm, r.mean_deviation_mm, r.clusters.len()
        );
        let counts = |v: &str| r.elements.iter().filter(|e| e.verdict == v).count();
        outln!(
            "verdicts: {} pass, {} fail, {} missing, {} not scanned, {} not meshed",
            counts("pass"),
            counts("fail"),
            counts("missing"),
            counts("not_scanned"),
            r.not_meshed.len()
        );
        for e in &r.not_meshed {
            outln!(
                "  NOT MESHED {} {} (#{}): {}",
                e.class,
                e.global_id,
                e.express_id,
                e.reason
            );
        }
        if let Some(b) = &r.baseline {
            outln!(
                "change detection ({}): {} — {} changed region(s), {} of {} compared points beyond both the level of detection and {} mm (LoD95 median {:.2} mm, p95 {:.2} mm; alignment residual {:.2} mm, bound {:.1} mm; {} points not compared)",
                b.method,
                b.verdict.to_uppercase(),
                b.changed_regions,
                b.changed_points,
                b.compared_points,
                r.threshold_mm,
                b.lod95_median_mm,
                b.lod95_p95_mm,
                b.registration_error_mm,
                b.registration_bound_mm,
                b.not_compared_points
            );
            for c in &r.clusters {
                outln!(
                    "  CHANGED region at ({:.3}, {:.3}, {:.3}) m: {:.3} m², {} points, median {:+.1} mm, peak {:+.1} mm",
                    c.centroid[0], c.centroid[1], c.centroid[2], c.area_m2, c.point_count, c.median_mm, c.peak_mm
                );
            }
        }
        for e in r.elements.iter().filter(|e| e.verdict == "missing") {
            outln!(
                "  MISSING {} {} {:?}: coverage {:.0} % where the stations would have seen {:.0} %",
                e.class,
                e.global_id,
                e.name,
                e.coverage_pct,
                e.expected_visible_pct.unwrap_or(0.0)
            );
        }
        for e in r.elements.iter().filter(|e| e.verdict == "fail") {
            outln!(
                "  FAIL {} {} {:?}: p95 {:.1} mm, max {:.1} mm, compliant {} % (tolerance {} mm), coverage {:.0} %",
                e.class, e.global_id, e.name, e.abs_mm.p95, e.abs_mm.max, pct_1dp(e.compliant_pct), e.tolerance_mm, e.coverage_pct
            );
        }
        if let Some(p) = &r.perception {
            let located = r.detections.iter().filter(|d| d.position.is_some()).count();
            outln!(
                "perception ({}): {} view(s), {} detection(s), {} located, {} confirmed by a deviation cluster",
                p["backend"].as_str().unwrap_or("?"),
                p["views"].as_array().map_or(0, Vec::len),
                r.detections.len(),
                located,
                r.detections.iter().filter(|d| d.cluster.is_some()).count()
            );
            for d in &r.detections {
                let class = d.class.as_deref().unwrap_or("(no class)");
                let conf = d.confidence.map_or(String::new(), |c| format!(" {:.2}", c));
                let on = match d.view {
                    Some(v) => format!("view {v}"),
                    None => format!("{} map", d.map),
                };
                let b = d.pixel_box;
                let at = match d.position {
                    Some(q) => format!("at ({:.3}, {:.3}, {:.3}) m", q[0], q[1], q[2]),
                    None => "UNLOCATED (no depth in the box)".to_string(),
                };
                let element = d
                    .element
                    .as_deref()
                    .map_or(String::new(), |g| format!(" on {g}"));
                let cluster = d
                    .cluster
                    .map_or(String::new(), |c| format!(", confirmed by cluster {c}"));
                outln!(
                    "  DETECTED {class}{conf} on {on} box [{:.0}, {:.0}, {:.0}×{:.0}] {at}{element}{cluster}",
                    b[0], b[1], b[2], b[3]
                );
            }
        }
        for p in &outcome.written {
            outln!("wrote {}", p.display());
        }
        if let Some(seq) = record {
            outln!("signed into the ledger as sequence {seq}");
        }
        if !flags.is_empty() {
            outln!(
                "FLAGGED {} anomal{} over twice the tolerance (flag records {:?})",
                flags.len(),
                if flags.len() == 1 { "y" } else { "ies" },
                flags
            );
        }
    }
    Ok(if failed.is_empty() && !changed {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_INVALID)
    })
}

/// Appends the report (summary inline, files as blobs) to the ledger, preceded by a flag
/// record per anomaly over twice its tolerance; returns the report's sequence and the flags'.
fn sign_report(
    db: &Path,
    key: &ed25519_dalek::SigningKey,
    device: DeviceId,
    cfg: &InspectConfig,
    outcome: &pipeline::Outcome,
) -> Result<(u64, Vec<u64>)> {
    let r = &outcome.report;
    let mut entry = Entry::new(RecordKind::Report, device);
    entry.sensor_serial = cfg.sensor_serial.clone();
    entry.software_version = SOFTWARE_VERSION.to_owned();
    let summary = serde_json::json!({
        "compliant_pct": r.compliant_pct,
        "max_deviation_mm": r.max_deviation_mm,
        "mean_deviation_mm": r.mean_deviation_mm,
        "point_count": r.point_count,
        "threshold_mm": r.threshold_mm,
        "coverage_pct": r.coverage_pct,
        "failed": r.elements.iter().filter(|e| matches!(e.verdict, "fail" | "missing")).map(|e| e.global_id.clone()).collect::<Vec<_>>(),
    });
    let mut summary = summary;
    if r.perception.is_some() {
        // The seed's detections, located, with class and element (the maps go as blobs).
        summary["detections"] = r
            .detections
            .iter()
            .map(|d| {
                serde_json::json!({
                    "class": d.class, "confidence": d.confidence,
                    "position": d.position, "element": d.element, "cluster": d.cluster,
                })
            })
            .collect();
    }
    entry.payload = serde_json::to_vec(&summary)?;
    for p in &outcome.written {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let ty = if name.ends_with(".png") {
            "image/png"
        } else {
            "application/json"
        };
        let content = std::fs::read(p).with_context(|| format!("{}", p.display()))?;
        entry.blobs.push((name, ty.to_owned(), content));
    }
    if let (Some(path), Some(meta)) = (&cfg.ifc_path, &r.metadata) {
        if !meta.ifc_blake3.is_empty() {
            let mut b = [0u8; 32];
            hex::decode_to_slice(&meta.ifc_blake3, &mut b)?;
            entry.reference_model = Some(ReferenceModel {
                name: path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                blake3: b,
            });
        }
    }
    // The seed's rule: an anomaly over 2× its tolerance is flagged at once — a flag record
    // per failing cluster, ahead of the report in the same group commit.
    let rule = eds_edge::mission::track::FlagRule::default();
    let mut entries = Vec::new();
    for c in eds_edge::mission::track::candidates(r, &rule) {
        let mut f = Entry::new(RecordKind::Flag, entry.device_id.clone());
        f.sensor_serial = entry.sensor_serial.clone();
        f.reference_model = entry.reference_model.clone();
        f.payload = serde_json::to_vec(&serde_json::json!({
            "class": c.class, "deviation_mm": c.peak_mm.abs(), "peak_mm": c.peak_mm,
            "tolerance_mm": c.tolerance_mm, "element": c.element, "area_m2": c.area_m2,
            "confidence": c.confidence, "scan_blake3": r.metadata.as_ref().map(|m| m.scan_blake3.clone()),
            "location": {"x_m": c.centroid[0], "y_m": c.centroid[1], "z_m": c.centroid[2]},
        }))?;
        entries.push(f);
    }
    entries.push(entry);
    let ledger = Ledger::open(db)?;
    let appended = ledger.append_batch(key, entries)?;
    let flags: Vec<u64> = appended[..appended.len() - 1]
        .iter()
        .map(|a| a.sequence)
        .collect();
    let report = appended.last().map(|a| a.sequence).unwrap_or_default();
    Ok((report, flags))
}

// ---------------------------------------------------------------- eds inspect simulate

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DefectsFile {
    #[serde(default)]
    defect: Vec<DefectEntry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DefectEntry {
    kind: String,
    element: String,
    center: Option<[f64; 3]>,
    area_m2: Option<f64>,
    depth_mm: Option<f64>,
    height_mm: Option<f64>,
    angle_deg: Option<f64>,
    axis: Option<[f64; 3]>,
    bars: Option<u32>,
    diameter_mm: Option<f64>,
    spacing_mm: Option<f64>,
    length_m: Option<f64>,
    size_m: Option<[f64; 2]>,
    offset_mm: Option<f64>,
    direction: Option<[f64; 3]>,
}

pub(super) fn read_defects(path: &Path) -> Result<Vec<Defect>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let f: DefectsFile = toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    f.defect
        .into_iter()
        .enumerate()
        .map(|(i, d)| {
            let at = format!("{}: defect {} ({})", path.display(), i + 1, d.kind);
            let need = |v: Option<f64>, k: &str| v.ok_or_else(|| anyhow!("{at}: {k} is missing"));
            Ok(match d.kind.as_str() {
                "depression" => Defect::Depression {
                    element: d.element,
                    center: d.center.ok_or_else(|| anyhow!("{at}: center is missing"))?,
                    area_m2: need(d.area_m2, "area_m2")?,
                    depth_m: need(d.depth_mm, "depth_mm")? / 1000.0,
                },
                "bulge" => Defect::Bulge {
                    element: d.element,
                    center: d.center.ok_or_else(|| anyhow!("{at}: center is missing"))?,
                    area_m2: need(d.area_m2, "area_m2")?,
                    height_m: need(d.height_mm, "height_mm")? / 1000.0,
                },
                "tilt" => Defect::Tilt {
                    element: d.element,
                    angle_deg: need(d.angle_deg, "angle_deg")?,
                    axis: d.axis.unwrap_or([1.0, 0.0, 0.0]),
                },
                "missing" => Defect::Missing { element: d.element },
                "rebar" => Defect::Rebar {
                    element: d.element,
                    center: d.center.ok_or_else(|| anyhow!("{at}: center is missing"))?,
                    bars: d.bars.unwrap_or(4),
                    diameter_m: d.diameter_mm.unwrap_or(12.0) / 1000.0,
                    height_m: need(d.height_mm, "height_mm")? / 1000.0,
                    spacing_m: d.spacing_mm.unwrap_or(150.0) / 1000.0,
                    length_m: need(d.length_m, "length_m")?,
                    direction: d.direction,
                },
                "panel" => {
                    let [w, h] = d.size_m.ok_or_else(|| anyhow!("{at}: size_m is missing"))?;
                    Defect::Panel {
                        element: d.element,
                        center: d.center.ok_or_else(|| anyhow!("{at}: center is missing"))?,
                        width_m: w,
                        height_m: h,
                        offset_m: need(d.offset_mm, "offset_mm")? / 1000.0,
                        direction: d.direction,
                    }
                }
                other => bail!(
                    "{at}: kind {other:?}: expected depression, bulge, tilt, missing, rebar or panel"
                ),
            })
        })
        .collect()
}

fn simulate(a: SimulateArgs) -> Result<ExitCode> {
    // The whole building is the scene (occlusion, ceilings); --storey places the stations.
    let filter = Filter {
        storeys: a.storey.clone(),
        ..Filter::default()
    };
    let design = pipeline::load_design(&a.ifc, &filter)
        .map_err(|e| anyhow!("{e}"))?
        .full;
    let defects = match &a.defects {
        Some(p) => read_defects(p)?,
        None => Vec::new(),
    };
    for d in &defects {
        let id = d.element();
        if design.by_global_id(id).is_none() {
            bail!(
                "defect on element {id}: no element of {} has that GlobalId",
                a.ifc.display()
            );
        }
    }
    let built = sim::try_as_built(&design, &defects).map_err(|e| anyhow!("{e}"))?;
    let scene = DesignIndex::build(&built);
    let stations = if a.station.is_empty() {
        let design_scene = DesignIndex::build(&design);
        sim::stations_on_grid(
            &design,
            &design_scene,
            a.station_spacing,
            1.5,
            a.storey.first().map(String::as_str),
        )
    } else {
        a.station.clone()
    };
    if stations.is_empty() {
        bail!("no scanner station: none of the grid positions is inside the building; give --station x,y,z");
    }
    let mut cfg = SimConfig::tls(stations.clone());
    cfg.angular_step_deg = a.step_deg;
    cfg.noise_sigma_m = a.noise_mm / 1000.0;
    cfg.max_range_m = a.max_range;
    cfg.seed = a.seed;
    let t = std::time::Instant::now();
    let s = sim::simulate(&design, &scene, &cfg, &defects);
    let file = std::fs::File::create(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let mut w = BufWriter::new(file);
    eds_inspect::scan::write_ply_with_stations(&mut w, &s.points, &stations)
        .with_context(|| format!("{}", a.out.display()))?;
    drop(w);
    if let Some(tp) = &a.truth {
        let truth = serde_json::json!({
            "stations": stations,
            "points": s.points.len(),
            "coverage": design.elements.iter().zip(&s.truth.coverage).map(|(e, c)| serde_json::json!({
                "global_id": e.global_id, "class": e.class, "coverage_pct": c * 100.0,
            })).collect::<Vec<_>>(),
            "defects": s.truth.defects.iter().map(|d| serde_json::json!({
                "element": d.element, "kind": d.kind, "centroid": d.centroid,
                "magnitude_mm": d.magnitude_m * 1000.0, "area_m2": d.area_m2,
                "direction": d.direction, "outline": d.outline,
            })).collect::<Vec<_>>(),
        });
        std::fs::write(tp, serde_json::to_vec_pretty(&truth)?)
            .with_context(|| format!("{}", tp.display()))?;
    }
    outln!(
        "simulated {} points from {} stations over {} elements in {:.1} s; wrote {}",
        s.points.len(),
        stations.len(),
        design.elements.len(),
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
