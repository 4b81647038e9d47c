//! Crash test of the edge ledger: `eds ledger stress` is SIGKILLed at random moments and
//! restarted on the same store, alternating single appends and batches (group commit). Every
//! `(sequence, hash)` it acknowledged before a kill must survive with exactly that hash, the store
//! must reopen every time (a torn tail would make the next `stress` fail), and at the end the
//! chain must verify through the library and through `eds ledger verify`, and an exported
//! bundle must verify with a checkpoint covering every acknowledged record. Kills land in every
//! phase of an append, including while blob files are being written (they are then left
//! incomplete, and replaced when the restarted `stress` appends the same content again).
//!
//! The kill moments come from a xorshift generator seeded from the clock; the seed is printed,
//! and `EDS_CRASH_SEED=<seed>` replays a run.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use eds_edge::ledger::Ledger;
use eds_shared::keys::{generate, write_secret_key, KeyStatus, TrustedKeys};
use eds_shared::sign::record_hash;

/// Number of SIGKILLs.
const KILLS: usize = 40;
const DEVICE: &str = "crash-rig-1";

struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

fn seed() -> u64 {
    std::env::var("EDS_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0x9e37_79b9, |d| d.as_nanos() as u64)
        })
        .max(1)
}

/// Parses one complete `acked <seq> <hex>` line.
fn parse_ack(line: &str) -> (u64, String) {
    let mut parts = line.split_whitespace();
    assert_eq!(parts.next(), Some("acked"), "unexpected line {line:?}");
    let seq = parts.next().and_then(|s| s.parse().ok());
    let hash = parts.next().filter(|h| h.len() == 64);
    match (seq, hash, parts.next()) {
        (Some(seq), Some(hash), None) => (seq, hash.to_owned()),
        _ => panic!("malformed ack line {line:?}"),
    }
}

/// Reads complete lines from the child's stdout until EOF. A line cut by the kill (no final
/// newline) was never fully acknowledged and is dropped.
fn spawn_reader(child: &mut Child) -> (mpsc::Receiver<(u64, String)>, std::thread::JoinHandle<()>) {
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel();
    let h = std::thread::spawn(move || {
        let mut r = BufReader::new(stdout);
        let mut line = String::new();
        loop {
            line.clear();
            match r.read_line(&mut line) {
                Ok(0) | Err(_) => return,
                Ok(_) if !line.ends_with('\n') => return,
                Ok(_) => {
                    if tx.send(parse_ack(line.trim_end())).is_err() {
                        return;
                    }
                }
            }
        }
    });
    (rx, h)
}

fn stderr_of(child: &mut Child) -> String {
    let mut s = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut s);
    }
    s
}

/// Records an acknowledgement; a sequence acknowledged twice must have the same hash.
fn record_ack(acked: &mut BTreeMap<u64, String>, seq: u64, hash: String, round: usize) {
    if let Some(prev) = acked.insert(seq, hash.clone()) {
        assert_eq!(
            prev, hash,
            "round {round}: sequence {seq} was acknowledged with two different hashes"
        );
    }
}

