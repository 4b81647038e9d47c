//! `eds bench ledger`: the ledger's DESIGN §9 targets, each measured against its peer or physical
//! limit in the same run, on the same directory (so the same disk):
//!
//! - (a) raw fsync rate: 256-byte write + `File::sync_data`, in a loop (interleaved with (b) in
//!   rounds so that the disk's drift during the run hits both alike);
//! - (b) durable appends with one flush each → target b/a ≥ 0.8;
//! - (c) durable appends in batches (group commit) → target ≥ 10,000 records/s;
//! - (d) chain verification via `ChainVerifier` over the stored records (`Ledger::verify`);
//! - (e) raw ed25519-dalek `verify_batch` over the same signatures and messages → target
//!   d/e ≥ 0.8; (d) and (e) alternate in rounds too.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Subcommand;
use ed25519_dalek::{Signature, SigningKey, VerifyingKey};
use eds_edge::ledger::{Entry, Ledger};
use eds_proto::record::{DeviceId, Record, RecordBody, RecordKind, ReferenceModel};
use eds_shared::keys::{KeyStatus, TrustedKeys};
use serde_json::json;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Ledger throughput: fsync, one-flush and batched appends, verification.
    Ledger {
        /// Records for the batched append, verification and raw batch-verify runs.
        #[arg(long, default_value_t = 20_000)]
        records: u64,
        /// Appends for the one-flush run and fsyncs for the raw fsync run (default:
        /// min(records, 2000)).
        #[arg(long)]
        flush_records: Option<u64>,
        /// Records per batch in the batched run.
        #[arg(long, default_value_t = 1000)]
        batch: u64,
        /// Bytes of the blob attached to each record (0 = none).
        #[arg(long, default_value_t = 256)]
        blob_bytes: usize,
        /// Directory to measure in (a scratch folder is made inside and removed afterwards).
        /// Default: the system temporary directory.
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Ledger {
            records,
            flush_records,
            batch,
            blob_bytes,
            dir,
            json,
        } => {
            let flush_records = flush_records.unwrap_or(records.min(2000)).max(1);
            bench_ledger(
                records.max(1),
                flush_records,
                batch.max(1),
                blob_bytes,
                dir,
                json,
            )
        }
    }
}

fn rate(n: u64, t: f64) -> f64 {
    if t > 0.0 {
        n as f64 / t
    } else {
        f64::INFINITY
    }
}

fn entry(dev: &DeviceId, i: u64, blob_bytes: usize) -> Entry {
    let mut e = Entry::new(RecordKind::Report, dev.clone());
    e.sensor_serial = "LIDAR-BENCH-0001".into();
    e.reference_model = Some(ReferenceModel {
        name: "AC20-FZK-Haus.ifc".into(),
        blake3: [7; 32],
    });
    e.payload = format!("{{\"record\":{i}}}").into_bytes();
    if blob_bytes > 0 {
        let mut content = vec![0u8; blob_bytes];
        let mut h = blake3::Hasher::new();
        h.update(&i.to_le_bytes());
        h.finalize_xof().fill(&mut content);
        e.blobs
            .push(("report.json".into(), "application/json".into(), content));
    }
    e
}

/// Rounds in which the raw fsync loop and the one-flush appends alternate, so that drift in the
/// disk's speed during the run affects both alike.
const ROUNDS: u64 = 10;

/// (a) and (b), interleaved: returns (raw fsyncs/s, one-flush appends/s).
fn fsync_and_one_flush(
    dir: &Path,
    key: &SigningKey,
    dev: &DeviceId,
    n: u64,
    blob: usize,
) -> Result<(f64, f64)> {
    let path = dir.join("fsync.bin");
    let mut f = std::fs::OpenOptions::new()
        .create_new(true)
        .append(true)
        .open(&path)
        .with_context(|| path.display().to_string())?;
    let ledger = Ledger::open(dir.join("one-flush"))?;
    let buf = [0x5au8; 256];
    let (mut t_fsync, mut t_append) = (0.0, 0.0);
    let (mut done_fsync, mut done_append) = (0, 0);
    for round in 0..ROUNDS {
        let k = n * (round + 1) / ROUNDS - n * round / ROUNDS;
        let t = Instant::now();
        for _ in 0..k {
            f.write_all(&buf)
                .and_then(|_| f.sync_data())
                .with_context(|| path.display().to_string())?;
        }
        t_fsync += t.elapsed().as_secs_f64();
        done_fsync += k;
        let t = Instant::now();
        for _ in 0..k {
            ledger.append(key, entry(dev, done_append, blob))?;
            done_append += 1;
        }
        t_append += t.elapsed().as_secs_f64();
    }
    Ok((rate(done_fsync, t_fsync), rate(done_append, t_append)))
}

fn batched(
    ledger: &Ledger,
    key: &SigningKey,
    dev: &DeviceId,
    n: u64,
    batch: u64,
    blob: usize,
) -> Result<f64> {
    let t = Instant::now();
    let mut i = 0;
    while i < n {
        let end = (i + batch).min(n);
        let entries = (i..end).map(|j| entry(dev, j, blob)).collect();
        ledger.append_batch(key, entries)?;
        i = end;
    }
    Ok(rate(n, t.elapsed().as_secs_f64()))
}

/// Rounds in which chain verification (d) and raw batch verification (e) alternate.
const VERIFY_ROUNDS: usize = 3;

/// Rates of (d), (e) and the informational raw run in batches of [`SMALL_BATCH`].
struct VerifyRates {
    signatures: u64,
    chain: f64,
    raw: f64,
    raw_small: f64,
}

