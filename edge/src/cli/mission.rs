//! `eds mission run` (the robot's mission loop: sweeps → inspection → signed records →
//! automatic flags, with the uplink beside it under `--sync`), `eds mission simulate`
//! (sweeps along a route through an IFC model, for tests and demos) and `eds mission
//! synthetic` (alias `record`: pseudo-random records for uplink volume tests).

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use eds_edge::ledger::Ledger;
use eds_edge::mission::run::{Event, Mission, MissionConfig};
use eds_edge::mission::source::{DirSource, SweepSource};
use eds_edge::mission::stream::{Listen, StreamSource};
use eds_edge::mission::track::FlagRule;
use eds_edge::mission::{self, MissionSpec};
use eds_edge::uplink::engine::{Engine, LedgerAccess, SyncEvent};
use eds_inspect::pipeline::{self, Perception, Timings};
use eds_proto::record::DeviceId;
use serde::Deserialize;

use super::sync::{sync_options, SyncFile};
use super::EXIT_ERROR;

#[derive(Debug, Subcommand)]
pub enum MissionCommand {
    /// Run a mission (mission.toml): each sweep from the source inspected against the design
    /// and recorded as a signed `sweep` record, anomalies over 2× their tolerance flagged at
    /// once, a signed mission report at the end. Killed and restarted, or paused (SIGINT /
    /// SIGTERM) and run again, it continues the same mission. Exit 0 complete or paused,
    /// 2 could not run.
    Run(RunArgs),
    /// Simulate a robot's sweeps along a route through an IFC model (one sweep file and pose
    /// sidecar per stop, renamed into place, at a chosen rate), with defects on the route.
    Simulate(super::mission_sim::SimulateArgs),
    /// Record a synthetic mission: pseudo-random sweeps, flags and multi-MB reports, as fast
    /// as the disk allows (volume for the uplink tests and benchmark; not an inspection).
    #[command(alias = "record")]
    Synthetic {
        /// Ledger directory (created if missing).
        #[arg(long)]
        db: PathBuf,
        /// Device secret key.
        #[arg(long)]
        key: PathBuf,
        /// Device id.
        #[arg(long)]
        device_id: String,
        /// Mission length in hours.
        #[arg(long, default_value_t = 4.0)]
        hours: f64,
        /// Seconds between sweeps.
        #[arg(long, default_value_t = 2)]
        sweep_every_s: u64,
        /// Seconds between flags (0: none).
        #[arg(long, default_value_t = 900)]
        flag_every_s: u64,
        /// Number of reports.
        #[arg(long, default_value_t = 3)]
        reports: u32,
        /// Bytes of each report's scan (bulk) blob.
        #[arg(long, default_value_t = 3_000_000)]
        scan_bytes: usize,
        /// Bytes of each report's heatmap PNG.
        #[arg(long, default_value_t = 400_000)]
        heatmap_bytes: usize,
        /// Bytes of each report's JSON.
        #[arg(long, default_value_t = 40_000)]
        report_json_bytes: usize,
        /// Content seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Mission configuration (TOML; see docs/cli.md). Relative paths are relative to it.
    #[arg(short = 'c', long)]
    config: PathBuf,
    /// Run the uplink beside the mission with `[sync]`: flags leave at once on any link, the
    /// backlog when the link allows; at the end, wait until the cloud holds everything.
    #[arg(long)]
    sync: bool,
    /// Print one JSON object per event on stdout (mission_start, sweep, flag, end).
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: MissionCommand) -> Result<ExitCode> {
    match cmd {
        MissionCommand::Run(a) => run_mission(a),
        MissionCommand::Simulate(a) => super::mission_sim::simulate(a),
        MissionCommand::Synthetic {
            db,
            key,
            device_id,
            hours,
            sweep_every_s,
            flag_every_s,
            reports,
            scan_bytes,
            heatmap_bytes,
            report_json_bytes,
            seed,
        } => {
            anyhow::ensure!(
                hours.is_finite() && hours > 0.0 && hours <= 24.0 * 30.0,
                "--hours must be in (0, 720]"
            );
            let key = eds_shared::keys::read_secret_key(&key)?;
            let device = DeviceId::new(&device_id).map_err(|e| anyhow!("--device-id: {e}"))?;
            let spec = MissionSpec {
                duration_s: (hours * 3600.0).round() as u64,
                sweep_every_s,
                flag_every_s,
                reports,
                report_json_bytes,
                heatmap_bytes,
                scan_bytes,
                seed,
                ..MissionSpec::default()
            };
            let summary = mission::record(&db, &key, &device, &spec)?;
            outln!("{}", serde_json::to_string(&summary)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}

// ---------------------------------------------------------------- mission.toml

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MissionFile {
    mission: MissionSection,
    source: SourceSection,
    ledger: LedgerSection,
    #[serde(default)]
    flags: FlagsSection,
    #[serde(default)]
    output: OutputSection,
    sync: Option<SyncFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MissionSection {
    id: String,
    route: Option<String>,
    /// An `eds inspect scan` configuration (model, filter, tolerances, registration,
    /// camera and inference), without `scan_path`.
    inspection: PathBuf,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SourceSection {
    /// `directory` (default) or `stream`.
    kind: Option<String>,
    dir: Option<PathBuf>,
    /// `127.0.0.1:PORT` or `unix:/path` (kind `stream`).
    listen: Option<String>,
}

/// Where the sweeps come from.
enum SourceSpec {
    Dir(PathBuf),
    Stream(Listen),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LedgerSection {
    db: PathBuf,
    key: PathBuf,
    device_id: String,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct FlagsSection {
    factor: Option<f64>,
    radius_m: Option<f64>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct OutputSection {
    dir: Option<PathBuf>,
    sweep_maps: Option<bool>,
    sweep_clouds_every: Option<u64>,
    log: Option<PathBuf>,
    voxel_mm: Option<f64>,
    state_dir: Option<PathBuf>,
}

/// Everything `eds mission run` needs, read and checked.
struct Loaded {
    cfg: MissionConfig,
    source: SourceSpec,
    db: PathBuf,
    log: PathBuf,
    sync: Option<SyncFile>,
    perception: Option<eds_perceive::step::Step>,
    notes: Vec<String>,
}

fn read_mission(path: &Path) -> Result<Loaded> {
    let at = path.display().to_string();
    let text = std::fs::read_to_string(path).with_context(|| at.clone())?;
    let f: MissionFile = toml::from_str(&text).map_err(|e| anyhow!("{at}: {e}"))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let id = f.mission.id;
    if !(1..=64).contains(&id.len())
        || !id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
    {
        bail!("{at}: [mission] id = {id:?}: expected 1–64 characters of [A-Za-z0-9._-]");
    }
    let source = match f.source.kind.as_deref().unwrap_or("directory") {
        "directory" => {
            SourceSpec::Dir(rel(f.source.dir.as_deref().ok_or_else(|| {
                anyhow!("{at}: [source] dir is missing (kind \"directory\")")
            })?))
        }
        "stream" => {
            let l = f
                .source
                .listen
                .as_deref()
                .ok_or_else(|| anyhow!("{at}: [source] listen is missing (kind \"stream\")"))?;
            SourceSpec::Stream(
                Listen::parse(l).map_err(|e| anyhow!("{at}: [source] listen = {e}"))?,
            )
        }
        other => bail!("{at}: [source] kind = {other:?}: expected \"directory\" or \"stream\""),
    };
    let out_dir = rel(f.output.dir.as_deref().unwrap_or(Path::new("out")));
    let mut rule = FlagRule::default();
    if let Some(x) = f.flags.factor {
        if !(x.is_finite() && x >= 1.0) {
            bail!("{at}: [flags] factor = {x}: expected a number >= 1");
        }
        rule.factor = x;
    }
    if let Some(x) = f.flags.radius_m {
        if !(x.is_finite() && x > 0.0) {
            bail!("{at}: [flags] radius_m = {x}: expected a positive number");
        }
        rule.radius_m = x;
    }
    let voxel_mm = f.output.voxel_mm.unwrap_or(25.0);
    if !(voxel_mm.is_finite() && (1.0..=500.0).contains(&voxel_mm)) {
        bail!("{at}: [output] voxel_mm = {voxel_mm}: expected 1..500");
    }
    let device =
        DeviceId::new(&f.ledger.device_id).map_err(|e| anyhow!("{at}: [ledger] device_id: {e}"))?;
    let key_path = rel(&f.ledger.key);
    let key = eds_shared::keys::read_secret_key(&key_path)
        .with_context(|| format!("{at}: [ledger] key"))?;
    let inspection = rel(&f.mission.inspection);
    let (mut inspect, notes, perception) =
        super::inspect::read_config_for(&inspection, Some(out_dir.clone()), false)
            .with_context(|| format!("{at}: [mission] inspection"))?;
    inspect.timestamp = super::inspect::now_rfc3339();
    let state_dir = f
        .output
        .state_dir
        .as_deref()
        .map(rel)
        .unwrap_or_else(|| out_dir.join(format!(".mission-{id}")));
    let mut sync = f.sync;
    if let Some(s) = sync.as_mut() {
        s.link_file = s.link_file.as_deref().map(rel);
        s.token_file = s.token_file.as_deref().map(rel);
        s.ca_file = s.ca_file.as_deref().map(rel);
        s.client_cert = s.client_cert.as_deref().map(rel);
        s.client_key = s.client_key.as_deref().map(rel);
        s.key = Some(s.key.as_deref().map_or_else(|| key_path.clone(), rel));
    }
    Ok(Loaded {
        cfg: MissionConfig {
            route: f.mission.route.unwrap_or_default(),
            id,
            inspect,
            flags: rule,
            sweep_maps: f.output.sweep_maps.unwrap_or(false),
            sweep_clouds_every: f.output.sweep_clouds_every.unwrap_or(0),
            state_dir,
            device,
            key,
            voxel_m: voxel_mm / 1000.0,
        },
        source,
        db: rel(&f.ledger.db),
        log: f
            .output
            .log
            .as_deref()
            .map(rel)
            .unwrap_or_else(|| out_dir.join("mission.log")),
        sync,
        perception,
        notes,
    })
}

// ---------------------------------------------------------------- eds mission run

/// What the uplink thread last said, for the live line.
#[derive(Debug, Default)]
struct UplinkStatus {
    link: String,
    backlog_bytes: u64,
    flag_frames: u64,
    error: Option<String>,
}

fn init_log(path: &Path) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("{}", d.display()))?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("log file {}", path.display()))?;
    let _ = tracing_subscriber::fmt()
        .with_writer(Mutex::new(file))
        .with_ansi(false)
        .try_init();
    Ok(())
}

fn run_mission(a: RunArgs) -> Result<ExitCode> {
    let loaded = read_mission(&a.config)?;
    for n in &loaded.notes {
        eprintln!("note: {n}");
    }
    if a.sync && loaded.sync.is_none() {
        bail!(
            "{}: --sync needs a [sync] table (url, link_file or link, …: the keys of `eds sync --config`)",
            a.config.display()
        );
    }
    init_log(&loaded.log)?;
    let cfg = &loaded.cfg;
    let t = Instant::now();
    let mut timings = Timings::default();
    let mut prepared = pipeline::prepare(&cfg.inspect, &mut timings).map_err(|e| anyhow!("{e}"))?;
    pipeline::prepare_coverage(&cfg.inspect, &mut prepared).map_err(|e| anyhow!("{e}"))?;
    let elements = prepared
        .design
        .as_ref()
        .map_or(0, |d| d.selected.elements.len());
    tracing::info!(mission = %cfg.id, elements, load_s = t.elapsed().as_secs_f64(), "design prepared");
    let ledger = Arc::new(
        Ledger::open(&loaded.db).with_context(|| format!("ledger {}", loaded.db.display()))?,
    );
    let mut source: Box<dyn SweepSource> = match &loaded.source {
        SourceSpec::Dir(d) => Box::new(
            DirSource::new(d).map_err(|e| anyhow!("{}: [source] dir: {e}", a.config.display()))?,
        ),
        SourceSpec::Stream(l) => Box::new(
            StreamSource::bind(l)
                .map_err(|e| anyhow!("{}: [source] listen: {e}", a.config.display()))?,
        ),
    };

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    let status = Arc::new(Mutex::new(UplinkStatus::default()));
    let receipt = Arc::new(AtomicU64::new(0));
    let sync_stop = Arc::new(AtomicBool::new(false));
    let uplink = match (a.sync, loaded.sync) {
        (true, Some(file)) => {
            let what = format!("{}: [sync]", a.config.display());
            let mut options = sync_options(file, None, &what)?;
            options.watch = true;
            options.stop = Some(sync_stop.clone());
            options.refresh = Duration::from_millis(500);
            let engine = Engine::new(LedgerAccess::Shared(ledger.clone()), options)?;
            let (status, receipt) = (status.clone(), receipt.clone());
            Some(std::thread::spawn(move || {
                let mut on = |e: &SyncEvent| {
                    let mut s = status.lock().expect("uplink status");
                    match e {
                        SyncEvent::Link(r) => {
                            s.link = r.describe();
                            tracing::info!(link = %s.link, "link");
                        }
                        SyncEvent::Progress(p) => {
                            s.link = p.link.clone();
                            s.backlog_bytes = p.classes.values().map(|c| c.pending_bytes).sum();
                        }
                        SyncEvent::FlagFrame {
                            sequence,
                            status: st,
                        } => {
                            s.flag_frames += 1;
                            tracing::info!(sequence, status = %st, "flag frame");
                        }
                        SyncEvent::Receipt(r) => {
                            receipt.fetch_max(r.size, Ordering::SeqCst);
                            tracing::info!(size = r.size, "receipt");
                        }
                        SyncEvent::Retry { what, error } => {
                            tracing::debug!(%what, %error, "retry");
                        }
                        _ => {}
                    }
                };
                let r = engine.run(&mut on);
                if let Err(e) = &r {
                    status.lock().expect("uplink status").error =
                        Some(format!("[{}] {e}", e.code()));
                    tracing::error!(error = %e, "uplink stopped");
                }
                r
            }))
        }
        _ => None,
    };

    let live = !a.json && std::io::stderr().is_terminal();
    let started = Instant::now();
    let mut flags = 0u64;
    let mut recorded = 0u64;
    let perception = loaded.perception.as_ref().map(|p| p as &dyn Perception);
    let m = Mission::open(cfg, &ledger, &prepared, perception).map_err(|e| anyhow!("{e}"))?;
    let mut on = |e: &Event| {
        log_event(e);
        match e {
            Event::Flag { .. } => flags += 1,
            Event::Sweep { .. } => recorded += 1,
            _ => {}
        }
        if a.json {
            if let Ok(v) = serde_json::to_string(e) {
                outln!("{v}");
            }
            return;
        }
        match e {
            Event::Started {
                resumed,
                sweeps_done,
                anomalies,
                source,
                ..
            } => {
                if let Some(l) = source["listen"].as_str() {
                    outln!("listening for sweeps on {l}");
                }
                if *resumed {
                    outln!("mission {}: resumed after {sweeps_done} recorded sweeps, {anomalies} anomalies known", cfg.id);
                } else {
                    outln!(
                        "mission {}: started ({elements} elements under inspection)",
                        cfg.id
                    );
                }
            }
            Event::Flag {
                anomaly,
                class,
                element,
                peak_mm,
                sweep,
                sequence,
                ..
            } => {
                if live {
                    eprint!("\r\x1b[K");
                }
                outln!("FLAG {anomaly} {class} on {element}: peak {peak_mm:+.1} mm (sweep {sweep}, record {sequence})");
            }
            Event::Sweep {
                sweep,
                status: "refused",
                code,
                reason,
                ..
            } => {
                if live {
                    eprint!("\r\x1b[K");
                }
                outln!(
                    "REFUSED sweep {sweep} [{}]: {}",
                    code.unwrap_or("?"),
                    reason.as_deref().unwrap_or("")
                );
            }
            _ => {}
        }
        if live {
            let rate = recorded as f64 / started.elapsed().as_secs_f64().max(1e-3);
            let s = status.lock().expect("uplink status");
            let link = if a.sync {
                format!(
                    " | link {} backlog {} kB, {} flag frames",
                    if s.link.is_empty() { "?" } else { &s.link },
                    s.backlog_bytes / 1000,
                    s.flag_frames
                )
            } else {
                String::new()
            };
            eprint!("\r\x1b[K{recorded} sweeps ({rate:.1}/s), {flags} flags{link}");
        }
    };
    let outcome = m.run(source.as_mut(), &stop, &mut on);
    if live {
        eprintln!();
    }
    let outcome = match outcome {
        Ok(o) => o,
        Err(e) => {
            sync_stop.store(true, Ordering::SeqCst);
            eprintln!("eds mission run: {e}");
            return Ok(ExitCode::from(EXIT_ERROR));
        }
    };
    if !a.json {
        outln!(
            "mission {} {}: {} sweeps ({} inspected, {} refused; {} this run), {} anomalies flagged{}",
            outcome.mission,
            outcome.status.replace('_', " "),
            outcome.sweeps,
            outcome.inspected,
            outcome.refused,
            outcome.this_run,
            outcome.anomalies.len(),
            outcome.coverage_pct.map_or(String::new(), |c| format!(", route coverage {} %", eds_inspect::render::pct_1dp(c)))
        );
        if outcome.merge_missing > 0 {
            eprintln!(
                "warning: {} recorded sweep(s) have no merged-route file in {} (deleted or damaged): the report's coverage leaves them out",
                outcome.merge_missing,
                cfg.state_dir.display()
            );
        }
        for p in &outcome.written {
            outln!("wrote {}", p.display());
        }
    }
    if let Some(h) = uplink {
        // The backlog goes when the link allows: wait until the cloud's receipt covers the
        // ledger, unless stopped.
        let target = ledger.len()?;
        while !stop.load(Ordering::SeqCst)
            && !h.is_finished()
            && receipt.load(Ordering::SeqCst) < target
        {
            std::thread::sleep(Duration::from_millis(100));
        }
        sync_stop.store(true, Ordering::SeqCst);
        let r = h
            .join()
            .map_err(|_| anyhow!("the uplink thread panicked"))?;
        let synced = receipt.load(Ordering::SeqCst);
        match r {
            Ok(rep) => {
                if a.json {
                    outln!(
                        "{}",
                        serde_json::json!({"event": "synced", "ledger_records": target, "receipt_size": synced, "cloud_records": rep.cloud_records})
                    );
                } else {
                    outln!(
                        "synced: the cloud holds {} of {target} records (receipt covers {synced})",
                        rep.cloud_records
                    );
                }
            }
            Err(e) => {
                eprintln!("eds mission run: uplink: [{}] {e}", e.code());
                return Ok(ExitCode::from(EXIT_ERROR));
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn log_event(e: &Event) {
    match e {
        Event::Started {
            mission,
            resumed,
            sweeps_done,
            sequence,
            ..
        } => {
            tracing::info!(%mission, resumed, sweeps_done, sequence, "mission_start")
        }
        Event::Sweep {
            sweep,
            index,
            sequence,
            status,
            code,
            points,
            inspect_ms,
            ..
        } => {
            tracing::info!(%sweep, index, sequence, status, code = code.unwrap_or(""), points, inspect_ms, "sweep")
        }
        Event::Flag {
            anomaly,
            sequence,
            class,
            element,
            peak_mm,
            ..
        } => {
            tracing::warn!(anomaly, sequence, %class, %element, peak_mm, "flag")
        }
        Event::Ended(o) => {
            tracing::info!(status = %o.status, sweeps = o.sweeps, flags = o.anomalies.len(), "mission_end")
        }
    }
}