#[test]
fn sigkill_never_loses_an_acknowledged_record() {
    let seed = seed();
    println!("crash test seed {seed} (EDS_CRASH_SEED={seed} replays it)");
    let mut rng = XorShift(seed);
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("ledger");
    let key_path = dir.path().join("device.key");
    let key = generate();
    write_secret_key(&key_path, &key).expect("write key");
    let eds = eds_tests::bin("eds");

    let mut acked: BTreeMap<u64, String> = BTreeMap::new();
    for round in 0..KILLS {
        let batch = if round % 2 == 0 {
            1
        } else {
            2 + rng.below(300)
        };
        let blob_bytes = [0, 100, 4096, 70_000][rng.below(4) as usize];
        let mut child = Command::new(&eds)
            .args(["ledger", "stress", "--device-id", DEVICE])
            .arg("--db")
            .arg(&db)
            .arg("--key")
            .arg(&key_path)
            .args(["--batch", &batch.to_string()])
            .args(["--blob-bytes", &blob_bytes.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn eds ledger stress");
        let (rx, reader) = spawn_reader(&mut child);
        let mut got = Vec::new();
        // Mostly kill mid-stream (after a first ack); sometimes during start-up / recovery.
        if rng.below(4) != 0 {
            match rx.recv_timeout(Duration::from_secs(30)) {
                Ok(a) => got.push(a),
                Err(_) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    panic!(
                        "round {round}: no acknowledgement within 30 s; stderr: {}",
                        stderr_of(&mut child)
                    );
                }
            }
        }
        std::thread::sleep(Duration::from_millis(rng.below(120)));
        if let Ok(Some(status)) = child.try_wait() {
            let stderr = stderr_of(&mut child);
            // The one benign way to exit early: the previous (killed) process's sled lock not
            // yet released under load. Anything else is a failure.
            if stderr.contains("lock") && got.is_empty() {
                eprintln!("round {round}: stress could not take the ledger lock yet ({status}): {stderr}; retrying");
                reader.join().expect("reader thread");
                continue;
            }
            panic!(
                "round {round}: eds ledger stress exited by itself ({status}); stderr: {stderr}"
            );
        }
        child.kill().expect("SIGKILL");
        child.wait().expect("wait");
        reader.join().expect("reader thread");
        got.extend(rx.try_iter());
        for w in got.windows(2) {
            assert_eq!(w[1].0, w[0].0 + 1, "round {round}: acks out of order");
        }
        if let (Some(first), Some(last)) = (got.first(), acked.keys().next_back()) {
            assert!(
                first.0 > *last,
                "round {round}: sequence {} acknowledged again",
                first.0
            );
        }
        println!(
            "round {round}: batch {batch}, blob {blob_bytes} B, {} acks, total {}",
            got.len(),
            acked.len() + got.len()
        );
        for (seq, hash) in got {
            record_ack(&mut acked, seq, hash, round);
        }
    }
    assert!(!acked.is_empty(), "no record was ever acknowledged");
    check_library(&db, &key.verifying_key(), &acked);
    check_cli(&eds, &db, &acked);
}

fn check_library(db: &Path, key: &ed25519_dalek::VerifyingKey, acked: &BTreeMap<u64, String>) {
    let ledger = Ledger::open(db).expect("reopen after the last kill");
    let mut trust = TrustedKeys::new();
    trust.insert(*key, KeyStatus::Active);
    let chain = ledger.verify(&trust).expect("chain verifies");
    for (seq, hash) in acked {
        let bytes = ledger
            .get(*seq)
            .expect("read")
            .unwrap_or_else(|| panic!("acknowledged record {seq} is missing"));
        assert_eq!(
            &hex::encode(record_hash(&bytes)),
            hash,
            "acknowledged record {seq} has another hash"
        );
    }
    let last = *acked.keys().next_back().expect("non-empty");
    assert!(
        chain.len() > last,
        "chain of {} records lacks {last}",
        chain.len()
    );
    println!(
        "{} acknowledged records present; chain of {} records verifies",
        acked.len(),
        chain.len()
    );
    // The stored checkpoint may lag the records after a kill (it is written after them), never
    // lead them: the exported bundle verifies and its checkpoint covers at least every
    // acknowledged record.
    let out = db.with_file_name("bundle");
    ledger.export(&out).expect("export after the last kill");
    let report = eds_shared::bundle::verify_bundle(&out, &trust).expect("verify the bundle");
    assert!(report.valid, "bundle: {:?}", report.failure);
    let size = report.checkpoint_size.expect("a checkpoint");
    assert!(
        size > last,
        "the checkpoint covers {size} records, the last acknowledged is {last}"
    );
}

fn check_cli(eds: &Path, db: &Path, acked: &BTreeMap<u64, String>) {
    let out = Command::new(eds)
        .args(["ledger", "verify", "--db"])
        .arg(db)
        .output()
        .expect("run eds ledger verify");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.starts_with("valid: "),
        "eds ledger verify: {}\n{stdout}{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let (last, hash) = acked.iter().next_back().expect("non-empty");
    for seq in [*acked.keys().next().expect("non-empty"), *last] {
        let out = Command::new(eds)
            .args(["ledger", "show", "--seq", &seq.to_string(), "--db"])
            .arg(db)
            .output()
            .expect("run eds ledger show");
        assert!(out.status.success(), "eds ledger show --seq {seq}");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("show prints JSON");
        assert_eq!(v["sequence"], seq);
        if seq == *last {
            assert_eq!(v["record_hash"].as_str(), Some(hash.as_str()));
        }
    }
}
