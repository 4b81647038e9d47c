//! `eds mission simulate`: a robot's sweeps along a route through an IFC model, written the
//! way a sensor driver feeds `eds mission run`'s directory source (docs/formats.md §19): for
//! each stop, the pose sidecar and then the cloud (sensor frame), each renamed into place; at
//! the end an `END` file. Defects (the `eds inspect simulate` defects file) are part of the
//! as-built model, so they appear in the sweeps that see them. `--malformed` injects broken
//! sweeps (the refusals a mission must record and survive).

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use eds_inspect::distance::DesignIndex;
use eds_inspect::geom::{RayCast, V3};
use eds_inspect::model::Filter;
use eds_inspect::pipeline;
use eds_inspect::sim::{self, SimConfig};

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// IFC design model.
    #[arg(long)]
    ifc: PathBuf,
    /// Directory to write the sweeps into (created; the mission's `[source] dir`).
    #[arg(long, required_unless_present = "stream", conflicts_with = "stream")]
    out: Option<PathBuf>,
    /// Send the sweeps as frames to a mission's stream source instead (`127.0.0.1:PORT` or
    /// `unix:/path`; docs/formats.md §19.2), and wait for every acknowledgement.
    #[arg(long)]
    stream: Option<String>,
    /// Defects TOML (`[[defect]]` tables, as for `eds inspect simulate`).
    #[arg(long)]
    defects: Option<PathBuf>,
    /// Storey the route runs through (name).
    #[arg(long)]
    storey: Option<String>,
    /// Route waypoints `x,y,z` (design frame), in order; repeatable. Default: a serpentine
    /// through the storey's scanner grid.
    #[arg(long, value_parser = super::inspect::parse_v3)]
    waypoint: Vec<[f64; 3]>,
    /// Grid spacing of the default route, metres.
    #[arg(long, default_value_t = 2.5)]
    spacing: f64,
    /// Number of sweeps along the route.
    #[arg(long, default_value_t = 60)]
    sweeps: usize,
    /// Sweeps per second (0: as fast as they are simulated).
    #[arg(long, default_value_t = 0.0)]
    rate_hz: f64,
    /// Angular step of the sensor, degrees.
    #[arg(long, default_value_t = 1.0)]
    step_deg: f64,
    /// Range noise, 1 σ, millimetres.
    #[arg(long, default_value_t = 2.0)]
    noise_mm: f64,
    /// Sensor range, metres.
    #[arg(long, default_value_t = 15.0)]
    max_range: f64,
    /// RNG seed (each sweep adds its index).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// First sweep number (names are `sweep-NNNNNN.ply`).
    #[arg(long, default_value_t = 1)]
    first: usize,
    /// Do not write `END` after the last sweep (the route goes on, or is resumed).
    #[arg(long)]
    no_end: bool,
    /// Broken sweeps, `KIND@N` (comma-separated or repeated): `truncated` (the cloud cut in
    /// half), `nan_pose`, `empty` (no points), `mm` (coordinates in millimetres).
    #[arg(long, value_delimiter = ',')]
    malformed: Vec<String>,
    /// Ground truth JSON to write (the route and the realised defects).
    #[arg(long)]
    truth: Option<PathBuf>,
}

