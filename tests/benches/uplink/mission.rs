//! Mission backlog over shaped links (issue #11 item 8): not one blob but what a robot brings
//! back, recorded with `eds mission synthetic` (sweeps, flags, reports with a JSON report, a
//! heatmap PNG and a bulk scan each), synced by the real `eds sync --once` CLI through the link
//! simulator shaped to each profile, once with no cuts and once cut 9 s up / 2 s down.
//!
//! Per run, against the limits measured in the same run:
//!
//! - **goodput ÷ capacity**: payload the cloud holds at the end (encoded records it stored +
//!   blob bytes it received, read from the cloud, not from the edge's report) ÷ the bytes the
//!   simulated link could carry while up during the run (its capacity counter); classes the
//!   link does not carry are held and count for neither;
//! - **upstream wire ÷ payload**: every byte `eds sync` put on the simulated uplink (HTTP
//!   framing, flag frames, probes, retries and bytes lost in cuts included) ÷ that payload;
//! - **return path**: downstream bytes ÷ upstream bytes on the wire;
//! - **duplicates**: `eds_records_duplicate_total` from the cloud's `/metrics` (a fresh cloud
//!   per run), as % of the mission's records;
//! - cuts, wall time of `eds sync`.
//!
//! Then flag latency on VDES-TER ×2 with a heatmap in flight (append → `mosquitto_sub`, as the
//! flag-latency part of the bench; needs `bash infra/services.sh start`).
//!
//! Missed targets are printed, never asserted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use eds_edge::ledger::Ledger;
use eds_edge::uplink::profile::Profiles;
use eds_proto::record::Record;
use eds_tests::bin;
use eds_tests::ingest::*;
use eds_tests::linksim::{LinkConfig, LinkSim, Schedule};
use serde_json::{json, Value};

use super::{compressed_profile, flag_latency, upstream};

const DEVICE: &str = "bench-mission";

/// The cut pattern of the mission runs.
const UP: Duration = Duration::from_secs(9);
const DOWN: Duration = Duration::from_secs(2);

/// A mission to record: `eds mission synthetic` arguments.
struct MissionKind {
    name: &'static str,
    args: &'static [&'static str],
}

/// The narrow links' mission: `eds mission synthetic` defaults (4 h, a sweep every 2 s, a flag
/// every 15 min, 3 reports of 40 KB JSON + 400 KB PNG + 3 MB scan; 7,221 records, 1.9 MB of
/// them). VDES-TER carries the records, JSON and heatmaps (3.2 MB, 104 s at ×2 of 15.4 kB/s);
/// S-VDES the records and JSON (2.0 MB, 80 s at ×4 of 6.25 kB/s).
const NARROW: MissionKind = MissionKind {
    name: "4 h, 3 reports × (40 KB JSON + 400 KB PNG + 3 MB scan)",
    args: &[],
};

/// The wide links' mission: 4 h, 6 reports of 40 KB JSON + 2 MB PNG + 50 MB scan. VSAT carries
/// all but the scans (14.1 MB, 81 s at 175 kB/s); Starlink everything (314 MB: 84 s at the
/// 3.75 MB/s of the baseline's profile, 168 s at 1.875 MB/s). The same mission before and after
/// a change, so the runs compare.
const WIDE: MissionKind = MissionKind {
    name: "4 h, 6 reports × (40 KB JSON + 2 MB PNG + 50 MB scan)",
    args: &[
        "--reports",
        "6",
        "--heatmap-bytes",
        "2000000",
        "--scan-bytes",
        "50000000",
    ],
};

/// `--quick`: half-hour missions, 5–15 s of link each.
const NARROW_QUICK: MissionKind = MissionKind {
    name: "0.5 h, 1 report × (40 KB JSON + 100 KB PNG + 1 MB scan)",
    args: &[
        "--hours",
        "0.5",
        "--reports",
        "1",
        "--heatmap-bytes",
        "100000",
        "--scan-bytes",
        "1000000",
    ],
};

const WIDE_QUICK: MissionKind = MissionKind {
    name: "0.5 h, 1 report × (40 KB JSON + 1 MB PNG + 20 MB scan)",
    args: &[
        "--hours",
        "0.5",
        "--reports",
        "1",
        "--heatmap-bytes",
        "1000000",
        "--scan-bytes",
        "20000000",
    ],
};

