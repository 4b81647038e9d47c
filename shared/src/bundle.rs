//! Evidence bundles: a directory a regulator can verify offline with `eds-verify`.
//!
//! ```text
//! BUNDLE/
//!   README.txt        how to verify, for the regulator
//!   manifest.json     summary (never trusted, but cross-checked against the verified chain)
//!   records.bin       record stream (docs/formats.md §3), genesis first
//!   blobs/<hex>       blob contents, named by their lower-case hex BLAKE3
//!   keys/<hex>.pub    public keys that signed records (never trusted, cross-checked)
//!   checkpoint.txt    latest signed checkpoint (C2SP tlog-checkpoint)
//! ```
//!
//! Layout and verification rules: docs/formats.md §6. The verifier reads only regular files
//! inside the bundle (never through a symbolic link, never a FIFO or device), with bounded
//! reads: records.bin is streamed, checkpoint.txt and manifest.json are capped, and a blob's
//! length is compared with its descriptor before it is hashed. Every file of the bundle is
//! either verified, cross-checked against what was verified, or fixed text; anything else is
//! `unknown_file`.

use std::cell::RefCell;
use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use ed25519_dalek::VerifyingKey;
use eds_proto::record::{Hash, Record, MAX_RECORD_LEN};
use eds_proto::{stream, DecodeError};
use serde::Serialize;

use crate::chain::{BlobSource, ChainError, ChainVerifier, Failure, VerifiedChain};
use crate::keys::{key_id, KeyStatus, TrustedKeys};
use crate::merkle;
use crate::note_sig::{verify_checkpoint, verify_note, NoteVerifier};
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
/// Largest `checkpoint.txt` (and `--checkpoint` note) read: a signed note is at most this long
/// (docs/formats.md §8.1).
pub const MAX_NOTE_FILE: u64 = 65_536;
/// Largest `manifest.json` read (docs/formats.md §6).
pub const MAX_MANIFEST_FILE: u64 = 1 << 20;
/// Largest later checkpoint or receipt file read (a receipt is JSON around a note).
pub const MAX_RECEIPT_FILE: u64 = 1 << 20;
/// `format` of `manifest.json`.
pub const MANIFEST_FORMAT: &str = "edgesentry-evidence-bundle";
/// `version` of `manifest.json`.
pub const MANIFEST_VERSION: u64 = 1;
/// `note` of `manifest.json`, fixed text.
pub const MANIFEST_NOTE: &str =
    "informational only; eds-verify trusts only the keys given on its command line";

/// The checkpoint origin (and signed-note key name) of a device's log.
pub fn device_origin(device_id: &str) -> String {
    format!("edgesentry/device/{device_id}")
}

/// A problem that stops a bundle from being written or read at all (not a verdict on it).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BundleError {
    /// File system error on a path.
    // `error`, not `source`: the message already carries it, and `{:#}` would print it twice.
    #[error("{path}: {error}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Underlying error.
        error: std::io::Error,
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
    move |error| BundleError::Io {
        path: path.to_path_buf(),
        error,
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
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "records": self.count,
            "public_keys": self.keys.iter().map(|k| hex::encode(k.as_bytes())).collect::<Vec<_>>(),
            "note": MANIFEST_NOTE,
        });
        let text = serde_json::to_string_pretty(&manifest).expect("json") + "\n";
        write_synced(&d.join(MANIFEST_FILE), text.as_bytes())?;
        write_synced(&d.join(README_FILE), README_TEXT.as_bytes())?;
        sync_dir(d)?;
        Ok(BundleSummary {
            records: self.count,
            records_bytes: self.records.len() as u64,
            keys: self.keys.len(),
            checkpoint: self.checkpoint.is_some(),
        })
    }
}

/// The fixed text of `README.txt` (format version 1): a verifier requires it byte for byte
/// (docs/formats.md §6 gives its length and BLAKE3).
pub const README_TEXT: &str = "\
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

// ---- Reading the bundle: regular files only, bounded ----------------------------------------

/// What a path inside the bundle holds.
enum Entry {
    /// Nothing.
    Missing,
    /// Something that is not a regular file (described, e.g. "a FIFO").
    NotRegular(&'static str),
    /// An open regular file and its length.
    File(std::fs::File, u64),
}

/// "a FIFO", "a symbolic link", ...: what a non-regular entry is.
fn describe(ft: std::fs::FileType) -> &'static str {
    if ft.is_symlink() {
        return "a symbolic link";
    }
    if ft.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO";
        }
        if ft.is_socket() {
            return "a socket";
        }
        if ft.is_block_device() {
            return "a block device";
        }
        if ft.is_char_device() {
            return "a character device";
        }
    }
    "not a regular file"
}

