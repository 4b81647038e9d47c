//! The signature rule of docs/formats.md §2 is deterministic: a chain with crafted signatures
//! (torsioned R, which the rule accepts; identity or small-order R, which it refuses) gets the
//! same verdict, at the same record, however the records are split into signature batches, on
//! one thread or several, and however many records follow.

use ed25519_dalek::SigningKey;
use eds_proto::record::{RecordKind, GENESIS_PREV_HASH};
use eds_shared::chain::{ChainVerifier, NoBlobs};
use eds_shared::keys::{KeyStatus, TrustedKeys};
use eds_shared::sign::SignedRecord;
use eds_tests::vectors::sig::{sign_record_crafted, Nonce};
use eds_tests::vectors::{drafts, sign_one, DEVICE, K1_SEED};

const N: usize = 300;

/// A chain of `N` reports signed with K1; `crafted(i)` picks a crafted nonce for record i.
fn chain(crafted: &dyn Fn(usize) -> Option<Nonce>) -> Vec<SignedRecord> {
    let template = drafts(DEVICE)[1].body.clone();
    let key = SigningKey::from_bytes(&K1_SEED);
    let mut prev = GENESIS_PREV_HASH;
    (0..N)
        .map(|i| {
            let mut body = template.clone();
            body.kind = RecordKind::Report;
            body.sequence = i as u64;
            body.timestamp_ms += i as u64;
            body.prev_hash = prev;
            let r = match crafted(i) {
                Some(n) => sign_record_crafted(&body, &K1_SEED, n),
                None => sign_one(&body, &key),
            };
            prev = r.hash;
            r
        })
        .collect()
}

/// Tiny deterministic generator for the batch boundaries.
fn lcg(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    *state >> 33
}

/// Verifies `records`, flushing the signature batch where `split` says; the failure's index and
/// code, or None when valid.
fn verdict(
    records: &[SignedRecord],
    threads: usize,
    split: &mut dyn FnMut() -> bool,
) -> Option<(usize, String)> {
    let mut trust = TrustedKeys::new();
    trust.insert(
        SigningKey::from_bytes(&K1_SEED).verifying_key(),
        KeyStatus::Active,
    );
    let mut v = ChainVerifier::new(trust)
        .without_blob_checks()
        .with_threads(threads);
    for r in records {
        if let Err(e) = v.push(&r.bytes, &NoBlobs) {
            return Some((e.index, e.code().to_string()));
        }
        if split() {
            if let Err(e) = v.flush() {
                return Some((e.index, e.code().to_string()));
            }
        }
    }
    v.finish().err().map(|e| (e.index, e.code().to_string()))
}

/// Every split, thread count and prefix length gives `expect(prefix_len)`.
fn check_all(records: &[SignedRecord], expect: &dyn Fn(usize) -> Option<(usize, String)>) {
    let mut seed = 7u64;
    for len in [1, 2, 3, 17, 64, 65, 150, 257, N] {
        let prefix = &records[..len];
        for threads in [1, 2] {
            // one batch for everything; one per record; random boundaries (several runs)
            assert_eq!(
                verdict(prefix, threads, &mut || false),
                expect(len),
                "len {len} whole"
            );
            assert_eq!(
                verdict(prefix, threads, &mut || true),
                expect(len),
                "len {len} singles"
            );
            for _ in 0..3 {
                let every = 1 + lcg(&mut seed) % 40;
                let mut n = 0;
                let got = verdict(prefix, threads, &mut || {
                    n += 1;
                    n % every == 0 || lcg(&mut seed).is_multiple_of(11)
                });
                assert_eq!(got, expect(len), "len {len} random split");
            }
        }
    }
}

#[test]
fn torsioned_r_is_valid_in_every_batch_split_and_prefix() {
    // One record in three carries a torsion component of some order (2, 4 or 8).
    let records = chain(&|i| (i % 3 == 1).then_some(Nonce::Torsioned(1 + i % 7)));
    check_all(&records, &|_| None);
}

#[test]
fn small_order_r_is_refused_at_its_record_in_every_batch_split_and_prefix() {
    for (at, nonce) in [
        (0, Nonce::SmallOrder(0)),
        (40, Nonce::SmallOrder(0)),
        (151, Nonce::SmallOrder(3)),
        (299, Nonce::NonCanonicalIdentity),
    ] {
        // Torsioned (valid) records around it must not mask or move the failure.
        let records = chain(&|i| {
            if i == at {
                Some(nonce)
            } else {
                (i % 5 == 2).then_some(Nonce::Torsioned(1 + i % 7))
            }
        });
        check_all(&records, &|len| {
            (len > at).then(|| (at, "bad_signature".to_string()))
        });
    }
}

/// `eds ledger verify` applies the same rule to what its sled store holds: a record re-signed
/// with an identity `R` (both Ed25519 equations hold) is `bad_signature` at its sequence.
#[test]
fn eds_ledger_verify_refuses_an_identity_r_record_in_its_store() {
    use eds_edge::ledger::{Entry, Ledger};
    use eds_proto::record::{DeviceId, Record};
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("ledger");
    let key = SigningKey::from_bytes(&K1_SEED);
    {
        let l = Ledger::open(&db).unwrap();
        for i in 0..4u8 {
            let e = Entry::new(RecordKind::Report, DeviceId::new(DEVICE).unwrap()).with_blob(
                "b.bin",
                "application/octet-stream",
                vec![i; 64],
            );
            l.append(&key, e).unwrap();
        }
    }
    // Re-sign record 1's body with R = identity, S = k·a, straight in the sled store.
    let mut tries = 0;
    let store = loop {
        match sled::open(&db) {
            Ok(s) => break s,
            Err(_) if tries < 600 => {
                tries += 1;
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            Err(e) => panic!("{e}"),
        }
    };
    let records = store.open_tree("records").unwrap();
    let stored = records.get(1u64.to_be_bytes()).unwrap().unwrap();
    let (record, _) = Record::decode(&stored).unwrap();
    let crafted = sign_record_crafted(&record.body, &K1_SEED, Nonce::SmallOrder(0));
    records.insert(1u64.to_be_bytes(), crafted.bytes).unwrap();
    store.flush().unwrap();
    drop(records);
    drop(store);

    let pubkey = hex::encode(key.verifying_key().as_bytes());
    let db_arg = db.display().to_string();
    let out = eds_tests::run(
        "eds",
        &["ledger", "verify", "--db", &db_arg, "--pubkey", &pubkey],
    );
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("bad_signature"), "{text}");
    assert!(text.contains("sequence 1"), "{text}");
}
