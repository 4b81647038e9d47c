//! Making writes durable: what sled 0.34 leaves undone, and what the ledger adds.
//!
//! # What sled 0.34 does
//!
//! `Db::flush` writes sled's in-memory log buffers to the data file `db` with `pwrite` and then
//! calls `sync_file_range(WAIT_BEFORE | WRITE | WAIT_AFTER)` on the written range (Linux, without
//! the `io_uring` feature; `pagecache/iobuf.rs`). That starts and waits for the write-back of
//! those pages and nothing more: it does not flush the disk's volatile write cache, and it does
//! not commit file metadata — and every flush grows `db`, so the new file size is such metadata.
//! After a SIGKILL that is enough (the pages are in the kernel's cache); after a power cut the
//! tail of `db` can be lost or read back as zeros. The bench shows it: with sled's flush alone,
//! one-flush appends ran at about 10× the raw `write + fdatasync` rate of the same disk, which no
//! durable write can do.
//!
//! The other files sled writes:
//! - `blobs/<lsn>`: a log message larger than a quarter of a segment (about 128 KiB with the
//!   default 512 KiB segments) is written to its own file, referenced from `db`
//!   (`pagecache/blob_io.rs::write_blob`). sled never syncs these files nor the `blobs/`
//!   directory. Since the ledger stores blob contents itself (see [`super::blobs`]), what can
//!   still spill there is a large tree page (a leaf holds up to 16 records, and a record may
//!   carry a 64 KiB payload), so they are rare but possible.
//! - `conf`: written once when the store is created, without a sync.
//! - `snap.<lsn>`: written (`sync_all`, then renamed into place) only while sled recovers on
//!   open; the rename and the removal of older snapshots are not followed by a directory sync.
//! - segment zeroing and truncation during recovery and segment reuse: sled `sync_all`s those.
//!
//! # What the ledger adds ([`SledFiles`])
//!
//! - On open, after sled has recovered: `fdatasync` `conf`, `db` and every file in `blobs/`,
//!   and `fsync` the `blobs/` directory and the ledger directory (so the entries of `db`, `conf`,
//!   `blobs/`, `objects/` and any new snapshot are durable).
//! - After every `Db::flush` ([`SledFiles::sync`]): `fdatasync` of `db`, plus `fdatasync` of
//!   every `blobs/<lsn>` file not synced before and then an `fsync` of `blobs/`. Listing
//!   `blobs/` costs one small `readdir` per flush. `fdatasync` (not `fsync`) suffices: it commits
//!   the data and the metadata needed to read it back (size, block map), which is all sled needs;
//!   timestamps are not.
//!
//! The `fdatasync` of `db` covers every write that reached `db` before it, so one call serves
//! every append that joined the flush (group commit is unchanged).
//!
//! All syncs of one step run concurrently ([`run`]): a file system merges concurrent cache
//! flushes into one journal commit and one device flush, so syncing a file and its directory, or
//! a thousand new blob files, costs about one device flush instead of one each.

use std::collections::BTreeSet;
use std::ffi::OsString;
use std::fs::File;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use super::LedgerError;

/// At most this many threads run the syncs of one step.
const MAX_SYNC_THREADS: usize = 32;

/// One file or directory to make durable.
#[derive(Debug)]
pub(crate) enum SyncJob<'a> {
    /// `fdatasync` a file opened for this job.
    Data(File, PathBuf),
    /// `fdatasync` a file that stays open.
    DataRef(&'a File, &'a Path),
    /// `fdatasync` a file written and closed before: opened again for the sync. (Linux reports
    /// a write-back error to a descriptor opened after it as long as no one has seen it yet,
    /// since 4.16; nothing else syncs these files.)
    DataPath(PathBuf),
    /// `fsync` a directory (makes its entries durable).
    Dir(PathBuf),
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(io::Error) -> LedgerError + '_ {
    move |source| LedgerError::Io {
        path: path.to_owned(),
        source,
    }
}

/// `fsync`s a directory.
pub(crate) fn sync_dir(path: &Path) -> Result<(), LedgerError> {
    File::open(path)
        .and_then(|d| d.sync_all())
        .map_err(io_err(path))
}

impl SyncJob<'_> {
    fn run(&self) -> Result<(), LedgerError> {
        match self {
            SyncJob::Data(f, path) => f.sync_data().map_err(io_err(path)),
            SyncJob::DataRef(f, path) => f.sync_data().map_err(io_err(path)),
            SyncJob::DataPath(path) => File::options()
                .read(true)
                .write(cfg!(windows))
                .open(path)
                .and_then(|f| f.sync_data())
                .map_err(io_err(path)),
            SyncJob::Dir(path) => sync_dir(path),
        }
    }
}

