//! Two `eds-cloud serve` replicas on the same S3 bucket (moto), each fed by its own `eds push`
//! at the same time:
//!
//! - the same chain pushed twice at once (two copies of one ledger) is stored exactly once:
//!   one object per sequence, nothing under `equivocations/`, a bundle that verifies;
//! - an equivocating device (two ledgers with the same id and key, different records) racing
//!   on the two replicas: one chain wins, the other push is refused with `equivocation` and its
//!   record is kept as evidence under `equivocations/`.

use std::path::Path;

use ed25519_dalek::SigningKey;
use eds_edge::ledger::Ledger;
use eds_shared::sign::record_hash;
use eds_tests::ingest::*;

const RECORDS: u64 = 300;

/// Blobs of the race ledgers: a few small ones and one that takes three chunks.
fn blob(i: u64, tag: &str) -> Option<Vec<u8>> {
    match i {
        150 => Some(pseudo_random(&format!("{tag}-big"), 2_500_000)),
        _ if i % 60 == 7 => Some(pseudo_random(&format!("{tag}-{i}"), 100_000)),
        _ => None,
    }
}

/// A replica `name` on `bucket`, sharing the cloud key with the others (as replicas do).
fn replica(dir: &Path, bucket: &str, name: &str, device: &str, key: &SigningKey) -> Cloud {
    let config = write_config(
        &dir.join(format!("cloud-{name}.toml")),
        &dir.join("cloud.key"),
        &s3_store(bucket),
        &[(device, &pubkey_hex(key))],
        "",
    );
    Cloud::start(&config, &dir.join(format!("cloud-{name}.log")))
}

/// Two replicas on one fresh bucket.
fn replicas(dir: &Path, device: &str, key: &SigningKey) -> (String, Cloud, Cloud) {
    let bucket = unique_name("race");
    let one = replica(dir, &bucket, "one", device, key);
    let two = replica(dir, &bucket, "two", device, key);
    (bucket, one, two)
}

fn logs(one: &Cloud, two: &Cloud) -> String {
    format!(
        "--- replica one:\n{}\n--- replica two:\n{}",
        one.log(),
        two.log()
    )
}

fn record_keys(device: &str, n: u64) -> Vec<String> {
    (0..n)
        .map(|i| format!("records/{device}/{i:020}"))
        .collect()
}

fn hashes_hex(hashes: &[[u8; 32]]) -> Vec<String> {
    hashes.iter().map(hex::encode).collect()
}

fn stored_hashes(url: &str, device: &str) -> Vec<String> {
    cloud_records(url, device)
        .iter()
        .map(|r| hex::encode(record_hash(r)))
        .collect()
}

#[test]
fn one_chain_pushed_to_two_replicas_at_once_is_stored_once() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "race-twin-1";
    let key = eds_shared::keys::generate();
    let hashes = build_ledger(&dir.join("a"), &key, device, RECORDS, "same", |i| {
        blob(i, "same")
    });
    copy_dir(&dir.join("a"), &dir.join("b"));
    let (bucket, one, two) = replicas(dir, device, &key);

    let pa = spawn_push(&dir.join("a"), &one.url, &["--batch-records", "20"]);
    let pb = spawn_push(&dir.join("b"), &two.url, &["--batch-records", "20"]);
    let (a, b) = (finish_push(pa), finish_push(pb));
    assert_eq!(a.code, 0, "{a:?}\n{}", logs(&one, &two));
    assert_eq!(b.code, 0, "{b:?}\n{}", logs(&one, &two));
    for p in [&a, &b] {
        let v = &p.json;
        assert_eq!(
            v["records_stored"].as_u64().unwrap() + v["records_duplicate"].as_u64().unwrap(),
            v["records_sent"].as_u64().unwrap(),
            "{v}"
        );
        assert_eq!(v["receipt"]["size"], RECORDS, "{v}");
    }
    let stored =
        a.json["records_stored"].as_u64().unwrap() + b.json["records_stored"].as_u64().unwrap();
    eprintln!(
        "stored by push a: {}, by push b: {} (duplicates {} + {}); blob retries {} + {}",
        a.json["records_stored"],
        b.json["records_stored"],
        a.json["records_duplicate"],
        b.json["records_duplicate"],
        a.json["blob_retries"],
        b.json["blob_retries"]
    );
    assert!(stored >= RECORDS, "{stored} records stored in all");

    // Exactly one object per sequence, and nothing else, in the bucket.
    assert_eq!(
        s3_keys(&bucket, &format!("records/{device}/")),
        record_keys(device, RECORDS)
    );
    assert!(s3_keys(&bucket, "equivocations/").is_empty());
    // Both replicas serve the one chain, which is ours; so does a new one (which reads the
    // bucket afresh).
    assert_eq!(stored_hashes(&one.url, device), hashes_hex(&hashes));
    assert_eq!(stored_hashes(&two.url, device), hashes_hex(&hashes));
    let three = replica(dir, &bucket, "three", device, &key);
    assert_eq!(stored_hashes(&three.url, device), hashes_hex(&hashes));
    // The two receipts are the same stored checkpoint.
    let receipt = |db: &Path| {
        let l = Ledger::open_existing(db).unwrap();
        let r = l
            .receipts()
            .get(RECORDS.to_be_bytes())
            .unwrap()
            .expect("receipt");
        r.to_vec()
    };
    assert_eq!(receipt(&dir.join("a")), receipt(&dir.join("b")));

    let bundle = fetch_bundle(&two.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey_hex(&key));
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["records_verified"], RECORDS);
    assert_eq!(verdict["checkpoint_size"], RECORDS);
}

