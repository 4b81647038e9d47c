//! `eds push` end to end, every part a process on the embedded defaults (a local WORM store):
//! `eds keygen`, `eds ledger append` with blobs (one above 3 MiB, so it takes several chunks),
//! `eds-cloud serve`, `eds push`; then the cloud's evidence bundle, downloaded and unpacked,
//! must pass `eds-verify` with the device key, a second push must send nothing, and the receipt
//! must be in the ledger. Also: a cut blob upload resumes with the missing ranges only, an
//! unregistered device is refused (exit 1, `unknown_device`) and no server is exit 2.

use std::path::Path;

use eds_edge::ledger::Ledger;
use eds_tests::ingest::*;
use eds_tests::run;

const CHUNK: u64 = 1 << 20;

fn write(dir: &Path, name: &str, content: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, content).unwrap();
    p
}

fn start_cloud(dir: &Path, devices: &[(&str, &str)]) -> Cloud {
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&dir.join("store")),
        devices,
        "",
    );
    Cloud::start(&config, &dir.join("cloud.log"))
}

fn n(v: &serde_json::Value, field: &str) -> u64 {
    v[field]
        .as_u64()
        .unwrap_or_else(|| panic!("no number {field} in {v}"))
}

fn receipt_in_ledger(db: &Path, size: u64) -> Option<String> {
    let ledger = Ledger::open_existing(db).unwrap();
    let v = ledger.receipts().get(size.to_be_bytes()).unwrap();
    v.map(|b| String::from_utf8(b.to_vec()).unwrap())
}

#[test]
fn push_uploads_records_blobs_and_checkpoint_and_a_second_push_sends_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-push-1";
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");

    let report = write(dir, "report.json", br#"{"compliant_pct":97.5}"#);
    let heatmap = write(dir, "heatmap.png", &pseudo_random("heatmap", 50_000));
    let big_len = 3 * CHUNK + 300_000;
    let scan = write(dir, "scan.bin", &pseudo_random("scan", big_len as usize));
    let flag = write(
        dir,
        "flag.json",
        br#"{"deviation_mm":31.5,"class":"dent","location":{"x_m":1.5,"y_m":2.0,"z_m":0.3}}"#,
    );
    let mut hashes = vec![
        append(&db, &key, device, "mission_start", &[], None),
        append(&db, &key, device, "report", &[&report, &heatmap], None),
        append(&db, &key, device, "sweep", &[&scan], None),
        append(&db, &key, device, "flag", &[], Some(&flag)),
        // The same content again: one blob in the cloud.
        append(&db, &key, device, "report", &[&report], None),
        append(&db, &key, device, "mission_end", &[], None),
    ];
    let records = hashes.len() as u64;
    let blob_bytes = 22 + 50_000 + big_len;

    let cloud = start_cloud(dir, &[(device, &pubkey)]);
    assert!(cloud_head(&cloud.url, device).is_none());

    // First push: everything.
    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}\ncloud log:\n{}", cloud.log());
    let v = &p.json;
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(v["device_id"], device);
    assert!(v["cloud_records_before"].is_null(), "{v}");
    assert_eq!(n(v, "records_sent"), records, "{v}");
    assert_eq!(n(v, "records_stored"), records, "{v}");
    assert_eq!(n(v, "records_duplicate"), 0, "{v}");
    assert_eq!(n(v, "blobs_uploaded"), 3, "{v}");
    assert_eq!(n(v, "blob_bytes_sent"), blob_bytes, "{v}");
    // report + heatmap in one chunk each, the scan in four 1 MiB chunks.
    assert_eq!(n(v, "chunks_sent"), 2 + big_len.div_ceil(CHUNK), "{v}");
    assert_eq!(v["receipt"]["size"], records, "{v}");

    // The cloud holds exactly our chain.
    let stored: Vec<String> = cloud_records(&cloud.url, device)
        .iter()
        .map(|r| hex::encode(eds_shared::sign::record_hash(r)))
        .collect();
    assert_eq!(stored, hashes);
    let head = cloud_head(&cloud.url, device).unwrap();
    assert_eq!(head["record_hash"], hashes[5].as_str());

    // The receipt is in the ledger, under the tree size, and is the cloud's checkpoint.
    let receipt = receipt_in_ledger(&db, records).expect("receipt stored");
    let (status, text) = http_get(&format!("{}/v1/devices/{device}/checkpoint", cloud.url));
    assert_eq!(status, 200);
    assert_eq!(receipt, String::from_utf8(text).unwrap());
    assert_eq!(n(&v["receipt"], "bytes"), receipt.len() as u64);
    assert!(receipt.contains("— edgesentry/cloud "), "{receipt}");

    // The cloud's bundle verifies offline with the device key (records, blobs, checkpoint).
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["valid"], true);
    assert_eq!(verdict["records_verified"], records);
    assert_eq!(verdict["checkpoint_size"], records);
    assert_eq!(std::fs::read_dir(bundle.join("blobs")).unwrap().count(), 3);

    // Second push: nothing new is stored, no blob byte is sent, the receipt is confirmed.
    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}");
    let v = &p.json;
    assert_eq!(n(v, "cloud_records_before"), records, "{v}");
    assert_eq!(n(v, "records_stored"), 0, "{v}");
    assert_eq!(n(v, "records_sent"), 0, "{v}");
    assert_eq!(n(v, "blob_bytes_sent"), 0, "{v}");
    assert_eq!(n(v, "chunks_sent"), 0, "{v}");
    assert_eq!(v["receipt"]["size"], records, "{v}");
    assert_eq!(receipt_in_ledger(&db, records).unwrap(), receipt);

    // Human output names what happened.
    let out = run(
        "eds",
        &["push", "--db", db.to_str().unwrap(), "--url", &cloud.url],
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{out:?}");
    assert!(
        text.contains(&format!("cloud holds {records} records")),
        "{text}"
    );
    assert!(
        text.contains(&format!("receipt: tree size {records}")),
        "{text}"
    );

    // One more record: only it and its new blob travel (blobs are looked at from the last
    // receipt on).
    let extra = write(dir, "extra.bin", &pseudo_random("extra", 10_000));
    hashes.push(append(&db, &key, device, "sweep", &[&extra, &report], None));
    let p = push(&db, &cloud.url, &["--batch-records", "1"]);
    assert_eq!(p.code, 0, "{p:?}");
    let v = &p.json;
    assert_eq!(n(v, "start_sequence"), records, "{v}");
    assert_eq!(n(v, "records_stored"), 1, "{v}");
    assert_eq!(n(v, "blobs_checked"), 2, "{v}");
    assert_eq!(n(v, "blobs_already_stored"), 1, "{v}");
    assert_eq!(n(v, "blob_bytes_sent"), 10_000, "{v}");
    assert_eq!(v["receipt"]["size"], records + 1, "{v}");
    assert!(receipt_in_ledger(&db, records + 1).is_some());
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download2"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
    assert_eq!(verdict["head_hash"], hashes[6].as_str());
}

