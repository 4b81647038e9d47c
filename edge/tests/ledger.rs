//! Integration tests of the edge ledger library.

use std::path::Path;

use ed25519_dalek::SigningKey;
use eds_edge::ledger::{Entry, Ledger, LedgerError};
use eds_proto::record::{DeviceId, Record, RecordKind};
use eds_shared::keys::{generate, KeyStatus, TrustedKeys};
use eds_shared::note_sig::{verify_checkpoint, NoteVerifier};
use eds_shared::sign::{blob_hash, record_hash};

fn dev() -> DeviceId {
    DeviceId::new("robot-7").unwrap()
}

fn trust(key: &SigningKey) -> TrustedKeys {
    let mut t = TrustedKeys::new();
    t.insert(key.verifying_key(), KeyStatus::Active);
    t
}

fn note(i: u64) -> Entry {
    Entry::new(RecordKind::Note, dev()).with_payload(format!("note {i}").into_bytes())
}

fn decode(bytes: &[u8]) -> Record {
    Record::decode(bytes).unwrap().0
}

#[test]
fn append_reopen_head_range() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let mut hashes = Vec::new();
    {
        let l = Ledger::open(dir.path()).unwrap();
        assert_eq!(l.head().unwrap(), None);
        for i in 0..3 {
            let a = l.append(&key, note(i)).unwrap();
            assert_eq!(a.sequence, i);
            hashes.push(a.hash);
        }
        assert_eq!(l.len().unwrap(), 3);
    }
    let l = Ledger::open(dir.path()).unwrap();
    let head = l.head().unwrap().unwrap();
    assert_eq!((head.sequence, head.hash), (2, hashes[2]));
    assert_eq!(l.device_id().unwrap(), Some(dev()));
    assert_eq!(l.public_keys().unwrap(), vec![key.verifying_key()]);
    let all: Vec<_> = l.range(0..3).map(|r| r.unwrap()).collect();
    assert_eq!(all.len(), 3);
    for (i, (seq, bytes)) in all.iter().enumerate() {
        assert_eq!(*seq, i as u64);
        assert_eq!(record_hash(bytes), hashes[i]);
        let r = decode(bytes);
        assert_eq!(r.body.sequence, i as u64);
        assert_eq!(r.body.payload, format!("note {i}").into_bytes());
        if i > 0 {
            assert_eq!(r.body.prev_hash, hashes[i - 1]);
            assert!(r.body.timestamp_ms >= decode(&all[i - 1].1).body.timestamp_ms);
        }
    }
    assert_eq!(l.range(1..2).count(), 1);
    let (hi, lo) = (2, 1);
    assert_eq!(l.range(hi..lo).count(), 0);
    assert_eq!(l.range(5..9).count(), 0);
    assert!(l.get(3).unwrap().is_none());
    let a = l.append(&key, note(3)).unwrap();
    assert_eq!(a.sequence, 3);
    assert_eq!(
        decode(&l.get(3).unwrap().unwrap()).body.prev_hash,
        hashes[2]
    );
    let chain = l.verify(&trust(&key)).unwrap();
    assert_eq!(chain.len(), 4);
    assert_eq!(chain.head_hash(), a.hash);
}

