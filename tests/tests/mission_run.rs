//! The robot's mission for real (`eds mission run`): sweeps simulated along a route through
//! AC20-FZK-Haus's ground floor with three injected defects (`eds mission simulate`), fed into
//! the mission's directory the way a sensor driver does (renamed into place, a few at a time),
//! inspected against the IFC, recorded as signed sweep records, the defects flagged by the
//! mission itself, the uplink running in the same process (`--sync`):
//!
//! 1. offline (the link file says `down`): the first defect is flagged on board, nothing
//!    leaves;
//! 2. VDES (time-compressed, through the link simulator, cut every few seconds): the held flag
//!    leaves, and the next two defects reach an external `mosquitto_sub` within 2 s of their
//!    sweep's record;
//! 3. docked (Ethernet): the rest of the route, the mission report, and the backlog; the
//!    process exits by itself when the cloud's receipt covers the ledger.
//!
//! Then every record is at the cloud exactly once, the bundle verifies with `eds-verify`, each
//! defect was flagged exactly once (no flag for a clean sweep), and the malformed sweeps were
//! recorded as refused with their reasons. A second test SIGKILLs a mission mid-route and
//! SIGTERMs (pauses) it, and checks that nothing is lost or recorded twice.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use eds_edge::ledger::Ledger;
use eds_proto::record::{Record, RecordKind};
use eds_shared::sign::record_hash;
use eds_tests::ingest::*;
use eds_tests::linksim::{LinkConfig, LinkSim, Schedule};
use eds_tests::{bin, shared_data};
use serde_json::Value;

const WALL: &str = "3jjW3rL656ex34Gws22EfM";

/// Three defects on two walls of the ground floor (shared with infra/demo.sh).
const DEFECTS: &str = include_str!("../../infra/scenarios/fzk-mission-defects.toml");

/// The route's waypoints (a jump where a wall is between two).
const ROUTE: [&str; 8] = [
    "1.0,8.0,1.2",
    "3.3,8.0,1.2",
    "4.7,8.0,1.2",
    "7.3,8.0,1.2",
    "9.0,5.0,1.2",
    "11.0,8.5,1.2",
    "1.0,2.0,1.2",
    "11.0,2.0,1.2",
];

fn ifc() -> PathBuf {
    shared_data().join("ifc/AC20-FZK-Haus.ifc")
}

/// Writes the inspection and mission configurations; returns the mission.toml path.
fn write_mission(dir: &Path, id: &str, sync: Option<&str>) -> PathBuf {
    std::fs::write(
        dir.join("inspect.toml"),
        format!(
            "ifc_path = {:?}\n[filter]\nstoreys = [\"Erdgeschoss\"]\n[clusters]\nmin_points = 10\n",
            ifc().display().to_string()
        ),
    )
    .unwrap();
    let mut text = format!(
        "[mission]\nid = {id:?}\nroute = \"AC20-FZK-Haus ground floor\"\ninspection = \"inspect.toml\"\n\n[source]\ndir = \"sweeps\"\n\n[ledger]\ndb = \"ledger\"\nkey = \"device.key\"\ndevice_id = \"robot-7\"\n\n[output]\ndir = \"out\"\n"
    );
    if let Some(s) = sync {
        text.push_str(s);
    }
    let path = dir.join("mission.toml");
    std::fs::write(&path, text).unwrap();
    std::fs::create_dir_all(dir.join("sweeps")).unwrap();
    path
}

