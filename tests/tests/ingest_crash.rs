//! Crash injection (#10): `eds-cloud serve` on the moto bucket, publishing flags to the shared
//! Mosquitto and to a moto SQS FIFO queue, is SIGKILLed at random points of `eds push` runs of a
//! ledger of flag records with two blobs each, and restarted at once, at least 50 times. A kill
//! lands anywhere: between a record's write and its blob references or outbox entry, inside a
//! chunk upload, between a sink's ack and its marker. In the end every `eds push` completes, every
//! blob is stored, and every flag reached both sinks (deduplicated by record hash, as consumers
//! do).
//!
//! The randomness is seeded from `EDS_CRASH_SEED` (or the clock) and printed.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;
use std::time::{Duration, Instant};

use ed25519_dalek::SigningKey;
use eds_edge::ledger::{Entry, Ledger};
use eds_proto::record::{DeviceId, RecordKind};
use eds_proto::Record;
use eds_shared::sign::record_hash;
use eds_tests::ingest::*;

const DEVICE: &str = "crash-rig-1";
/// Flag records in the ledger at first; more are appended when a push completes before the
/// kills are done.
const FIRST: u64 = 150;
const MORE: u64 = 25;
const KILLS: usize = 50;
const PUSH_ARGS: [&str; 4] = ["--batch-records", "5", "--chunk-bytes", "65536"];

/// Appends `n` flag records, each with a small scan blob and a photo (every 10th one taking
/// several chunks).
fn append_flags(db: &Path, key: &SigningKey, n: u64) {
    let ledger = Ledger::open(db).expect("open the ledger");
    let dev = DeviceId::new(DEVICE).unwrap();
    let first = ledger.len().unwrap();
    let entries: Vec<Entry> = (first..first + n)
        .map(|i| {
            let payload = serde_json::json!({
                "deviation_mm": 10.0 + i as f64,
                "class": "crack",
                "location": {"x_m": i as f64, "y_m": 0.5, "z_m": 1.0},
            });
            let photo = if i % 10 == 3 { 300_000 } else { 20_000 };
            Entry::new(RecordKind::Flag, dev.clone())
                .with_payload(payload.to_string().into_bytes())
                .with_blob(
                    format!("scan-{i}.bin"),
                    "application/octet-stream",
                    pseudo_random(&format!("crash-scan-{i}"), 2_000 + (i as usize % 7) * 300),
                )
                .with_blob(
                    format!("photo-{i}.jpg"),
                    "image/jpeg",
                    pseudo_random(&format!("crash-photo-{i}"), photo),
                )
        })
        .collect();
    ledger.append_batch(key, entries).expect("append");
}

/// Record hashes (hex) and blob hashes of the ledger.
fn ledger_contents(db: &Path) -> (Vec<String>, Vec<[u8; 32]>) {
    let ledger = Ledger::open_existing(db).unwrap();
    let len = ledger.len().unwrap();
    let mut flags = Vec::new();
    let mut blobs = Vec::new();
    for r in ledger.range(0..len) {
        let (_, bytes) = r.unwrap();
        let (record, _) = Record::decode(&bytes).unwrap();
        if record.body.kind == RecordKind::Flag {
            flags.push(hex::encode(record_hash(&bytes)));
        }
        blobs.extend(record.body.blobs.iter().map(|b| b.blake3));
    }
    (flags, blobs)
}

