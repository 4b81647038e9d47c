//! Object storage behind one trait, with two backends: S3 with Object Lock ([`s3`]) and a local
//! WORM directory ([`local`], the embedded default). Both use the key layout of [`crate::layout`].
//!
//! Every write is create-if-absent: a second write to a key never replaces the first, which is
//! what keeps two ingest replicas from forking a device chain. Objects are of two classes:
//! [`ObjectClass::Evidence`] is immutable for its retention period (S3 Object Lock COMPLIANCE;
//! read-only files locally) and can never be deleted through this trait;
//! [`ObjectClass::State`] (outbox entries, upload chunks) is create-if-absent too but may be
//! deleted once done with.

use async_trait::async_trait;
use bytes::Bytes;

pub mod local;
pub mod s3;

/// Whether an object is evidence (WORM) or working state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectClass {
    /// Immutable and undeletable for the retention period.
    Evidence,
    /// Create-if-absent, deletable.
    State,
}

/// Result of a create-if-absent write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PutOutcome {
    /// The object was created by this call.
    Created,
    /// An object already existed under the key; nothing was written. The caller re-reads it.
    Exists,
}

/// Storage failures. `code()` gives a stable code; none of them means "already exists" (that is
/// [`PutOutcome::Exists`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The key is not a valid key of the layout.
    #[error("invalid object key {0:?}")]
    InvalidKey(String),
    /// Deleting evidence was attempted.
    #[error("object {0:?} is evidence and cannot be deleted")]
    Immutable(String),
    /// The backend failed (network, permissions, disk).
    #[error("storage backend: {0}")]
    Backend(String),
}

impl StoreError {
    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            StoreError::InvalidKey(_) => "invalid_key",
            StoreError::Immutable(_) => "immutable",
            StoreError::Backend(_) => "storage_unavailable",
        }
    }
}

/// The storage the ingest service needs.
#[async_trait]
pub trait ObjectStore: Send + Sync + std::fmt::Debug {
    /// Writes `body` under `key` unless an object exists there. Evidence is written with its
    /// retention (Object Lock) and an integrity checksum.
    async fn put_if_absent(
        &self,
        key: &str,
        body: Bytes,
        class: ObjectClass,
    ) -> Result<PutOutcome, StoreError>;

    /// Reads an object, `None` when absent.
    async fn get(&self, key: &str) -> Result<Option<Bytes>, StoreError>;

    /// Whether an object exists.
    async fn exists(&self, key: &str) -> Result<bool, StoreError>;

    /// Keys under `prefix`, ascending, starting after `start_after` when given, at most `limit`.
    async fn list(
        &self,
        prefix: &str,
        start_after: Option<&str>,
        limit: usize,
    ) -> Result<Vec<String>, StoreError>;

    /// Deletes a [`ObjectClass::State`] object (absent is fine). Refuses evidence keys.
    async fn delete_state(&self, key: &str) -> Result<(), StoreError>;

    /// A short name for logs and metrics (`local`, `s3`).
    fn backend(&self) -> &'static str;
}

/// Checks that a key only uses the characters of the layout and has no empty or dot segments.
pub fn validate_key(key: &str) -> Result<(), StoreError> {
    let ok = !key.is_empty()
        && key.len() <= 512
        && key
            .bytes()
            .all(|c| c.is_ascii_alphanumeric() || b"._:/-".contains(&c))
        && key
            .split('/')
            .all(|seg| !seg.is_empty() && seg != "." && seg != "..");
    if ok {
        Ok(())
    } else {
        Err(StoreError::InvalidKey(key.to_owned()))
    }
}

/// Whether `key` is evidence: everything except the state prefixes `uploads/`, `outbox/`,
/// `delivered/`, `beacons/` (unauthenticated by design), `effects/` and `leases/` of
/// [`crate::layout`]. Evidence keys can never be deleted.
pub fn is_evidence_key(key: &str) -> bool {
    ![
        "uploads/",
        "outbox/",
        "delivered/",
        "beacons/",
        "effects/",
        "leases/",
    ]
    .iter()
    .any(|p| key.starts_with(p))
}
