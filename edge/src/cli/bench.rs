//! `eds bench ledger`: the ledger's DESIGN §9 targets, each measured against its peer or physical
//! limit in the same run, on the same directory (so the same disk):
//!
//! - (a) raw fsync rate: a write of the bytes one append writes (its share of sled's log plus
//!   the blob), then `File::sync_data`, in a loop on one file;
//! - (b) durable appends with one flush each, each with a blob → target b/a ≥ 0.8;
//! - (a2) the physical floor of such an append: a new blob file (write, then `fdatasync` and
//!   a directory `fsync` together), *then* the record (write + `fdatasync`) — the blob must be
//!   durable before the record is written, so two device flushes one after the other;
//! - (a0) raw fsync rate for the record bytes alone, and (b0) one-flush appends without blobs
//!   → target b0/a0 ≥ 0.8;
//! - (s) sled's own write path with a real sync: insert a value of a record's size and one of
//!   the checkpoint's size, `Db::flush`, `fdatasync` of sled's `db` file — what (b0) costs without
//!   signing, encoding and checks: the ceiling of any ledger built on sled 0.34 this way;
//! - (c) durable appends in batches (group commit) → target ≥ 10,000 records/s;
//! - (d) chain verification via `ChainVerifier` over the stored records (`Ledger::verify`);
//! - (e) raw ed25519-dalek `verify_batch` over the same signatures and messages → target
//!   d/e ≥ 0.8.
//!
//! (a), (b), (a2), (a0), (b0) and (s) alternate operation by operation, and (d) and (e) in
//! rounds, so that drift in the disk's or the CPU's speed during the run hits each alike.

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
    /// Mission per-sweep latency: a 300 k-point sweep through `eds mission run`'s loop on one
    /// core (target < 2 s), against the nearest-surface query alone.
    Mission(super::bench_mission::MissionBenchArgs),
    /// Ledger throughput: fsync, one-flush and batched appends, verification.
    Ledger {
        /// Records for the batched append, verification and raw batch-verify runs.
        #[arg(long, default_value_t = 20_000)]
        records: u64,
        /// Operations in each of the one-flush and raw fsync runs (default: min(records, 1000)).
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
        BenchCommand::Mission(a) => super::bench_mission::run(a),
        BenchCommand::Ledger {
            records,
            flush_records,
            batch,
            blob_bytes,
            dir,
            json,
        } => {
            let flush_records = flush_records.unwrap_or(records.min(1000)).max(1);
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

/// Number of interleaved one-flush lines: (a), (b), (a2), (a0), (b0), (s).
const LINES: usize = 6;

/// Appends made before timing, to measure the bytes sled writes per append.
const WARM_UP: u64 = 16;

/// Rates (per second) of the interleaved one-flush runs.
struct FlushRates {
    /// Bytes sled writes to its log per append (record, checkpoint, sled's headers).
    log_bytes: u64,
    raw: f64,
    append: f64,
    floor: f64,
    raw_record: f64,
    append_no_blob: f64,
    sled: f64,
}

/// A file appended to with `write + fdatasync`.
struct RawLog {
    file: std::fs::File,
    path: PathBuf,
}

impl RawLog {
    fn create(path: PathBuf) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&path)
            .with_context(|| path.display().to_string())?;
        Ok(RawLog { file, path })
    }

    fn write_synced(&mut self, buf: &[u8]) -> Result<()> {
        self.file
            .write_all(buf)
            .and_then(|_| self.file.sync_data())
            .with_context(|| self.path.display().to_string())
    }
}

/// The physical floor of one append with a blob: the blob as a new file (`fdatasync` and the
/// directory's `fsync` together), then the record.
fn floor_op(dir: &Path, i: u64, blob: &[u8], log: &mut RawLog, record: &[u8]) -> Result<()> {
    let path = dir.join(format!("{i:016x}"));
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
        .with_context(|| path.display().to_string())?;
    f.write_all(blob)
        .with_context(|| path.display().to_string())?;
    std::thread::scope(|s| {
        let d = s.spawn(|| std::fs::File::open(dir).and_then(|d| d.sync_all()));
        let r = f.sync_data();
        d.join()
            .map_err(|_| anyhow::anyhow!("directory sync thread panicked"))??;
        r.with_context(|| path.display().to_string())
    })?;
    log.write_synced(record)
}

/// Bytes of sled's data file `db` in ledger directory `dir`.
fn log_len(dir: &Path) -> Result<u64> {
    let path = dir.join("db");
    Ok(std::fs::metadata(&path)
        .with_context(|| path.display().to_string())?
        .len())
}

/// sled alone: a tree and the `db` file to `fdatasync` after each flush.
struct SledOnly {
    db: sled::Db,
    tree: sled::Tree,
    file: std::fs::File,
    path: PathBuf,
}