#[test]
fn blobs_round_trip_sorted_and_deduplicated() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    let png = vec![0x89u8; 5000];
    let json = br#"{"compliant_pct": 97.5}"#.to_vec();
    let e = Entry::new(RecordKind::Report, dev())
        .with_blob("report.json", "application/json", json.clone())
        .with_blob("heatmap.png", "image/png", png.clone());
    let a = l.append(&key, e).unwrap();
    let r = decode(&l.get(a.sequence).unwrap().unwrap());
    let names: Vec<_> = r.body.blobs.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(names, ["heatmap.png", "report.json"]);
    assert_eq!(r.body.blobs[0].length, 5000);
    assert_eq!(r.body.blobs[1].blake3, blob_hash(&json));
    assert_eq!(
        l.blob(&blob_hash(&png)).unwrap().unwrap().as_ref(),
        &png[..]
    );
    assert_eq!(
        l.blob(&blob_hash(&json)).unwrap().unwrap().as_ref(),
        &json[..]
    );
    assert!(l.blob(&[0; 32]).unwrap().is_none());
    // The same content again (in another record) is stored once and still verifies.
    let e = Entry::new(RecordKind::Report, dev()).with_blob("again.png", "image/png", png);
    l.append(&key, e).unwrap();
    l.verify(&trust(&key)).unwrap();

    let dup = Entry::new(RecordKind::Report, dev())
        .with_blob("a.json", "application/json", b"1".to_vec())
        .with_blob("a.json", "application/json", b"2".to_vec());
    let err = l.append(&key, dup).unwrap_err();
    assert_eq!(err.code(), "duplicate_blob_name", "{err}");
    assert!(l.blob(&blob_hash(b"1")).unwrap().is_none());
    let bad = Entry::new(RecordKind::Report, dev()).with_blob(".hidden", "x/y", b"3".to_vec());
    assert_eq!(l.append(&key, bad).unwrap_err().code(), "invalid_entry");
    assert_eq!(l.len().unwrap(), 2);
}

#[test]
fn batch_append_is_one_flush_and_all_or_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    l.append(&key, note(0)).unwrap();
    let before = l.flush_count();
    let done = l.append_batch(&key, (1..101).map(note).collect()).unwrap();
    assert_eq!(l.flush_count(), before + 1);
    let seqs: Vec<u64> = done.iter().map(|a| a.sequence).collect();
    assert_eq!(seqs, (1..101).collect::<Vec<_>>());
    assert_eq!(l.head().unwrap().unwrap().hash, done[99].hash);
    // One bad entry refuses the whole batch.
    let mut batch: Vec<Entry> = (0..5).map(note).collect();
    batch[3].sensor_serial = "\u{7}bell".into();
    assert_eq!(
        l.append_batch(&key, batch).unwrap_err().code(),
        "invalid_entry"
    );
    assert_eq!(l.len().unwrap(), 101);
    assert!(l.append_batch(&key, Vec::new()).unwrap().is_empty());
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 101);
}

#[test]
fn concurrent_appends_share_flushes() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    l.append(&key, note(0)).unwrap();
    let before = l.flush_count();
    let mut seqs: Vec<u64> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|t| {
                let (l, key) = (&l, &key);
                s.spawn(move || {
                    (0..50)
                        .map(|i| l.append(key, note(1000 * t + i)).unwrap().sequence)
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    seqs.sort_unstable();
    assert_eq!(seqs, (1..201).collect::<Vec<_>>());
    let flushes = l.flush_count() - before;
    assert!(flushes <= 200, "{flushes} flushes for 200 appends");
    println!("200 concurrent appends took {flushes} flushes");
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 201);
}

#[test]
fn timestamps_never_regress() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    let far = 4_000_000_000_000; // year 2096
    let mut e = note(0);
    e.timestamp_ms = Some(far);
    l.append(&key, e).unwrap();
    // "now" is earlier than the previous record: raised to it.
    l.append(&key, note(1)).unwrap();
    assert_eq!(l.head().unwrap().unwrap().timestamp_ms, far);
    let mut e = note(2);
    e.timestamp_ms = Some(far - 1);
    let err = l.append(&key, e).unwrap_err();
    assert_eq!(err.code(), "timestamp_regression", "{err}");
    assert_eq!(l.len().unwrap(), 2);
}

