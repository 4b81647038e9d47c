//! `eds ledger ...`: append, rotate-key, head, show, export, verify and the hidden stress loop.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use ed25519_dalek::VerifyingKey;
use eds_edge::ledger::{Appended, Entry, Ledger, SOFTWARE_VERSION};
use eds_proto::record::{DeviceId, Record, RecordKind, ReferenceModel};
use eds_shared::keys::{self, KeyStatus, TrustedKeys};
use eds_shared::sign::record_hash;

use super::{json, EXIT_INVALID};

#[derive(Debug, Subcommand)]
pub enum LedgerCommand {
    /// Append one signed record; prints `sequence <n>` and `record_hash <hex>`.
    Append(AppendArgs),
    /// Append a key-rotation record signed by the old key that introduces the new one.
    RotateKey {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
        /// The current (old) secret key file.
        #[arg(long)]
        key: PathBuf,
        /// The new key: its secret key file, or a file holding its public key in hex.
        #[arg(long)]
        new_key: PathBuf,
        /// Device id (must match the ledger's).
        #[arg(long)]
        device_id: String,
    },
    /// Print the last record's sequence and hash (or `empty`).
    Head {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
    },
    /// Print one record as JSON.
    Show {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
        /// Sequence number.
        #[arg(long)]
        seq: u64,
    },
    /// Write an evidence bundle (records, blobs, public keys, latest checkpoint).
    Export {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
        /// Bundle directory to create (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
    },
    /// Re-verify the whole chain; exit 1 if it is invalid.
    Verify {
        /// Ledger directory.
        #[arg(long)]
        db: PathBuf,
        /// Trusted public key (hex); repeatable. Default: the ledger's genesis key.
        #[arg(long)]
        pubkey: Vec<String>,
    },
    /// Append forever, printing `acked <seq> <hash>` after each durable append (crash test).
    #[command(hide = true)]
    Stress(StressArgs),
}

#[derive(Debug, Args)]
pub struct AppendArgs {
    /// Ledger directory (created if missing).
    #[arg(long)]
    db: PathBuf,
    /// Secret key file.
    #[arg(long)]
    key: PathBuf,
    /// Device id.
    #[arg(long)]
    device_id: String,
    /// Record kind: report, sweep, flag, mission_start, mission_end, note.
    #[arg(long)]
    kind: String,
    /// File to attach; its file name is the blob name. Repeatable.
    #[arg(long)]
    blob: Vec<PathBuf>,
    /// Media type of a blob, `NAME=TYPE` (default: guessed from the extension). Repeatable.
    #[arg(long)]
    media_type: Vec<String>,
    /// Sensor serial number.
    #[arg(long, default_value = "")]
    sensor_serial: String,
    /// Design model (IFC) compared against; its file name and BLAKE3 are recorded.
    #[arg(long)]
    reference_model: Option<PathBuf>,
    /// File whose bytes are the record's inline payload.
    #[arg(long)]
    payload_file: Option<PathBuf>,
    /// Timestamp in ms since the Unix epoch (default: now).
    #[arg(long)]
    timestamp_ms: Option<u64>,
}

#[derive(Debug, Args)]
pub struct StressArgs {
    /// Ledger directory (created if missing).
    #[arg(long)]
    db: PathBuf,
    /// Secret key file.
    #[arg(long)]
    key: PathBuf,
    /// Device id.
    #[arg(long)]
    device_id: String,
    /// Records per append call (1 = single appends, more = one transaction and flush each).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Size of the blob attached to each record (0 = none).
    #[arg(long, default_value_t = 0)]
    blob_bytes: usize,
    /// Stop after this many records (default: never).
    #[arg(long)]
    max_records: Option<u64>,
}

