//! Blob contents, stored as files outside sled, content-addressed by BLAKE3:
//! `<ledger>/objects/<first 2 hex digits>/<64 hex digits>`.
//!
//! (Not `<ledger>/blobs/`: sled 0.34 owns that directory for its own large values and removes
//! files there whose names it cannot parse as log sequence numbers.)
//!
//! A new store creates `objects/` with all 256 shard directories at once, so an append never
//! pays for making one.
//!
//! [`BlobStore::put`] returns only once every blob it was given is durable: each file is
//! `fdatasync`ed and its shard directory `fsync`ed, all concurrently (see [`super::durable`]):
//! for one append's few blobs that costs about one device flush; a large batch is bounded by how
//! many syncs the device completes in parallel (about 20,000 files/s on the development VM).
//! The ledger calls it *before* it writes the records that name the blobs, so the commit point
//! of an append stays the durable write of its record: a record on disk always has its blobs on
//! disk.
//!
//! A crash can leave files that no record names (the append never committed), and, since new
//! files are written in place, such a file can be incomplete. Both are harmless: nothing refers
//! to them, opening and verifying never list the directory, and [`BlobStore::put`] checks the
//! length and hash of a file it finds already present (under the store's write lock, so never
//! one that this process is still writing) and replaces it (written aside, then renamed over it)
//! when it does not match. It also syncs a file it finds present, because a file left by a
//! crashed process may not be durable yet.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use eds_proto::record::Hash;

use super::durable::{self, io_err, SyncJob};
use super::LedgerError;

/// Name of the blob directory inside a ledger directory.
pub const OBJECTS_DIR: &str = "objects";

/// At most this many blob files of one call are held open between writing and syncing them (so
/// that a large batch stays well within a process's file descriptor limit); the others are
/// closed after writing and reopened by their sync job.
const MAX_OPEN_FILES: usize = 256;

/// The content-addressed blob files of one ledger.
#[derive(Debug)]
pub(crate) struct BlobStore {
    root: PathBuf,
    /// Held while checking for and writing files (not while syncing them).
    write: Mutex<()>,
}

/// Creates `path`, which must not exist.
fn create_new(path: &Path) -> io::Result<File> {
    File::options().write(true).create_new(true).open(path)
}

fn write_new(mut f: File, path: &Path, content: &[u8]) -> Result<File, LedgerError> {
    f.write_all(content).map_err(io_err(path))?;
    Ok(f)
}