impl SledOnly {
    fn open(dir: &Path) -> Result<Self> {
        let db = sled::Config::new()
            .path(dir)
            .flush_every_ms(None)
            .open()
            .with_context(|| dir.display().to_string())?;
        let tree = db.open_tree("records")?;
        let path = dir.join("db");
        let file = std::fs::File::open(&path).with_context(|| path.display().to_string())?;
        Ok(SledOnly {
            db,
            tree,
            file,
            path,
        })
    }

    fn append(&self, i: u64, record: &[u8], tip: &[u8]) -> Result<()> {
        self.tree.insert(i.to_be_bytes(), record)?;
        self.tree.insert(b"tip", tip)?;
        self.db.flush()?;
        self.file
            .sync_data()
            .with_context(|| self.path.display().to_string())
    }
}

/// (a), (b), (a2), (a0), (b0), (s), interleaved.
fn one_flush_rates(
    dir: &Path,
    key: &SigningKey,
    dev: &DeviceId,
    n: u64,
    blob: usize,
) -> Result<FlushRates> {
    let with_blob = Ledger::open(dir.join("one-flush"))?;
    let no_blob = Ledger::open(dir.join("one-flush-no-blob"))?;
    let before = log_len(&dir.join("one-flush-no-blob"))?;
    for i in 0..WARM_UP {
        with_blob.append(key, entry(dev, i, blob))?;
        no_blob.append(key, entry(dev, i, 0))?;
    }
    let record_len = no_blob.get(0)?.map_or(0, |r| r.len());
    let tip_len = no_blob.checkpoint()?.map_or(0, |c| c.len() + 64);
    let sled_only = SledOnly::open(&dir.join("sled-only"))?;
    let (sled_record, sled_tip) = (vec![0x5au8; record_len], vec![0x5au8; tip_len]);
    let record_len = record_len as u64;
    let log_bytes = ((log_len(&dir.join("one-flush-no-blob"))? - before) / WARM_UP).max(record_len);
    let record = vec![0x5au8; log_bytes as usize];
    let record_and_blob = vec![0x5au8; log_bytes as usize + blob];
    let blob_content = vec![0xa5u8; blob];
    let mut raw = RawLog::create(dir.join("raw.bin"))?;
    let mut raw_record = RawLog::create(dir.join("raw-record.bin"))?;
    let mut floor_log = RawLog::create(dir.join("floor.bin"))?;
    let floor_dir = dir.join("floor");
    std::fs::create_dir(&floor_dir).with_context(|| floor_dir.display().to_string())?;
    // Operation by operation, in a fresh random order each time, so that the disk's drift and
    // any effect of one operation on the next are shared alike.
    let mut t = [0.0f64; LINES];
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut order: [usize; LINES] = std::array::from_fn(|l| l);
    for i in 0..n {
        for k in (1..LINES).rev() {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            order.swap(k, (rng % (k as u64 + 1)) as usize);
        }
        for line in order {
            // Entries are built before the clock starts.
            let mut e = match line {
                1 => Some(entry(dev, WARM_UP + i, blob)),
                4 => Some(entry(dev, WARM_UP + i, 0)),
                _ => None,
            };
            let start = Instant::now();
            match line {
                0 => raw.write_synced(&record_and_blob)?,
                1 | 4 => {
                    let ledger = if line == 1 { &with_blob } else { &no_blob };
                    let e = e.take().context("entry")?;
                    ledger.append(key, e)?;
                }
                2 => floor_op(&floor_dir, i, &blob_content, &mut floor_log, &record)?,
                3 => raw_record.write_synced(&record)?,
                _ => sled_only.append(i, &sled_record, &sled_tip)?,
            }
            t[line] += start.elapsed().as_secs_f64();
        }
    }
    Ok(FlushRates {
        log_bytes,
        raw: rate(n, t[0]),
        append: rate(n, t[1]),
        floor: rate(n, t[2]),
        raw_record: rate(n, t[3]),
        append_no_blob: rate(n, t[4]),
        sled: rate(n, t[5]),
    })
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
    /// A prime-order (torsion) check of every signature's R: what refusing every torsioned R
    /// would add (formats.md §2 explains why the rule is cofactored instead).
    torsion_check: f64,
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
    let mut t = [0.0f64; 4];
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
        let start = Instant::now();
        for s in &sigs {
            let r = VerifyingKey::from_bytes(s.r_bytes()).context("R is not a point")?;
            anyhow::ensure!(r.to_edwards().is_torsion_free(), "R with torsion");
        }
        t[3] += start.elapsed().as_secs_f64();
    }
    let raw_total = len * VERIFY_ROUNDS as u64;
    Ok(VerifyRates {
        signatures: len,
        chain: rate(verified, t[0]),
        raw: rate(raw_total, t[1]),
        raw_small: rate(raw_total, t[2]),
        torsion_check: rate(raw_total, t[3]),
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

    let f = one_flush_rates(dir, &key, &dev, flush_records, blob_bytes)?;
    let ledger = Ledger::open(dir.join("batched"))?;
    let batch_rate = batched(&ledger, &key, &dev, records, batch, blob_bytes)?;
    let mut trust = TrustedKeys::new();
    trust.insert(vk, KeyStatus::Active);
    let VerifyRates {
        signatures: raw_n,
        chain: verify,
        raw,
        raw_small,
        torsion_check,
    } = verify_rates(&ledger, &trust, &vk)?;

    let r_flush = f.append / f.raw;
    let r_floor = f.append / f.floor;
    let r_floor_raw = f.floor / f.raw;
    let r_no_blob = f.append_no_blob / f.raw_record;
    let r_sled = f.sled / f.raw_record;
    let r_no_blob_sled = f.append_no_blob / f.sled;
    let r_verify = verify / raw;
    let ok_flush = r_flush >= 0.8;
    let ok_no_blob = r_no_blob >= 0.8;
    let ok_batch = batch_rate >= 10_000.0;
    let ok_verify = r_verify >= 0.8;
    let raw_bytes = f.log_bytes as usize + blob_bytes;
    if as_json {
        let v = json!({
            "dir": parent.display().to_string(),
            "records": records,
            "flush_records": flush_records,
            "batch": batch,
            "blob_bytes": blob_bytes,
            "log_bytes_per_append": f.log_bytes,
            "raw_fsync_per_s": f.raw,
            "raw_fsync_bytes": raw_bytes,
            "one_flush_appends_per_s": f.append,
            "blob_then_record_floor_per_s": f.floor,
            "raw_fsync_record_per_s": f.raw_record,
            "one_flush_appends_no_blob_per_s": f.append_no_blob,
            "sled_insert_flush_fdatasync_per_s": f.sled,
            "batched_appends_per_s": batch_rate,
            "verify_records_per_s": verify,
            "raw_batch_verify_per_s": raw,
            "raw_batch_verify_signatures": raw_n,
            "raw_batch_verify_256_per_s": raw_small,
            "torsion_check_of_r_per_s": torsion_check,
            "ratio_one_flush_to_fsync": r_flush,
            "ratio_one_flush_to_floor": r_floor,
            "ratio_floor_to_fsync": r_floor_raw,
            "ratio_one_flush_no_blob_to_fsync": r_no_blob,
            "ratio_sled_to_fsync": r_sled,
            "ratio_one_flush_no_blob_to_sled": r_no_blob_sled,
            "ratio_verify_to_raw": r_verify,
            "targets": {
                "one_flush_ge_0_8_fsync": ok_flush,
                "one_flush_no_blob_ge_0_8_fsync": ok_no_blob,
                "batched_ge_10000": ok_batch,
                "verify_ge_0_8_raw": ok_verify,
            },
        });
        outln!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        outln!(
            "eds bench ledger in {}: {records} records (batches of {batch}), \
             {flush_records} single appends per run, {blob_bytes}-byte blob per record, \
             {} bytes of sled log per append",
            parent.display(),
            f.log_bytes
        );
        outln!(
            "(a)  raw fsync ({raw_bytes} B write + sync_data)   {:>10.0} /s",
            f.raw
        );
        outln!(
            "(b)  durable appends with a blob, one flush {:>10.0} /s   b/a = {r_flush:.2} \
             (target >= 0.80) {}",
            f.append,
            verdict(ok_flush)
        );
        outln!(
            "(a2) floor: blob file synced, then record  {:>10.0} /s   b/a2 = {r_floor:.2}, \
             a2/a = {r_floor_raw:.2}",
            f.floor
        );
        outln!(
            "(a0) raw fsync ({} B write + sync_data)   {:>10.0} /s",
            f.log_bytes,
            f.raw_record
        );
        outln!(
            "(b0) durable appends, no blob, one flush   {:>10.0} /s   b0/a0 = {r_no_blob:.2} \
             (target >= 0.80) {}",
            f.append_no_blob,
            verdict(ok_no_blob)
        );
        outln!(
            "(s)  sled insert + flush + fdatasync       {:>10.0} /s   s/a0 = {r_sled:.2}, \
             b0/s = {r_no_blob_sled:.2}",
            f.sled
        );
        outln!(
            "(c)  durable appends, batched              {batch_rate:>10.0} /s   \
             (target >= 10000) {}",
            verdict(ok_batch)
        );
        outln!(
            "(d)  chain verification (ChainVerifier)    {verify:>10.0} /s   d/e = {r_verify:.2} \
             (target >= 0.80) {}",
            verdict(ok_verify)
        );
        outln!("(e)  raw ed25519 verify_batch, one call    {raw:>10.0} /s   ({raw_n} signatures)");
        outln!("     (info) raw verify_batch by {SMALL_BATCH}       {raw_small:>10.0} /s");
        outln!(
            "     (info) prime-order check of each R      {torsion_check:>10.0} /s   \
             (the cost of refusing torsioned R instead of the cofactored rule)"
        );
    }
    Ok(ExitCode::SUCCESS)
}