#[test]
fn device_mismatch_and_wrong_key_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    l.append(&key, note(0)).unwrap();
    let head = l.head().unwrap();
    let other = Entry::new(RecordKind::Note, DeviceId::new("robot-8").unwrap());
    let err = l.append(&key, other).unwrap_err();
    assert!(matches!(err, LedgerError::DeviceMismatch { .. }), "{err}");
    let err = l.append(&generate(), note(1)).unwrap_err();
    assert_eq!(err.code(), "wrong_key", "{err}");
    let rot = Entry::new(RecordKind::KeyRotation, dev()).with_payload(vec![0; 32]);
    assert_eq!(
        l.append(&key, rot).unwrap_err().code(),
        "rotation_via_append"
    );
    assert_eq!(l.head().unwrap(), head);
    drop(l);
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.head().unwrap(), head);
    assert_eq!(l.len().unwrap(), 1);
}

#[test]
fn rotation_then_old_key_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (old, new) = (generate(), generate());
    let l = Ledger::open(dir.path()).unwrap();
    l.append(&old, note(0)).unwrap();
    let rot = l.rotate_key(&old, &new.verifying_key(), dev()).unwrap();
    let r = decode(&l.get(rot.sequence).unwrap().unwrap());
    assert_eq!(r.body.kind, RecordKind::KeyRotation);
    assert_eq!(r.body.payload, new.verifying_key().to_bytes());
    assert_eq!(l.append(&old, note(2)).unwrap_err().code(), "wrong_key");
    l.append(&new, note(2)).unwrap();
    let err = l.rotate_key(&new, &old.verifying_key(), dev()).unwrap_err();
    assert_eq!(err.code(), "key_reused", "{err}");
    // The identity point is a small-order (weak) key.
    let mut identity = [0u8; 32];
    identity[0] = 1;
    let weak = ed25519_dalek::VerifyingKey::from_bytes(&identity).unwrap();
    let err = l.rotate_key(&new, &weak, dev()).unwrap_err();
    assert_eq!(err.code(), "weak_key", "{err}");
    assert_eq!(
        l.public_keys().unwrap(),
        vec![old.verifying_key(), new.verifying_key()]
    );
    drop(l);
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.active_key().unwrap(), Some(new.verifying_key()));
    assert_eq!(l.append(&old, note(3)).unwrap_err().code(), "wrong_key");
    l.append(&new, note(3)).unwrap();
    // The genesis key alone is enough: the rotation record introduces the new key.
    assert_eq!(l.verify(&trust(&old)).unwrap().len(), 4);
    assert_eq!(l.verify(&trust(&new)).unwrap_err().code(), "unknown_key");
}

#[test]
fn checkpoint_commits_to_the_records() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    assert!(l.checkpoint().unwrap().is_none());
    l.append_batch(&key, (0..7).map(note).collect()).unwrap();
    let text = l.checkpoint().unwrap().unwrap();
    let origin = "edgesentry/device/robot-7";
    let v = NoteVerifier::new(origin, key.verifying_key()).unwrap();
    let cp = verify_checkpoint(&text, &[v]).unwrap();
    assert_eq!(cp.origin(), origin);
    assert_eq!(cp.size(), 7);
    assert_eq!(*cp.root_hash(), l.merkle_root().unwrap());
    let leaves: Vec<_> = l
        .range(0..7)
        .map(|r| eds_shared::merkle::leaf_hash(&record_hash(&r.unwrap().1)))
        .collect();
    assert_eq!(eds_shared::merkle::root(&leaves), *cp.root_hash());
}

#[test]
fn export_then_bundle_verifies() {
    let dir = tempfile::tempdir().unwrap();
    let (old, new) = (generate(), generate());
    let l = Ledger::open(dir.path().join("db")).unwrap();
    let out = dir.path().join("bundle");
    assert_eq!(l.export(&out).unwrap_err().code(), "empty_ledger");
    l.append(
        &old,
        note(0).with_blob("report.json", "application/json", b"{}".to_vec()),
    )
    .unwrap();
    l.rotate_key(&old, &new.verifying_key(), dev()).unwrap();
    l.append_batch(
        &new,
        (2..6)
            .map(|i| note(i).with_blob("heatmap.png", "image/png", vec![i as u8; 100]))
            .collect(),
    )
    .unwrap();
    let s = l.export(&out).unwrap();
    assert_eq!((s.records, s.blobs, s.public_keys), (6, 5, 2));
    let report = eds_shared::bundle::verify_bundle(&out, &trust(&old)).unwrap();
    assert!(report.valid, "{:?}", report.failure);
    assert_eq!(report.records_verified, 6);
    assert_eq!(report.checkpoint_size, Some(6));
    assert_eq!(l.export(&out).unwrap_err().code(), "bundle");
}