/// One stop of the route: position and heading (yaw about +z, radians).
fn route(design_scene: &dyn RayCast, stations: &[V3], n: usize) -> Vec<(V3, f64)> {
    if stations.len() == 1 || n <= 1 {
        return (0..n).map(|_| (stations[0], 0.0)).collect();
    }
    // Legs between consecutive stations; a leg through a wall is a jump (no stops on it).
    let legs: Vec<(V3, V3, bool)> = stations
        .windows(2)
        .map(|w| {
            let d = sub(w[1], w[0]);
            let len = norm(d);
            let open = len > 0.0 && design_scene.cast(w[0], d.map(|c| c / len), len).is_none();
            (w[0], w[1], open)
        })
        .collect();
    let walk: f64 = legs
        .iter()
        .map(|(a, b, open)| if *open { norm(sub(*b, *a)) } else { 0.0 })
        .sum();
    let jumps = legs.iter().filter(|l| !l.2).count();
    // Stops on open legs by length; each jump's destination is a stop too.
    let mut out = Vec::with_capacity(n);
    let per_m = (n.saturating_sub(jumps + 1)) as f64 / walk.max(1e-9);
    let mut heading = 0.0;
    out.push((stations[0], heading));
    for (a, b, open) in &legs {
        let d = sub(*b, *a);
        heading = d[1].atan2(d[0]);
        if *open {
            let k = ((norm(d) * per_m).round() as usize).max(1);
            for i in 1..=k {
                let t = i as f64 / k as f64;
                out.push(([a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]], heading));
            }
        } else {
            out.push((*b, heading));
        }
    }
    // Exactly n: thin evenly, or dwell at the end.
    if out.len() > n {
        let m = out.len();
        out = (0..n).map(|i| out[i * (m - 1) / (n - 1)]).collect();
    }
    while out.len() < n {
        let last = *out.last().expect("a stop");
        out.push(last);
    }
    out
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: V3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// Serpentine order of grid stations (rows by y, alternate rows reversed).
fn serpentine(mut s: Vec<V3>) -> Vec<V3> {
    s.sort_by(|a, b| a[1].total_cmp(&b[1]).then(a[0].total_cmp(&b[0])));
    let mut rows: Vec<Vec<V3>> = Vec::new();
    for p in s {
        match rows.last_mut() {
            Some(r) if (r[0][1] - p[1]).abs() < 1e-6 => r.push(p),
            _ => rows.push(vec![p]),
        }
    }
    rows.into_iter()
        .enumerate()
        .flat_map(|(i, mut r)| {
            if i % 2 == 1 {
                r.reverse();
            }
            r
        })
        .collect()
}

/// Writes `bytes` to `dir/name` under a temporary name, then renames it into place.
fn put(dir: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes).with_context(|| format!("{}", tmp.display()))?;
    std::fs::rename(&tmp, dir.join(name)).with_context(|| format!("{}", dir.join(name).display()))
}

