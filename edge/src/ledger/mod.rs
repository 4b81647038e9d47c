//! The edge ledger: Ed25519-signed, BLAKE3 hash-chained records in a local sled 0.34 store,
//! their blobs in content-addressed files beside it.
//!
//! - [`Ledger::open`] creates or reopens a store, makes what sled wrote durable, and checks that
//!   its tail is consistent (a torn or altered tail is a [`LedgerError::Corrupt`] naming the
//!   sequence, never repaired).
//! - [`Ledger::append`] / [`Ledger::append_batch`] first make the blobs durable as files
//!   (content-addressed by BLAKE3), then write the signed records and a freshly signed
//!   checkpoint, and return only once they are durable: sled's flush followed by an `fdatasync`
//!   of sled's files. Concurrent callers share flushes (group commit).
//! - [`Ledger::rotate_key`] appends a key-rotation record signed by the old key.
//! - [`Ledger::export`] writes an evidence bundle; [`Ledger::verify`] re-verifies the whole chain.
//!
//! Nothing is ever deleted from the store. Layout: [`store`]; blob files: [`blobs`]; what is
//! synced and why: [`durable`].

mod append;
pub mod blobs;
pub mod durable;
mod error;
mod export;
pub mod store;
mod verify;

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

use ed25519_dalek::VerifyingKey;
use eds_proto::record::{DeviceId, Hash, RecordKind, ReferenceModel};

pub use error::LedgerError;
pub use export::{ExportSummary, StoreBlobSource};

use blobs::BlobStore;
use durable::SledFiles;
use store::State;

/// Software version recorded by this build: `eds/<crate version>`.
pub const SOFTWARE_VERSION: &str = concat!("eds/", env!("CARGO_PKG_VERSION"));

/// The last record of the ledger.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Head {
    /// Its sequence number (the ledger holds `sequence + 1` records).
    pub sequence: u64,
    /// Its record hash.
    pub hash: Hash,
    /// Its timestamp (ms since the Unix epoch).
    pub timestamp_ms: u64,
}

/// A record that has been durably appended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Appended {
    /// Its sequence number.
    pub sequence: u64,
    /// Its record hash.
    pub hash: Hash,
}

/// What to append: everything of a record except what the ledger fills in (sequence, previous
/// hash, key id, signature).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    /// Record kind (not [`RecordKind::KeyRotation`]: use [`Ledger::rotate_key`]).
    pub kind: RecordKind,
    /// Device id; the first record binds it and every later one must repeat it.
    pub device_id: DeviceId,
    /// Sensor serial number (0–128 printable ASCII bytes).
    pub sensor_serial: String,
    /// Design model compared against, if any.
    pub reference_model: Option<ReferenceModel>,
    /// Software that produced the record, e.g. [`SOFTWARE_VERSION`].
    pub software_version: String,
    /// Attachments as `(name, media type, content)`, in any order (the ledger sorts them by
    /// name; duplicate names are refused).
    pub blobs: Vec<(String, String, Vec<u8>)>,
    /// Kind-specific inline data (at most 64 KiB).
    pub payload: Vec<u8>,
    /// Milliseconds since the Unix epoch. `None` = now, raised to the previous record's
    /// timestamp if the clock went backwards; an explicit value earlier than the previous
    /// record's is refused.
    pub timestamp_ms: Option<u64>,
}

impl Entry {
    /// An entry with no blobs, no payload, no sensor serial or reference model, this build's
    /// [`SOFTWARE_VERSION`] and the current time.
    pub fn new(kind: RecordKind, device_id: DeviceId) -> Self {
        Entry {
            kind,
            device_id,
            sensor_serial: String::new(),
            reference_model: None,
            software_version: SOFTWARE_VERSION.to_owned(),
            blobs: Vec::new(),
            payload: Vec::new(),
            timestamp_ms: None,
        }
    }

