//! Evidence bundles: a directory a regulator can verify offline with `eds-verify`.
//!
//! ```text
//! BUNDLE/
//!   README.txt        how to verify, for the regulator
//!   manifest.json     summary (informational only: never trusted by the verifier)
//!   records.bin       record stream (docs/formats.md §3), genesis first
//!   blobs/<hex>       blob contents, named by their lower-case hex BLAKE3
//!   keys/<hex>.pub    public keys that signed records (hints only, never trusted)
//!   checkpoint.txt    latest signed checkpoint (C2SP tlog-checkpoint)
//! ```
//!
//! Layout and verification rules: docs/formats.md §6.

use std::io::Write;
use std::path::{Path, PathBuf};

use ed25519_dalek::VerifyingKey;
use eds_proto::record::Hash;
use eds_proto::stream;
use serde::Serialize;

use crate::chain::{BlobSource, ChainVerifier, Failure, VerifiedChain};
use crate::keys::{key_id, KeyStatus, TrustedKeys};
use crate::merkle;
use crate::note_sig::{verify_checkpoint, NoteVerifier};
use crate::sign::blob_hash;

/// File of the record stream.
pub const RECORDS_FILE: &str = "records.bin";
/// Folder of blob contents.
pub const BLOBS_DIR: &str = "blobs";
/// Folder of public keys.
pub const KEYS_DIR: &str = "keys";
/// File of the signed checkpoint.
pub const CHECKPOINT_FILE: &str = "checkpoint.txt";
/// File of the summary.
pub const MANIFEST_FILE: &str = "manifest.json";
/// File of the regulator's notes.
pub const README_FILE: &str = "README.txt";
/// Largest records.bin the verifier reads (it holds the whole stream in memory).
pub const MAX_RECORDS_FILE: u64 = 4 << 30;

/// The checkpoint origin (and signed-note key name) of a device's log.
pub fn device_origin(device_id: &str) -> String {
    format!("edgesentry/device/{device_id}")
}

/// A problem that stops a bundle from being written or read at all (not a verdict on it).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BundleError {
    /// File system error on a path.
    #[error("{path}: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The output folder exists and is not empty.
    #[error("{0}: already exists and is not empty")]
    NotEmpty(PathBuf),
    /// No trusted key was given: verification fails closed.
    #[error("no trusted keys: give at least one public key")]
    NoTrustedKeys,
    /// Invalid input to the writer.
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |source| BundleError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes a bundle. Files are written and synced on [`BundleWriter::finish`].
#[derive(Debug)]
pub struct BundleWriter {
    dir: PathBuf,
    records: Vec<u8>,
    count: u64,
    checkpoint: Option<String>,
    keys: Vec<VerifyingKey>,
}

/// What a finished bundle holds.
#[derive(Debug, Clone, Serialize)]
pub struct BundleSummary {
    /// Records written.
    pub records: u64,
    /// Bytes of records.bin.
    pub records_bytes: u64,
    /// Public keys written.
    pub keys: usize,
    /// Whether a checkpoint was written.
    pub checkpoint: bool,
}

impl BundleWriter {
    /// Starts a bundle in `dir`, which must not exist or be empty.
    pub fn create(dir: &Path) -> Result<Self, BundleError> {
        if dir.exists() {
            let mut entries = std::fs::read_dir(dir).map_err(io(dir))?;
            if entries.next().is_some() {
                return Err(BundleError::NotEmpty(dir.to_path_buf()));
            }
        }
        let blobs = dir.join(BLOBS_DIR);
        std::fs::create_dir_all(&blobs).map_err(io(&blobs))?;
        let keys = dir.join(KEYS_DIR);
        std::fs::create_dir_all(&keys).map_err(io(&keys))?;
        let mut records = Vec::new();
        stream::write_header(&mut records);
        Ok(BundleWriter {
            dir: dir.to_path_buf(),
            records,
            count: 0,
            checkpoint: None,
            keys: Vec::new(),
        })
    }

