//! `eds bench mission`: the per-sweep latency of `eds mission run` (seed UC-2: under 2 s for a
//! 300 k-point sweep on one core), measured through the real mission loop — registration,
//! deviation against the IFC, report, merged route, signed sweep record appended durably —
//! with the peer measured in the same run on the same points: the nearest-surface query for
//! every point alone (`DesignIndex::closest_many`), the work no inspection can skip.
//!
//! The sweep is simulated once (one stop of AC20-FZK-Haus's ground floor, or the model and
//! storey given) at the angular step that yields the requested point count, then fed to the
//! mission `--sweeps` times from memory, everything on a rayon pool of `--threads` threads.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use clap::Args;
use eds_edge::ledger::Ledger;
use eds_edge::mission::run::{Event, Mission, MissionConfig};
use eds_edge::mission::source::{Next, Pose, Sweep, SweepSource};
use eds_edge::mission::track::FlagRule;
use eds_inspect::distance::DesignIndex;
use eds_inspect::model::Filter;
use eds_inspect::pipeline::{self, InspectConfig, OutputConfig, Reference, ScanData, Timings};
use eds_inspect::sim::{self, SimConfig};
use eds_proto::record::DeviceId;
use serde_json::json;

#[derive(Debug, Args)]
pub struct MissionBenchArgs {
    /// IFC model (e.g. ../shared/data/ifc/AC20-FZK-Haus.ifc).
    #[arg(long)]
    ifc: PathBuf,
    /// Storey of the sweep's stop (default: the model's first storey grid position).
    #[arg(long)]
    storey: Option<String>,
    /// The sensor's position `x,y,z` (default: the first grid stop of the storey).
    #[arg(long, value_parser = super::inspect::parse_v3)]
    at: Option<[f64; 3]>,
    /// Points per sweep.
    #[arg(long, default_value_t = 300_000)]
    points: usize,
    /// Sweeps timed.
    #[arg(long, default_value_t = 10)]
    sweeps: usize,
    /// Threads of the inspection (the seed's budget is for one core).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// The same sweep, `n` times.
struct Repeat {
    scan: ScanData,
    pose: Pose,
    left: usize,
    n: usize,
}

impl SweepSource for Repeat {
    fn next(&mut self, _done: &dyn Fn(&str) -> bool) -> Next {
        if self.left == 0 {
            return Next::End;
        }
        self.left -= 1;
        Next::Sweep(Box::new(Sweep {
            name: format!("bench-{:06}", self.n - self.left),
            timestamp_ms: 0,
            pose: self.pose,
            scan: self.scan.clone(),
            blake3: String::new(),
            raw: None,
        }))
    }