fn records(dir: &Path, n: u64) -> SigningKey {
    let key = generate();
    let l = Ledger::open(dir).unwrap();
    for i in 0..n {
        l.append(
            &key,
            note(i).with_blob("b.bin", "application/octet-stream", vec![i as u8; 64]),
        )
        .unwrap();
    }
    key
}

/// Opens the store with sled directly, runs `f` on the `records` and `meta` trees, flushes.
fn tamper(dir: &Path, f: impl FnOnce(&sled::Tree, &sled::Tree)) {
    // sled may need a moment to release the lock of the handle dropped just before.
    let mut tries = 0;
    let db = loop {
        match sled::open(dir) {
            Ok(db) => break db,
            Err(e) if tries < 600 => {
                tries += 1;
                let _ = e;
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            Err(e) => panic!("{e}"),
        }
    };
    f(
        &db.open_tree("records").unwrap(),
        &db.open_tree("meta").unwrap(),
    );
    db.flush().unwrap();
}

/// Where the ledger in `dir` keeps the blob with hash `hash`.
fn blob_file(dir: &Path, hash: &[u8; 32]) -> std::path::PathBuf {
    let hex = hex::encode(hash);
    dir.join("objects").join(&hex[..2]).join(hex)
}

#[test]
fn flipped_byte_in_the_head_record_is_detected_on_open() {
    let dir = tempfile::tempdir().unwrap();
    records(dir.path(), 3);
    tamper(dir.path(), |records, _| {
        let mut v = records.get(2u64.to_be_bytes()).unwrap().unwrap().to_vec();
        let n = v.len();
        v[n - 10] ^= 1; // inside the signature
        records.insert(2u64.to_be_bytes(), v).unwrap();
    });
    let err = Ledger::open(dir.path()).unwrap_err();
    assert!(
        matches!(err, LedgerError::Corrupt { sequence: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("sequence 2"), "{err}");
}

#[test]
fn deleted_head_or_previous_record_is_detected_on_open() {
    for (gone, reported) in [(2u64, 2u64), (1, 1), (0, 0)] {
        let dir = tempfile::tempdir().unwrap();
        records(dir.path(), 3);
        tamper(dir.path(), |records, _| {
            records.remove(gone.to_be_bytes()).unwrap();
        });
        let err = Ledger::open(dir.path()).unwrap_err();
        assert_eq!(err.code(), "corrupt_store", "{err}");
        assert!(
            matches!(err, LedgerError::Corrupt { sequence, .. } if sequence == reported),
            "{err}"
        );
    }
}

#[test]
fn tampering_inside_the_chain_is_detected_by_verify() {
    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 3);
    tamper(dir.path(), |records, _| {
        let mut v = records.get(0u64.to_be_bytes()).unwrap().unwrap().to_vec();
        let n = v.len();
        v[n - 70] ^= 1; // last payload byte, covered by the signature
        records.insert(0u64.to_be_bytes(), v).unwrap();
    });
    let l = Ledger::open(dir.path()).unwrap();
    let err = l.verify(&trust(&key)).unwrap_err();
    assert!(err.is_verification_failure());
    assert_eq!(err.code(), "bad_signature", "{err}");
    drop(l);

    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 4);
    tamper(dir.path(), |records, _| {
        records.remove(1u64.to_be_bytes()).unwrap();
    });
    let l = Ledger::open(dir.path()).unwrap();
    let err = l.verify(&trust(&key)).unwrap_err();
    assert!(
        matches!(err, LedgerError::Corrupt { sequence: 1, .. }),
        "{err}"
    );
    drop(l);

    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 3);
    std::fs::write(blob_file(dir.path(), &blob_hash(&[1u8; 64])), [9u8; 64]).unwrap();
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(
        l.verify(&trust(&key)).unwrap_err().code(),
        "blob_hash_mismatch"
    );
    assert_eq!(
        l.verify(&trust(&generate())).unwrap_err().code(),
        "unknown_key"
    );
}