/// Length and BLAKE3 of a file's content.
fn hash_file(f: &mut File) -> io::Result<(u64, Hash)> {
    let mut h = blake3::Hasher::new();
    let mut buf = [0u8; 16 * 1024];
    let mut len = 0u64;
    loop {
        match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                h.update(&buf[..n]);
                len += n as u64;
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok((len, *h.finalize().as_bytes()))
}

impl BlobStore {
    /// The blob store of the ledger in `dir`. A new store gets `objects/` and all 256 shard
    /// directories at once (so that appends never pay for creating one); the caller makes the
    /// entries of `dir` and `objects/` durable.
    pub(crate) fn open(dir: &Path) -> Result<Self, LedgerError> {
        let root = dir.join(OBJECTS_DIR);
        match std::fs::create_dir(&root) {
            Ok(()) => {
                for b in 0..=u8::MAX {
                    let shard = root.join(hex::encode([b]));
                    std::fs::create_dir(&shard).map_err(io_err(&shard))?;
                }
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(io_err(&root)(e)),
        }
        Ok(BlobStore {
            root,
            write: Mutex::new(()),
        })
    }

    /// The `objects/` directory.
    pub(crate) fn root(&self) -> &Path {
        &self.root
    }

    fn shard(&self, hash: &Hash) -> PathBuf {
        self.root.join(hex::encode(&hash[..1]))
    }

    /// Path of the file holding the blob with hash `hash`.
    pub(crate) fn path(&self, hash: &Hash) -> PathBuf {
        self.shard(hash).join(hex::encode(hash))
    }
}

/// Path of the file holding (or that would hold) the blob with hash `hash` in the ledger in
/// `dir`, without opening the ledger: `dir/objects/<first byte, 2 hex>/<64 hex>`.
pub fn object_path(dir: &Path, hash: &Hash) -> PathBuf {
    dir.join(OBJECTS_DIR)
        .join(hex::encode(&hash[..1]))
        .join(hex::encode(hash))
}

impl BlobStore {
    /// The stored content (as it is on disk, not checked against `hash`), `None` if absent.
    pub(crate) fn read(&self, hash: &Hash) -> Result<Option<Vec<u8>>, LedgerError> {
        let path = self.path(hash);
        match std::fs::read(&path) {
            Ok(v) => Ok(Some(v)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io_err(&path)(e)),
        }
    }

    /// Length and actual BLAKE3 of the stored content, `None` if absent.
    pub(crate) fn stat(&self, hash: &Hash) -> io::Result<Option<(u64, Hash)>> {
        match File::open(self.path(hash)) {
            Ok(mut f) => hash_file(&mut f).map(Some),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Length of the stored file, `None` if absent (no hashing: for the tail check on open).
    pub(crate) fn stored_len(&self, hash: &Hash) -> io::Result<Option<u64>> {
        match std::fs::metadata(self.path(hash)) {
            Ok(m) => Ok(Some(m.len())),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Stores every `(hash, content)` (each `hash` must be the BLAKE3 of its content) and
    /// returns once all of them are durable.
    pub(crate) fn put(&self, blobs: &[(Hash, Vec<u8>)]) -> Result<(), LedgerError> {
        if blobs.is_empty() {
            return Ok(());
        }
        let mut dirs = BTreeSet::new();
        let mut new_shard = false;
        let mut jobs = self.write_files(blobs, &mut dirs, &mut new_shard)?;
        // A directory sync after its entries were made covers them, whatever became of the
        // files' data; it runs alongside the files' own syncs.
        jobs.extend(dirs.into_iter().map(SyncJob::Dir));
        if new_shard {
            jobs.push(SyncJob::Dir(self.root.clone()));
        }
        durable::run(&jobs)
    }

    /// Writes (or checks) the files; returns their sync jobs and adds their directories to
    /// `dirs`. The first [`MAX_OPEN_FILES`] files stay open for their sync, later ones are
    /// closed and synced through their path.
    fn write_files(
        &self,
        blobs: &[(Hash, Vec<u8>)],
        dirs: &mut BTreeSet<PathBuf>,
        new_shard: &mut bool,
    ) -> Result<Vec<SyncJob<'static>>, LedgerError> {
        let mut jobs = Vec::with_capacity(blobs.len() + 1);
        let _guard = self.write.lock().map_err(|_| LedgerError::Poisoned)?;
        for (hash, content) in blobs {
            let shard = self.shard(hash);
            let path = shard.join(hex::encode(hash));
            let file = match create_new(&path) {
                Ok(f) => write_new(f, &path, content)?,
                Err(e) if e.kind() == io::ErrorKind::NotFound => {
                    // A shard missing (a store whose creation was interrupted): make it.
                    match std::fs::create_dir(&shard) {
                        Ok(()) => *new_shard = true,
                        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
                        Err(e) => return Err(io_err(&shard)(e)),
                    }
                    write_new(create_new(&path).map_err(io_err(&path))?, &path, content)?
                }
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                    // (fdatasync needs no write access on Unix; Windows' FlushFileBuffers does.)
                    let mut f = File::options()
                        .read(true)
                        .write(cfg!(windows))
                        .open(&path)
                        .map_err(io_err(&path))?;
                    let want = (content.len() as u64, *hash);
                    if hash_file(&mut f).map_err(io_err(&path))? == want {
                        f
                    } else {
                        self.replace(&path, content)?
                    }
                }
                Err(e) => return Err(io_err(&path)(e)),
            };
            if jobs.len() < MAX_OPEN_FILES {
                jobs.push(SyncJob::Data(file, path));
            } else {
                drop(file);
                jobs.push(SyncJob::DataPath(path));
            }
            dirs.insert(shard);
        }
        Ok(jobs)
    }

    /// Replaces the file at `path` (an incomplete or altered copy) by `content`, written aside
    /// and renamed over it.
    fn replace(&self, path: &Path, content: &[u8]) -> Result<File, LedgerError> {
        let tmp = path.with_extension("tmp");
        let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(content).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io_err(path))?;
        Ok(f)
    }
}