#[test]
fn an_equivocating_device_racing_on_two_replicas_keeps_one_chain_and_the_evidence() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "race-liar-1";
    let key = eds_shared::keys::generate();
    // Same device, same key, different records from sequence 0 on.
    let ha = build_ledger(&dir.join("a"), &key, device, RECORDS, "left", |i| {
        blob(i, "left")
    });
    let hb = build_ledger(&dir.join("b"), &key, device, RECORDS, "right", |i| {
        blob(i, "right")
    });
    assert_ne!(ha[0], hb[0]);
    let (bucket, one, two) = replicas(dir, device, &key);

    let pa = spawn_push(&dir.join("a"), &one.url, &["--batch-records", "20"]);
    let pb = spawn_push(&dir.join("b"), &two.url, &["--batch-records", "20"]);
    let (a, b) = (finish_push(pa), finish_push(pb));
    let (winner, loser, winner_db, loser_db, wh, lh) = match (a.code, b.code) {
        (0, 1) => (&a, &b, "a", "b", &ha, &hb),
        (1, 0) => (&b, &a, "b", "a", &hb, &ha),
        _ => panic!(
            "expected one push to win and one to be refused:\n{a:?}\n{b:?}\n{}",
            logs(&one, &two)
        ),
    };
    assert_eq!(winner.json["receipt"]["size"], RECORDS, "{}", winner.json);
    let err = &loser.json["error"];
    assert_eq!(err["code"], "equivocation", "{}", loser.json);
    assert_eq!(err["status"], 409, "{}", loser.json);
    assert!(loser.stderr.contains("equivocation"), "{}", loser.stderr);
    assert!(loser.json["receipt"].is_null(), "{}", loser.json);
    let seq = err["sequence"]
        .as_u64()
        .expect("the refusal names the sequence");

    // The loser stored nothing: the bucket holds the winner's chain, once.
    assert_eq!(
        s3_keys(&bucket, &format!("records/{device}/")),
        record_keys(device, RECORDS)
    );
    // Read through a new replica: the loser's replica may still serve the chain as it was
    // when it last wrote (see `a_replica_serves_what_another_replica_stored`).
    let three = replica(dir, &bucket, "three", device, &key);
    assert_eq!(stored_hashes(&three.url, device), hashes_hex(wh));
    // The refused record is kept as evidence, under its sequence and hash.
    let evidence = s3_keys(&bucket, &format!("equivocations/{device}/"));
    let expected = format!(
        "equivocations/{device}/{seq:020}/{}",
        hex::encode(lh[seq as usize])
    );
    assert!(
        evidence.contains(&expected),
        "{evidence:?} lacks {expected}"
    );
    // No receipt in the loser's ledger; the winner's is there.
    let receipts = |db: &str| {
        Ledger::open_existing(dir.join(db))
            .unwrap()
            .receipts()
            .len()
    };
    assert_eq!(receipts(loser_db), 0);
    assert_eq!(receipts(winner_db), 1);

    let bundle = fetch_bundle(&three.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey_hex(&key));
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["head_hash"], hex::encode(wh[RECORDS as usize - 1]));

    // Pushing the losing ledger again is refused the same way (idempotently).
    let again = push(&dir.join(loser_db), &three.url, &[]);
    assert_eq!(again.code, 1, "{again:?}");
    assert_eq!(again.json["error"]["code"], "equivocation");
}