    /// Adds the next record (an encoded record, in sequence order).
    pub fn add_record(&mut self, encoded: &[u8]) -> Result<(), BundleError> {
        if encoded.is_empty() || encoded.len() > eds_proto::record::MAX_RECORD_LEN {
            return Err(BundleError::Invalid(format!(
                "record of {} bytes cannot be framed",
                encoded.len()
            )));
        }
        stream::write_frame(&mut self.records, encoded);
        self.count += 1;
        Ok(())
    }

    /// Adds a blob (idempotent) and returns its BLAKE3.
    pub fn add_blob(&mut self, content: &[u8]) -> Result<Hash, BundleError> {
        let hash = blob_hash(content);
        let path = self.dir.join(BLOBS_DIR).join(hex::encode(hash));
        if !path.exists() {
            write_synced(&path, content)?;
        }
        Ok(hash)
    }

    /// Adds a public key (a hint for people; the verifier never trusts it).
    pub fn add_public_key(&mut self, key: &VerifyingKey) -> Result<(), BundleError> {
        if !self.keys.contains(key) {
            self.keys.push(*key);
        }
        Ok(())
    }

    /// Sets the signed checkpoint text.
    pub fn set_checkpoint(&mut self, signed_note: &str) -> Result<(), BundleError> {
        self.checkpoint = Some(signed_note.to_owned());
        Ok(())
    }

    /// Writes records, keys, checkpoint, manifest and README, and syncs them.
    pub fn finish(self) -> Result<BundleSummary, BundleError> {
        let d = &self.dir;
        write_synced(&d.join(RECORDS_FILE), &self.records)?;
        for k in &self.keys {
            let p = d
                .join(KEYS_DIR)
                .join(format!("{}.pub", hex::encode(key_id(k))));
            write_synced(&p, format!("{}\n", hex::encode(k.as_bytes())).as_bytes())?;
        }
        if let Some(cp) = &self.checkpoint {
            write_synced(&d.join(CHECKPOINT_FILE), cp.as_bytes())?;
        }
        let manifest = serde_json::json!({
            "format": "edgesentry-evidence-bundle",
            "version": 1,
            "records": self.count,
            "public_keys": self.keys.iter().map(|k| hex::encode(k.as_bytes())).collect::<Vec<_>>(),
            "note": "informational only; eds-verify trusts only the keys given on its command line",
        });
        let text = serde_json::to_string_pretty(&manifest).expect("json") + "\n";
        write_synced(&d.join(MANIFEST_FILE), text.as_bytes())?;
        write_synced(&d.join(README_FILE), REGULATOR_README.as_bytes())?;
        sync_dir(d)?;
        Ok(BundleSummary {
            records: self.count,
            records_bytes: self.records.len() as u64,
            keys: self.keys.len(),
            checkpoint: self.checkpoint.is_some(),
        })
    }
}

const REGULATOR_README: &str = "\
EdgeSentry evidence bundle
==========================

This folder is a self-contained copy of one device's signed, hash-chained inspection ledger.

Verify it offline, with the device's public key obtained from the operator through a channel
you trust (never from this folder):

    eds-verify THIS_FOLDER --pubkey <64 hex digits>
    eds-verify THIS_FOLDER --trusted-keys trusted-keys.txt --json

Exit status: 0 valid, 1 invalid (the first failing record and a reason code are printed),
2 could not run. `valid` means: every record is signed by a trusted key (or one that a trusted
key introduced by a key-rotation record), the sequence runs 0, 1, 2, ... without gaps,
duplicates or forks, each record commits to the hash of the one before, timestamps never go
back, every attachment in blobs/ matches the length and BLAKE3 its record states, and the signed
checkpoint commits to exactly these records (so none was withheld up to it).

Files: records.bin (the records), blobs/ (attachments by BLAKE3), keys/ (public keys, for
reference only), checkpoint.txt (signed tree head), manifest.json (summary, not trusted).
The byte-exact format is specified in EdgeSentry's docs/formats.md, so an independent verifier
can be written from it.
";

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), BundleError> {
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

fn sync_dir(dir: &Path) -> Result<(), BundleError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io(dir))
}

/// Blobs in a bundle's `blobs/` folder.
#[derive(Debug)]
pub struct DirBlobs(pub PathBuf);