/// Simulates `n` sweeps along the route into `dir/all` (with `END`), malformed ones as given.
fn simulate(dir: &Path, n: usize, malformed: &str) -> Value {
    std::fs::write(dir.join("defects.toml"), DEFECTS).unwrap();
    let mut args: Vec<String> = [
        "mission",
        "simulate",
        "--ifc",
        ifc().to_str().unwrap(),
        "--storey",
        "Erdgeschoss",
        "--out",
        dir.join("all").to_str().unwrap(),
        "--defects",
        dir.join("defects.toml").to_str().unwrap(),
        "--truth",
        dir.join("truth.json").to_str().unwrap(),
        "--sweeps",
        &n.to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for w in ROUTE {
        args.push("--waypoint".into());
        args.push(w.into());
    }
    if !malformed.is_empty() {
        args.push("--malformed".into());
        args.push(malformed.into());
    }
    let out = Command::new(bin("eds")).args(&args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap()
}

/// Moves sweeps `from..=to` (sidecar first, then the cloud: the driver's convention) from
/// `dir/all` into `dir/sweeps`; with `end`, the END file too.
fn feed(dir: &Path, from: usize, to: usize, end: bool) {
    for i in from..=to {
        for ext in ["pose.json", "ply"] {
            let name = format!("sweep-{i:06}.{ext}");
            std::fs::rename(dir.join("all").join(&name), dir.join("sweeps").join(&name))
                .unwrap_or_else(|e| panic!("feeding {name}: {e}"));
        }
    }
    if end {
        std::fs::rename(dir.join("all/END"), dir.join("sweeps/END")).unwrap();
    }
}

/// A running `eds mission run --json`: its events, line by line.
struct Run {
    child: Child,
    events: mpsc::Receiver<Value>,
    seen: Vec<Value>,
}

impl Run {
    fn start(config: &Path, sync: bool) -> Run {
        let mut cmd = Command::new(bin("eds"));
        cmd.args(["mission", "run", "--json", "-c"]).arg(config);
        if sync {
            cmd.arg("--sync");
        }
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start eds mission run");
        let stdout = child.stdout.take().unwrap();
        let (tx, events) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let v: Value = serde_json::from_str(&line)
                    .unwrap_or_else(|e| panic!("not a JSON event ({e}): {line}"));
                if tx.send(v).is_err() {
                    break;
                }
            }
        });
        Run {
            child,
            events,
            seen: Vec::new(),
        }
    }

    /// Waits for an event matching `pred` (events before it are kept in `seen`).
    fn wait(&mut self, what: &str, timeout: Duration, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let v = self.events.recv_timeout(left).unwrap_or_else(|e| {
                panic!(
                    "waiting for {what}: {e}; events so far: {:?}",
                    self.seen.last()
                )
            });
            self.seen.push(v.clone());
            if pred(&v) {
                return v;
            }
        }
    }

    fn sweep_done(&mut self, name: &str, timeout: Duration) -> Value {
        let n = name.to_owned();
        self.wait(&format!("sweep {name}"), timeout, move |v| {
            v["event"] == "sweep" && v["sweep"] == n.as_str()
        })
    }

    fn finish(mut self, timeout: Duration) -> (i32, Vec<Value>) {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                while let Ok(v) = self.events.recv_timeout(Duration::from_millis(200)) {
                    self.seen.push(v);
                }
                return (st.code().unwrap_or(-1), self.seen);
            }
            assert!(Instant::now() < deadline, "eds mission run did not exit");
            while let Ok(v) = self.events.try_recv() {
                self.seen.push(v);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A temporary folder; with EDS_TEST_KEEP set, left behind for a look.
fn workdir() -> tempfile::TempDir {
    let mut t = tempfile::Builder::new()
        .prefix("eds-mission-")
        .tempdir()
        .unwrap();
    if std::env::var_os("EDS_TEST_KEEP").is_some() {
        eprintln!("keeping {}", t.path().display());
        t.disable_cleanup(true);
    }
    t
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

/// Every record of the ledger: (sequence, kind, payload JSON, hash).
fn records(db: &Path) -> Vec<(u64, RecordKind, Value, [u8; 32])> {
    let l = Ledger::open_existing(db).unwrap();
    let n = l.len().unwrap();
    l.range(0..n)
        .map(|it| {
            let (seq, bytes) = it.unwrap();
            let (r, _) = Record::decode(&bytes).unwrap();
            let v = serde_json::from_slice(&r.body.payload).unwrap_or(Value::Null);
            (seq, r.body.kind, v, record_hash(&bytes))
        })
        .collect()
}

fn dist(a: &Value, b: &[f64; 3]) -> f64 {
    let p: Vec<f64> = ["x_m", "y_m", "z_m"]
        .iter()
        .map(|k| a[*k].as_f64().unwrap())
        .collect();
    ((p[0] - b[0]).powi(2) + (p[1] - b[1]).powi(2) + (p[2] - b[2]).powi(2)).sqrt()
}

/// Checks the flags against the truth: one per defect, each near its defect.
fn check_flags(recs: &[(u64, RecordKind, Value, [u8; 32])], truth: &Value) -> Vec<u64> {
    let flags: Vec<_> = recs.iter().filter(|r| r.1 == RecordKind::Flag).collect();
    let defects = truth["defects"].as_array().unwrap();
    assert_eq!(
        flags.len(),
        defects.len(),
        "one flag per defect: {:?}",
        flags.iter().map(|f| &f.2).collect::<Vec<_>>()
    );
    for d in defects {
        let c: Vec<f64> = d["centroid"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let c = [c[0], c[1], c[2]];
        let near = flags
            .iter()
            .filter(|f| dist(&f.2["location"], &c) < 0.3 && f.2["element"] == d["element"])
            .count();
        assert_eq!(near, 1, "defect {d} flagged {near} times");
    }
    flags.iter().map(|f| f.0).collect()
}

#[test]
fn a_real_mission_flags_each_defect_once_over_the_radio_and_syncs_on_dock() {
    let s = services();
    let tmp = workdir();
    let dir = tmp.path();
    let device = "robot-7";
    let pubkey = keygen(&dir.join("device.key"));
    let truth = simulate(dir, 300, "truncated@45,nan_pose@120,empty@170,mm@260");

    let bucket = unique_name("mission-run");
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &s3_store(&bucket),
        &[(device, &pubkey)],
        &mqtt_flags(s, "eds-mission-run-cloud"),
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let upstream = cloud.url.trim_start_matches("http://").to_owned();
    // VDES-TER 8× faster than life on both sides, cut for 600 ms every 4 s.
    let speedup = 8;
    std::fs::write(
        dir.join("profiles.toml"),
        format!(
            "[profiles.vdes-ter]\nrate_bps = {}\nlatency_ms = 100\n",
            307_200 * speedup
        ),
    )
    .unwrap();
    let sim = LinkSim::start(
        upstream.as_str(),
        LinkConfig {
            latency: Duration::from_millis(100),
            schedule: Schedule::Periodic {
                up: Duration::from_secs(4),
                down: Duration::from_millis(600),
            },
            ..LinkConfig::shaped((307_200 * speedup) as u64 * 4 / 10 / 8)
        },
    )
    .expect("start the link simulator");
    let link = dir.join("link");
    std::fs::write(&link, "down\n").unwrap();
    let sync = format!(
        "\n[sync]\nurl = {:?}\nlink_file = \"link\"\n\n[sync.profiles.vdes-ter]\nrate_bps = {}\nlatency_ms = 100\n",
        sim.url(),
        307_200 * speedup
    );
    let mission = write_mission(dir, "fzk-eg-route-1", Some(&sync));
    let sub = Subscriber::start(&s.mqtt_host, s.mqtt_port, &format!("eds/flags/{device}"), 3);

    // 1. Offline: the first defect is flagged on board; nothing reaches the cloud.
    let mut run = Run::start(&mission, true);
    feed(dir, 1, 30, false);
    run.sweep_done("sweep-000030.ply", Duration::from_secs(120));
    let offline_flags: Vec<Value> = run
        .seen
        .iter()
        .filter(|v| v["event"] == "flag")
        .cloned()
        .collect();
    assert_eq!(offline_flags.len(), 1, "{offline_flags:?}");
    assert!(
        sub.next_message(Duration::from_secs(2)).is_none(),
        "a flag left with the link down"
    );
    assert!(cloud_head(&cloud.url, device).is_none_or(|h| h["records"] == 0));

    // 2. VDES with cuts: the held flag leaves; the next defects' flags arrive within 2 s.
    std::fs::write(&link, "vdes-ter\n").unwrap();
    let first = sub.messages(1, Duration::from_secs(30));
    assert_eq!(first[0].2["class"], "depression");
    let (t0, w0) = (Instant::now(), now_ms());
    feed(dir, 31, 200, false);
    run.sweep_done("sweep-000200.ply", Duration::from_secs(240));
    let radio_flags: Vec<Value> = run
        .seen
        .iter()
        .filter(|v| v["event"] == "flag")
        .skip(1)
        .cloned()
        .collect();
    assert_eq!(radio_flags.len(), 2, "{radio_flags:?}");
    let got = sub.messages(2, Duration::from_secs(30));
    for (at, _, msg) in &got {
        let f = radio_flags
            .iter()
            .find(|f| f["sequence"] == msg["sequence"])
            .unwrap_or_else(|| panic!("an unexpected flag at the broker: {msg}"));
        let arrived_ms = w0 + at.duration_since(t0).as_millis() as u64;
        let latency = arrived_ms.saturating_sub(f["recorded_ms"].as_u64().unwrap());
        eprintln!(
            "flag {} reached the broker {latency} ms after its record",
            f["anomaly"]
        );
        assert!(latency <= 2000, "flag {f} took {latency} ms");
    }
    // The backlog waits: VDES does not carry the bulk, and the chain is still going up.

    // 3. Docked: Ethernet; the rest of the route and END; the process exits when synced.
    sim.set_schedule(Schedule::Always);
    sim.set_rate(None, None);
    sim.set_latency(Duration::from_millis(1));
    std::fs::write(&link, "ethernet\n").unwrap();
    feed(dir, 201, 300, true);
    let (code, events) = run.finish(Duration::from_secs(300));
    assert_eq!(code, 0, "{:?}", events.last());
    let ended = events.iter().find(|v| v["event"] == "ended").unwrap();
    assert_eq!(ended["status"], "complete");
    assert_eq!(ended["sweeps"], 300);
    assert_eq!(ended["refused"], 4, "{ended}");
    let synced = events.iter().find(|v| v["event"] == "synced").unwrap();

    let db = dir.join("ledger");
    let recs = records(&db);
    assert_eq!(synced["receipt_size"], recs.len() as u64, "{synced}");
    let flag_seqs = check_flags(&recs, &truth);
    let mut at_broker: Vec<u64> = first
        .iter()
        .chain(&got)
        .map(|(_, _, v)| v["sequence"].as_u64().unwrap())
        .collect();
    at_broker.sort();
    assert_eq!(at_broker, flag_seqs, "every flag at the broker, once");

    // Refused sweeps are recorded with their reasons; the mission went on.
    let refused: Vec<(String, String)> = recs
        .iter()
        .filter(|r| r.1 == RecordKind::Sweep && r.2["status"] == "refused")
        .map(|r| {
            (
                r.2["sweep"].as_str().unwrap().to_owned(),
                r.2["code"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    assert_eq!(
        refused,
        [
            ("sweep-000045.ply", "bad_scan"),
            ("sweep-000120.ply", "bad_pose"),
            ("sweep-000170.ply", "no_points"),
            ("sweep-000260.ply", "frame_mismatch"),
        ]
        .map(|(a, b)| (a.to_owned(), b.to_owned()))
    );
    let sweeps: Vec<&str> = recs
        .iter()
        .filter(|r| r.1 == RecordKind::Sweep)
        .map(|r| r.2["sweep"].as_str().unwrap())
        .collect();
    assert_eq!(sweeps.len(), 300);
    // The signed mission report: the route's verdicts and the anomalies.
    let report = recs.iter().find(|r| r.1 == RecordKind::Report).unwrap();
    assert_eq!(report.2["anomalies"].as_array().unwrap().len(), 3);
    assert!(report.2["failed"]
        .as_array()
        .unwrap()
        .iter()
        .any(|g| g == WALL));

    // Every record at the cloud exactly once, in order; the bundle verifies offline.
    let ledger_hashes: Vec<[u8; 32]> = recs.iter().map(|r| r.3).collect();
    let stored: Vec<[u8; 32]> = cloud_records(&cloud.url, device)
        .iter()
        .map(|r| record_hash(r))
        .collect();
    assert!(
        stored == ledger_hashes,
        "the cloud's chain differs from the ledger"
    );
    assert_eq!(
        s3_keys(&bucket, &format!("records/{device}/")).len(),
        recs.len(),
        "one object per record"
    );
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["records_verified"], recs.len() as u64);
}

#[test]
fn a_mission_killed_or_paused_mid_route_loses_and_duplicates_nothing() {
    let tmp = workdir();
    let dir = tmp.path();
    keygen(&dir.join("device.key"));
    let truth = simulate(dir, 90, "truncated@20");
    let mission = write_mission(dir, "fzk-eg-route-2", None);
    feed(dir, 1, 90, true);

    // SIGKILL after 25 sweeps, mid-route.
    let mut run = Run::start(&mission, false);
    run.sweep_done("sweep-000025.ply", Duration::from_secs(120));
    Command::new("kill")
        .args(["-KILL", &run.child.id().to_string()])
        .status()
        .unwrap();
    let _ = run.child.wait();

    // SIGTERM (pause) after 50: mission_end "paused".
    let mut run = Run::start(&mission, false);
    let started = run.wait("the restart", Duration::from_secs(60), |v| {
        v["event"] == "started"
    });
    assert_eq!(started["resumed"], true);
    assert!(started["sweeps_done"].as_u64().unwrap() >= 25, "{started}");
    run.sweep_done("sweep-000050.ply", Duration::from_secs(120));
    Command::new("kill")
        .args(["-TERM", &run.child.id().to_string()])
        .status()
        .unwrap();
    let (code, events) = run.finish(Duration::from_secs(60));
    assert_eq!(code, 0);
    assert_eq!(events.last().unwrap()["status"], "paused");

    // Resumed: completes the route.
    let (code, events) = Run::start(&mission, false).finish(Duration::from_secs(120));
    assert_eq!(code, 0);
    let ended = events.last().unwrap();
    assert_eq!(ended["status"], "complete", "{ended}");

    let recs = records(&dir.join("ledger"));
    let mut names: Vec<&str> = recs
        .iter()
        .filter(|r| r.1 == RecordKind::Sweep)
        .map(|r| r.2["sweep"].as_str().unwrap())
        .collect();
    assert_eq!(names.len(), 90, "every sweep recorded once");
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 90, "no sweep recorded twice");
    let starts = recs
        .iter()
        .filter(|r| r.1 == RecordKind::MissionStart)
        .count();
    assert_eq!(starts, 3);
    // The defects this part of the route sees, each flagged once across the three runs.
    let flags: Vec<_> = recs.iter().filter(|r| r.1 == RecordKind::Flag).collect();
    let mut anomalies: Vec<u64> = flags
        .iter()
        .map(|f| f.2["anomaly"].as_u64().unwrap())
        .collect();
    anomalies.dedup();
    assert_eq!(anomalies.len(), flags.len(), "no flag raised twice");
    assert!(flags.len() >= 2, "{truth}");

    // The merged route of the interrupted mission covers what an uninterrupted one does.
    let once = tempfile::tempdir().unwrap();
    let d2 = once.path();
    std::fs::copy(dir.join("device.key"), d2.join("device.key")).unwrap();
    let m2 = write_mission(d2, "fzk-eg-route-2", None);
    for e in std::fs::read_dir(dir.join("sweeps")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d2.join("sweeps").join(e.file_name())).unwrap();
    }
    let (_, ev2) = Run::start(&m2, false).finish(Duration::from_secs(120));
    let cov = |e: &Value| e["coverage_pct"].as_f64().unwrap();
    let whole = ev2.last().unwrap();
    assert!(
        (cov(ended) - cov(whole)).abs() < 0.05,
        "coverage {} after a kill and a pause, {} uninterrupted",
        cov(ended),
        cov(whole)
    );
    assert_eq!(
        ended["anomalies"].as_array().unwrap().len(),
        whole["anomalies"].as_array().unwrap().len()
    );

    // The chain verifies.
    let out = Command::new(bin("eds"))
        .args(["ledger", "verify", "--db"])
        .arg(dir.join("ledger"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn a_bad_mission_configuration_names_the_file_and_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    keygen(&dir.join("device.key"));
    let mission = write_mission(dir, "m", None);
    let text = std::fs::read_to_string(&mission).unwrap();
    let cases = [
        (
            text.replace("[output]", "[flags]\nfactor = 0.5\n\n[output]"),
            "[flags] factor = 0.5",
        ),
        (
            text.replace("dir = \"out\"", "dir = \"out\"\ncolour = 1"),
            "unknown field `colour`",
        ),
        (text.replace("id = \"m\"", "id = \"a b\""), "[mission] id"),
        (
            text.replace("dir = \"sweeps\"", "dir = \"nowhere\""),
            "[source] dir",
        ),
        (
            text.replace("device_id = \"robot-7\"", "device_id = \"\""),
            "[ledger] device_id",
        ),
    ];
    for (bad, want) in cases {
        std::fs::write(&mission, &bad).unwrap();
        let out = Command::new(bin("eds"))
            .args(["mission", "run", "-c"])
            .arg(&mission)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(
            err.contains("mission.toml") && err.contains(want),
            "{want}: {err}"
        );
    }
    // --sync without [sync].
    std::fs::write(&mission, &text).unwrap();
    let out = Command::new(bin("eds"))
        .args(["mission", "run", "--sync", "-c"])
        .arg(&mission)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("[sync]"));
    // An inspection configuration with a scan_path is not a mission's.
    let insp = dir.join("inspect.toml");
    let t = std::fs::read_to_string(&insp).unwrap();
    std::fs::write(&insp, format!("scan_path = \"x.ply\"\n{t}")).unwrap();
    let out = Command::new(bin("eds"))
        .args(["mission", "run", "-c"])
        .arg(&mission)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("inspect.toml") && err.contains("scan_path"),
        "{err}"
    );
}

/// The same rule in `eds inspect scan`: a failing anomaly over twice its tolerance adds a flag
/// record (ahead of the report); a clean scan adds none.
#[test]
fn an_inspection_signed_into_the_ledger_flags_an_anomaly_over_twice_its_tolerance() {
    let tmp = workdir();
    let dir = tmp.path();
    keygen(&dir.join("device.key"));
    std::fs::write(
        dir.join("defects.toml"),
        "[[defect]]\nkind = \"depression\"\nelement = \"3jjW3rL656ex34Gws22EfM\"\ncenter = [5.0, 6.0, 1.0]\narea_m2 = 0.08\ndepth_mm = 35\n",
    )
    .unwrap();
    for (name, defects, want) in [("clean", false, 0usize), ("defect", true, 1)] {
        let scan = dir.join(format!("{name}.ply"));
        let mut args = vec![
            "inspect".to_owned(),
            "simulate".into(),
            "--ifc".into(),
            ifc().display().to_string(),
            "--storey".into(),
            "Erdgeschoss".into(),
            "--station=6.0,8.333,1.5".into(),
            "--step-deg".into(),
            "0.3".into(),
            "--out".into(),
            scan.display().to_string(),
        ];
        if defects {
            args.push("--defects".into());
            args.push(dir.join("defects.toml").display().to_string());
        }
        let out = Command::new(bin("eds")).args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let cfg = dir.join(format!("{name}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "ifc_path = {:?}\nscan_path = {:?}\n[filter]\nstoreys = [\"Erdgeschoss\"]\n[output]\ndir = {:?}\n",
                ifc().display().to_string(),
                scan.display().to_string(),
                dir.join(format!("out-{name}")).display().to_string()
            ),
        )
        .unwrap();
        let db = dir.join(format!("ledger-{name}"));
        let out = Command::new(bin("eds"))
            .args(["inspect", "scan", "--json", "-c"])
            .arg(&cfg)
            .arg("--ledger")
            .arg(&db)
            .arg("--key")
            .arg(dir.join("device.key"))
            .args(["--device-id", "site-pc-1"])
            .output()
            .unwrap();
        let v: Value = serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
        let recs = records(&db);
        let flags: Vec<_> = recs.iter().filter(|r| r.1 == RecordKind::Flag).collect();
        assert_eq!(flags.len(), want, "{name}: {v}");
        assert_eq!(v["flag_sequences"].as_array().unwrap().len(), want);
        assert_eq!(recs.last().unwrap().1, RecordKind::Report);
        if let Some(f) = flags.first() {
            assert_eq!(f.2["element"], WALL);
            assert!(dist(&f.2["location"], &[5.0, 5.99, 1.0]) < 0.2, "{}", f.2);
            assert!(f.2["deviation_mm"].as_f64().unwrap() > 20.0);
        }
    }
}

/// The stream source: a driver pushes framed sweeps over a Unix socket and gets an
/// acknowledgement per durable record; the mission is SIGKILLed mid-route, restarted, and the
/// driver resends everything it sent: the recorded sweeps are acknowledged as duplicates, the
/// rest recorded, nothing twice.
#[test]
fn a_streamed_mission_acknowledges_each_sweep_and_takes_a_resend_after_a_kill() {
    let tmp = workdir();
    let dir = tmp.path();
    keygen(&dir.join("device.key"));
    std::fs::write(dir.join("defects.toml"), DEFECTS).unwrap();
    let sock = dir.join("sweeps.sock");
    let mission = write_mission(dir, "fzk-eg-stream", None);
    let text = std::fs::read_to_string(&mission).unwrap().replace(
        "dir = \"sweeps\"",
        &format!("kind = \"stream\"\nlisten = \"unix:{}\"", sock.display()),
    );
    std::fs::write(&mission, text).unwrap();
    let drive = |n: usize| {
        let mut args: Vec<String> = [
            "mission",
            "simulate",
            "--ifc",
            ifc().to_str().unwrap(),
            "--storey",
            "Erdgeschoss",
            "--defects",
            dir.join("defects.toml").to_str().unwrap(),
            "--sweeps",
            &n.to_string(),
            "--malformed",
            "nan_pose@4",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        for w in &ROUTE[..2] {
            args.push("--waypoint".into());
            args.push((*w).into());
        }
        args.push("--stream".into());
        args.push(format!("unix:{}", sock.display()));
        args
    };

    let mut run = Run::start(&mission, false);
    run.wait("the listener", Duration::from_secs(60), |v| {
        v["event"] == "started"
    });
    let mut args = drive(20);
    args.push("--no-end".into());
    let driver = Command::new(bin("eds"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    run.sweep_done("sweep-000008", Duration::from_secs(120));
    Command::new("kill")
        .args(["-KILL", &run.child.id().to_string()])
        .status()
        .unwrap();
    let _ = run.child.wait();
    let _ = driver.wait_with_output();

    // Restarted; the driver resends all 20 and ends the route.
    let run = Run::start(&mission, false);
    std::thread::sleep(Duration::from_secs(3));
    let out = Command::new(bin("eds")).args(drive(20)).output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("duplicate"), "{said}");
    let (code, events) = run.finish(Duration::from_secs(120));
    assert_eq!(code, 0);
    assert_eq!(events.last().unwrap()["status"], "complete");

    let recs = records(&dir.join("ledger"));
    let mut names: Vec<&str> = recs
        .iter()
        .filter(|r| r.1 == RecordKind::Sweep)
        .map(|r| r.2["sweep"].as_str().unwrap())
        .collect();
    assert_eq!(names.len(), 20, "{names:?}");
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 20, "a sweep recorded twice");
    let refused: Vec<_> = recs
        .iter()
        .filter(|r| r.1 == RecordKind::Sweep && r.2["status"] == "refused")
        .map(|r| r.2["code"].as_str().unwrap())
        .collect();
    assert_eq!(refused, ["bad_pose"]);
    let flags = recs.iter().filter(|r| r.1 == RecordKind::Flag).count();
    assert_eq!(flags, 1, "the first defect, once");
}

/// A mission resumed after its state folder was lost: the records stand, the report says
/// which part of the route its coverage leaves out.
#[test]
fn a_mission_resumed_without_its_state_folder_says_what_its_coverage_lacks() {
    let tmp = workdir();
    let dir = tmp.path();
    keygen(&dir.join("device.key"));
    simulate(dir, 8, "");
    let mission = write_mission(dir, "fzk-eg-lost-state", None);
    feed(dir, 1, 3, false);
    let mut run = Run::start(&mission, false);
    run.sweep_done("sweep-000003.ply", Duration::from_secs(120));
    Command::new("kill")
        .args(["-TERM", &run.child.id().to_string()])
        .status()
        .unwrap();
    let (_, events) = run.finish(Duration::from_secs(60));
    assert_eq!(events.last().unwrap()["status"], "paused");
    std::fs::remove_dir_all(dir.join("out/.mission-fzk-eg-lost-state")).unwrap();
    feed(dir, 4, 8, true);
    let out = Command::new(bin("eds"))
        .args(["mission", "run", "-c"])
        .arg(&mission)
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("3 recorded sweep(s) have no merged-route file"),
        "{err}"
    );
    let mj: Value =
        serde_json::from_slice(&std::fs::read(dir.join("out/mission.json")).unwrap()).unwrap();
    assert_eq!(mj["merge_missing_sweeps"], 3);
    assert_eq!(mj["sweeps"], 8);
}