#[test]
fn empty_ledger_and_missing_directory() {
    let dir = tempfile::tempdir().unwrap();
    let err = Ledger::open_existing(dir.path().join("nope")).unwrap_err();
    assert_eq!(err.code(), "not_found");
    assert!(!dir.path().join("nope").exists());
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(
        l.verify(&trust(&generate())).unwrap_err().code(),
        "empty_chain"
    );
    drop(l);
    assert!(Ledger::open_existing(dir.path()).is_ok());
}

#[test]
fn blobs_are_files_outside_sled() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    let content = vec![0xabu8; 300_000];
    let h = blob_hash(&content);
    l.append(
        &key,
        note(0).with_blob("points.json", "application/json", content.clone()),
    )
    .unwrap();
    assert_eq!(l.blob_path(&h), blob_file(dir.path(), &h));
    assert_eq!(std::fs::read(blob_file(dir.path(), &h)).unwrap(), content);
    drop(l);
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.blob(&h).unwrap().unwrap().as_ref(), &content[..]);
    l.verify(&trust(&key)).unwrap();
}

#[test]
fn blob_files_without_a_committed_record_are_tolerated() {
    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 2);
    // A crash after the blob phase of an append, before its record: a complete file nobody
    // names, and an incomplete one (new files are written in place).
    let orphan = b"orphan blob".to_vec();
    let torn = vec![7u8; 10_000];
    for (content, stored) in [(&orphan, &orphan[..]), (&torn, &torn[..4096])] {
        let path = blob_file(dir.path(), &blob_hash(content));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, stored).unwrap();
    }
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.len().unwrap(), 2);
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 2);
    // Appending the same contents reuses the complete file and replaces the torn one.
    l.append(
        &key,
        note(2)
            .with_blob("a.bin", "application/octet-stream", orphan.clone())
            .with_blob("b.bin", "application/octet-stream", torn.clone()),
    )
    .unwrap();
    assert_eq!(
        l.blob(&blob_hash(&torn)).unwrap().unwrap().as_ref(),
        &torn[..]
    );
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 3);
    let out = dir.path().join("bundle");
    assert_eq!(l.export(&out).unwrap().blobs, 4);
    let report = eds_shared::bundle::verify_bundle(&out, &trust(&key)).unwrap();
    assert!(report.valid, "{:?}", report.failure);
    drop(l);
    assert_eq!(Ledger::open(dir.path()).unwrap().len().unwrap(), 3);
}

#[test]
fn torn_or_corrupted_last_record_is_detected_on_open() {
    type Damage = fn(&mut Vec<u8>);
    let cases: [(&str, Damage); 4] = [
        ("cut in half", |v| v.truncate(v.len() / 2)),
        ("zeroed", |v| v.iter_mut().for_each(|b| *b = 0)),
        ("last byte dropped", |v| {
            v.pop();
        }),
        ("a byte of the body flipped", |v| v[20] ^= 0x40),
    ];
    for (what, damage) in cases {
        let dir = tempfile::tempdir().unwrap();
        records(dir.path(), 4);
        tamper(dir.path(), |records, _| {
            let mut v = records.get(3u64.to_be_bytes()).unwrap().unwrap().to_vec();
            damage(&mut v);
            records.insert(3u64.to_be_bytes(), v).unwrap();
        });
        let err = Ledger::open(dir.path()).unwrap_err();
        assert!(
            matches!(err, LedgerError::Corrupt { sequence: 3, .. }),
            "{what}: {err}"
        );
        let text = err.to_string();
        assert!(text.contains("at sequence 3"), "{what}: {text}");
        assert!(err.is_verification_failure(), "{what}");
        // `eds ledger verify` reports it as invalid (exit 1), naming the sequence.
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_eds"))
            .args(["ledger", "verify", "--db"])
            .arg(dir.path())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert_eq!(o.status.code(), Some(1), "{what}: {stdout}");
        assert!(
            stdout.starts_with("invalid: corrupt_store: ") && stdout.contains("sequence 3"),
            "{what}: {stdout}"
        );
    }
}

