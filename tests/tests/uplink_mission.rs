//! The UC-2 robot: a time-compressed 4-hour mission recorded offline (`eds mission synthetic`:
//! 7,200 sweeps, a flag every 15 minutes, three multi-MB reports), then synced by `eds sync
//! --watch` through the link simulator to a real `eds-cloud serve` on the moto Object Lock
//! bucket, with flags fanned out to the shared Mosquitto:
//!
//! 1. over VDES-TER (time-compressed 8×: the profile's rate and the simulator's both scaled),
//!    the simulated link cut every few seconds — flags, records, JSON reports and heatmaps go,
//!    bulk scans are held;
//! 2. then docked: the link-state file says `ethernet` and the simulator drops its shaping and
//!    cuts, and the running sync picks it up and ships the bulk.
//!
//! Afterwards the cloud holds every record exactly once and the chain verifies with
//! `eds-verify`; every flag reached an external `mosquitto_sub` before any bulk byte left the
//! robot; and no acknowledged byte was sent twice (bytes sent − bytes of cut requests = bytes
//! acknowledged = what the mission holds, per class).
//!
//! A second test SIGKILLs `eds sync` in the middle of a big blob and restarts it: it resumes
//! from what the cloud acknowledged.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use eds_edge::ledger::Ledger;
use eds_proto::record::Record;
use eds_shared::sign::record_hash;
use eds_tests::bin;
use eds_tests::ingest::*;
use eds_tests::linksim::{LinkConfig, LinkSim, Schedule};
use serde_json::Value;

/// Time compression of the VDES phase.
const SPEEDUP: u64 = 8;
/// vdes-ter's nominal rate (bits/s) and effective factor × channel share (profile.rs: 0.8 × 0.5).
const VDES_BPS: u64 = 307_200;
const VDES_FACTOR: f64 = 0.4;

fn record_mission(dir: &Path, device: &str, args: &[&str]) -> (PathBuf, PathBuf, String, Value) {
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");
    let out = Command::new(bin("eds"))
        .args(["mission", "synthetic", "--db"])
        .arg(&db)
        .arg("--key")
        .arg(&key)
        .args(["--device-id", device])
        .args(args)
        .output()
        .expect("run eds mission synthetic");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Value = serde_json::from_slice(&out.stdout).expect("mission summary JSON");
    (db, key, pubkey, summary)
}

fn spawn_sync(db: &Path, url: &str, key: &Path, extra: &[&str]) -> Child {
    Command::new(bin("eds"))
        .args(["sync", "--json", "--db"])
        .arg(db)
        .args(["--url", url, "--key"])
        .arg(key)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start eds sync")
}

