//! Errors of the edge ledger.

use std::path::PathBuf;

use eds_proto::record::InvalidField;
use eds_shared::chain::ChainError;

/// Everything that can go wrong opening, writing, exporting or verifying a ledger.
///
/// Every variant has a stable machine-readable [`code`](LedgerError::code); storage and I/O
/// errors name the path involved.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LedgerError {
    /// A file-system operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// File or directory involved.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// sled reported an error (I/O, corruption detected by sled itself, ...).
    #[error("ledger store {}: {source}", path.display())]
    Storage {
        /// Ledger directory.
        path: PathBuf,
        /// Underlying error.
        source: sled::Error,
    },
    /// Another process holds the ledger open (sled's exclusive file lock): two `eds` commands
    /// cannot use one ledger at the same time.
    #[error(
        "ledger {} is in use by another process ({}); wait for it to finish or stop it",
        path.display(),
        holder.map_or_else(|| "another eds process".to_owned(), |p| format!("pid {p}"))
    )]
    InUse {
        /// Ledger directory.
        path: PathBuf,
        /// The process that holds it, when known (from the pid file the holder wrote).
        holder: Option<u32>,
    },
    /// The disk is full: this ledger was opened by releasing its reserve
    /// ([`RESERVE_FILE`](super::RESERVE_FILE)), and appends are refused so that the freed
    /// space stays for reading, verifying and shipping the records already there.
    #[error(
        "the disk of ledger {} is full (no space left on device): appends are refused until \
         space is freed (the ledger can still be read, verified, exported and synced)",
        path.display()
    )]
    DiskFull {
        /// Ledger directory.
        path: PathBuf,
    },
    /// There is no ledger at the path (only for [`Ledger::open_existing`](super::Ledger::open_existing)).
    #[error("no ledger at {}", path.display())]
    NotFound {
        /// Path that was given.
        path: PathBuf,
    },
    /// The stored ledger is inconsistent (a torn or altered tail, a missing record, bad meta
    /// data). Never repaired automatically.
    #[error("ledger {} is inconsistent at sequence {sequence}: {reason}", path.display())]
    Corrupt {
        /// Ledger directory.
        path: PathBuf,
        /// The sequence number where the inconsistency was found.
        sequence: u64,
        /// What is wrong.
        reason: String,
    },
    /// The ledger's meta data is unreadable (a value of the wrong size or format).
    #[error("ledger {} meta entry {key:?} is invalid: {reason}", path.display())]
    BadMeta {
        /// Ledger directory.
        path: PathBuf,
        /// Meta key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The entry names a different device than the one bound by the ledger's first record.
    #[error("device id {given:?} does not match the ledger's device {expected:?}")]
    DeviceMismatch {
        /// The ledger's device.
        expected: String,
        /// The device id given.
        given: String,
    },
    /// The signing key is not the ledger's active key.
    #[error("signing key {given} is not the ledger's active key {expected}")]
    WrongKey {
        /// Key id (hex) of the active key.
        expected: String,
        /// Key id (hex) of the key given.
        given: String,
    },
    /// A key rotation names a key that this ledger has already used.
    #[error("key {key_id} has already been used by this ledger; a rotation needs a fresh key")]
    KeyReused {
        /// Key id (hex).
        key_id: String,
    },
    /// A key rotation names a weak (small-order) Ed25519 key, which verifiers refuse.
    #[error("key {key_id} is a weak Ed25519 key and cannot be rotated to")]
    WeakKey {
        /// Key id (hex).
        key_id: String,
    },
    /// A `key_rotation` record was passed to `append`; use `rotate_key`.
    #[error("entry {index}: key_rotation records are written by rotate_key, not append")]
    RotationViaAppend {
        /// Position of the entry in the batch.
        index: usize,
    },
    /// Two blobs of one entry have the same name.
    #[error("entry {index}: duplicate blob name {name:?}")]
    DuplicateBlobName {
        /// Position of the entry in the batch.
        index: usize,
        /// The repeated name.
        name: String,
    },
    /// An explicit timestamp is earlier than the previous record's.
    #[error(
        "entry {index}: timestamp {given} ms is earlier than the previous record's {previous} ms"
    )]
    TimestampRegression {
        /// Position of the entry in the batch.
        index: usize,
        /// Timestamp given.
        given: u64,
        /// Timestamp of the previous record.
        previous: u64,
    },
    /// An entry breaks a rule of the record format.
    #[error("entry {index}: {source}")]
    InvalidEntry {
        /// Position of the entry in the batch.
        index: usize,
        /// The field and rule.
        source: InvalidField,
    },
    /// The ledger has no records (e.g. nothing to export).
    #[error("ledger {} has no records", path.display())]
    Empty {
        /// Ledger directory.
        path: PathBuf,
    },
    /// Building or signing the checkpoint failed.
    #[error("checkpoint: {reason}")]
    Checkpoint {
        /// What failed.
        reason: String,
    },
    /// The chain does not verify.
    #[error("chain verification failed: {source}")]
    Chain {
        /// The first failure.
        #[source]
        source: ChainError,
    },
    /// The chain verifies but the stored Merkle frontier or signed checkpoint does not match it.
    #[error("checkpoint does not match the verified chain: {reason}")]
    CheckpointMismatch {
        /// What differs.
        reason: String,
    },
    /// Writing the evidence bundle failed.
    #[error("evidence bundle {}: {reason}", path.display())]
    Bundle {
        /// Bundle directory.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// A thread panicked while holding a ledger lock, or a write failed part-way; the in-memory
    /// state can no longer be trusted. Reopen the ledger.
    #[error(
        "ledger handle unusable (a writer panicked or a write failed part-way); reopen the ledger"
    )]
    Poisoned,
}

impl LedgerError {
    /// Stable machine-readable snake_case code. For [`LedgerError::Chain`] it is the chain
    /// verifier's own code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Io { .. } => "io",
            Self::Storage { .. } => "storage",
            Self::InUse { .. } => "ledger_in_use",
            Self::DiskFull { .. } => "disk_full",
            Self::NotFound { .. } => "not_found",
            Self::Corrupt { .. } => "corrupt_store",
            Self::BadMeta { .. } => "bad_meta",
            Self::DeviceMismatch { .. } => "device_mismatch",
            Self::WrongKey { .. } => "wrong_key",
            Self::KeyReused { .. } => "key_reused",
            Self::WeakKey { .. } => "weak_key",
            Self::RotationViaAppend { .. } => "rotation_via_append",
            Self::DuplicateBlobName { .. } => "duplicate_blob_name",
            Self::TimestampRegression { .. } => "timestamp_regression",
            Self::InvalidEntry { .. } => "invalid_entry",
            Self::Empty { .. } => "empty_ledger",
            Self::Checkpoint { .. } => "checkpoint",
            Self::Chain { source } => source.code(),
            Self::CheckpointMismatch { .. } => "checkpoint_mismatch",
            Self::Bundle { .. } => "bundle",
            Self::Poisoned => "poisoned",
        }
    }

    /// True when the error means "the chain or store is not valid" (as opposed to "could not
    /// run"): used by `eds ledger verify` to choose exit code 1 rather than 2.
    pub fn is_verification_failure(&self) -> bool {
        matches!(
            self,
            Self::Chain { .. } | Self::Corrupt { .. } | Self::CheckpointMismatch { .. }
        )
    }
}