#[test]
fn every_flag_and_blob_survives_fifty_sigkills_of_the_ingest() {
    let started = Instant::now();
    let seed = std::env::var("EDS_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    eprintln!("ingest crash test: EDS_CRASH_SEED={seed}");
    let mut rng = eds_tests::linksim::SplitMix(seed);

    let s = services();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let db = dir.join("ledger");
    let key = eds_shared::keys::generate();
    append_flags(&db, &key, FIRST);

    let queue = create_fifo_queue("eds-crash");
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &s3_store(&unique_name("crash")),
        &[(DEVICE, &pubkey_hex(&key))],
        &flags_config(&queue, &unique_name("eds-crash-cloud")),
    );
    let log = dir.join("cloud.log");
    let sub = Subscriber::start(
        &s.mqtt_host,
        s.mqtt_port,
        &format!("eds/flags/{DEVICE}"),
        1_000_000,
    );

    // Kill/restart cycles over one long push: each cycle starts the service, starts a push,
    // and SIGKILLs the service after a random delay.
    let mut kills = 0;
    let mut cycles = 0;
    let mut codes: BTreeMap<String, usize> = BTreeMap::new();
    while kills < KILLS {
        assert!(
            started.elapsed() < Duration::from_secs(400),
            "only {kills} kills in {:?}",
            started.elapsed()
        );
        cycles += 1;
        let mut cloud = Cloud::start(&config, &log);
        // The first request loads the device's state (replaying its records, and re-running
        // the side effects of the tail the last kill left); the kill window is for the push.
        cloud_head(&cloud.url, DEVICE);
        let mut pushing = spawn_push(&db, &cloud.url, &PUSH_ARGS);
        std::thread::sleep(Duration::from_millis(20 + rng.below(1200)));
        let running = pushing.try_wait().unwrap().is_none();
        cloud.kill();
        let run = finish_push(pushing);
        let code = if run.code == 0 {
            "0".to_owned()
        } else {
            format!("{} {}", run.code, run.json["error"]["code"])
        };
        assert!(
            run.code != 1,
            "cycle {cycles}: eds push was refused (exit 1): {}\n{}",
            run.json,
            run.stderr
        );
        *codes.entry(code).or_default() += 1;
        if running {
            kills += 1;
        }
        if run.code == 0 {
            // Pushed completely before the kill: give the next cycles more to push.
            append_flags(&db, &key, MORE);
        }
    }
    let kill_phase = started.elapsed();

    // A last service, left running: every push completes now.
    let cloud = Cloud::start(&config, &log);
    let done = push(&db, &cloud.url, &PUSH_ARGS);
    assert_eq!(done.code, 0, "{done:?}");
    let again = push(&db, &cloud.url, &PUSH_ARGS);
    assert_eq!(again.code, 0, "{again:?}");
    assert_eq!(again.json["records_sent"], 0, "{}", again.json);

    let (flags, blobs) = ledger_contents(&db);
    let head = cloud_head(&cloud.url, DEVICE).unwrap();
    assert_eq!(head["records"], flags.len() as u64, "{head}");
    let distinct_blobs: HashSet<[u8; 32]> = blobs.iter().copied().collect();
    for b in &distinct_blobs {
        let (status, body) = http_get(&format!("{}/v1/blobs/{}", cloud.url, hex::encode(b)));
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(status, 200, "{v}");
        assert_eq!(v["complete"], true, "blob {}: {v}", hex::encode(b));
    }

    // Every flag on both sinks.
    let want: HashSet<String> = flags.iter().cloned().collect();
    let mut mqtt_total = 0;
    let mut mqtt: HashSet<String> = HashSet::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    while mqtt.len() < want.len() && Instant::now() < deadline {
        let Some(v) = sub.next_message(Duration::from_secs(5)) else {
            continue;
        };
        mqtt_total += 1;
        mqtt.insert(v["record_hash"].as_str().unwrap().to_owned());
    }
    let sqs_all = sqs_drain(&queue, want.len(), 120);
    let sqs: HashSet<String> = sqs_all.iter().cloned().collect();
    let missing_mqtt: Vec<_> = want.difference(&mqtt).collect();
    let missing_sqs: Vec<_> = want.difference(&sqs).collect();
    eprintln!(
        "ingest crash test: seed {seed}; {cycles} cycles, {kills} kills during a push, kill phase {kill_phase:?}, \
         total {:?}; push exits {codes:?}; {} flag records, {} blobs; MQTT {} distinct of {} messages, \
         SQS {} distinct of {} messages",
        started.elapsed(),
        want.len(),
        distinct_blobs.len(),
        mqtt.len(),
        mqtt_total,
        sqs.len(),
        sqs_all.len()
    );
    assert!(
        missing_mqtt.is_empty() && missing_sqs.is_empty(),
        "seed {seed}: {} flags never reached MQTT ({:?}…), {} never reached SQS ({:?}…)",
        missing_mqtt.len(),
        missing_mqtt.first(),
        missing_sqs.len(),
        missing_sqs.first()
    );
    assert!(mqtt.is_subset(&want) && sqs.is_subset(&want));
}