#[test]
fn a_cut_blob_upload_resumes_with_the_missing_ranges_only() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-push-2";
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");
    let len = 3 * CHUNK + 12_345;
    let content = pseudo_random("resume", len as usize);
    let scan = write(dir, "scan.bin", &content);
    append(&db, &key, device, "mission_start", &[], None);
    append(&db, &key, device, "sweep", &[&scan], None);
    let cloud = start_cloud(dir, &[(device, &pubkey)]);

    // An earlier upload that stopped: the records are stored, two chunks of the blob arrived.
    let body = {
        let ledger = Ledger::open_existing(&db).unwrap();
        let mut s = Vec::new();
        eds_proto::stream::write_header(&mut s);
        for r in ledger.range(0..2) {
            eds_proto::stream::write_frame(&mut s, &r.unwrap().1);
        }
        s
    };
    let (status, v) = http_send(
        "POST",
        &format!("{}/v1/devices/{device}/records", cloud.url),
        "application/vnd.edgesentry.records",
        &body,
    );
    assert_eq!(status, 200, "{v}");
    let hash = hex::encode(blake3::hash(&content).as_bytes());
    for (start, end) in [(0, CHUNK), (2 * CHUNK, 2 * CHUNK + CHUNK / 2)] {
        let (status, v) = http_send(
            "PUT",
            &format!("{}/v1/blobs/{hash}/chunks/{start}", cloud.url),
            "application/octet-stream",
            &content[start as usize..end as usize],
        );
        assert_eq!(status, 200, "{v}");
        assert_eq!(v["complete"], false, "{v}");
    }

    // The push sends only [1 MiB, 2 MiB) and [2.5 MiB, end), in chunks of 700 000 bytes.
    let p = push(&db, &cloud.url, &["--chunk-bytes", "700000"]);
    assert_eq!(p.code, 0, "{p:?}\n{}", cloud.log());
    let v = &p.json;
    assert_eq!(n(v, "records_sent"), 0, "{v}");
    assert_eq!(n(v, "blob_bytes_sent"), len - CHUNK - CHUNK / 2, "{v}");
    let first_gap = CHUNK.div_ceil(700_000);
    let second_gap = (len - 2 * CHUNK - CHUNK / 2).div_ceil(700_000);
    assert_eq!(n(v, "chunks_sent"), first_gap + second_gap, "{v}");
    let (status, stored) = http_get(&format!("{}/v1/blobs/{hash}/content", cloud.url));
    assert_eq!(status, 200);
    assert!(
        stored == content,
        "the stored blob differs from the original"
    );
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
}