/// Runs `jobs` concurrently, on up to [`MAX_SYNC_THREADS`] threads (the caller's included), and
/// returns the first error.
pub(crate) fn run(jobs: &[SyncJob<'_>]) -> Result<(), LedgerError> {
    match jobs {
        [] => return Ok(()),
        [one] => return one.run(),
        _ => {}
    }
    let threads = jobs.len().min(MAX_SYNC_THREADS);
    let next = AtomicUsize::new(0);
    let work = || -> Result<(), LedgerError> {
        while let Some(job) = jobs.get(next.fetch_add(1, Ordering::Relaxed)) {
            job.run()?;
        }
        Ok(())
    };
    std::thread::scope(|s| {
        let helpers: Vec<_> = (1..threads).map(|_| s.spawn(work)).collect();
        let mut result = work();
        for h in helpers {
            let r = h.join().unwrap_or(Err(LedgerError::Poisoned));
            if result.is_ok() {
                result = r;
            }
        }
        result
    })
}

/// The files sled writes in a ledger directory, kept open to be synced after each flush.
#[derive(Debug)]
pub(crate) struct SledFiles {
    /// sled's data file `db`.
    db: File,
    db_path: PathBuf,
    /// sled's `blobs/` directory.
    spill_dir: PathBuf,
    /// Names in `blobs/` known durable.
    synced: Mutex<BTreeSet<OsString>>,
}

impl SledFiles {
    /// Opens sled's files in `dir` (after sled has opened and recovered the store) and makes
    /// everything sled wrote so far durable, together with the entries of `dir` and of each
    /// directory in `also_dirs`.
    pub(crate) fn open(dir: &Path, also_dirs: &[&Path]) -> Result<Self, LedgerError> {
        let db_path = dir.join("db");
        // fdatasync needs no write access on Unix; Windows' FlushFileBuffers does.
        let db = File::options()
            .read(true)
            .write(cfg!(windows))
            .open(&db_path)
            .map_err(io_err(&db_path))?;
        let files = SledFiles {
            db,
            db_path,
            spill_dir: dir.join("blobs"),
            synced: Mutex::new(BTreeSet::new()),
        };
        let conf = dir.join("conf");
        let conf_file = File::open(&conf).map_err(io_err(&conf))?;
        let (mut jobs, present) = files.new_spill_files(true)?;
        jobs.push(SyncJob::DataRef(&files.db, &files.db_path));
        jobs.push(SyncJob::Data(conf_file, conf));
        jobs.push(SyncJob::Dir(dir.to_owned()));
        jobs.extend(also_dirs.iter().map(|d| SyncJob::Dir(d.to_path_buf())));
        run(&jobs)?;
        drop(jobs);
        *files.synced.lock().map_err(|_| LedgerError::Poisoned)? = present;
        Ok(files)
    }

    /// Jobs for the files in `blobs/` not known durable, plus the directory itself when there is
    /// one (or when `always_dir`); and every name present now.
    fn new_spill_files(
        &self,
        always_dir: bool,
    ) -> Result<(Vec<SyncJob<'_>>, BTreeSet<OsString>), LedgerError> {
        let synced = self.synced.lock().map_err(|_| LedgerError::Poisoned)?;
        let mut present = BTreeSet::new();
        let mut jobs = Vec::new();
        let entries = match std::fs::read_dir(&self.spill_dir) {
            Ok(e) => e,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok((jobs, present)),
            Err(e) => return Err(io_err(&self.spill_dir)(e)),
        };
        for entry in entries {
            let entry = entry.map_err(io_err(&self.spill_dir))?;
            let name = entry.file_name();
            if !synced.contains(&name) {
                let path = entry.path();
                match File::open(&path) {
                    Ok(f) => jobs.push(SyncJob::Data(f, path)),
                    // Removed by sled in the meantime.
                    Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                    Err(e) => return Err(io_err(&path)(e)),
                }
            }
            present.insert(name);
        }
        if always_dir || !jobs.is_empty() {
            jobs.push(SyncJob::Dir(self.spill_dir.clone()));
        }
        Ok((jobs, present))
    }

    /// Makes everything sled has written durable; call right after `Db::flush`. Callers are
    /// serialized (the ledger's flush lock).
    pub(crate) fn sync(&self) -> Result<(), LedgerError> {
        let (mut jobs, present) = self.new_spill_files(false)?;
        jobs.push(SyncJob::DataRef(&self.db, &self.db_path));
        run(&jobs)?;
        drop(jobs);
        *self.synced.lock().map_err(|_| LedgerError::Poisoned)? = present;
        Ok(())
    }
}