pub fn simulate(a: SimulateArgs) -> Result<ExitCode> {
    let mut malformed: Vec<(String, usize)> = Vec::new();
    for m in &a.malformed {
        let (kind, n) = m
            .split_once('@')
            .ok_or_else(|| anyhow!("--malformed {m:?}: expected KIND@N"))?;
        let n: usize = n
            .parse()
            .map_err(|e| anyhow!("--malformed {m:?}: sweep number: {e}"))?;
        if !["truncated", "nan_pose", "empty", "mm"].contains(&kind) {
            bail!("--malformed {m:?}: kind {kind:?}: expected truncated, nan_pose, empty or mm");
        }
        malformed.push((kind.to_owned(), n));
    }
    if !(a.step_deg.is_finite() && a.step_deg > 0.0) {
        bail!("--step-deg {}: must be a positive number", a.step_deg);
    }
    let filter = Filter {
        storeys: a.storey.iter().cloned().collect(),
        ..Filter::default()
    };
    let design = pipeline::load_design(&a.ifc, &filter)
        .map_err(|e| anyhow!("{e}"))?
        .full;
    let defects = match &a.defects {
        Some(p) => super::inspect::read_defects(p)?,
        None => Vec::new(),
    };
    let built = sim::try_as_built(&design, &defects).map_err(|e| anyhow!("{e}"))?;
    let scene = DesignIndex::build(&built);
    let design_scene = DesignIndex::build(&design);
    let stations = if a.waypoint.is_empty() {
        serpentine(sim::stations_on_grid(
            &design,
            &design_scene,
            a.spacing,
            1.2,
            a.storey.as_deref(),
        ))
    } else {
        a.waypoint.clone()
    };
    if stations.is_empty() {
        bail!("no route: none of the grid positions is inside the building; give --waypoint x,y,z");
    }
    let stops = route(&design_scene, &stations, a.sweeps.max(1));
    let mut sink = match (&a.out, &a.stream) {
        (Some(dir), _) => {
            std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
            Sink::Dir(dir.clone())
        }
        (None, Some(addr)) => {
            if malformed.iter().any(|(k, _)| k == "truncated") {
                bail!("--malformed truncated@N: a stream frame cut short is a broken connection, not a sweep (use --out)");
            }
            Sink::Stream(StreamSink::connect(addr)?)
        }
        (None, None) => bail!("give --out DIR or --stream ADDR"),
    };
    let t0 = Instant::now();
    let mut realised = Vec::new();
    let mut points_total = 0usize;
    for (i, (pos, yaw)) in stops.iter().enumerate() {
        let number = a.first + i;
        let mut cfg = SimConfig::tls(vec![*pos]);
        cfg.angular_step_deg = a.step_deg;
        cfg.noise_sigma_m = a.noise_mm / 1000.0;
        cfg.max_range_m = a.max_range;
        cfg.seed = a.seed.wrapping_add(number as u64);
        cfg.coverage_spacing_m = 0.25;
        let s = sim::try_simulate(&design, &scene, &cfg, &defects).map_err(|e| anyhow!("{e}"))?;
        if i == 0 {
            realised = s.truth.defects.clone();
        }
        let bad = malformed
            .iter()
            .find(|(_, n)| *n == number)
            .map(|(k, _)| k.as_str());
        // Sensor frame: v = Rᵀ (p − t), R a yaw about +z.
        let (sn, cs) = yaw.sin_cos();
        let scale = if bad == Some("mm") { 1000.0 } else { 1.0 };
        let local: Vec<V3> = if bad == Some("empty") {
            Vec::new()
        } else {
            s.points
                .iter()
                .map(|p| {
                    let d = sub(*p, *pos);
                    [
                        (cs * d[0] + sn * d[1]) * scale,
                        (-sn * d[0] + cs * d[1]) * scale,
                        d[2] * scale,
                    ]
                })
                .collect()
        };
        points_total += local.len();
        let name = format!("sweep-{number:06}");
        let half = (yaw / 2.0).sin_cos();
        let position = if bad == Some("nan_pose") {
            serde_json::json!([pos[0], null, pos[2]])
        } else {
            serde_json::json!(pos)
        };
        let now_ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        let mut pose = serde_json::json!({
            "timestamp_ms": now_ms,
            "position": position,
            "orientation": [0.0, 0.0, half.0, half.1],
        });
        if bad == Some("nan_pose") {
            // JSON has no NaN: the driver's NaN arrives as null (or a string).
            pose["position"] = serde_json::json!([pos[0], "NaN", pos[2]]);
        }
        match &mut sink {
            Sink::Dir(dir) => {
                put(
                    dir,
                    &format!("{name}.pose.json"),
                    pose.to_string().as_bytes(),
                )?;
                let mut ply = Vec::new();
                {
                    let mut w = BufWriter::new(&mut ply);
                    eds_inspect::scan::write_ply(&mut w, &local)?;
                }
                if bad == Some("truncated") {
                    ply.truncate(ply.len() / 2);
                }
                put(dir, &format!("{name}.ply"), &ply)?;
            }
            Sink::Stream(st) => {
                pose["sweep"] = name.clone().into();
                pose["count"] = local.len().into();
                st.send(&eds_edge::mission::stream::encode_frame(&pose, &local))?;
            }
        }
        if a.rate_hz > 0.0 {
            let due = t0 + Duration::from_secs_f64((i + 1) as f64 / a.rate_hz);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
    let where_to = match &mut sink {
        Sink::Dir(dir) => {
            if !a.no_end {
                put(dir, "END", b"")?;
            }
            dir.display().to_string()
        }
        Sink::Stream(st) => {
            let acks = st.wait_acks(stops.len(), Duration::from_secs(600))?;
            if !a.no_end {
                st.send(&eds_edge::mission::stream::encode_frame(
                    &serde_json::json!({"end": true}),
                    &[],
                ))?;
            }
            format!("{} ({acks})", a.stream.as_deref().unwrap_or_default())
        }
    };
    if let Some(tp) = &a.truth {
        let truth = serde_json::json!({
            "stops": stops.iter().map(|(p, y)| serde_json::json!({"position": p, "yaw_rad": y})).collect::<Vec<_>>(),
            "defects": realised.iter().map(|d| serde_json::json!({
                "element": d.element, "kind": d.kind, "centroid": d.centroid,
                "magnitude_mm": d.magnitude_m * 1000.0, "area_m2": d.area_m2,
            })).collect::<Vec<_>>(),
            "malformed": malformed.iter().map(|(k, n)| serde_json::json!({"kind": k, "sweep": format!("sweep-{n:06}.ply")})).collect::<Vec<_>>(),
        });
        std::fs::write(tp, serde_json::to_vec_pretty(&truth)?)
            .with_context(|| format!("{}", tp.display()))?;
    }
    outln!(
        "simulated {} sweeps ({} points) along {} route stations in {:.1} s; sent to {where_to}",
        stops.len(),
        points_total,
        stations.len(),
        t0.elapsed().as_secs_f64(),
    );
    Ok(ExitCode::SUCCESS)
}

/// Where simulated sweeps go.
enum Sink {
    Dir(PathBuf),
    Stream(StreamSink),
}

/// A connection to a mission's stream source, with its acknowledgement lines.
struct StreamSink {
    w: Box<dyn std::io::Write + Send>,
    acks: std::sync::mpsc::Receiver<serde_json::Value>,
}

impl StreamSink {
    fn connect(addr: &str) -> Result<StreamSink> {
        use std::io::BufRead;
        let (w, r): (
            Box<dyn std::io::Write + Send>,
            Box<dyn std::io::Read + Send>,
        ) = match eds_edge::mission::stream::Listen::parse(addr)
            .map_err(|e| anyhow!("--stream {e}"))?
        {
            eds_edge::mission::stream::Listen::Tcp(a) => {
                let c = std::net::TcpStream::connect(a).with_context(|| format!("--stream {a}"))?;
                (Box::new(c.try_clone()?), Box::new(c))
            }
            #[cfg(unix)]
            eds_edge::mission::stream::Listen::Unix(p) => {
                let c = std::os::unix::net::UnixStream::connect(&p)
                    .with_context(|| format!("--stream unix:{}", p.display()))?;
                (Box::new(c.try_clone()?), Box::new(c))
            }
            #[cfg(not(unix))]
            eds_edge::mission::stream::Listen::Unix(p) => {
                bail!("{}: no Unix sockets here", p.display())
            }
        };
        let (tx, acks) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(r).lines() {
                let Ok(line) = line else { break };
                let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
                    continue;
                };
                if tx.send(v).is_err() {
                    break;
                }
            }
        });
        Ok(StreamSink { w, acks })
    }

    fn send(&mut self, frame: &[u8]) -> Result<()> {
        self.w.write_all(frame).context("sending a sweep frame")?;
        self.w.flush().context("sending a sweep frame")
    }

    /// Waits for `n` acknowledgements; a summary of their statuses.
    fn wait_acks(&mut self, n: usize, timeout: Duration) -> Result<String> {
        let deadline = Instant::now() + timeout;
        let mut by: std::collections::BTreeMap<String, usize> = Default::default();
        let mut got = 0;
        while got < n {
            let left = deadline.saturating_duration_since(Instant::now());
            let v = self
                .acks
                .recv_timeout(left)
                .map_err(|_| anyhow!("{got} of {n} sweeps acknowledged by the mission"))?;
            if let Some(e) = v.get("error") {
                bail!("the mission closed the stream: {e}");
            }
            *by.entry(v["status"].as_str().unwrap_or("?").to_owned())
                .or_default() += 1;
            got += 1;
        }
        Ok(by
            .iter()
            .map(|(k, v)| format!("{v} {k}"))
            .collect::<Vec<_>>()
            .join(", "))
    }
}