impl BlobSource for DirBlobs {
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        let path = self.0.join(hex::encode(hash));
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e),
        };
        let mut h = blake3::Hasher::new();
        let len = std::io::copy(&mut std::io::BufReader::new(file), &mut h)?;
        Ok(Some((len, *h.finalize().as_bytes())))
    }
}

/// The first failure found in a bundle.
#[derive(Debug, Clone, Serialize)]
pub struct BundleFailure {
    /// Stable reason code (docs/formats.md §5).
    pub code: &'static str,
    /// Position of the failing record in records.bin, when the failure is a record's.
    pub index: Option<usize>,
    /// Its sequence number, when known.
    pub sequence: Option<u64>,
    /// Human-readable explanation.
    pub message: String,
}

/// The verdict on a bundle.
#[derive(Debug, Clone, Serialize)]
pub struct BundleReport {
    /// True when every check passed.
    pub valid: bool,
    /// Device of the chain (when at least the first record verified).
    pub device_id: Option<String>,
    /// Records that verified before the first failure (all of them when valid).
    pub records_verified: u64,
    /// Head sequence (when valid).
    pub head_sequence: Option<u64>,
    /// Head record hash, hex (when valid).
    pub head_hash: Option<String>,
    /// RFC 6962 root over all record hashes, hex (when valid).
    pub merkle_root: Option<String>,
    /// Tree size the checkpoint commits to.
    pub checkpoint_size: Option<u64>,
    /// Public keys (hex) that signed records.
    pub signing_keys: Vec<String>,
    /// First failure, when invalid.
    pub failure: Option<BundleFailure>,
}

/// Verifies the bundle at `dir`, trusting exactly `trust`. `Err` means the verification could
/// not run (exit 2); an invalid bundle is `Ok` with `valid == false` (exit 1).
pub fn verify_bundle(dir: &Path, trust: &TrustedKeys) -> Result<BundleReport, BundleError> {
    if trust.is_empty() {
        return Err(BundleError::NoTrustedKeys);
    }
    let records_path = dir.join(RECORDS_FILE);
    let meta = std::fs::metadata(&records_path).map_err(io(&records_path))?;
    if meta.len() > MAX_RECORDS_FILE {
        return Err(BundleError::Invalid(format!(
            "{}: {} bytes is more than this verifier reads ({MAX_RECORDS_FILE})",
            records_path.display(),
            meta.len()
        )));
    }
    let bytes = std::fs::read(&records_path).map_err(io(&records_path))?;
    let blobs = DirBlobs(dir.join(BLOBS_DIR));
    let mut report = BundleReport {
        valid: false,
        device_id: None,
        records_verified: 0,
        head_sequence: None,
        head_hash: None,
        merkle_root: None,
        checkpoint_size: None,
        signing_keys: Vec::new(),
        failure: None,
    };
    let chain = match verify_stream(&bytes, trust, &blobs) {
        Ok(chain) => chain,
        Err((failure, _)) if failure.code == "io_error" => {
            return Err(BundleError::Invalid(failure.message));
        }
        Err((failure, verified)) => {
            report.records_verified = verified;
            report.failure = Some(failure);
            return Ok(report);
        }
    };
    report.device_id = Some(chain.device_id().to_string());
    report.records_verified = chain.len();
    report.signing_keys = chain
        .signing_keys()
        .iter()
        .map(|k| hex::encode(k.as_bytes()))
        .collect();
    let leaves: Vec<Hash> = chain
        .record_hashes()
        .iter()
        .map(|h| merkle::leaf_hash(h))
        .collect();
    match check_checkpoint(dir, &chain, trust, &leaves) {
        Ok(size) => report.checkpoint_size = Some(size),
        Err(failure) => {
            report.failure = Some(failure);
            return Ok(report);
        }
    }
    report.valid = true;
    report.head_sequence = Some(chain.head_sequence());
    report.head_hash = Some(hex::encode(chain.head_hash()));
    report.merkle_root = Some(hex::encode(merkle::root(&leaves)));
    Ok(report)
}

