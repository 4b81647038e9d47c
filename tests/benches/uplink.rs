//! Uplink benchmarks (DESIGN.md §9), each against the physical limit measured in the same run:
//!
//! - **goodput ÷ shaped rate, per profile, with cuts**: one `eds sync` run per link profile
//!   through the link simulator shaped to that profile's rate, cut on a schedule; goodput is
//!   the payload the cloud acknowledged divided by what the simulated link could carry while
//!   it was up (its capacity counter);
//! - **flag latency during a bulk upload**: the uplink engine in this process over a shared
//!   ledger uploads a large blob while flags are appended; latency is append → the event on an
//!   external `mosquitto_sub`;
//! - **dock sync**: the 4-hour mission backlog over the Ethernet profile (simulator at its
//!   shaped rate), wall time to the receipt, beside the link time for the same bytes;
//! - **mission backlog over shaped links** (`mission.rs` beside this file): a recorded mission
//!   (`eds mission synthetic`) synced by the `eds sync` CLI per profile, with and without a
//!   9 s up / 2 s down cut pattern: goodput, wire overhead both ways, duplicates at the cloud;
//!   and flag latency on VDES with a heatmap in flight.
//!
//! Run: `bash infra/services.sh start && cargo bench -p eds-tests --bench uplink` (add
//! `-- --quick` for a short smoke run; `-- mission` for the mission part alone, `-- mission
//! --quick` for its small mission, `-- mission --only vdes-ter,vsat` for some profiles). The ingest is `eds-cloud serve` on a local WORM store
//! (release build), so the link, not moto, is what is measured; the mission test in
//! tests/tests/uplink_mission.rs runs the same flow against moto.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use eds_edge::ledger::{Entry, Ledger};
use eds_edge::uplink::engine::{Engine, LedgerAccess, SyncOptions};
use eds_edge::uplink::link_state::LinkSource;
use eds_edge::uplink::profile::{LinkProfile, Profiles};
use eds_proto::record::{DeviceId, RecordKind};
use eds_tests::bin;
use eds_tests::ingest::*;
use eds_tests::linksim::{LinkConfig, LinkSim, Schedule};
use serde_json::Value;

// In a folder of its own: a file beside this one would be a bench target of its own.
#[path = "uplink/mission.rs"]
mod mission;

struct Setup {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    key_path: PathBuf,
    key: ed25519_dalek::SigningKey,
    cloud: Cloud,
}

fn setup(device: &str, flags: bool) -> Setup {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_owned();
    let key_path = dir.join("device.key");
    let pubkey = keygen(&key_path);
    let key = eds_shared::keys::read_secret_key(&key_path).unwrap();
    let extra = if flags {
        let s = services();
        format!(
            "[flags]\nretry_interval_secs = 1\n\n[flags.mqtt]\nhost = {:?}\nport = {}\nclient_id = {:?}\n",
            s.mqtt_host,
            s.mqtt_port,
            unique_name("eds-bench-cloud")
        )
    } else {
        String::new()
    };
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(device, &pubkey)],
        &extra,
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    Setup {
        _tmp: tmp,
        dir,
        key_path,
        key,
        cloud,
    }
}

fn upstream(cloud: &Cloud) -> String {
    cloud.url.trim_start_matches("http://").to_owned()
}

fn sync_once(db: &Path, url: &str, key: &Path, extra: &[&str]) -> Value {
    let out = Command::new(bin("eds"))
        .args(["sync", "--json", "--db"])
        .arg(db)
        .args(["--url", url, "--key"])
        .arg(key)
        .args(extra)
        .output()
        .expect("run eds sync");
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Value = text
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null);
    assert!(
        out.status.success(),
        "eds sync failed: {v}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    v
}