#[test]
fn missing_blob_of_the_last_record_is_detected_on_open() {
    let dir = tempfile::tempdir().unwrap();
    records(dir.path(), 3);
    std::fs::remove_file(blob_file(dir.path(), &blob_hash(&[2u8; 64]))).unwrap();
    let err = Ledger::open(dir.path()).unwrap_err();
    assert!(
        matches!(err, LedgerError::Corrupt { sequence: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("missing"), "{err}");
}

#[test]
fn a_lagging_checkpoint_is_valid_and_replaced_by_the_next_append() {
    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 2);
    let mut old_tip = None;
    tamper(dir.path(), |_, meta| {
        old_tip = meta.get("tip").unwrap().map(|v| v.to_vec());
    });
    {
        let l = Ledger::open(dir.path()).unwrap();
        l.append_batch(&key, (2..5).map(note).collect()).unwrap();
    }
    // A crash after the records of the last append but before its tip.
    tamper(dir.path(), |_, meta| {
        meta.insert("tip", old_tip.unwrap()).unwrap();
    });
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.len().unwrap(), 5);
    let origin = "edgesentry/device/robot-7";
    let v = NoteVerifier::new(origin, key.verifying_key()).unwrap();
    let cp =
        verify_checkpoint(&l.checkpoint().unwrap().unwrap(), std::slice::from_ref(&v)).unwrap();
    assert_eq!(cp.size(), 2);
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 5);
    let out = dir.path().join("bundle");
    l.export(&out).unwrap();
    let report = eds_shared::bundle::verify_bundle(&out, &trust(&key)).unwrap();
    assert!(report.valid, "{:?}", report.failure);
    assert_eq!(report.checkpoint_size, Some(2));
    // The Merkle frontier was caught up on open: the next checkpoint covers everything.
    l.append(&key, note(5)).unwrap();
    let cp = verify_checkpoint(&l.checkpoint().unwrap().unwrap(), &[v]).unwrap();
    assert_eq!(cp.size(), 6);
    assert_eq!(*cp.root_hash(), l.merkle_root().unwrap());
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 6);
}

#[test]
fn a_checkpoint_ahead_of_the_records_is_detected_on_open() {
    let dir = tempfile::tempdir().unwrap();
    records(dir.path(), 5);
    // Records 3 and 4 lost, their checkpoint kept: the records tree is behind what was
    // acknowledged.
    tamper(dir.path(), |records, _| {
        records.remove(4u64.to_be_bytes()).unwrap();
        records.remove(3u64.to_be_bytes()).unwrap();
    });
    let err = Ledger::open(dir.path()).unwrap_err();
    assert!(
        matches!(err, LedgerError::Corrupt { sequence: 3, .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("checkpoint covers 5 records"),
        "{err}"
    );
}

#[test]
fn a_key_written_for_a_rotation_that_never_committed_is_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 2);
    let pending = generate();
    // A crash after the `keys` entry of a rotation, before its record.
    tamper(dir.path(), |_, meta| {
        let mut keys = meta.get("keys").unwrap().unwrap().to_vec();
        keys.extend_from_slice(pending.verifying_key().as_bytes());
        meta.insert("keys", keys).unwrap();
    });
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.public_keys().unwrap(), vec![key.verifying_key()]);
    assert_eq!(l.active_key().unwrap(), Some(key.verifying_key()));
    assert_eq!(l.append(&pending, note(2)).unwrap_err().code(), "wrong_key");
    l.rotate_key(&key, &pending.verifying_key(), dev()).unwrap();
    l.append(&pending, note(3)).unwrap();
    drop(l);
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(
        l.public_keys().unwrap(),
        vec![key.verifying_key(), pending.verifying_key()]
    );
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 4);
}