/// Runs the chain verifier over a record stream.
fn verify_stream(
    bytes: &[u8],
    trust: &TrustedKeys,
    blobs: &dyn BlobSource,
) -> Result<VerifiedChain, (BundleFailure, u64)> {
    let mut v = ChainVerifier::new(trust.clone());
    let chain_failure = |e: crate::chain::ChainError| BundleFailure {
        code: e.code(),
        index: Some(e.index),
        sequence: e.sequence,
        message: e.to_string(),
    };
    let frames = stream::frames(bytes).map_err(|e| {
        (
            BundleFailure {
                code: e.code(),
                index: None,
                sequence: None,
                message: format!("{RECORDS_FILE}: {e}"),
            },
            0,
        )
    })?;
    for (count, frame) in frames.enumerate() {
        let count = count as u64;
        let frame = match frame {
            Ok(f) => f,
            Err(e) => {
                // A bad signature earlier in the pending batch comes first.
                v.flush().map_err(|e| {
                    let n = e.index as u64;
                    (chain_failure(e), n)
                })?;
                return Err((
                    BundleFailure {
                        code: e.code(),
                        index: Some(count as usize),
                        sequence: None,
                        message: format!("{RECORDS_FILE}: {e}"),
                    },
                    count,
                ));
            }
        };
        v.push(frame.bytes, blobs).map_err(|e| {
            let n = e.index as u64;
            let mut f = chain_failure(e);
            f.message = format!(
                "{f_msg} (frame at byte {})",
                frame.offset,
                f_msg = f.message
            );
            (f, n)
        })?;
    }
    v.finish().map_err(|e| {
        let n = if e.failure == Failure::Empty {
            0
        } else {
            e.index as u64
        };
        (chain_failure(e), n)
    })
}

/// Checks the signed checkpoint against the verified chain; returns its tree size.
fn check_checkpoint(
    dir: &Path,
    chain: &VerifiedChain,
    trust: &TrustedKeys,
    leaves: &[Hash],
) -> Result<u64, BundleFailure> {
    let fail = |code: &'static str, message: String| BundleFailure {
        code,
        index: None,
        sequence: None,
        message,
    };
    let path = dir.join(CHECKPOINT_FILE);
    let text = match std::fs::read(&path) {
        Ok(bytes) => match String::from_utf8(bytes) {
            Ok(t) => t,
            Err(_) => {
                return Err(fail(
                    "checkpoint_invalid",
                    format!("{CHECKPOINT_FILE} is not UTF-8"),
                ))
            }
        },
        Err(e) => {
            return Err(fail(
                "checkpoint_missing",
                format!(
                    "{}: {e}: without a signed checkpoint, withheld records cannot be ruled out",
                    path.display()
                ),
            ))
        }
    };
    let origin = device_origin(chain.device_id().as_str());
    // Any key that signed the chain, the key in force at its end (possibly introduced by a
    // final rotation and not used yet), or a trusted active key may sign it.
    let mut keys: Vec<VerifyingKey> = chain.signing_keys().to_vec();
    keys.push(*chain.active_key());
    keys.extend(
        trust
            .iter()
            .filter(|(_, (_, s))| *s == KeyStatus::Active)
            .map(|(_, (k, _))| *k),
    );
    let verifiers: Vec<NoteVerifier> = keys
        .into_iter()
        .filter_map(|k| NoteVerifier::new(origin.clone(), k).ok())
        .collect();
    let cp = verify_checkpoint(&text, &verifiers).map_err(|e| {
        fail(
            "checkpoint_invalid",
            format!("{CHECKPOINT_FILE}: {e} (expected origin {origin:?})"),
        )
    })?;
    let n = chain.len();
    if cp.size() > n {
        return Err(fail(
            "records_withheld",
            format!(
                "the signed checkpoint commits to {} records but the bundle holds {n}",
                cp.size()
            ),
        ));
    }
    if cp.size() == 0 {
        return Err(fail(
            "checkpoint_mismatch",
            "checkpoint of an empty tree".into(),
        ));
    }
    let root = merkle::root(&leaves[..cp.size() as usize]);
    if &root != cp.root_hash() {
        return Err(fail(
            "checkpoint_mismatch",
            format!(
                "the checkpoint's root for {} records is not the root of the bundle's first {} records",
                cp.size(),
                cp.size()
            ),
        ));
    }
    Ok(cp.size())
}