/// Targets (DESIGN.md §9 / issue #11).
struct Targets {
    /// Goodput ÷ capacity at least.
    goodput: Option<f64>,
    /// Downstream ÷ upstream at most.
    return_path: Option<f64>,
}

/// Upstream bytes on the wire ÷ payload, at most.
const WIRE_TARGET: f64 = 1.05;
/// Duplicate records at the cloud, % of the records, at most.
const DUP_TARGET_PCT: f64 = 1.0;
/// Flag latency on VDES with a heatmap in flight, seconds, at most.
const FLAG_TARGET_S: f64 = 1.0;

struct Case {
    profile: &'static str,
    speedup: u64,
    wide: bool,
    targets: Targets,
}

const CASES: [Case; 4] = [
    Case {
        profile: "vdes-ter",
        speedup: 2,
        wide: false,
        targets: Targets {
            goodput: Some(0.9),
            return_path: Some(0.05),
        },
    },
    Case {
        profile: "starlink-maritime",
        speedup: 1,
        wide: true,
        targets: Targets {
            goodput: Some(0.9),
            return_path: None,
        },
    },
    Case {
        profile: "vsat",
        speedup: 1,
        wide: true,
        targets: Targets {
            goodput: Some(0.8),
            return_path: None,
        },
    },
    Case {
        profile: "s-vdes",
        speedup: 4,
        wide: false,
        targets: Targets {
            goodput: None,
            return_path: Some(0.05),
        },
    },
];

/// A recorded mission, copied for every run.
struct Recorded {
    _tmp: tempfile::TempDir,
    db: PathBuf,
    key: PathBuf,
    pubkey: String,
    summary: Value,
    record_s: f64,
}

fn record(kind: &MissionKind) -> Recorded {
    let tmp = tempfile::tempdir().unwrap();
    let key = tmp.path().join("device.key");
    let pubkey = keygen(&key);
    let db = tmp.path().join("ledger");
    let start = Instant::now();
    let out = Command::new(bin("eds"))
        .args(["mission", "synthetic", "--db"])
        .arg(&db)
        .arg("--key")
        .arg(&key)
        .args(["--device-id", DEVICE])
        .args(kind.args)
        .output()
        .expect("run eds mission synthetic");
    assert!(
        out.status.success(),
        "eds mission synthetic: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Value = serde_json::from_slice(&out.stdout).expect("mission summary JSON");
    Recorded {
        _tmp: tmp,
        db,
        key,
        pubkey,
        summary,
        record_s: start.elapsed().as_secs_f64(),
    }
}

/// A blob of a record: `(hash, length, class)`.
type Blob = ([u8; 32], u64, &'static str);

/// The mission as the cloud should end up holding it: per record its encoded length and its
/// blobs.
struct Contents {
    records: Vec<(u64, Vec<Blob>)>,
}

fn class_of(media_type: &str) -> &'static str {
    match media_type {
        "application/json" => "reports",
        "image/png" => "heatmaps",
        _ => "bulk",
    }
}

fn contents(db: &Path) -> Contents {
    let ledger = Ledger::open_existing(db).unwrap();
    let len = ledger.len().unwrap();
    let records = ledger
        .range(0..len)
        .map(|item| {
            let bytes = item.unwrap().1;
            let (record, _) = Record::decode(&bytes).unwrap();
            let blobs = record
                .body
                .blobs
                .iter()
                .map(|b| (b.blake3, b.length, class_of(b.media_type.as_str())))
                .collect();
            (bytes.len() as u64, blobs)
        })
        .collect();
    Contents { records }
}

/// Bytes of a blob the cloud holds (its length when complete, else its received ranges).
fn blob_received(url: &str, hash: &[u8; 32], len: u64) -> u64 {
    let (status, body) = http_get(&format!("{url}/v1/blobs/{}", hex::encode(hash)));
    if status != 200 {
        return 0;
    }
    let v: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
    if v["complete"] == true {
        return len;
    }
    v["received"]
        .as_array()
        .map(|r| {
            r.iter()
                .map(|x| x[1].as_u64().unwrap_or(0) - x[0].as_u64().unwrap_or(0))
                .sum()
        })
        .unwrap_or(0)
}

/// Payload the cloud holds, by class (`record-headers`: the encoded records it stored), and
/// the bytes of the classes the link does not carry.
fn cloud_payload(url: &str, c: &Contents, carried: &[String]) -> (Value, u64, u64, bool) {
    let stored = cloud_head(url, DEVICE).map_or(0, |h| h["records"].as_u64().unwrap_or(0));
    let mut by_class: std::collections::BTreeMap<&str, u64> = Default::default();
    let mut held = 0;
    let mut all = stored == c.records.len() as u64;
    for (seq, (len, blobs)) in c.records.iter().enumerate() {
        if (seq as u64) < stored {
            *by_class.entry("record-headers").or_default() += len;
        }
        for (hash, blen, class) in blobs {
            if !carried.iter().any(|k| k == class) {
                held += blen;
                continue;
            }
            let got = blob_received(url, hash, *blen);
            all &= got == *blen;
            *by_class.entry(class).or_default() += got;
        }
    }
    let total = by_class.values().sum();
    (json!(by_class), total, held, all)
}

/// A counter of the cloud's `/metrics` (0 when absent).
fn metric(url: &str, name: &str) -> u64 {
    let (_, body) = http_get(&format!("{url}/metrics"));
    String::from_utf8_lossy(&body)
        .lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| {
            let (series, value) = l.rsplit_once(' ')?;
            (series == name).then(|| value.trim().parse::<f64>().ok())?
        })
        .map_or(0, |v| v as u64)
}