    /// Adds a blob.
    pub fn with_blob(
        mut self,
        name: impl Into<String>,
        media_type: impl Into<String>,
        content: Vec<u8>,
    ) -> Self {
        self.blobs.push((name.into(), media_type.into(), content));
        self
    }

    /// Sets the payload.
    pub fn with_payload(mut self, payload: Vec<u8>) -> Self {
        self.payload = payload;
        self
    }
}

/// An open edge ledger. Cheap to share between threads (`&Ledger` is `Sync`): writers are
/// serialized internally and share flushes.
#[derive(Debug)]
pub struct Ledger {
    path: PathBuf,
    db: sled::Db,
    records: sled::Tree,
    meta: sled::Tree,
    receipts: sled::Tree,
    /// The blob files.
    blobs: BlobStore,
    /// sled's files, synced after each flush.
    files: SledFiles,
    /// Writer state; held for read-head / sign / insert.
    state: Mutex<State>,
    /// Number of records written to sled (not necessarily durable).
    written: AtomicU64,
    /// Number of records known durable; held while flushing.
    durable: Mutex<u64>,
    /// The same, readable without waiting for a flush in progress.
    durable_len: AtomicU64,
    /// Number of flushes issued.
    flushes: AtomicU64,
    /// Set when a write failed part-way: the in-memory state may no longer match the store.
    failed: AtomicBool,
    /// The disk is full and the reserve is gone ([`RESERVE_FILE`]): appends are refused.
    reserve_released: bool,
}

/// How long [`Ledger::open`] waits for sled's file lock (a handle dropped just before may still
/// be releasing it: sled frees its file from deferred, epoch-based garbage collection).
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(3);

/// File beside sled's files holding the pid of the process that has the ledger open, so that
/// a second process can say who holds the lock. Informational only: the lock is sled's.
pub const PID_FILE: &str = "eds.pid";

/// A file of [`RESERVE_BYTES`] zeros kept in the ledger directory: disk space set aside so the
/// ledger still opens on a full disk. sled zero-fills the rest of its current segment at every
/// open (about half a MB); on a full disk that fails, and the backlog could not be shipped or
/// exported until someone freed space. An open that fails for want of space deletes the
/// reserve and tries again (and says so on stderr); a later open re-creates it when the space
/// is there.
pub const RESERVE_FILE: &str = "reserve";

/// Size of [`RESERVE_FILE`].
pub const RESERVE_BYTES: usize = 2 << 20;

/// Whether a sled error is the disk being full.
fn is_disk_full(e: &sled::Error) -> bool {
    matches!(e, sled::Error::Io(io) if io.kind() == std::io::ErrorKind::StorageFull)
}

/// Writes the reserve when it is missing (best effort: on a full disk it stays missing);
/// whether it is there now.
fn ensure_reserve(dir: &Path) -> bool {
    let path = dir.join(RESERVE_FILE);
    if std::fs::metadata(&path).is_ok_and(|m| m.len() == RESERVE_BYTES as u64) {
        return true;
    }
    // Real bytes, synced: a sparse file would reserve nothing.
    let written = std::fs::File::create(&path).and_then(|mut f| {
        use std::io::Write as _;
        f.write_all(&vec![0u8; RESERVE_BYTES])?;
        f.sync_all()
    });
    if written.is_err() {
        let _ = std::fs::remove_file(&path);
    }
    written.is_ok()
}

/// Whether a sled open failed on the file lock another process holds.
fn is_lock_error(e: &sled::Error) -> bool {
    matches!(e, sled::Error::Io(io) if io.to_string().contains("could not acquire lock"))
}