/// A `--profiles` TOML time-compressing `profile` by `speedup`: rate and chunk size scaled
/// together, so a chunk takes as long as on the real link and the round trip weighs the same.
/// A link with passes (s-vdes) is made continuous: the simulator stands for the link during a
/// pass, and the bench's cut schedule, not the wall clock, says when it is down.
fn compressed_profile(profile: &LinkProfile, speedup: u64) -> String {
    format!(
        "[profiles.{}]\nrate_bps = {}\nchunk_bytes = {}\n{}",
        profile.name,
        profile.rate_bps * speedup,
        profile.chunk_bytes as u64 * speedup,
        if profile.passes.is_some() {
            "passes = \"none\"\n"
        } else {
            ""
        }
    )
}

fn acked(report: &Value) -> u64 {
    report["classes"]
        .as_object()
        .map(|m| {
            m.values()
                .map(|c| c["bytes_acked"].as_u64().unwrap_or(0))
                .sum()
        })
        .unwrap_or(0)
}

/// Goodput of one profile: a report with a `len`-byte JSON blob, through the simulator shaped
/// to the profile's rate (× `speedup` on both sides), cut as `schedule` says.
fn goodput(profile: &LinkProfile, len: usize, speedup: u64, schedule: Schedule) -> (f64, Value) {
    let device = "bench-goodput";
    let s = setup(device, false);
    let db = s.dir.join("ledger");
    {
        let ledger = Ledger::open(&db).unwrap();
        let dev = DeviceId::new(device).unwrap();
        ledger
            .append(
                &s.key,
                Entry::new(RecordKind::Report, dev).with_blob(
                    "report.json",
                    "application/json",
                    pseudo_random("goodput", len),
                ),
            )
            .unwrap();
    }
    let rate = (profile.shaped_rate_bytes_per_s() * speedup as f64) as u64;
    let sim = LinkSim::start(
        upstream(&s.cloud).as_str(),
        LinkConfig {
            latency: Duration::from_millis(u64::from(profile.latency_ms)),
            schedule,
            ..LinkConfig::shaped(rate)
        },
    )
    .unwrap();
    // Time-compressed: rate and chunk scale together, so a chunk takes as long as on the real
    // link and the round trip weighs the same.
    let profiles = s.dir.join("profiles.toml");
    std::fs::write(&profiles, compressed_profile(profile, speedup)).unwrap();
    let before = sim.stats();
    let report = sync_once(
        &db,
        &sim.url(),
        &s.key_path,
        &[
            "--link",
            &profile.name,
            "--profiles",
            profiles.to_str().unwrap(),
        ],
    );
    let stats = sim.stats();
    let capacity =
        (stats.uplink.capacity.unwrap_or(u64::MAX) - before.uplink.capacity.unwrap_or(0)) as f64;
    let payload = acked(&report);
    // Whole run: the payload over what the link could carry while `eds sync` ran (its start-up
    // round trips and the receipt included). Transfer: from the first to the last
    // acknowledgement of the blob, over the link's capacity in that time.
    let run = payload as f64 / capacity;
    let c = &report["classes"]["reports"];
    let window_s = (c["last_ack_ms"].as_f64().unwrap_or(0.0)
        - c["first_ack_ms"].as_f64().unwrap_or(0.0))
        / 1000.0;
    let chunk = (profile.chunk_bytes as u64 * speedup).min(len as u64);
    let transfer = (payload.saturating_sub(chunk)) as f64
        / (window_s * rate as f64 * stats.uptime_fraction).max(1.0);
    (
        transfer,
        serde_json::json!({
            "profile": profile.name,
            "speedup": speedup,
            "shaped_bytes_per_s": rate,
            "payload_bytes": payload,
            "run_s": stats.elapsed_s - before.elapsed_s,
            "run_ratio": run,
            "transfer_s": window_s,
            "transfer_ratio": transfer,
            "uptime": stats.uptime_fraction,
            "cuts": stats.cuts,
            "bytes_lost_in_cuts": c["bytes_failed"],
        }),
    )
}

