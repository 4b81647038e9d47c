//! The ingest service SIGKILLed in the middle of a push: the push fails (exit 2, no answer),
//! the service restarts on the same store (the local WORM directory, and an Object Lock bucket
//! on the moto server), and the push run again completes. In the
//! end the cloud holds every record exactly once, its head is the ledger's last record, and
//! its evidence bundle verifies.

use std::time::{Duration, Instant};

use eds_edge::ledger::Ledger;
use eds_shared::sign::record_hash;
use eds_tests::ingest::*;

const RECORDS: u64 = 2000;
const DEVICE: &str = "restart-rig-1";

fn blob(i: u64) -> Option<Vec<u8>> {
    match i {
        1000 => Some(pseudo_random("restart-big", 1_500_000)),
        _ if i % 97 == 5 => Some(pseudo_random(&format!("restart-{i}"), 20_000)),
        _ => None,
    }
}

#[test]
fn a_push_cut_by_a_killed_server_completes_after_the_restart() {
    killed_mid_push_then_resumed(false);
}

#[test]
fn a_push_cut_by_a_killed_server_completes_after_the_restart_on_s3() {
    killed_mid_push_then_resumed(true);
}

fn killed_mid_push_then_resumed(s3: bool) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let db = dir.join("ledger");
    let key = eds_shared::keys::generate();
    let hashes = build_ledger(&db, &key, DEVICE, RECORDS, "restart", blob);
    let store = if s3 {
        s3_store(&unique_name("restart"))
    } else {
        local_store(&dir.join("store"))
    };
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &store,
        &[(DEVICE, &pubkey_hex(&key))],
        "",
    );
    let log = dir.join("cloud.log");
    let mut cloud = Cloud::start(&config, &log);

    // Small batches, so that the push takes a while; kill the service once part is stored.
    let mut pushing = spawn_push(&db, &cloud.url, &["--batch-records", "10"]);
    let deadline = Instant::now() + Duration::from_secs(60);
    let at_kill = loop {
        if let Some(h) = cloud_head(&cloud.url, DEVICE) {
            let n = h["records"].as_u64().unwrap();
            if n >= 300 {
                break n;
            }
        }
        assert!(
            pushing.try_wait().unwrap().is_none(),
            "the push ended before the kill"
        );
        assert!(Instant::now() < deadline, "the push makes no progress");
        std::thread::sleep(Duration::from_millis(10));
    };
    cloud.kill();
    let cut = finish_push(pushing);
    assert_eq!(cut.code, 2, "{cut:?}");
    assert_eq!(cut.json["error"]["code"], "unreachable", "{}", cut.json);
    let sent_before = cut.json["records_stored"].as_u64().unwrap();
    // The head seen before the kill may include one batch whose answer was cut.
    assert!(
        sent_before + 10 >= at_kill && sent_before < RECORDS,
        "{at_kill} stored before the kill; {}",
        cut.json
    );
    assert!(cut.json["receipt"].is_null());
    assert!(Ledger::open_existing(&db).unwrap().receipts().is_empty());

    // Same store, new process (and port).
    let cloud = Cloud::start(&config, &log);
    let head = cloud_head(&cloud.url, DEVICE).expect("records survived the kill");
    let resumed_at = head["records"].as_u64().unwrap();
    assert!(resumed_at >= sent_before, "{head}");
    let done = push(&db, &cloud.url, &["--batch-records", "250"]);
    assert_eq!(done.code, 0, "{done:?}\n{}", cloud.log());
    let v = &done.json;
    assert_eq!(v["start_sequence"], resumed_at, "{v}");
    assert_eq!(v["records_sent"], RECORDS - resumed_at, "{v}");
    assert_eq!(v["records_stored"], RECORDS - resumed_at, "{v}");
    assert_eq!(v["receipt"]["size"], RECORDS, "{v}");

    // Every record exactly once, in order; the head is the last one.
    let stored: Vec<[u8; 32]> = cloud_records(&cloud.url, DEVICE)
        .iter()
        .map(|r| record_hash(r))
        .collect();
    assert_eq!(stored.len() as u64, RECORDS);
    assert!(stored == hashes, "the stored chain differs from the ledger");
    let head = cloud_head(&cloud.url, DEVICE).unwrap();
    assert_eq!(head["sequence"], RECORDS - 1);
    assert_eq!(
        head["record_hash"],
        hex::encode(hashes[RECORDS as usize - 1])
    );
    if !s3 {
        let files = std::fs::read_dir(dir.join("store/records").join(DEVICE))
            .unwrap()
            .count() as u64;
        assert_eq!(files, RECORDS, "one object per record in the store");
    }

    let bundle = fetch_bundle(&cloud.url, DEVICE, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey_hex(&key));
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["records_verified"], RECORDS);
    assert_eq!(verdict["checkpoint_size"], RECORDS);
}