pub fn run(cmd: LedgerCommand) -> Result<ExitCode> {
    match cmd {
        LedgerCommand::Append(a) => append(a),
        LedgerCommand::RotateKey {
            db,
            key,
            new_key,
            device_id,
        } => {
            let ledger = Ledger::open_existing(&db)?;
            let old = keys::read_secret_key(&key)?;
            let new = read_any_public_key(&new_key)?;
            let done = ledger.rotate_key(&old, &new, device(&device_id)?)?;
            print_appended(&done);
            outln!("new_key_id {}", hex::encode(keys::key_id(&new)));
            Ok(ExitCode::SUCCESS)
        }
        LedgerCommand::Head { db } => {
            let ledger = Ledger::open_existing(&db)?;
            match ledger.head()? {
                None => outln!("empty"),
                Some(h) => {
                    outln!("sequence {}", h.sequence);
                    outln!("record_hash {}", hex::encode(h.hash));
                    outln!("timestamp_ms {}", h.timestamp_ms);
                    if let Some(d) = ledger.device_id()? {
                        outln!("device_id {d}");
                    }
                    outln!("merkle_root {}", hex::encode(ledger.merkle_root()?));
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        LedgerCommand::Show { db, seq } => {
            let ledger = Ledger::open_existing(&db)?;
            let bytes = ledger
                .get(seq)?
                .ok_or_else(|| anyhow!("{}: no record with sequence {seq}", db.display()))?;
            let (record, _) = Record::decode(&bytes)
                .with_context(|| format!("{}: record {seq} does not decode", db.display()))?;
            let v = json::record(&record, &record_hash(&bytes));
            outln!("{}", serde_json::to_string_pretty(&v)?);
            Ok(ExitCode::SUCCESS)
        }
        LedgerCommand::Export { db, out } => {
            let ledger = Ledger::open_existing(&db)?;
            let s = ledger.export(&out)?;
            outln!(
                "exported {} records, {} blobs, {} public keys to {}",
                s.records,
                s.blobs,
                s.public_keys,
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        LedgerCommand::Verify { db, pubkey } => verify(&db, &pubkey),
        LedgerCommand::Stress(a) => stress(a),
    }
}

fn device(id: &str) -> Result<DeviceId> {
    DeviceId::new(id).with_context(|| format!("--device-id {id:?}"))
}

fn print_appended(a: &Appended) {
    outln!("sequence {}", a.sequence);
    outln!("record_hash {}", hex::encode(a.hash));
}

/// Media type guessed from a file name's extension.
fn guess_media_type(name: &str) -> &'static str {
    let ext = name.rsplit_once('.').map(|(_, e)| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("json") => "application/json",
        Some("png") => "image/png",
        _ => "application/octet-stream",
    }
}

fn file_name(path: &Path) -> Result<String> {
    path.file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| anyhow!("{}: no UTF-8 file name", path.display()))
}

fn append(a: AppendArgs) -> Result<ExitCode> {
    let kind = RecordKind::from_name(&a.kind).ok_or_else(|| {
        let names: Vec<_> = RecordKind::ALL
            .iter()
            .filter(|k| **k != RecordKind::KeyRotation)
            .map(|k| k.name())
            .collect();
        anyhow!("--kind {:?}: not one of {}", a.kind, names.join(", "))
    })?;
    if kind == RecordKind::KeyRotation {
        bail!("--kind key_rotation: use `eds ledger rotate-key`");
    }
    let mut media: BTreeMap<String, String> = BTreeMap::new();
    for m in &a.media_type {
        let (name, ty) = m
            .split_once('=')
            .ok_or_else(|| anyhow!("--media-type {m:?}: expected NAME=TYPE"))?;
        media.insert(name.to_owned(), ty.to_owned());
    }
    let mut entry = Entry::new(kind, device(&a.device_id)?);
    entry.sensor_serial = a.sensor_serial;
    entry.software_version = SOFTWARE_VERSION.to_owned();
    entry.timestamp_ms = a.timestamp_ms;
    for path in &a.blob {
        let name = file_name(path)?;
        let content = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
        let ty = media
            .remove(&name)
            .unwrap_or_else(|| guess_media_type(&name).to_owned());
        entry.blobs.push((name, ty, content));
    }
    if let Some(name) = media.keys().next() {
        bail!("--media-type {name}=...: no --blob has that file name");
    }
    if let Some(path) = &a.reference_model {
        let f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
        let mut h = blake3::Hasher::new();
        h.update_reader(f)
            .with_context(|| format!("{}", path.display()))?;
        entry.reference_model = Some(ReferenceModel {
            name: file_name(path)?,
            blake3: *h.finalize().as_bytes(),
        });
    }
    if let Some(path) = &a.payload_file {
        entry.payload = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    }
    let key = keys::read_secret_key(&a.key)?;
    let ledger = Ledger::open(&a.db)?;
    let done = ledger.append(&key, entry)?;
    print_appended(&done);
    Ok(ExitCode::SUCCESS)
}

/// A public key from a secret key file (its public half) or from a file holding 64 hex digits.
fn read_any_public_key(path: &Path) -> Result<VerifyingKey> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    if text.lines().next() == Some(keys::SECRET_KEY_HEADER) {
        Ok(keys::read_secret_key(path)?.verifying_key())
    } else {
        keys::parse_public_key(text.trim()).with_context(|| format!("{}", path.display()))
    }
}

fn verify(db: &Path, pubkeys: &[String]) -> Result<ExitCode> {
    let ledger = Ledger::open_existing(db);
    let ledger = match ledger {
        Err(e) if e.is_verification_failure() => {
            outln!("invalid: {}: {e}", e.code());
            return Ok(ExitCode::from(EXIT_INVALID));
        }
        other => other?,
    };
    let mut trust = TrustedKeys::new();
    if pubkeys.is_empty() {
        let genesis = ledger.public_keys()?.into_iter().next();
        match genesis {
            Some(k) => trust.insert(k, KeyStatus::Active),
            None => {
                outln!(
                    "invalid: empty_chain: ledger {} has no records",
                    db.display()
                );
                return Ok(ExitCode::from(EXIT_INVALID));
            }
        }
    }
    for p in pubkeys {
        trust.insert(
            keys::parse_public_key(p).with_context(|| format!("--pubkey {p:?}"))?,
            KeyStatus::Active,
        );
    }
    match ledger.verify(&trust) {
        Ok(chain) => {
            outln!(
                "valid: {} records, head {} {}",
                chain.len(),
                chain.head_sequence(),
                hex::encode(chain.head_hash())
            );
            Ok(ExitCode::SUCCESS)
        }
        Err(e) if e.is_verification_failure() => {
            outln!("invalid: {}: {e}", e.code());
            Ok(ExitCode::from(EXIT_INVALID))
        }
        Err(e) => Err(e.into()),
    }
}

/// Deterministic content of the stress blob of record `n`.
fn stress_blob(n: u64, len: usize) -> Vec<u8> {
    let mut buf = vec![0u8; len];
    let mut h = blake3::Hasher::new();
    h.update(b"eds-stress");
    h.update(&n.to_le_bytes());
    h.finalize_xof().fill(&mut buf);
    buf
}

fn stress(a: StressArgs) -> Result<ExitCode> {
    let batch = a.batch.max(1);
    let key = keys::read_secret_key(&a.key)?;
    let dev = device(&a.device_id)?;
    let ledger = Ledger::open(&a.db)?;
    let mut n = ledger.len()?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut text = String::new();
    loop {
        if a.max_records.is_some_and(|m| n >= m) {
            return Ok(ExitCode::SUCCESS);
        }
        let entries: Vec<Entry> = (n..n + batch as u64)
            .map(|i| {
                let mut e = Entry::new(RecordKind::Sweep, dev.clone())
                    .with_payload(format!("{{\"stress\":{i}}}").into_bytes());
                if a.blob_bytes > 0 {
                    e = e.with_blob(
                        "data.bin",
                        "application/octet-stream",
                        stress_blob(i, a.blob_bytes),
                    );
                }
                e
            })
            .collect();
        let done = if batch == 1 {
            let e = entries
                .into_iter()
                .next()
                .ok_or_else(|| anyhow!("no entry"))?;
            vec![ledger.append(&key, e)?]
        } else {
            ledger.append_batch(&key, entries)?
        };
        text.clear();
        for d in &done {
            use std::fmt::Write as _;
            let _ = writeln!(text, "acked {} {}", d.sequence, hex::encode(d.hash));
        }
        if !super::out::write_all(&mut out, text.as_bytes()) {
            // Nobody reads the acknowledgements any more: stop appending.
            return Ok(ExitCode::SUCCESS);
        }
        n += done.len() as u64;
    }
}