struct Row {
    profile: String,
    speedup: u64,
    shaped: u64,
    latency_ms: u32,
    cuts_label: &'static str,
    payload: u64,
    held: u64,
    complete: bool,
    ok: bool,
    gave_up: Option<f64>,
    wall_s: f64,
    cuts: u64,
    goodput: f64,
    wire: f64,
    return_path: f64,
    dup_pct: f64,
    detail: Value,
}

fn run_case(case: &Case, m: &Recorded, contents: &Contents, cut: bool) -> Row {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let db = dir.join("ledger");
    copy_dir(&m.db, &db);
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(DEVICE, &m.pubkey)],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let profile = Profiles::builtin().get(case.profile).unwrap().clone();
    let carried: Vec<String> = profile
        .classes
        .iter()
        .map(|c| c.as_str().to_owned())
        .collect();
    let rate = (profile.shaped_rate_bytes_per_s() * case.speedup as f64) as u64;
    let schedule = if cut {
        Schedule::Periodic { up: UP, down: DOWN }
    } else {
        Schedule::Always
    };
    let sim = LinkSim::start(
        upstream(&cloud).as_str(),
        LinkConfig {
            latency: Duration::from_millis(u64::from(profile.latency_ms)),
            schedule,
            ..LinkConfig::shaped(rate)
        },
    )
    .unwrap();
    let profiles = dir.join("profiles.toml");
    std::fs::write(&profiles, compressed_profile(&profile, case.speedup)).unwrap();

    // A run that does not finish (a livelock under cuts) is stopped after three times its
    // link time plus a minute, and reported with what the cloud holds by then.
    let carried_bytes: u64 = contents
        .records
        .iter()
        .map(|(len, blobs)| {
            len + blobs
                .iter()
                .filter(|(_, _, class)| carried.iter().any(|k| k == class))
                .map(|(_, blen, _)| blen)
                .sum::<u64>()
        })
        .sum();
    let deadline = Duration::from_secs_f64(60.0 + 3.0 * carried_bytes as f64 / rate as f64);
    let stdout = dir.join("sync.out");
    let stderr = dir.join("sync.err");
    let before = sim.stats();
    let start = Instant::now();
    let mut child = Command::new(bin("eds"))
        .args(["sync", "--once", "--json", "--db"])
        .arg(&db)
        .args(["--url", &sim.url(), "--key"])
        .arg(&m.key)
        .args(["--link", case.profile, "--profiles"])
        .arg(&profiles)
        .stdout(std::fs::File::create(&stdout).unwrap())
        .stderr(std::fs::File::create(&stderr).unwrap())
        .spawn()
        .expect("run eds sync");
    let mut gave_up = false;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if !gave_up && start.elapsed() >= deadline {
            // SIGTERM: the sync stops and prints its report.
            gave_up = true;
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
        }
        if gave_up && start.elapsed() >= deadline + Duration::from_secs(15) {
            let _ = child.kill();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let wall_s = start.elapsed().as_secs_f64();
    // Let the connections `eds sync` left close, so every byte is counted.
    let settle = Instant::now();
    while sim.stats().open > 0 && settle.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let after = sim.stats();
    let report: Value = std::fs::read_to_string(&stdout)
        .unwrap_or_default()
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null);
    let ok = status.success() && !gave_up;
    if !ok {
        let err = std::fs::read_to_string(&stderr).unwrap_or_default();
        let tail: Vec<&str> = err.lines().rev().take(5).collect();
        eprintln!(
            "eds sync over {} {} ({status}): {report}\n{}",
            case.profile,
            if gave_up {
                format!("stopped after {:.0} s", deadline.as_secs_f64())
            } else {
                "failed".to_owned()
            },
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }

    let (by_class, payload, held, all) = cloud_payload(&cloud.url, contents, &carried);
    let records = contents.records.len() as u64;
    let duplicates = metric(&cloud.url, "eds_records_duplicate_total");
    let stored_metric = metric(&cloud.url, "eds_records_stored_total");
    let capacity = after.uplink.capacity.unwrap_or(0) - before.uplink.capacity.unwrap_or(0);
    let up = after.uplink.read - before.uplink.read;
    let down = after.downlink.read - before.downlink.read;
    let ratio = |a: u64, b: u64| if b > 0 { a as f64 / b as f64 } else { 0.0 };
    let (sent, engine_acked, failed) = report["classes"]
        .as_object()
        .map(|m| {
            m.values().fold((0, 0, 0), |(s, a, f), c| {
                (
                    s + c["bytes_sent"].as_u64().unwrap_or(0),
                    a + c["bytes_acked"].as_u64().unwrap_or(0),
                    f + c["bytes_failed"].as_u64().unwrap_or(0),
                )
            })
        })
        .unwrap_or((0, 0, 0));
    Row {
        profile: case.profile.to_owned(),
        speedup: case.speedup,
        shaped: rate,
        latency_ms: profile.latency_ms,
        cuts_label: if cut { "9 s up / 2 s down" } else { "none" },
        payload,
        held,
        complete: all,
        ok,
        gave_up: gave_up.then_some(deadline.as_secs_f64()),
        wall_s,
        cuts: after.cuts - before.cuts,
        goodput: ratio(payload, capacity),
        wire: ratio(up, payload),
        return_path: ratio(down, up),
        dup_pct: 100.0 * ratio(duplicates, records),
        detail: json!({
            "profile": case.profile,
            "cuts": if cut { "9s/2s" } else { "none" },
            "exit": status.code(),
            "stopped_after_s": gave_up.then_some(deadline.as_secs_f64()),
            "records": records,
            "stored_metric": stored_metric,
            "duplicates": duplicates,
            "payload_by_class": by_class,
            "held_bytes": held,
            "all_carried_at_cloud": all,
            "capacity_bytes": capacity,
            "link_time_s": ratio(payload, rate),
            "up_s": after.up_s - before.up_s,
            "uplink": {"read": up, "lost": after.uplink.lost - before.uplink.lost},
            "downlink": {"read": down, "lost": after.downlink.lost - before.downlink.lost},
            "connections": after.connections - before.connections,
            "refused": after.refused - before.refused,
            "engine": {
                "bytes_sent": sent,
                "bytes_acked": engine_acked,
                "bytes_failed": failed,
                "failures": report["failures"],
                "complete": report["complete"],
                "held": report["held"],
                "elapsed_ms": report["elapsed_ms"],
            },
        }),
    }
}