/// The live process named by the ledger's pid file, if any.
fn lock_holder(path: &Path) -> Option<u32> {
    let pid: u32 = std::fs::read_to_string(path.join(PID_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    // On Linux a live process has /proc/<pid>; elsewhere the file is taken at its word.
    let proc = Path::new("/proc");
    if proc.is_dir() && !proc.join(pid.to_string()).exists() {
        return None;
    }
    Some(pid)
}

fn open_db(path: &Path) -> sled::Result<sled::Db> {
    let start = std::time::Instant::now();
    loop {
        // No background flusher: every write the ledger needs durable is flushed (and synced)
        // explicitly, and a periodic flush would only compete with those.
        match sled::Config::new().path(path).flush_every_ms(None).open() {
            Err(sled::Error::Io(e))
                if e.to_string().contains("could not acquire lock")
                    && start.elapsed() < LOCK_WAIT =>
            {
                std::thread::sleep(std::time::Duration::from_millis(5));
            }
            other => return other,
        }
    }
}

impl Ledger {
    /// Opens the ledger in `dir`, creating it if missing, and checks its tail. Another process
    /// holding the ledger open makes this fail with [`LedgerError::InUse`] (after waiting a few
    /// seconds for the lock), naming its pid when its pid file ([`PID_FILE`]) says it.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, LedgerError> {
        let path = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&path).map_err(|source| LedgerError::Io {
            path: path.clone(),
            source,
        })?;
        let storage = |source| LedgerError::Storage {
            path: path.clone(),
            source,
        };
        let existed = path.join("db").is_file();
        let mut reserve_released;
        let db = match open_db(&path) {
            Err(e) if is_disk_full(&e) && path.join(RESERVE_FILE).is_file() => {
                let _ = std::fs::remove_file(path.join(RESERVE_FILE));
                reserve_released = true;
                eprintln!(
                    "eds: warning: the disk of {} is full: released the ledger's {} MiB \
                     reserve to open it; appends are refused until space is freed",
                    path.display(),
                    RESERVE_BYTES >> 20
                );
                open_db(&path)
            }
            // Opened after an earlier release, still without the space for a reserve.
            other => {
                reserve_released = existed && !path.join(RESERVE_FILE).is_file();
                other
            }
        };
        let db = db.map_err(|e| {
            if is_lock_error(&e) {
                LedgerError::InUse {
                    holder: lock_holder(&path),
                    path: path.clone(),
                }
            } else {
                storage(e)
            }
        })?;
        // Best effort: only for the message a second process prints.
        let _ = std::fs::write(path.join(PID_FILE), format!("{}\n", std::process::id()));
        let records = db.open_tree("records").map_err(storage)?;
        let meta = db.open_tree("meta").map_err(storage)?;
        let receipts = db.open_tree("receipts").map_err(storage)?;
        if store::init_format(&path, &meta)? {
            db.flush().map_err(storage)?;
        }
        let blobs = BlobStore::open(&path)?;
        let files = SledFiles::open(&path, &[blobs.root()])?;
        let state = store::load_state(&path, &records, &meta, &blobs)?;
        let len = state.len();
        if ensure_reserve(&path) {
            reserve_released = false;
        }
        Ok(Ledger {
            path,
            db,
            records,
            meta,
            receipts,
            blobs,
            files,
            state: Mutex::new(state),
            written: AtomicU64::new(len),
            durable: Mutex::new(len),
            durable_len: AtomicU64::new(len),
            flushes: AtomicU64::new(0),
            failed: AtomicBool::new(false),
            reserve_released,
        })
    }

    /// Opens an existing ledger; [`LedgerError::NotFound`] if `dir` holds none (so that a typo
    /// in a read-only command does not create an empty store).
    pub fn open_existing(dir: impl AsRef<Path>) -> Result<Self, LedgerError> {
        let dir = dir.as_ref();
        if !dir.join("db").is_file() || !dir.join("conf").is_file() {
            return Err(LedgerError::NotFound {
                path: dir.to_owned(),
            });
        }
        Self::open(dir)
    }

    /// The ledger directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn lock_state(&self) -> Result<MutexGuard<'_, State>, LedgerError> {
        if self.failed.load(Ordering::Acquire) {
            return Err(LedgerError::Poisoned);
        }
        self.state.lock().map_err(|_| LedgerError::Poisoned)
    }

    fn storage(&self) -> impl Fn(sled::Error) -> LedgerError + '_ {
        |source| LedgerError::Storage {
            path: self.path.clone(),
            source,
        }
    }

    /// The last record, or `None` for an empty ledger.
    pub fn head(&self) -> Result<Option<Head>, LedgerError> {
        Ok(self.lock_state()?.head)
    }

    /// Number of records.
    pub fn len(&self) -> Result<u64, LedgerError> {
        Ok(self.lock_state()?.len())
    }

    /// True when the ledger has no records.
    pub fn is_empty(&self) -> Result<bool, LedgerError> {
        Ok(self.len()? == 0)
    }

    /// The device id bound by the first record.
    pub fn device_id(&self) -> Result<Option<DeviceId>, LedgerError> {
        Ok(self.lock_state()?.device_id.clone())
    }

    /// The key that must sign the next record (`None` before the first record).
    pub fn active_key(&self) -> Result<Option<VerifyingKey>, LedgerError> {
        Ok(self.lock_state()?.active_key)
    }

    /// Every public key this ledger has used, in order of introduction (the first is the
    /// genesis key).
    pub fn public_keys(&self) -> Result<Vec<VerifyingKey>, LedgerError> {
        Ok(self.lock_state()?.keys.clone())
    }

    /// Number of records known durable (acknowledged, or covered by a completed flush). Records
    /// beyond it may be readable already but could still be lost in a crash: anything that
    /// leaves the device (the uplink) should stop here.
    /// Does not wait for a flush in progress.
    pub fn durable_len(&self) -> Result<u64, LedgerError> {
        if self.failed.load(Ordering::Acquire) {
            return Err(LedgerError::Poisoned);
        }
        Ok(self.durable_len.load(Ordering::Acquire))
    }

    /// The latest stored signed checkpoint (C2SP signed note text), `None` before the first
    /// append of an empty ledger. It normally covers every record; after a crash it can cover
    /// fewer (it is written after the records, and the next append replaces it), never more.
    pub fn checkpoint(&self) -> Result<Option<String>, LedgerError> {
        Ok(self
            .lock_state()?
            .checkpoint
            .as_ref()
            .map(|c| c.note.clone()))
    }

    /// The current Merkle tree root over the record hashes (RFC 6962, SHA-256).
    pub fn merkle_root(&self) -> Result<[u8; 32], LedgerError> {
        Ok(self.lock_state()?.frontier.root())
    }

    /// The encoded record with sequence number `seq`.
    pub fn get(&self, seq: u64) -> Result<Option<sled::IVec>, LedgerError> {
        self.records
            .get(store::seq_key(seq))
            .map_err(self.storage())
    }

    /// Encoded records with sequence numbers in `range`, in order, as `(sequence, bytes)`.
    pub fn range(
        &self,
        range: Range<u64>,
    ) -> impl Iterator<Item = Result<(u64, sled::IVec), LedgerError>> + '_ {
        let lo = store::seq_key(range.start);
        let hi = store::seq_key(range.end.max(range.start));
        self.records.range(lo..hi).map(move |kv| {
            let (k, v) = kv.map_err(self.storage())?;
            Ok((store::parse_seq_key(&self.path, &k)?, v))
        })
    }

    /// The content of the blob with BLAKE3 hash `hash`, as stored (not re-hashed: a file altered
    /// on disk is returned as it is; [`Ledger::verify`] and the bundle verifier check hashes).
    pub fn blob(&self, hash: &Hash) -> Result<Option<sled::IVec>, LedgerError> {
        Ok(self.blobs.read(hash)?.map(sled::IVec::from))
    }

    /// The file that holds (or would hold) the blob with hash `hash`.
    pub fn blob_path(&self, hash: &Hash) -> PathBuf {
        self.blobs.path(hash)
    }

    /// The `receipts` tree, where the cloud's receipts are kept (reserved for the uplink). Make
    /// a write to it durable with [`Ledger::sync`].
    pub fn receipts(&self) -> &sled::Tree {
        &self.receipts
    }
}