/// Opens `path` only if it is a regular file, never following a symbolic link and never opening
/// a FIFO or device: the type is checked with `symlink_metadata` before the open, and again on
/// the opened file (an entry swapped in between is refused, not read).
fn open_regular(path: &Path) -> std::io::Result<Entry> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Entry::Missing),
        Err(e) => return Err(e),
    };
    if !meta.file_type().is_file() {
        return Ok(Entry::NotRegular(describe(meta.file_type())));
    }
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        // Should the entry be swapped after the check: O_NOFOLLOW refuses a symbolic link and
        // O_NONBLOCK keeps the open of a FIFO from waiting for a writer (a safe flag, no unsafe
        // code); the opened file's type is checked below either way.
        opts.custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK);
    }
    let file = match opts.open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Entry::Missing),
        #[cfg(unix)]
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Ok(Entry::NotRegular("a symbolic link"))
        }
        Err(e) => return Err(e),
    };
    let meta = file.metadata()?;
    if !meta.file_type().is_file() {
        return Ok(Entry::NotRegular(describe(meta.file_type())));
    }
    Ok(Entry::File(file, meta.len()))
}

/// A small file read whole, at most a cap.
enum Capped {
    Missing,
    NotRegular(&'static str),
    TooLarge(u64),
    Bytes(Vec<u8>),
}

/// Reads a regular file of at most `cap` bytes (never more than `cap + 1` bytes are read).
fn read_capped(path: &Path, cap: u64) -> std::io::Result<Capped> {
    use std::io::Read;
    match open_regular(path)? {
        Entry::Missing => Ok(Capped::Missing),
        Entry::NotRegular(kind) => Ok(Capped::NotRegular(kind)),
        Entry::File(_, len) if len > cap => Ok(Capped::TooLarge(len)),
        Entry::File(f, len) => {
            let mut buf = Vec::with_capacity(len as usize);
            f.take(cap + 1).read_to_end(&mut buf)?;
            if buf.len() as u64 > cap {
                return Ok(Capped::TooLarge(buf.len() as u64));
            }
            Ok(Capped::Bytes(buf))
        }
    }
}

fn read_full(r: &mut impl std::io::Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Blobs in a bundle's `blobs/` folder: regular files only; a blob's length (from its metadata)
/// is compared with what the record states before its content is hashed.
#[derive(Debug)]
pub struct DirBlobs {
    dir: PathBuf,
    /// (hash, length) of the descriptors of the record being checked.
    expected: RefCell<Vec<(Hash, u64)>>,
    /// Why the last blob was refused (a non-regular entry), naming its path in the bundle.
    refused: RefCell<Option<String>>,
    /// Blobs already hashed: hash → (length, actual BLAKE3).
    hashed: RefCell<HashMap<Hash, (u64, Hash)>>,
}

impl DirBlobs {
    /// Blobs of the folder `dir` (a bundle's `blobs/`).
    pub fn new(dir: PathBuf) -> Self {
        DirBlobs {
            dir,
            expected: RefCell::new(Vec::new()),
            refused: RefCell::new(None),
            hashed: RefCell::new(HashMap::new()),
        }
    }

    /// Announces the (hash, length) pairs of the descriptors of the record checked next: a blob
    /// whose length is none of the lengths stated for its hash is reported without hashing it
    /// (its length already fails the check, which comes before the hash).
    pub fn expect(&self, descriptors: impl IntoIterator<Item = (Hash, u64)>) {
        let mut e = self.expected.borrow_mut();
        e.clear();
        e.extend(descriptors);
    }

    /// The reason the last blob was refused as not a regular file, if it was.
    pub fn take_refused(&self) -> Option<String> {
        self.refused.borrow_mut().take()
    }

    fn refuse(&self, message: String) -> std::io::Error {
        let e = std::io::Error::other(message.clone());
        *self.refused.borrow_mut() = Some(message);
        e
    }
}

impl BlobSource for DirBlobs {
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        match std::fs::symlink_metadata(&self.dir) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e),
            Ok(m) if !m.file_type().is_dir() => {
                return Err(self.refuse(format!(
                    "{BLOBS_DIR} is {}, not a directory",
                    describe(m.file_type())
                )))
            }
            Ok(_) => {}
        }
        if let Some(done) = self.hashed.borrow().get(hash) {
            return Ok(Some(*done));
        }
        let name = hex::encode(hash);
        let (file, len) = match open_regular(&self.dir.join(&name))? {
            Entry::Missing => return Ok(None),
            Entry::NotRegular(kind) => {
                return Err(self.refuse(format!("{BLOBS_DIR}/{name} is {kind}, not a regular file")))
            }
            Entry::File(f, len) => (f, len),
        };
        let stated: Vec<u64> = self
            .expected
            .borrow()
            .iter()
            .filter(|(h, _)| h == hash)
            .map(|(_, l)| *l)
            .collect();
        if !stated.is_empty() && !stated.contains(&len) {
            // Never compared: the length check fails first. Not the hash, to be sure.
            return Ok(Some((len, hash.map(|b| !b))));
        }
        use std::io::Read;
        let mut h = blake3::Hasher::new();
        let n = std::io::copy(
            &mut std::io::BufReader::with_capacity(1 << 16, file.take(len)),
            &mut h,
        )?;
        if n != len {
            return Err(std::io::Error::other(format!(
                "{BLOBS_DIR}/{name} shrank from {len} to {n} bytes while being read"
            )));
        }
        let got = (len, *h.finalize().as_bytes());
        self.hashed.borrow_mut().insert(*hash, got);
        Ok(Some(got))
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

impl BundleFailure {
    fn bundle(code: &'static str, message: String) -> Self {
        BundleFailure {
            code,
            index: None,
            sequence: None,
            message,
        }
    }
}

/// The verdict on a bundle.
#[derive(Debug, Clone, Serialize)]
pub struct BundleReport {
    /// True when every check passed.
    pub valid: bool,
    /// Device of the chain: set once the whole chain verified (so null for a failure of the
    /// chain, set for a failure of the checkpoint or of the bundle's unsigned parts).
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
    /// Tree sizes of the later checkpoints given with `--checkpoint` that the bundle is
    /// consistent with, in the order given.
    pub later_checkpoint_sizes: Vec<u64>,
    /// Public keys (hex) that signed records.
    pub signing_keys: Vec<String>,
    /// First failure, when invalid.
    pub failure: Option<BundleFailure>,
}

/// A checkpoint from outside the bundle (a later device checkpoint, or the cloud's receipt),
/// against which the bundle is checked for withheld records and a different history.
#[derive(Debug, Clone)]
pub struct LaterCheckpoint {
    /// Where it came from (a file name), for messages.
    pub source: String,
    /// The signed note.
    pub note: String,
}

impl LaterCheckpoint {
    /// From a file's text: a signed checkpoint note, or the cloud's receipt (the JSON object of
    /// `POST /v1/devices/{device}/checkpoints`, whose `checkpoint` field is the note; its other
    /// fields, such as `cloud_public_key`, are not trusted).
    pub fn from_text(source: &str, text: &str) -> Result<Self, BundleError> {
        let bad = |why: String| BundleError::Invalid(format!("{source}: {why}"));
        let note = if text.trim_start().starts_with('{') {
            let v: serde_json::Value = serde_json::from_str(text)
                .map_err(|e| bad(format!("a receipt must be a JSON object: {e}")))?;
            v.get("checkpoint")
                .and_then(|c| c.as_str())
                .ok_or_else(|| bad("receipt has no string field \"checkpoint\"".into()))?
                .to_owned()
        } else {
            text.to_owned()
        };
        Ok(LaterCheckpoint {
            source: source.to_owned(),
            note,
        })
    }