#[test]
fn an_unregistered_device_is_refused_with_exit_1() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let registered = keygen(&dir.join("other.key"));
    let key = dir.join("device.key");
    keygen(&key);
    let db = dir.join("ledger");
    append(&db, &key, "robot-stranger", "note", &[], None);
    let cloud = start_cloud(dir, &[("robot-known", &registered)]);

    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 1, "{p:?}");
    assert_eq!(p.json["ok"], false, "{}", p.json);
    assert_eq!(p.json["error"]["code"], "unknown_device", "{}", p.json);
    assert_eq!(p.json["error"]["status"], 404, "{}", p.json);
    assert!(p.stderr.contains("unknown_device"), "{}", p.stderr);
    assert!(receipt_in_ledger(&db, 1).is_none());

    // Human output too.
    let out = run(
        "eds",
        &["push", "--db", db.to_str().unwrap(), "--url", &cloud.url],
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown_device"));
}

#[test]
fn no_server_is_exit_2() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let key = dir.join("device.key");
    keygen(&key);
    let db = dir.join("ledger");
    append(&db, &key, "robot-alone", "note", &[], None);
    let url = format!("http://127.0.0.1:{}", dead_port());

    let p = push(&db, &url, &[]);
    assert_eq!(p.code, 2, "{p:?}");
    assert_eq!(p.json["error"]["code"], "unreachable", "{}", p.json);
    assert!(p.stderr.contains("could not push"), "{}", p.stderr);
    assert!(receipt_in_ledger(&db, 1).is_none());

    // A URL that is not one is a usage error: exit 2 as well.
    let out = run(
        "eds",
        &["push", "--db", db.to_str().unwrap(), "--url", "127.0.0.1:1"],
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
}

/// `--cloud-pubkey` pins the cloud: a receipt countersigned by another key is not stored.
#[test]
fn a_receipt_from_an_untrusted_cloud_key_is_not_stored() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");
    append(&db, &key, "robot-pin", "note", &[], None);
    let cloud = start_cloud(dir, &[("robot-pin", &pubkey)]);
    let stranger = keygen(&dir.join("stranger.key"));

    let p = push(&db, &cloud.url, &["--cloud-pubkey", &stranger]);
    assert_eq!(p.code, 2, "{p:?}");
    assert!(p.stderr.contains("not a trusted cloud key"), "{}", p.stderr);
    assert!(receipt_in_ledger(&db, 1).is_none());

    // The same push pinned to the key the cloud really uses stores the receipt.
    let plain = push(&db, &cloud.url, &["--cloud-pubkey", &stranger]);
    let real = plain.json["error"]["message"]
        .as_str()
        .and_then(|m| {
            m.split_whitespace()
                .map(|w| w.trim_matches(|c: char| !c.is_ascii_hexdigit()))
                .find(|w| w.len() == 64)
        })
        .expect("the message names the cloud key")
        .to_owned();
    let p = push(&db, &cloud.url, &["--cloud-pubkey", &real]);
    assert_eq!(p.code, 0, "{p:?}");
    assert!(receipt_in_ledger(&db, 1).is_some());
}

/// A 3 MB blob of a stored record, its record pushed (`POST records`), nothing of it uploaded.
fn stored_record_with_a_blob(
    dir: &Path,
    device: &str,
    tag: &str,
) -> (Cloud, std::path::PathBuf, Vec<u8>, String, String) {
    let key = dir.join("device.key");
    let pubkey = keygen(&key);
    let db = dir.join("ledger");
    let content = pseudo_random(tag, 3_000_000);
    let scan = write(dir, "scan.bin", &content);
    append(&db, &key, device, "sweep", &[&scan], None);
    let cloud = start_cloud(dir, &[(device, &pubkey)]);
    let body = {
        let ledger = Ledger::open_existing(&db).unwrap();
        let mut s = Vec::new();
        eds_proto::stream::write_header(&mut s);
        eds_proto::stream::write_frame(&mut s, &ledger.get(0).unwrap().unwrap());
        s
    };
    let (status, v) = http_send(
        "POST",
        &format!("{}/v1/devices/{device}/records", cloud.url),
        "application/vnd.edgesentry.records",
        &body,
    );
    assert_eq!(status, 200, "{v}");
    let hash = hex::encode(blake3::hash(&content).as_bytes());
    (cloud, db, content, hash, pubkey)
}