fn finish(child: Child) -> (i32, Value, String) {
    let out = child.wait_with_output().expect("wait for eds sync");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let json = stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null);
    (
        out.status.code().unwrap_or(-1),
        json,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn sync_state(db: &Path) -> Value {
    std::fs::read(db.join("uplink/state.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(Value::Null)
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) -> Duration {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
    start.elapsed()
}

fn n(v: &Value, path: &[&str]) -> u64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_u64().unwrap_or(0)
}

/// The blobs the ledger's records reference, as `(hash, length, media type)`.
fn blobs_of(db: &Path) -> Vec<([u8; 32], u64, String)> {
    let ledger = Ledger::open_existing(db).unwrap();
    let len = ledger.len().unwrap();
    let mut out = Vec::new();
    for item in ledger.range(0..len) {
        let (record, _) = Record::decode(&item.unwrap().1).unwrap();
        for b in &record.body.blobs {
            out.push((b.blake3, b.length, b.media_type.as_str().to_owned()));
        }
    }
    out
}

fn blob_complete(url: &str, hash: &[u8; 32]) -> bool {
    let (status, body) = http_get(&format!("{url}/v1/blobs/{}", hex::encode(hash)));
    status == 200 && serde_json::from_slice::<Value>(&body).is_ok_and(|v| v["complete"] == true)
}

#[test]
fn a_four_hour_mission_syncs_over_a_cut_vdes_link_then_docks_onto_ethernet() {
    let s = services();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-mission-1";
    let (db, key, pubkey, mission) = record_mission(
        dir,
        device,
        &[
            "--hours",
            "4",
            "--scan-bytes",
            "2000000",
            "--heatmap-bytes",
            "300000",
        ],
    );
    let records = n(&mission, &["records"]);
    assert!(n(&mission, &["sweeps"]) >= 7200, "{mission}");
    let flags: Vec<u64> = mission["flags"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(flags.len(), 16, "{mission}");

    let bucket = unique_name("mission");
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &s3_store(&bucket),
        &[(device, &pubkey)],
        &mqtt_flags(s, "eds-mission-cloud"),
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let upstream = cloud.url.trim_start_matches("http://").to_owned();

    // VDES, 8× faster than life on both sides: the profile and the simulated radio.
    let shaped = (VDES_BPS * SPEEDUP) as f64 * VDES_FACTOR / 8.0;
    let profiles = dir.join("profiles.toml");
    std::fs::write(
        &profiles,
        format!(
            "[profiles.vdes-ter]\nrate_bps = {}\nlatency_ms = 100\n",
            VDES_BPS * SPEEDUP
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
            ..LinkConfig::shaped(shaped as u64)
        },
    )
    .expect("start the link simulator");
    let link = dir.join("link");
    std::fs::write(&link, "vdes-ter\n").unwrap();

    let sub = Subscriber::start(
        &s.mqtt_host,
        s.mqtt_port,
        &format!("eds/flags/{device}"),
        16,
    );
    let started = Instant::now();
    let sync = spawn_sync(
        &db,
        &sim.url(),
        &key,
        &[
            "--watch",
            "--link-file",
            link.to_str().unwrap(),
            "--profiles",
            profiles.to_str().unwrap(),
            "--progress-s",
            "0.5",
        ],
    );

    // Flags first: all 16 reach the broker while the chain is still going up.
    let got = sub.messages(16, Duration::from_secs(120));
    let flags_done = started.elapsed();
    let head_at_flags = cloud_head(&cloud.url, device).map_or(0, |h| n(&h, &["records"]));
    assert!(
        head_at_flags < records,
        "the flags arrived only after the whole chain ({head_at_flags} records stored)"
    );

    // VDES carries the chain, the JSON reports and the heatmaps, not the bulk scans.
    // The mission's blobs (read from the ledger while the sync runs: it holds the ledger only
    // briefly, and `Ledger::open` waits for the lock).
    let blobs = blobs_of(&db);
    let carried: Vec<_> = blobs
        .iter()
        .filter(|(_, _, t)| t != "application/octet-stream")
        .collect();
    let bulk: Vec<_> = blobs
        .iter()
        .filter(|(_, _, t)| t == "application/octet-stream")
        .collect();
    let vdes_time = wait_for("the VDES phase", Duration::from_secs(300), || {
        carried.iter().all(|(h, _, _)| blob_complete(&cloud.url, h))
    });
    assert!(bulk.iter().all(|(h, _, _)| !blob_complete(&cloud.url, h)));
    let vdes_stats = sim.stats();
    assert!(vdes_stats.cuts >= 3, "{vdes_stats:?}");

    // Dock: the router says ethernet, the simulated link becomes a fast, steady one.
    sim.set_schedule(Schedule::Always);
    sim.set_rate(None, None);
    sim.set_latency(Duration::from_millis(1));
    std::fs::write(&link, "ethernet\n").unwrap();
    let docked = Instant::now();
    wait_for("the dock sync", Duration::from_secs(300), || {
        let st = sync_state(&db);
        st["receipt_size"] == records && st["complete"] == true
            || bulk.iter().all(|(h, _, _)| blob_complete(&cloud.url, h))
                && n(&st, &["receipt_size"]) == records
    });
    let dock_time = docked.elapsed();
    // SIGTERM: the watching sync stops and prints its report.
    let pid = sync.id().to_string();
    Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    let (code, report, stderr) = finish(sync);
    assert_eq!(code, 0, "{report}\n{stderr}");
    eprintln!(
        "flags at {flags_done:?}; VDES phase {vdes_time:?} ({} cuts, uptime {:.2}); dock sync {dock_time:?}",
        vdes_stats.cuts, vdes_stats.uptime_fraction
    );

    // Every record exactly once, in order; the chain verifies.
    let ledger_hashes: Vec<[u8; 32]> = {
        let l = Ledger::open_existing(&db).unwrap();
        ledger_hashes(&l)
    };
    let stored: Vec<[u8; 32]> = cloud_records(&cloud.url, device)
        .iter()
        .map(|r| record_hash(r))
        .collect();
    assert_eq!(stored.len() as u64, records);
    assert!(
        stored == ledger_hashes,
        "the cloud's chain differs from the ledger"
    );
    assert_eq!(
        s3_keys(&bucket, &format!("records/{device}/")).len() as u64,
        records,
        "one object per record"
    );
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(n(&verdict, &["records_verified"]), records);

    // Every flag, identified by its record hash.
    let mut got_hashes: Vec<String> = got
        .iter()
        .map(|(_, _, v)| v["record_hash"].as_str().unwrap().to_owned())
        .collect();
    got_hashes.sort();
    let mut want: Vec<String> = flags
        .iter()
        .map(|s| hex::encode(ledger_hashes[*s as usize]))
        .collect();
    want.sort();
    assert_eq!(got_hashes, want);

    // Flags before bulk: no bulk byte was sent before the last flag arrived (bulk waited for
    // the dock), and the report says the first bulk acknowledgement came after the dock.
    assert!(flags_done < docked - started);
    let bulk_first_ack = n(&report, &["classes", "bulk", "first_ack_ms"]);
    assert!(
        Duration::from_millis(bulk_first_ack) >= docked - started,
        "bulk acknowledged at {bulk_first_ack} ms, before the dock at {:?}",
        docked - started
    );

    // No acknowledged byte sent twice: per class everything is acknowledged exactly, and what
    // was sent is at most that plus the bytes of requests a cut interrupted (a re-sent
    // acknowledged byte would push it over; bytes the cloud kept of cut chunks pull it under).
    let want_bytes = [
        ("reports", n(&mission, &["json_bytes"])),
        ("heatmaps", n(&mission, &["png_bytes"])),
        ("bulk", n(&mission, &["bulk_bytes"])),
    ];
    for (class, total) in want_bytes {
        let c = &report["classes"][class];
        assert_eq!(n(c, &["bytes_acked"]), total, "{class}: {c}");
        assert!(
            n(c, &["bytes_sent"]) <= total + n(c, &["bytes_failed"]),
            "{class}: {c}"
        );
    }
    // Record batches: every acknowledged byte was acknowledged by its own answer or, for a
    // batch whose answer a cut lost, found stored by the cloud's head afterwards (salvaged,
    // never sent again).
    let rh = &report["classes"]["record-headers"];
    assert_eq!(
        n(rh, &["bytes_sent"]) - n(rh, &["bytes_failed"]) + n(rh, &["bytes_salvaged"]),
        n(rh, &["bytes_acked"]),
        "{rh}"
    );
    assert_eq!(report["links"][0], "vdes-ter", "{report}");
    assert!(
        report["links"]
            .as_array()
            .unwrap()
            .iter()
            .any(|l| l == "ethernet"),
        "{report}"
    );
    assert_eq!(n(&report, &["receipt", "size"]), records, "{report}");
}

#[test]
fn a_killed_sync_resumes_from_what_the_cloud_acknowledged() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-mission-2";
    let (db, key, pubkey, mission) = record_mission(
        dir,
        device,
        &[
            "--hours",
            "1",
            "--reports",
            "1",
            "--scan-bytes",
            "6000000",
            "--heatmap-bytes",
            "100000",
        ],
    );
    let records = n(&mission, &["records"]);
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(device, &pubkey)],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let upstream = cloud.url.trim_start_matches("http://").to_owned();
    let sim = LinkSim::start(upstream.as_str(), LinkConfig::shaped(1_500_000)).unwrap();
    // Ethernet with small chunks, so a kill lands between acknowledged chunks of the scan.
    let profiles = dir.join("profiles.toml");
    std::fs::write(
        &profiles,
        "[profiles.ethernet]\nchunk_bytes = 262144\nrate_bps = 12000000\n",
    )
    .unwrap();
    let args = [
        "--link",
        "ethernet",
        "--profiles",
        profiles.to_str().unwrap(),
    ];
    let (scan, scan_len, _) = blobs_of(&db)
        .into_iter()
        .find(|(_, _, t)| t == "application/octet-stream")
        .expect("the scan blob");
    let mut first = spawn_sync(&db, &sim.url(), &key, &args);
    let status_url = format!("{}/v1/blobs/{}", cloud.url, hex::encode(scan));
    let received = |url: &str| -> u64 {
        let (code, body) = http_get(url);
        if code != 200 {
            return 0;
        }
        let v: Value = serde_json::from_slice(&body).unwrap();
        v["received"]
            .as_array()
            .map(|r| {
                r.iter()
                    .map(|x| x[1].as_u64().unwrap() - x[0].as_u64().unwrap())
                    .sum()
            })
            .unwrap_or(0)
    };
    wait_for("a third of the scan", Duration::from_secs(120), || {
        assert!(
            first.try_wait().unwrap().is_none(),
            "the sync ended before the kill"
        );
        received(&status_url) >= scan_len / 3
    });
    first.kill().unwrap();
    let _ = first.wait();
    // A chunk whose body was already on the wire may still land: let the server finish it.
    std::thread::sleep(Duration::from_millis(500));
    let had = received(&status_url);
    assert!(had < scan_len, "killed too late");

    let second = spawn_sync(&db, &sim.url(), &key, &args);
    let (code, report, stderr) = finish(second);
    assert_eq!(code, 0, "{report}\n{stderr}");
    assert_eq!(report["complete"], true, "{report}");
    let bulk = &report["classes"]["bulk"];
    // Only what the cloud lacked was sent again (plus nothing: no cut on this link).
    assert_eq!(n(bulk, &["bytes_sent"]), scan_len - had, "{bulk}");
    assert_eq!(n(&report, &["cloud_records"]), records);
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
    assert!(
        Ledger::open_existing(&db)
            .unwrap()
            .receipts()
            .get(records.to_be_bytes())
            .unwrap()
            .is_some(),
        "the receipt is stored in the ledger"
    );
}

/// AIS carries nothing but beacons: a sync over it sends one 26-byte beacon per flag and holds
/// the rest; the cloud lists them as unauthenticated until the chain arrives (over Ethernet
/// here), which authenticates them.
#[test]
fn over_ais_only_beacons_go_and_the_chain_authenticates_them_later() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-mission-3";
    let (db, key, pubkey, mission) = record_mission(
        dir,
        device,
        &["--hours", "0.5", "--flag-every-s", "600", "--reports", "0"],
    );
    let flags = mission["flags"].as_array().unwrap().len();
    assert_eq!(flags, 3, "{mission}");
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        &[(device, &pubkey)],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let beacons = || -> Vec<Value> {
        let (code, body) = http_get(&format!("{}/v1/devices/{device}/beacons", cloud.url));
        assert_eq!(code, 200, "{}", String::from_utf8_lossy(&body));
        let v: Value = serde_json::from_slice(&body).unwrap();
        v["beacons"].as_array().unwrap().clone()
    };

    let (code, report, stderr) = finish(spawn_sync(&db, &cloud.url, &key, &["--link", "ais"]));
    assert_eq!(code, 0, "{report}\n{stderr}");
    assert_eq!(report["complete"], false, "{report}");
    assert!(
        report["held"].as_str().unwrap().contains("record-headers"),
        "{report}"
    );
    assert_eq!(
        n(&report, &["classes", "beacon", "bytes_acked"]),
        26 * flags as u64
    );
    assert!(
        cloud_head(&cloud.url, device).is_none(),
        "no record went over AIS"
    );
    let listed = beacons();
    assert_eq!(listed.len(), flags);
    assert!(
        listed.iter().all(|b| b["authenticated"] == false),
        "{listed:?}"
    );

    let (code, report, stderr) = finish(spawn_sync(&db, &cloud.url, &key, &["--link", "ethernet"]));
    assert_eq!(code, 0, "{report}\n{stderr}");
    assert_eq!(report["complete"], true, "{report}");
    let listed = beacons();
    assert!(
        listed.iter().all(|b| b["authenticated"] == true),
        "{listed:?}"
    );
}