    fn describe(&self) -> serde_json::Value {
        json!({"kind": "bench"})
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(a: MissionBenchArgs) -> Result<ExitCode> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.max(1))
        .build()
        .context("building the thread pool")?;
    pool.install(|| bench(&a))
}

fn bench(a: &MissionBenchArgs) -> Result<ExitCode> {
    let filter = Filter {
        storeys: a.storey.iter().cloned().collect(),
        ..Filter::default()
    };
    let design = pipeline::load_design(&a.ifc, &filter).map_err(|e| anyhow!("{e}"))?;
    let scene = DesignIndex::build(&design.full);
    let at = match a.at {
        Some(p) => p,
        None => *sim::stations_on_grid(&design.full, &scene, 2.5, 1.2, a.storey.as_deref())
            .first()
            .ok_or_else(|| anyhow!("no stop inside the model: give --at x,y,z"))?,
    };
    // The angular step that yields the points wanted (returns ∝ 1/step²).
    let mut step = 1.0f64;
    let mut points = Vec::new();
    for _ in 0..6 {
        let mut cfg = SimConfig::tls(vec![at]);
        cfg.angular_step_deg = step;
        cfg.coverage_spacing_m = 0.25;
        points = sim::try_simulate(&design.full, &scene, &cfg, &[])
            .map_err(|e| anyhow!("{e}"))?
            .points;
        if points.len() >= a.points {
            break;
        }
        step *= (points.len().max(1) as f64 / a.points as f64).sqrt() * 0.97;
    }
    points.truncate(a.points);
    let n_points = points.len();

    let scratch = tempfile::Builder::new()
        .prefix("eds-bench-mission-")
        .tempdir()?;
    let inspect = InspectConfig {
        ifc_path: Some(a.ifc.clone()),
        ifc_options: Default::default(),
        scan_path: PathBuf::new(),
        reference: Reference::Ifc,
        filter,
        registration: Default::default(),
        report: Default::default(),
        attribution_max_m: 0.1,
        output: OutputConfig {
            dir: scratch.path().join("out"),
            ..OutputConfig::default()
        },
        sensor_serial: String::new(),
        timestamp: String::new(),
        software_version: String::new(),
        stations: Vec::new(),
        max_range_m: 30.0,
    };
    let t = Instant::now();
    let mut timings = Timings::default();
    let mut prepared = pipeline::prepare(&inspect, &mut timings).map_err(|e| anyhow!("{e}"))?;
    pipeline::prepare_coverage(&inspect, &mut prepared).map_err(|e| anyhow!("{e}"))?;
    let prepare_s = t.elapsed().as_secs_f64();
    let index = prepared.design_index.as_ref().expect("IFC mode");

    // The peer: the nearest-surface query of every point, alone.
    let mut peer = Vec::new();
    for _ in 0..a.sweeps.clamp(1, 5) {
        let t = Instant::now();
        let c = index.closest_many(&points, inspect.attribution_max_m);
        peer.push(t.elapsed().as_secs_f64());
        std::hint::black_box(c);
    }
    let peer_s = median(&mut peer);

    let cfg = MissionConfig {
        id: "bench".into(),
        route: String::new(),
        inspect: inspect.clone(),
        flags: FlagRule::default(),
        sweep_maps: false,
        sweep_clouds_every: 0,
        state_dir: scratch.path().join("state"),
        device: DeviceId::new("bench-robot")?,
        key: eds_shared::keys::generate(),
        voxel_m: 0.025,
    };
    let ledger = Ledger::open(scratch.path().join("ledger"))?;
    let mut src = Repeat {
        scan: ScanData {
            points,
            stations: vec![at],
            stats: Default::default(),
        },
        pose: Pose {
            position: at,
            orientation: [0.0, 0.0, 0.0, 1.0],
            sensor_frame: false,
        },
        left: a.sweeps.max(1),
        n: a.sweeps.max(1),
    };
    let mut lat = Vec::new();
    let mut inspect_ms = Vec::new();
    let mut last = Instant::now();
    let stop = AtomicBool::new(false);
    let m = Mission::open(&cfg, &ledger, &prepared, None).map_err(|e| anyhow!("{e}"))?;
    m.run(&mut src, &stop, &mut |e| match e {
        Event::Started { .. } => last = Instant::now(),
        Event::Sweep { inspect_ms: ms, .. } => {
            lat.push(last.elapsed().as_secs_f64());
            inspect_ms.push(*ms as f64 / 1000.0);
            last = Instant::now();
        }
        _ => {}
    })
    .map_err(|e| anyhow!("{e}"))?;
    let med = median(&mut lat.clone());
    let worst = lat.iter().copied().fold(0.0, f64::max);
    let ok = worst < 2.0;
    if a.json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "points": n_points, "sweeps": lat.len(), "threads": a.threads,
                "prepare_s": prepare_s, "sweep_median_s": med, "sweep_max_s": worst,
                "inspect_median_s": median(&mut inspect_ms), "peer_closest_s": peer_s,
                "ratio_sweep_to_peer": med / peer_s, "target_under_2_s": ok,
            }))?
        );
    } else {
        outln!(
            "eds bench mission: {n_points}-point sweep of {} at ({:.2}, {:.2}, {:.2}), {} sweeps on {} thread(s); design prepared once in {prepare_s:.2} s",
            a.ifc.display(), at[0], at[1], at[2], lat.len(), a.threads
        );
        outln!(
            "(m) sweep → signed record (inspect, merge, append)  median {med:.3} s, max {worst:.3} s   (target < 2 s) {}",
            if ok { "ok" } else { "MISSED" }
        );
        outln!(
            "    of which inspection                            median {:.3} s",
            median(&mut inspect_ms)
        );
        outln!(
            "(p) peer: nearest-surface query of every point      median {peer_s:.3} s   m/p = {:.2}",
            med / peer_s
        );
    }
    Ok(ExitCode::SUCCESS)
}