/// Flags appended during a bulk upload: append → `mosquitto_sub` latency. `speedup` > 1
/// time-compresses the link as [`goodput`] does (rate and chunk size scaled, latency kept).
fn flag_latency(
    profile: &LinkProfile,
    speedup: u64,
    (name, media_type, bulk_bytes): (&str, &str, usize),
    flags: usize,
) -> Vec<f64> {
    let device = "bench-flags";
    let s = setup(device, true);
    let db = s.dir.join("ledger");
    let ledger = Arc::new(Ledger::open(&db).unwrap());
    let dev = DeviceId::new(device).unwrap();
    ledger
        .append(
            &s.key,
            Entry::new(RecordKind::Report, dev.clone()).with_blob(
                name,
                media_type,
                pseudo_random("bulk", bulk_bytes),
            ),
        )
        .unwrap();
    let rate = (profile.shaped_rate_bytes_per_s() * speedup as f64) as u64;
    let sim = LinkSim::start(
        upstream(&s.cloud).as_str(),
        LinkConfig {
            latency: Duration::from_millis(u64::from(profile.latency_ms)),
            ..LinkConfig::shaped(rate)
        },
    )
    .unwrap();
    let svc = services();
    let sub = Subscriber::start(
        &svc.mqtt_host,
        svc.mqtt_port,
        &format!("eds/flags/{device}"),
        flags,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = SyncOptions::new(sim.url(), LinkSource::Fixed(profile.name.clone()));
    if speedup > 1 {
        options.profiles = Profiles::from_toml(&compressed_profile(profile, speedup)).unwrap();
    }
    options.key = Some(s.key.clone());
    options.watch = true;
    options.refresh = Duration::from_millis(50);
    options.stop = Some(stop.clone());
    let engine = Engine::new(LedgerAccess::Shared(ledger.clone()), options).unwrap();
    let runner = std::thread::spawn(move || engine.run(&mut |_| {}));
    // Let the bulk upload get going, then raise flags one by one.
    std::thread::sleep(Duration::from_secs(2));
    let mut sent = Vec::new();
    for i in 0..flags {
        let payload = serde_json::json!({
            "deviation_mm": 20.0 + i as f64,
            "class": "dent",
            "location": {"x_m": 1.0, "y_m": 2.0, "z_m": 0.5},
        });
        let at = Instant::now();
        let a = ledger
            .append(
                &s.key,
                Entry::new(RecordKind::Flag, dev.clone())
                    .with_payload(payload.to_string().into_bytes()),
            )
            .unwrap();
        sent.push((hex::encode(a.hash), at));
        std::thread::sleep(Duration::from_millis(1500));
    }
    let got = sub.messages(flags, Duration::from_secs(120));
    stop.store(true, Ordering::Relaxed);
    let _ = runner.join();
    let mut lat = Vec::new();
    for (hash, at) in &sent {
        let (arrived, _, _) = got
            .iter()
            .find(|(_, _, v)| v["record_hash"] == hash.as_str())
            .expect("every flag arrives");
        lat.push(arrived.saturating_duration_since(*at).as_secs_f64());
    }
    lat
}

/// The 4-hour mission over the Ethernet profile: wall time to the receipt.
fn dock_sync() -> Value {
    let device = "bench-dock";
    let s = setup(device, false);
    let db = s.dir.join("ledger");
    let out = Command::new(bin("eds"))
        .args(["mission", "synthetic", "--db"])
        .arg(&db)
        .arg("--key")
        .arg(&s.key_path)
        .args(["--device-id", device])
        .output()
        .unwrap();
    assert!(out.status.success());
    let mission: Value = serde_json::from_slice(&out.stdout).unwrap();
    let ethernet = Profiles::builtin().get("ethernet").unwrap().clone();
    let rate = ethernet.shaped_rate_bytes_per_s() as u64;
    let sim = LinkSim::start(
        upstream(&s.cloud).as_str(),
        LinkConfig {
            latency: Duration::from_millis(u64::from(ethernet.latency_ms)),
            ..LinkConfig::shaped(rate)
        },
    )
    .unwrap();
    let start = Instant::now();
    let report = sync_once(&db, &sim.url(), &s.key_path, &["--link", "ethernet"]);
    let wall = start.elapsed().as_secs_f64();
    let bytes = acked(&report);
    serde_json::json!({
        "records": mission["records"],
        "payload_bytes": bytes,
        "wall_s": wall,
        "link_time_s": bytes as f64 / rate as f64,
        "receipt": report["receipt"]["size"],
        "target_s": 300,
    })
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    if std::env::args().any(|a| a == "mission") {
        mission::run(quick);
        return;
    }
    // `--only a,b`: only these goodput profiles, and nothing else.
    let only: Option<Vec<String>> = std::env::args()
        .skip_while(|a| a != "--only")
        .nth(1)
        .map(|v| v.split(',').map(str::to_owned).collect());
    let profiles = Profiles::builtin();
    println!(
        "# uplink benchmarks ({})",
        if quick { "quick" } else { "full" }
    );

    println!("\n## goodput ÷ shaped rate, with cuts (target ≥ 0.90)");
    // (profile, payload bytes, time compression): about 40 s of link time each in full runs.
    let cases: &[(&str, usize, u64)] = if quick {
        &[("vdes-ter", 200_000, 4), ("ethernet", 20_000_000, 1)]
    } else {
        &[
            ("vdes-ter", 1_200_000, 2),
            ("s-vdes", 1_000_000, 4),
            ("vsat", 7_000_000, 1),
            ("starlink-maritime", 150_000_000, 1),
            ("ethernet", 200_000_000, 1),
        ]
    };
    for &(name, len, speedup) in cases {
        if only.as_ref().is_some_and(|o| !o.iter().any(|n| n == name)) {
            continue;
        }
        let p = profiles.get(name).unwrap();
        for (label, schedule) in [
            ("no cuts", Schedule::Always),
            (
                "cut 1 s every 15 s",
                Schedule::Periodic {
                    up: Duration::from_secs(14),
                    down: Duration::from_secs(1),
                },
            ),
        ] {
            let (ratio, detail) = goodput(p, len, speedup, schedule);
            println!(
                "{name:<18} {label:<20} transfer goodput/capacity = {ratio:.3} {}  {detail}",
                if ratio >= 0.9 { "ok" } else { "MISSED" }
            );
        }
    }

    if only.is_some() {
        return;
    }
    println!("\n## flag latency during a bulk upload (target ≤ 1 s, append → broker)");
    // A blob the link carries: bulk on shore Wi-Fi, a heatmap on VSAT (which holds bulk).
    let flag_cases: &[(&str, (&str, &str, usize))] = if quick {
        &[(
            "shore-wifi",
            ("scan.ply", "application/octet-stream", 30_000_000),
        )]
    } else {
        &[
            (
                "shore-wifi",
                ("scan.ply", "application/octet-stream", 60_000_000),
            ),
            ("vsat", ("heatmap.png", "image/png", 10_000_000)),
        ]
    };
    for &(name, blob) in flag_cases {
        let p = profiles.get(name).unwrap();
        let n = if quick { 3 } else { 8 };
        let bulk = blob.2;
        let mut lat = flag_latency(p, 1, blob, n);
        lat.sort_by(f64::total_cmp);
        let max = lat.last().copied().unwrap_or(0.0);
        println!(
            "{name:<18} {n} flags during a {bulk}-byte bulk upload: p50 {:.3} s, max {max:.3} s {}",
            lat[lat.len() / 2],
            if max <= 1.0 { "ok" } else { "MISSED" }
        );
    }

    if !quick {
        println!(
            "\n## dock sync: the 4-hour mission backlog over the Ethernet profile (target < 300 s)"
        );
        let d = dock_sync();
        println!("{d}");
    }

    println!();
    mission::run(quick);
}
