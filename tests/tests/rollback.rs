//! The rollback attack (issue #15): a device's ledger directory restored from an old snapshot
//! and used to sign *different* records for sequences the cloud already holds. The cloud
//! refuses them as `equivocation` (exit 1 of `eds push`), keeps each as evidence under
//! `equivocations/{device}/{seq}/{hash}`, counts it, and the stored chain is untouched: its
//! head, its records and its bundle (which `eds-verify` accepts) are those of the original
//! history, and the device's next genuine records are still taken. A fork shorter than the
//! stored chain is caught by its signed checkpoint, kept under
//! `equivocations/{device}/checkpoints/`.

use eds_tests::ingest::*;

#[test]
fn a_ledger_restored_from_an_old_snapshot_and_re_signed_is_caught_as_equivocation() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let device = "robot-rollback";
    let key = eds_shared::keys::generate();
    let store = dir.join("store");
    let config = write_config(
        &dir.join("cloud.toml"),
        &dir.join("cloud.key"),
        &local_store(&store),
        &[(device, &pubkey_hex(&key))],
        "",
    );
    let cloud = Cloud::start(&config, &dir.join("cloud.log"));
    let url = &cloud.url;

    // The genuine history: 3 records, a snapshot of the directory, 3 more, all pushed.
    let db = dir.join("ledger");
    build_ledger(&db, &key, device, 3, "genuine", |_| None);
    let snapshot = dir.join("snapshot");
    copy_dir(&db, &snapshot);
    let genuine = build_ledger(&db, &key, device, 3, "genuine", |s| {
        (s == 4).then(|| vec![4u8; 2000])
    });
    let pushed = push(&db, url, &[]);
    assert_eq!(pushed.code, 0, "{}", pushed.stderr);
    let before = cloud_records(url, device);
    assert_eq!(before.len(), 6);

    // The attack: the snapshot restored, sequences 3.. re-signed with other content.
    let forged_db = dir.join("restored");
    copy_dir(&snapshot, &forged_db);
    let forged = build_ledger(&forged_db, &key, device, 3, "rewritten", |_| None);
    assert_eq!(forged[..3], genuine[..3]);
    assert_ne!(forged[3], genuine[3]);
    let attack = push(&forged_db, url, &[]);
    assert_eq!(attack.code, 1, "refused: {}", attack.json);
    assert_eq!(
        attack.json["error"]["code"], "equivocation",
        "{}",
        attack.json
    );
    // eds push resumes after the cloud's head: the forged record at that sequence is what
    // it sends first, and what the cloud catches.
    assert_eq!(attack.json["error"]["sequence"], 5, "{}", attack.json);

    // Evidence kept: the forged record 5, by its hash, beside the stored one.
    let evidence = store
        .join("equivocations")
        .join(device)
        .join(format!("{:020}", 5))
        .join(hex::encode(forged[5]));
    assert!(evidence.is_file(), "no evidence at {}", evidence.display());
    let (_, metrics) = http_get(&format!("{url}/metrics"));
    let metrics = String::from_utf8_lossy(&metrics);
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("eds_equivocations_total") && !l.ends_with(" 0")),
        "{metrics}"
    );

    // The stored chain is the genuine one, and verifies.
    assert_eq!(cloud_records(url, device), before);
    let head = cloud_head(url, device).unwrap();
    assert_eq!(head["records"], 6);
    assert_eq!(head["record_hash"], hex::encode(genuine[5]));
    let bundle = fetch_bundle(url, device, &dir.join("bundle"));
    let (code, report) = eds_verify(&bundle, &pubkey_hex(&key));
    assert_eq!(code, 0, "{report}");

    // A shorter fork (the snapshot plus one re-signed record, behind the cloud's head): no
    // record to send, but its signed checkpoint contradicts the stored chain — the same
    // verdict, the signed note kept as evidence.
    let short_db = dir.join("restored-short");
    copy_dir(&snapshot, &short_db);
    build_ledger(&short_db, &key, device, 1, "rewritten-short", |_| None);
    let short = push(&short_db, url, &[]);
    assert_eq!(short.code, 1, "{}", short.json);
    assert_eq!(
        short.json["error"]["code"], "equivocation",
        "{}",
        short.json
    );
    let kept: Vec<_> =
        std::fs::read_dir(store.join("equivocations").join(device).join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
    assert!(
        kept.iter().any(|k| k.starts_with(&format!("{:020}-", 4))),
        "{kept:?}"
    );

    // A second try is refused the same way; the genuine device goes on.
    assert_eq!(
        push(&forged_db, url, &[]).json["error"]["code"],
        "equivocation"
    );
    build_ledger(&db, &key, device, 2, "genuine", |_| None);
    let more = push(&db, url, &[]);
    assert_eq!(more.code, 0, "{}", more.stderr);
    assert_eq!(cloud_head(url, device).unwrap()["records"], 8);
}