fn put_chunk(cloud: &Cloud, hash: &str, offset: u64, bytes: &[u8]) -> (u16, serde_json::Value) {
    http_send(
        "PUT",
        &format!("{}/v1/blobs/{hash}/chunks/{offset}", cloud.url),
        "application/octet-stream",
        bytes,
    )
}

fn stored_blob_is(cloud: &Cloud, hash: &str, content: &[u8]) {
    let (status, stored) = http_get(&format!("{}/v1/blobs/{hash}/content", cloud.url));
    assert_eq!(status, 200);
    assert!(
        stored == content,
        "the stored blob differs from the original"
    );
}

/// #10, first attack: the device sent 1 MiB of a 3 MB blob; a stranger sends one wrong chunk
/// for all the rest. The join fails, but discards nothing: the device's MiB stays received,
/// and the push sends exactly the bytes it had not sent.
#[test]
fn a_strangers_wrong_chunk_does_not_wipe_a_devices_partial_upload() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-poison-1";
    let (cloud, db, content, hash, _) = stored_record_with_a_blob(dir, device, "poison-1");
    let (status, v) = put_chunk(&cloud, &hash, 0, &content[..CHUNK as usize]);
    assert_eq!(status, 200, "{v}");
    let junk = vec![0x55u8; content.len() - CHUNK as usize];
    let (status, v) = put_chunk(&cloud, &hash, CHUNK, &junk);
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["complete"], false, "{v}");
    let (_, body) = http_get(&format!("{}/v1/blobs/{hash}", cloud.url));
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["received"], serde_json::json!([[0, 3_000_000]]), "{v}");
    let device_chunk = serde_json::json!({
        "offset": 0, "length": CHUNK,
        "blake3": hex::encode(blake3::hash(&content[..CHUNK as usize]).as_bytes()),
    });
    assert!(
        v["chunks"].as_array().unwrap().contains(&device_chunk),
        "the device's chunk is gone: {v}"
    );

    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}\n{}", cloud.log());
    assert_eq!(
        n(&p.json, "blob_bytes_sent"),
        content.len() as u64 - CHUNK,
        "{}",
        p.json
    );
    stored_blob_is(&cloud, &hash, &content);
    // The stranger's chunk went with the upload.
    let (_, body) = http_get(&format!("{}/v1/blobs/{hash}", cloud.url));
    let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["complete"], true, "{v}");
}

/// #10, second attack: wrong chunks pre-seeded where the device will send its own (the same
/// offset and length as the device's first chunk, and the rest). The device's chunks are
/// stored beside them, and the push sends the blob's bytes once: not 4.05 MB for 3 MB.
#[test]
fn pre_seeded_wrong_chunks_cost_the_push_no_extra_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-poison-2";
    let (cloud, db, content, hash, pubkey) = stored_record_with_a_blob(dir, device, "poison-2");
    let (status, v) = put_chunk(&cloud, &hash, 0, &vec![0xaau8; CHUNK as usize]);
    assert_eq!(status, 200, "{v}");
    let (status, v) = put_chunk(&cloud, &hash, 2 * CHUNK, &vec![0xbbu8; 100_000]);
    assert_eq!(status, 200, "{v}");

    let p = push(&db, &cloud.url, &[]);
    assert_eq!(p.code, 0, "{p:?}\n{}", cloud.log());
    let v = &p.json;
    assert_eq!(n(v, "blob_bytes_sent"), content.len() as u64, "{v}");
    assert_eq!(n(v, "chunks_sent"), 3, "{v}");
    assert_eq!(n(v, "blob_retries"), 0, "{v}");
    stored_blob_is(&cloud, &hash, &content);
    let bundle = fetch_bundle(&cloud.url, device, &dir.join("download"));
    let (code, verdict) = eds_verify(&bundle, &pubkey);
    assert_eq!(code, 0, "{verdict}");
}