/// (d) and (e), interleaved in rounds over the same stored records.
fn verify_rates(ledger: &Ledger, trust: &TrustedKeys, key: &VerifyingKey) -> Result<VerifyRates> {
    let len = ledger.len()?;
    let mut msgs: Vec<Vec<u8>> = Vec::with_capacity(len as usize);
    let mut sigs: Vec<Signature> = Vec::with_capacity(len as usize);
    for kv in ledger.range(0..len) {
        let (_, bytes) = kv?;
        let (rec, body_len) = Record::decode(&bytes)?;
        msgs.push(RecordBody::signing_message(&bytes[..body_len]));
        sigs.push(Signature::from_bytes(&rec.signature));
    }
    let refs: Vec<&[u8]> = msgs.iter().map(Vec::as_slice).collect();
    let keys = vec![*key; refs.len()];
    let mut t = [0.0f64; 3];
    let mut verified = 0;
    for _ in 0..VERIFY_ROUNDS {
        let start = Instant::now();
        verified += ledger.verify(trust)?.len();
        t[0] += start.elapsed().as_secs_f64();
        let start = Instant::now();
        ed25519_dalek::verify_batch(&refs, &sigs, &keys).context("raw verify_batch failed")?;
        t[1] += start.elapsed().as_secs_f64();
        let start = Instant::now();
        for ((m, s), k) in refs
            .chunks(SMALL_BATCH)
            .zip(sigs.chunks(SMALL_BATCH))
            .zip(keys.chunks(SMALL_BATCH))
        {
            ed25519_dalek::verify_batch(m, s, k).context("raw verify_batch failed")?;
        }
        t[2] += start.elapsed().as_secs_f64();
    }
    let raw_total = len * VERIFY_ROUNDS as u64;
    Ok(VerifyRates {
        signatures: len,
        chain: rate(verified, t[0]),
        raw: rate(raw_total, t[1]),
        raw_small: rate(raw_total, t[2]),
    })
}

/// Batch size of the informational raw run (the chain verifier's batch size).
const SMALL_BATCH: usize = 256;

fn verdict(ok: bool) -> &'static str {
    if ok {
        "ok"
    } else {
        "MISSED"
    }
}

fn bench_ledger(
    records: u64,
    flush_records: u64,
    batch: u64,
    blob_bytes: usize,
    dir: Option<PathBuf>,
    as_json: bool,
) -> Result<ExitCode> {
    let parent = dir.unwrap_or_else(std::env::temp_dir);
    let scratch = tempfile::Builder::new()
        .prefix("eds-bench-")
        .tempdir_in(&parent)
        .with_context(|| parent.display().to_string())?;
    let dir = scratch.path();
    let key = eds_shared::keys::generate();
    let vk = key.verifying_key();
    let dev = DeviceId::new("bench-device")?;

    let (fsync, one) = fsync_and_one_flush(dir, &key, &dev, flush_records, blob_bytes)?;
    let ledger = Ledger::open(dir.join("batched"))?;
    let batch_rate = batched(&ledger, &key, &dev, records, batch, blob_bytes)?;
    let mut trust = TrustedKeys::new();
    trust.insert(vk, KeyStatus::Active);
    let VerifyRates {
        signatures: raw_n,
        chain: verify,
        raw,
        raw_small,
    } = verify_rates(&ledger, &trust, &vk)?;

    let r_flush = one / fsync;
    let r_verify = verify / raw;
    let ok_flush = r_flush >= 0.8;
    let ok_batch = batch_rate >= 10_000.0;
    let ok_verify = r_verify >= 0.8;
    if as_json {
        let v = json!({
            "dir": parent.display().to_string(),
            "records": records,
            "flush_records": flush_records,
            "batch": batch,
            "blob_bytes": blob_bytes,
            "raw_fsync_per_s": fsync,
            "one_flush_appends_per_s": one,
            "batched_appends_per_s": batch_rate,
            "verify_records_per_s": verify,
            "raw_batch_verify_per_s": raw,
            "raw_batch_verify_signatures": raw_n,
            "raw_batch_verify_256_per_s": raw_small,
            "ratio_one_flush_to_fsync": r_flush,
            "ratio_verify_to_raw": r_verify,
            "targets": {
                "one_flush_ge_0_8_fsync": ok_flush,
                "batched_ge_10000": ok_batch,
                "verify_ge_0_8_raw": ok_verify,
            },
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "eds bench ledger in {}: {records} records (batches of {batch}), \
             {flush_records} single appends, {blob_bytes}-byte blob per record",
            parent.display()
        );
        println!("(a) raw fsync (256 B write + sync_data)  {fsync:>10.0} /s");
        println!(
            "(b) durable appends, one flush each      {one:>10.0} /s   b/a = {r_flush:.2} \
             (target >= 0.80) {}",
            verdict(ok_flush)
        );
        println!(
            "(c) durable appends, batched             {batch_rate:>10.0} /s   \
             (target >= 10000) {}",
            verdict(ok_batch)
        );
        println!(
            "(d) chain verification (ChainVerifier)   {verify:>10.0} /s   d/e = {r_verify:.2} \
             (target >= 0.80) {}",
            verdict(ok_verify)
        );
        println!("(e) raw ed25519 verify_batch, one call   {raw:>10.0} /s   ({raw_n} signatures)");
        println!("    (info) raw verify_batch by {SMALL_BATCH}      {raw_small:>10.0} /s");
    }
    Ok(ExitCode::SUCCESS)
}