fn mb(b: u64) -> String {
    format!("{:.2} MB", b as f64 / 1e6)
}

/// `value (≥ target met)`, `value (≤ target **missed**)` or `value (—)`.
fn judged(value: String, target: Option<(bool, String)>) -> String {
    match target {
        None => value,
        Some((met, t)) => format!("{value} ({t} {})", if met { "met" } else { "**missed**" }),
    }
}

fn print_table(rows: &[Row], cases: &[Case]) {
    println!(
        "\n| profile (shaped rate, latency) | cuts | payload at the cloud (held) | its link time s | wall s | cuts seen | goodput ÷ capacity | upstream wire ÷ payload | downstream ÷ upstream | duplicate records |"
    );
    println!("|---|---|---:|---:|---:|---:|---|---|---|---|");
    for r in rows {
        let case = cases.iter().find(|c| c.profile == r.profile).unwrap();
        let name = if r.speedup > 1 {
            format!("{} ×{}", r.profile, r.speedup)
        } else {
            r.profile.clone()
        };
        let goodput = judged(
            format!("{:.3}", r.goodput),
            case.targets
                .goodput
                .map(|t| (r.goodput >= t, format!("≥ {t:.2}"))),
        );
        let wire = judged(
            format!("{:.3}", r.wire),
            Some((r.wire <= WIRE_TARGET, format!("≤ {WIRE_TARGET:.2}"))),
        );
        let ret = judged(
            format!("{:.3}", r.return_path),
            case.targets
                .return_path
                .map(|t| (r.return_path <= t, format!("≤ {t:.2}"))),
        );
        let dup = judged(
            format!("{:.2} %", r.dup_pct),
            Some((r.dup_pct <= DUP_TARGET_PCT, format!("≤ {DUP_TARGET_PCT} %"))),
        );
        let mut payload = format!("{} ({})", mb(r.payload), mb(r.held));
        if let Some(after) = r.gave_up {
            payload.push_str(&format!(" **unfinished: stopped after {after:.0} s**"));
        } else if !r.ok {
            payload.push_str(" **sync failed**");
        } else if !r.complete {
            payload.push_str(" **incomplete**");
        }
        println!(
            "| {name} ({:.1} kB/s, {} ms) | {} | {payload} | {:.1} | {:.1} | {} | {goodput} | {wire} | {ret} | {dup} |",
            r.shaped as f64 / 1e3,
            r.latency_ms,
            r.cuts_label,
            r.payload as f64 / r.shaped as f64,
            r.wall_s,
            r.cuts,
        );
    }
}