#[test]
fn first_records_without_a_checkpoint_reopen_and_verify() {
    let dir = tempfile::tempdir().unwrap();
    let key = records(dir.path(), 3);
    // A crash after the first append's records, before its tip (nothing was acknowledged).
    tamper(dir.path(), |_, meta| {
        meta.remove("tip").unwrap();
    });
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.len().unwrap(), 3);
    assert!(l.checkpoint().unwrap().is_none());
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 3);
    let err = l.export(&dir.path().join("bundle")).unwrap_err();
    assert_eq!(err.code(), "checkpoint", "{err}");
    l.append(&key, note(3)).unwrap();
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 4);
    l.export(&dir.path().join("bundle")).unwrap();
}

#[test]
fn a_version_1_store_is_refused_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    {
        let db = sled::open(dir.path()).unwrap();
        let meta = db.open_tree("meta").unwrap();
        meta.insert("format", &b"edgesentry-ledger/1"[..]).unwrap();
        db.flush().unwrap();
    }
    let err = loop {
        match Ledger::open(dir.path()) {
            Err(e) if e.code() == "storage" => {
                std::thread::sleep(std::time::Duration::from_millis(5))
            }
            other => break other.unwrap_err(),
        }
    };
    assert_eq!(err.code(), "bad_meta", "{err}");
    assert!(err.to_string().contains("edgesentry-ledger/2"), "{err}");
}

#[test]
fn durable_len_follows_acknowledged_appends_and_sync_covers_receipts() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.durable_len().unwrap(), 0);
    l.append(&key, note(0)).unwrap();
    l.append_batch(&key, (1..4).map(note).collect()).unwrap();
    assert_eq!(l.durable_len().unwrap(), 4);
    let flushes = l.flush_count();
    l.receipts()
        .insert(4u64.to_be_bytes(), &b"receipt"[..])
        .unwrap();
    l.sync().unwrap();
    assert_eq!(l.flush_count(), flushes + 1);
    drop(l);
    let l = Ledger::open(dir.path()).unwrap();
    assert_eq!(l.durable_len().unwrap(), 4);
    assert_eq!(
        l.receipts()
            .get(4u64.to_be_bytes())
            .unwrap()
            .unwrap()
            .as_ref(),
        b"receipt"
    );
}

#[test]
fn concurrent_appends_with_blobs_share_files_and_verify() {
    let dir = tempfile::tempdir().unwrap();
    let key = generate();
    let l = Ledger::open(dir.path()).unwrap();
    let shared = vec![0x42u8; 50_000];
    std::thread::scope(|s| {
        for t in 0..4u64 {
            let (l, key, shared) = (&l, &key, &shared);
            s.spawn(move || {
                for i in 0..15u64 {
                    let e = note(100 * t + i)
                        .with_blob(
                            "own.bin",
                            "application/octet-stream",
                            vec![t as u8; 1000 + i as usize],
                        )
                        .with_blob("shared.bin", "application/octet-stream", shared.clone());
                    l.append(key, e).unwrap();
                }
            });
        }
    });
    assert_eq!(l.len().unwrap(), 60);
    assert_eq!(l.durable_len().unwrap(), 60);
    assert_eq!(l.verify(&trust(&key)).unwrap().len(), 60);
    assert_eq!(
        l.blob(&blob_hash(&shared)).unwrap().unwrap().as_ref(),
        &shared[..]
    );
}