/// A replica must serve what another replica stored: the bucket is the source of truth. Replica
/// one loads the device's (empty) state first; after records arrive through replica two it must
/// answer the head with them and countersign the device's checkpoint, so that behind a load
/// balancer a device always gets its receipt.
#[test]
fn a_replica_serves_what_another_replica_stored() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "race-stale-1";
    let key = eds_shared::keys::generate();
    build_ledger(&dir.join("a"), &key, device, 3, "stale", |_| None);
    let (_bucket, one, two) = replicas(dir, device, &key);
    // Replica one loads the (empty) state of the device.
    assert!(cloud_head(&one.url, device).is_none());
    // The records arrive through replica two.
    let p = push(&dir.join("a"), &two.url, &[]);
    assert_eq!(p.code, 0, "{p:?}");
    // Replica one must see them.
    let head = cloud_head(&one.url, device);
    assert_eq!(head.map(|h| h["records"].clone()), Some(3.into()));
    let signed = Ledger::open_existing(dir.join("a"))
        .unwrap()
        .checkpoint()
        .unwrap()
        .unwrap();
    let (status, v) = http_send(
        "POST",
        &format!("{}/v1/devices/{device}/checkpoints", one.url),
        "text/plain",
        signed.as_bytes(),
    );
    assert_eq!(status, 200, "{v}");
}

/// #10: two replicas on one bucket, both publishing flags to the shared Mosquitto and one SQS
/// queue, each fed the same 40-flag ledger at once. Each outbox entry is published under its
/// lease by one replica only: the subscriber gets every flag exactly once (before the leases,
/// up to 14 of 40 arrived twice).
#[test]
fn two_replicas_publish_each_flag_once() {
    const FLAGS: u64 = 40;
    let s = services();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "race-flags-1";
    let key = eds_shared::keys::generate();
    {
        let ledger = Ledger::open(dir.join("a")).unwrap();
        let dev = eds_proto::record::DeviceId::new(device).unwrap();
        let entries: Vec<eds_edge::ledger::Entry> = (0..FLAGS)
            .map(|i| {
                eds_edge::ledger::Entry::new(eds_proto::record::RecordKind::Flag, dev.clone())
                    .with_payload(format!("{{\"deviation_mm\":{i},\"class\":\"crack\"}}").into())
            })
            .collect();
        ledger.append_batch(&key, entries).unwrap();
    }
    copy_dir(&dir.join("a"), &dir.join("b"));
    let queue = create_fifo_queue("eds-race-flags");
    let bucket = unique_name("race-flags");
    let replica = |name: &str| {
        let config = write_config(
            &dir.join(format!("cloud-{name}.toml")),
            &dir.join("cloud.key"),
            &s3_store(&bucket),
            &[(device, &pubkey_hex(&key))],
            &flags_config(&queue, &unique_name(&format!("eds-race-{name}"))),
        );
        Cloud::start(&config, &dir.join(format!("cloud-{name}.log")))
    };
    let (one, two) = (replica("one"), replica("two"));
    let sub = Subscriber::start(
        &s.mqtt_host,
        s.mqtt_port,
        &format!("eds/flags/{device}"),
        1000,
    );
    let pa = spawn_push(&dir.join("a"), &one.url, &["--batch-records", "4"]);
    let pb = spawn_push(&dir.join("b"), &two.url, &["--batch-records", "4"]);
    let (a, b) = (finish_push(pa), finish_push(pb));
    assert_eq!(a.code, 0, "{a:?}\n{}", logs(&one, &two));
    assert_eq!(b.code, 0, "{b:?}\n{}", logs(&one, &two));

    let mut got: Vec<String> = Vec::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while (got.len() as u64) < FLAGS && std::time::Instant::now() < deadline {
        if let Some(v) = sub.next_message(std::time::Duration::from_secs(2)) {
            got.push(v["record_hash"].as_str().unwrap().to_owned());
        }
    }
    // Time for a second copy to show up (both publishers pass at least every second).
    while let Some(v) = sub.next_message(std::time::Duration::from_secs(4)) {
        got.push(v["record_hash"].as_str().unwrap().to_owned());
    }
    let distinct: std::collections::HashSet<&String> = got.iter().collect();
    eprintln!(
        "MQTT: {} messages, {} distinct flags",
        got.len(),
        distinct.len()
    );
    assert_eq!(distinct.len() as u64, FLAGS, "{}", logs(&one, &two));
    assert_eq!(got.len() as u64, FLAGS, "flags delivered twice");
    let sqs = sqs_drain(&queue, FLAGS as usize, 60);
    let sqs_distinct: std::collections::HashSet<&String> = sqs.iter().collect();
    assert_eq!(sqs_distinct.len() as u64, FLAGS, "{sqs:?}");
    assert!(s3_keys(&bucket, "outbox/").is_empty());
    assert!(s3_keys(&bucket, "leases/").is_empty());
}