    /// Reads one from a file (a regular file, or a link to one; at most
    /// [`MAX_RECEIPT_FILE`] bytes).
    pub fn read(path: &Path) -> Result<Self, BundleError> {
        use std::io::Read;
        let meta = std::fs::metadata(path).map_err(io(path))?;
        if !meta.is_file() {
            return Err(BundleError::Invalid(format!(
                "{}: {}, not a regular file",
                path.display(),
                describe(meta.file_type())
            )));
        }
        let f = std::fs::File::open(path).map_err(io(path))?;
        let mut buf = Vec::new();
        f.take(MAX_RECEIPT_FILE + 1)
            .read_to_end(&mut buf)
            .map_err(io(path))?;
        if buf.len() as u64 > MAX_RECEIPT_FILE {
            return Err(BundleError::Invalid(format!(
                "{}: more than {MAX_RECEIPT_FILE} bytes",
                path.display()
            )));
        }
        let text = String::from_utf8(buf)
            .map_err(|_| BundleError::Invalid(format!("{}: not UTF-8", path.display())))?;
        Self::from_text(&path.display().to_string(), &text)
    }
}

/// What else [`verify_bundle_with`] checks the bundle against.
#[derive(Debug, Clone, Default)]
pub struct VerifyOptions {
    /// Later checkpoints or receipts (docs/formats.md §5.2).
    pub later_checkpoints: Vec<LaterCheckpoint>,
    /// Witness (cloud) keys: when any is given, every later checkpoint must also carry a valid
    /// signature by one of them.
    pub witnesses: Vec<NoteVerifier>,
}

/// Verifies the bundle at `dir`, trusting exactly `trust`. `Err` means the verification could
/// not run (exit 2); an invalid bundle is `Ok` with `valid == false` (exit 1).
pub fn verify_bundle(dir: &Path, trust: &TrustedKeys) -> Result<BundleReport, BundleError> {
    verify_bundle_with(dir, trust, &VerifyOptions::default())
}

/// [`verify_bundle`], and the bundle against later checkpoints (`opts`).
pub fn verify_bundle_with(
    dir: &Path,
    trust: &TrustedKeys,
    opts: &VerifyOptions,
) -> Result<BundleReport, BundleError> {
    if trust.is_empty() {
        return Err(BundleError::NoTrustedKeys);
    }
    let meta = std::fs::metadata(dir).map_err(io(dir))?;
    if !meta.is_dir() {
        return Err(BundleError::Invalid(format!(
            "{}: not a directory",
            dir.display()
        )));
    }
    let mut report = BundleReport {
        valid: false,
        device_id: None,
        records_verified: 0,
        head_sequence: None,
        head_hash: None,
        merkle_root: None,
        checkpoint_size: None,
        later_checkpoint_sizes: Vec::new(),
        signing_keys: Vec::new(),
        failure: None,
    };
    let records_path = dir.join(RECORDS_FILE);
    let file = match open_regular(&records_path).map_err(io(&records_path))? {
        Entry::Missing => {
            return Err(BundleError::Io {
                path: records_path,
                error: std::io::ErrorKind::NotFound.into(),
            })
        }
        Entry::NotRegular(kind) => {
            report.failure = Some(non_regular(RECORDS_FILE, kind));
            return Ok(report);
        }
        Entry::File(f, len) => std::io::Read::take(f, len),
    };
    let blobs = DirBlobs::new(dir.join(BLOBS_DIR));
    let Streamed { chain, referenced } = match verify_stream(file, trust, &blobs) {
        Ok(s) => s,
        Err(Stop::Io(e)) => return Err(io(&records_path)(e)),
        Err(Stop::Blob(why)) => return Err(BundleError::Invalid(why)),
        Err(Stop::Invalid(failure, verified)) => {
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
    for later in &opts.later_checkpoints {
        match check_later_checkpoint(later, &chain, trust, &opts.witnesses, &leaves)? {
            Ok(size) => report.later_checkpoint_sizes.push(size),
            Err(failure) => {
                report.failure = Some(failure);
                return Ok(report);
            }
        }
    }
    if let Some(failure) = check_layout(dir, &chain, &referenced)? {
        report.failure = Some(failure);
        return Ok(report);
    }
    report.valid = true;
    report.head_sequence = Some(chain.head_sequence());
    report.head_hash = Some(hex::encode(chain.head_hash()));
    report.merkle_root = Some(hex::encode(merkle::root(&leaves)));
    Ok(report)
}

fn non_regular(path: &str, kind: &str) -> BundleFailure {
    BundleFailure::bundle(
        "non_regular_file",
        format!("{path} is {kind}, not a regular file: a verifier reads only regular files inside the bundle"),
    )
}

/// A verified chain and the blobs its records reference.
struct Streamed {
    chain: VerifiedChain,
    referenced: HashSet<Hash>,
}

/// Why [`verify_stream`] stopped.
enum Stop {
    /// The records are invalid: the failure and the records verified before it.
    Invalid(BundleFailure, u64),
    /// Reading records.bin failed (not a verdict).
    Io(std::io::Error),
    /// Reading a blob failed (not a verdict).
    Blob(String),
}

/// Runs the chain verifier over a record stream, read frame by frame (never whole).
fn verify_stream(
    file: impl std::io::Read,
    trust: &TrustedKeys,
    blobs: &DirBlobs,
) -> Result<Streamed, Stop> {
    let mut r = std::io::BufReader::with_capacity(1 << 16, file);
    let mut v = ChainVerifier::new(trust.clone());
    let chain_failure = |e: ChainError| -> Stop {
        let n = if e.failure == Failure::Empty {
            0
        } else {
            e.index as u64
        };
        if e.code() == "io_error" {
            if let Some(why) = blobs.take_refused() {
                let f = BundleFailure {
                    code: "non_regular_file",
                    index: Some(e.index),
                    sequence: e.sequence,
                    message: format!(
                        "record #{}: {why}: a verifier reads only regular files inside the bundle",
                        e.index
                    ),
                };
                return Stop::Invalid(f, n);
            }
            return Stop::Blob(e.to_string());
        }
        Stop::Invalid(
            BundleFailure {
                code: e.code(),
                index: Some(e.index),
                sequence: e.sequence,
                message: e.to_string(),
            },
            n,
        )
    };
    let mut header = [0u8; 8];
    let got = read_full(&mut r, &mut header).map_err(Stop::Io)?;
    if let Err(e) = stream::frames(&header[..got]) {
        return Err(Stop::Invalid(
            BundleFailure::bundle(e.code(), format!("{RECORDS_FILE}: {e}")),
            0,
        ));
    }
    let mut offset = header.len();
    let mut index = 0usize;
    let mut referenced = HashSet::new();
    let mut record = Vec::new();
    loop {
        let mut prefix = [0u8; 4];
        let got = read_full(&mut r, &mut prefix).map_err(Stop::Io)?;
        if got == 0 {
            break;
        }
        let framing = if got < prefix.len() {
            Some(DecodeError::Truncated {
                offset,
                field: "frame_length",
                needed: prefix.len() - got,
            })
        } else {
            let len = u32::from_be_bytes(prefix) as usize;
            if len == 0 || len > MAX_RECORD_LEN {
                Some(DecodeError::Invalid {
                    offset,
                    field: "frame_length",
                    reason: format!("{len} not in 1..={MAX_RECORD_LEN}"),
                })
            } else {
                record.resize(len, 0);
                let got = read_full(&mut r, &mut record).map_err(Stop::Io)?;
                (got < len).then(|| DecodeError::Truncated {
                    offset: offset + 4,
                    field: "frame",
                    needed: len - got,
                })
            }
        };
        if let Some(e) = framing {
            // A bad signature earlier in the pending batch comes first.
            v.flush().map_err(chain_failure)?;
            return Err(Stop::Invalid(
                BundleFailure {
                    code: e.code(),
                    index: Some(index),
                    sequence: None,
                    message: format!("{RECORDS_FILE}: {e}"),
                },
                index as u64,
            ));
        }
        let descriptors: Vec<(Hash, u64)> = match Record::decode(&record) {
            Ok((rec, _)) => rec
                .body
                .blobs
                .iter()
                .map(|b| (b.blake3, b.length))
                .collect(),
            Err(_) => Vec::new(),
        };
        blobs.expect(descriptors.iter().copied());
        v.push(&record, blobs).map_err(|e| match chain_failure(e) {
            Stop::Invalid(mut f, n) if f.code != "non_regular_file" => {
                f.message = format!("{} (frame at byte {offset})", f.message);
                Stop::Invalid(f, n)
            }
            other => other,
        })?;
        referenced.extend(descriptors.iter().map(|(h, _)| *h));
        offset += 4 + record.len();
        index += 1;
    }
    let chain = v.finish().map_err(chain_failure)?;
    Ok(Streamed { chain, referenced })
}

/// The keys that may sign a checkpoint of the chain: any key that signed the chain, the key in
/// force at its end (possibly introduced by a final rotation and not used yet), or a trusted
/// active key.
/// The verifiers of a checkpoint note (formats.md §5): the keys in force for the tree size it
/// claims ([`VerifiedChain::checkpoint_signers`]), unless the trusted set revokes them. The size
/// is read from the note before its signatures are checked, only to pick the keys; a note that
/// does not parse gets the keys of the whole chain (and fails on its format).
fn checkpoint_verifiers(
    chain: &VerifiedChain,
    trust: &TrustedKeys,
    note: &str,
) -> Vec<NoteVerifier> {
    let origin = device_origin(chain.device_id().as_str());
    let size = eds_proto::note::SignedNote::parse(note)
        .ok()
        .and_then(|n| eds_proto::checkpoint::Checkpoint::parse(n.text()).ok())
        .map_or(chain.len(), |cp| cp.size());
    chain
        .checkpoint_signers(size)
        .into_iter()
        .filter(|k| {
            !matches!(
                trust.get(&crate::keys::key_id(k)),
                Some((_, KeyStatus::Revoked))
            )
        })
        .filter_map(|k| NoteVerifier::new(origin.clone(), k).ok())
        .collect()
}

/// Checks the signed checkpoint against the verified chain; returns its tree size.
fn check_checkpoint(
    dir: &Path,
    chain: &VerifiedChain,
    trust: &TrustedKeys,
    leaves: &[Hash],
) -> Result<u64, BundleFailure> {
    let fail = BundleFailure::bundle;
    let path = dir.join(CHECKPOINT_FILE);
    let bytes = match read_capped(&path, MAX_NOTE_FILE) {
        Ok(Capped::Bytes(b)) => b,
        Ok(Capped::NotRegular(kind)) => return Err(non_regular(CHECKPOINT_FILE, kind)),
        Ok(Capped::TooLarge(n)) => {
            return Err(fail(
                "checkpoint_invalid",
                format!(
                "{CHECKPOINT_FILE}: {n} bytes, more than a signed note may hold ({MAX_NOTE_FILE})"
            ),
            ))
        }
        Ok(Capped::Missing) => {
            return Err(fail(
                "checkpoint_missing",
                format!(
                "{}: missing: without a signed checkpoint, withheld records cannot be ruled out",
                path.display()
            ),
            ))
        }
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
    let Ok(text) = String::from_utf8(bytes) else {
        return Err(fail(
            "checkpoint_invalid",
            format!("{CHECKPOINT_FILE} is not UTF-8"),
        ));
    };
    let origin = device_origin(chain.device_id().as_str());
    let cp = verify_checkpoint(&text, &checkpoint_verifiers(chain, trust, &text)).map_err(|e| {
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

/// Checks the bundle against a later checkpoint: `Err` when the checkpoint itself does not
/// verify (the caller's input is wrong: exit 2), `Ok(Err)` when the bundle withholds records it
/// covers or holds another history, `Ok(Ok(size))` when consistent.
fn check_later_checkpoint(
    later: &LaterCheckpoint,
    chain: &VerifiedChain,
    trust: &TrustedKeys,
    witnesses: &[NoteVerifier],
    leaves: &[Hash],
) -> Result<Result<u64, BundleFailure>, BundleError> {
    let src = &later.source;
    let origin = device_origin(chain.device_id().as_str());
    let cp = verify_checkpoint(&later.note, &checkpoint_verifiers(chain, trust, &later.note)).map_err(|e| {
        BundleError::Invalid(format!(
            "--checkpoint {src}: not a checkpoint of {origin:?} signed by a trusted key or a key of the bundle's chain: {e}"
        ))
    })?;
    if !witnesses.is_empty() {
        verify_note(&later.note, witnesses).map_err(|e| {
            BundleError::Invalid(format!(
                "--checkpoint {src}: no valid signature by a --witness-key: {e}"
            ))
        })?;
    }
    let n = chain.len();
    let fail = BundleFailure::bundle;
    if cp.size() > n {
        return Ok(Err(fail(
            "records_withheld",
            format!(
                "the later checkpoint {src} commits to {} records but the bundle holds {n}: records were withheld",
                cp.size()
            ),
        )));
    }
    if cp.size() == 0 {
        return Ok(Err(fail(
            "checkpoint_mismatch",
            format!("the later checkpoint {src} is of an empty tree"),
        )));
    }
    if &merkle::root(&leaves[..cp.size() as usize]) != cp.root_hash() {
        return Ok(Err(fail(
            "checkpoint_mismatch",
            format!(
                "the later checkpoint {src} commits to another history: its root for {} records is not the root of the bundle's first {} records",
                cp.size(),
                cp.size()
            ),
        )));
    }
    Ok(Ok(cp.size()))
}

/// Entries of a folder (not following links), sorted by name byte-wise.
fn list_dir(dir: &Path) -> Result<Vec<(std::ffi::OsString, std::fs::FileType)>, BundleError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io(dir))? {
        let e = e.map_err(io(dir))?;
        out.push((e.file_name(), e.file_type().map_err(io(&e.path()))?));
    }
    out.sort_by(|a, b| a.0.as_encoded_bytes().cmp(b.0.as_encoded_bytes()));
    Ok(out)
}

fn is_lower_hex(s: &str, len: usize) -> bool {
    s.len() == len
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// Cross-checks the bundle's unsigned parts against the verified chain (docs/formats.md §6):
/// no unknown entry, README.txt the fixed text, manifest.json and keys/ consistent with the
/// chain, blobs/ only blobs its records reference.
fn check_layout(
    dir: &Path,
    chain: &VerifiedChain,
    referenced: &HashSet<Hash>,
) -> Result<Option<BundleFailure>, BundleError> {
    let fail = |code, message| Ok(Some(BundleFailure::bundle(code, message)));
    let unknown = |name: &str| {
        fail(
            "unknown_file",
            format!("{name:?} is not part of an evidence bundle (docs/formats.md §6)"),
        )
    };
    let mut has_keys_dir = false;
    for (name, ft) in list_dir(dir)? {
        let Some(name) = name.to_str() else {
            return unknown(&name.to_string_lossy());
        };
        match name {
            RECORDS_FILE | CHECKPOINT_FILE | MANIFEST_FILE | README_FILE if !ft.is_file() => {
                return Ok(Some(non_regular(name, describe(ft))))
            }
            RECORDS_FILE | CHECKPOINT_FILE | MANIFEST_FILE | README_FILE => {}
            BLOBS_DIR | KEYS_DIR if !ft.is_dir() => {
                return fail(
                    "non_regular_file",
                    format!("{name} is {}, not a directory", describe(ft)),
                )
            }
            KEYS_DIR => has_keys_dir = true,
            BLOBS_DIR => {}
            _ => return unknown(name),
        }
    }
    // README.txt: fixed text.
    let path = dir.join(README_FILE);
    match read_capped(&path, README_TEXT.len() as u64).map_err(io(&path))? {
        Capped::Missing => {}
        Capped::NotRegular(kind) => return Ok(Some(non_regular(README_FILE, kind))),
        Capped::Bytes(b) if b == README_TEXT.as_bytes() => {}
        Capped::Bytes(_) | Capped::TooLarge(_) => {
            return fail(
                "readme_mismatch",
                format!("{README_FILE} is not the fixed text of format version 1 (docs/formats.md §6): it was altered"),
            )
        }
    }
    // The keys the chain allows a bundle to list: those that signed, and the key in force.
    let mut allowed: Vec<VerifyingKey> = chain.signing_keys().to_vec();
    if !allowed.contains(chain.active_key()) {
        allowed.push(*chain.active_key());
    }
    // manifest.json
    let path = dir.join(MANIFEST_FILE);
    let manifest_keys = match read_capped(&path, MAX_MANIFEST_FILE).map_err(io(&path))? {
        Capped::Missing => None,
        Capped::NotRegular(kind) => return Ok(Some(non_regular(MANIFEST_FILE, kind))),
        Capped::TooLarge(n) => {
            return fail(
                "manifest_mismatch",
                format!("{MANIFEST_FILE}: {n} bytes, more than {MAX_MANIFEST_FILE}"),
            )
        }
        Capped::Bytes(b) => match check_manifest(&b, chain, &allowed) {
            Ok(keys) => Some(keys),
            Err(why) => return fail("manifest_mismatch", format!("{MANIFEST_FILE}: {why}")),
        },
    };
    // keys/
    let mut listed: Vec<VerifyingKey> = Vec::new();
    if has_keys_dir {
        let kdir = dir.join(KEYS_DIR);
        for (name, _) in list_dir(&kdir)? {
            let Some(name) = name.to_str() else {
                return unknown(&format!("{KEYS_DIR}/{}", name.to_string_lossy()));
            };
            let rel = format!("{KEYS_DIR}/{name}");
            let Some(id) = name.strip_suffix(".pub").filter(|id| is_lower_hex(id, 32)) else {
                return unknown(&rel);
            };
            let path = kdir.join(name);
            let text = match read_capped(&path, 65).map_err(io(&path))? {
                Capped::Missing => continue,
                Capped::NotRegular(kind) => return Ok(Some(non_regular(&rel, kind))),
                Capped::TooLarge(_) => Vec::new(),
                Capped::Bytes(b) => b,
            };
            let key = std::str::from_utf8(&text)
                .ok()
                .and_then(|t| t.strip_suffix('\n'))
                .filter(|h| is_lower_hex(h, 64))
                .and_then(|h| allowed.iter().find(|k| hex::encode(k.as_bytes()) == h));
            let Some(key) = key else {
                return fail(
                    "key_file_mismatch",
                    format!("{rel} is not one line of 64 hex digits holding a key that signed the chain (or the key in force at its end)"),
                );
            };
            if hex::encode(key_id(key)) != id {
                return fail(
                    "key_file_mismatch",
                    format!(
                        "{rel} holds the key with id {}, not {id}",
                        hex::encode(key_id(key))
                    ),
                );
            }
            listed.push(*key);
        }
    }
    if let Some(mkeys) = &manifest_keys {
        let missing = mkeys.iter().find(|k| !listed.contains(k));
        let extra = listed.iter().find(|k| !mkeys.contains(k));
        if let Some(k) = missing.or(extra) {
            return fail(
                "key_file_mismatch",
                format!(
                    "{KEYS_DIR}/ and the {MANIFEST_FILE} public_keys differ at key {}",
                    hex::encode(k.as_bytes())
                ),
            );
        }
    }
    // blobs/: only blobs the records reference.
    let bdir = dir.join(BLOBS_DIR);
    if std::fs::symlink_metadata(&bdir).is_ok_and(|m| m.is_dir()) {
        for (name, _) in list_dir(&bdir)? {
            let known = name
                .to_str()
                .filter(|n| is_lower_hex(n, 64))
                .and_then(|n| <[u8; 32]>::try_from(hex::decode(n).ok()?).ok())
                .is_some_and(|h| referenced.contains(&h));
            if !known {
                return unknown(&format!("{BLOBS_DIR}/{}", name.to_string_lossy()));
            }
        }
    }
    Ok(None)
}

/// Checks `manifest.json` against the verified chain; returns the keys it lists.
fn check_manifest(
    bytes: &[u8],
    chain: &VerifiedChain,
    allowed: &[VerifyingKey],
) -> Result<Vec<VerifyingKey>, String> {
    const FIELDS: [&str; 5] = ["format", "version", "records", "public_keys", "note"];
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| format!("not JSON: {e}"))?;
    let obj = v.as_object().ok_or("not a JSON object")?;
    if let Some(k) = obj.keys().find(|k| !FIELDS.contains(&k.as_str())) {
        return Err(format!("unknown field {k:?}"));
    }
    if let Some(k) = FIELDS.iter().find(|k| !obj.contains_key(**k)) {
        return Err(format!("no field {k:?}"));
    }
    if obj["format"].as_str() != Some(MANIFEST_FORMAT) {
        return Err(format!(
            "format is {}, not {MANIFEST_FORMAT:?}",
            obj["format"]
        ));
    }
    if obj["version"].as_u64() != Some(MANIFEST_VERSION) || !obj["version"].is_u64() {
        return Err(format!(
            "version is {}, not {MANIFEST_VERSION}",
            obj["version"]
        ));
    }
    if obj["records"].as_u64() != Some(chain.len()) {
        return Err(format!(
            "states {} records; the verified chain holds {}",
            obj["records"],
            chain.len()
        ));
    }
    if obj["note"].as_str() != Some(MANIFEST_NOTE) {
        return Err("note is not the fixed text".into());
    }
    let list = obj["public_keys"]
        .as_array()
        .ok_or("public_keys is not an array")?;
    let mut keys = Vec::new();
    for k in list {
        let key = k
            .as_str()
            .filter(|h| is_lower_hex(h, 64))
            .ok_or_else(|| format!("public_keys entry {k} is not 64 lower-case hex digits"))?;
        let found = allowed
            .iter()
            .find(|a| hex::encode(a.as_bytes()) == key)
            .ok_or_else(|| format!("lists key {key}, which signed no record of the chain and is not the key in force at its end"))?;
        if keys.contains(found) {
            return Err(format!("lists key {key} twice"));
        }
        keys.push(*found);
    }
    if let Some(k) = chain.signing_keys().iter().find(|k| !keys.contains(k)) {
        return Err(format!(
            "does not list key {}, which signed records of the chain",
            hex::encode(k.as_bytes())
        ));
    }
    Ok(keys)
}