/// The mission part: every profile with and without cuts, then flag latency on VDES.
pub fn run(quick: bool) {
    let started = Instant::now();
    println!(
        "# mission backlog over shaped links ({})",
        if quick { "quick" } else { "full" }
    );
    let (narrow_kind, wide_kind) = if quick {
        (&NARROW_QUICK, &WIDE_QUICK)
    } else {
        (&NARROW, &WIDE)
    };
    let mut missions = Vec::new();
    for kind in [narrow_kind, wide_kind] {
        let m = record(kind);
        let c = contents(&m.db);
        println!(
            "mission {:?}: recorded in {:.1} s: {}",
            kind.name, m.record_s, m.summary
        );
        missions.push((m, c));
    }
    // `--only a,b`: only these profiles (and no flag-latency part).
    let only: Option<Vec<String>> = std::env::args()
        .skip_while(|a| a != "--only")
        .nth(1)
        .map(|v| v.split(',').map(str::to_owned).collect());
    let mut rows = Vec::new();
    for case in &CASES {
        if only
            .as_ref()
            .is_some_and(|o| !o.iter().any(|n| n == case.profile))
        {
            continue;
        }
        let (m, c) = &missions[usize::from(case.wide)];
        for cut in [false, true] {
            let row = run_case(case, m, c, cut);
            println!("{}", row.detail);
            rows.push(row);
        }
    }
    println!("\n## mission sync per profile (eds sync --once through the link simulator)");
    print_table(&rows, &CASES);
    if only.is_some() {
        return;
    }

    println!("\n## flag latency on VDES with a heatmap in flight (target ≤ 1 s, append → broker)");
    let vdes = Profiles::builtin().get("vdes-ter").unwrap().clone();
    let (flags, heatmap) = if quick { (3, 400_000) } else { (8, 1_000_000) };
    let mut lat = flag_latency(&vdes, 2, ("heatmap.png", "image/png", heatmap), flags);
    lat.sort_by(f64::total_cmp);
    let max = lat.last().copied().unwrap_or(0.0);
    let p50 = lat[lat.len() / 2];
    println!("\n| link | in flight | flags | p50 | max | target ≤ {FLAG_TARGET_S} s |");
    println!("|---|---|---:|---:|---:|---|");
    println!(
        "| vdes-ter ×2 ({:.1} kB/s, {} ms) | {} heatmap.png | {flags} | {p50:.3} s | {max:.3} s | {} |",
        vdes.shaped_rate_bytes_per_s() * 2.0 / 1e3,
        vdes.latency_ms,
        mb(heatmap as u64),
        if max <= FLAG_TARGET_S {
            "met"
        } else {
            "**missed**"
        }
    );
    println!(
        "\nmission part: {:.0} s wall",
        started.elapsed().as_secs_f64()
    );
}
