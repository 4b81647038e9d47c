//! The verification gate: every record is re-verified with `eds-shared`'s `ChainVerifier`
//! against the device registry before anything is written, and the store's create-if-absent
//! writes make the stored chain the single source of truth.
//!
//! Per device the gate caches a verifier holding the stored chain's state (head, record hashes,
//! current key). The cache is derived from the store (replaying `records/{device}/`), so a
//! restarted or second replica rebuilds the same state. The store stays the source of truth:
//! every read first catches the cache up with records other replicas stored since (one LIST
//! after the cached head), a batch that finds a gap does the same, and whenever a write finds
//! the key taken (another replica won the race) the cache is dropped and rebuilt.
//!
//! A batch is verified completely on a copy of the state before the first write; a rejected
//! batch writes nothing (except the evidence of an equivocation).
//!
//! A record's side effects (its blob references, a flag's outbox entry) are derived from the
//! stored record alone and re-established idempotently: after every batch the gate writes the
//! marker `effects/{device}/{next}` ("the side effects of every record below `next` are
//! done"), and whenever it loads a device or catches it up with records another replica
//! stored, it re-runs the side effects of the records at and after the newest marker (the tail
//! a killed replica may have left without them) before it answers. That tail is at most the
//! batches in flight when a replica died, so the cost of a restart does not grow with the
//! chain.

use std::collections::HashMap;
use std::sync::Arc;

use bytes::Bytes;
use ed25519_dalek::SigningKey;
use eds_proto::record::{Hash, Record, RecordKind};
use eds_proto::stream;
use eds_shared::chain::{ChainError, ChainVerifier, Failure, NoBlobs};
use eds_shared::sign::record_hash;
use serde::Serialize;
use tokio::sync::Mutex;

use crate::flags::{FlagEvent, Outbox};
use crate::layout;
use crate::metrics::Metrics;
use crate::registry::Registry;
use crate::store::{ObjectClass, ObjectStore, PutOutcome, StoreError};

/// Why a request was refused. `code()` is the stable machine code, `status()` the HTTP status.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GateError {
    /// The device is not in the registry.
    #[error("device {0:?} is not registered")]
    UnknownDevice(String),
    /// The body is not a well-formed record stream.
    #[error("record #{index}: {message}")]
    Malformed {
        /// `malformed`, `truncated` or `trailing_bytes`.
        code: &'static str,
        /// Position in the batch.
        index: usize,
        /// Details.
        message: String,
    },
    /// A record failed verification.
    #[error("{0} (record numbers count from 0 within the batch)")]
    Rejected(Box<ChainError>),
    /// A different record is already stored for this sequence; both are kept as evidence.
    #[error("equivocation at sequence {sequence}: stored {}, received {}", hex::encode(.stored), hex::encode(.received))]
    Equivocation {
        /// Position in the batch.
        index: usize,
        /// Sequence number.
        sequence: u64,
        /// Hash of the stored record.
        stored: Hash,
        /// Hash of the refused record.
        received: Hash,
    },
    /// A checkpoint was refused.
    #[error("{message}")]
    Checkpoint {
        /// Stable code.
        code: &'static str,
        /// Details.
        message: String,
    },
    /// A blob operation was refused.
    #[error("{message}")]
    Blob {
        /// Stable code.
        code: &'static str,
        /// Details.
        message: String,
    },
    /// A flag frame or a beacon was refused (`cloud/src/frames.rs`).
    #[error("{message}")]
    Uplink {
        /// Stable code.
        code: &'static str,
        /// Details.
        message: String,
        /// Position of the offending beacon in the body.
        index: Option<usize>,
        /// Sequence the offending frame or beacon names, when it decoded.
        sequence: Option<u64>,
    },
    /// Something asked for does not exist.
    #[error("{message}")]
    NotFound {
        /// Stable code.
        code: &'static str,
        /// Details.
        message: String,
    },
    /// The store failed; the request may be retried.
    #[error("{0}")]
    Store(#[from] StoreError),
    /// A stored countersigned checkpoint carries no signature of a known cloud key (the
    /// replicas do not share the cloud key, or `cloud_previous_keys` lacks an earlier one).
    #[error(
        "stored checkpoint of {device:?} at size {size} is countersigned by no known cloud key"
    )]
    StoredReceiptUnverifiable {
        /// Device.
        device: String,
        /// Checkpoint size.
        size: u64,
    },
    /// The stored chain does not verify (should never happen; investigate).
    #[error("stored chain of {device:?} does not verify: {error}")]
    StoredChainInvalid {
        /// Device.
        device: String,
        /// First failure.
        error: Box<ChainError>,
    },
}

impl GateError {
    /// Stable machine-readable code (docs/api.md § Errors).
    pub fn code(&self) -> &'static str {
        match self {
            GateError::UnknownDevice(_) => "unknown_device",
            GateError::Malformed { code, .. } => code,
            GateError::Rejected(e) => e.code(),
            GateError::Equivocation { .. } => "equivocation",
            GateError::Checkpoint { code, .. }
            | GateError::Blob { code, .. }
            | GateError::Uplink { code, .. }
            | GateError::NotFound { code, .. } => code,
            GateError::Store(_) => "storage_unavailable",
            GateError::StoredChainInvalid { .. } => "stored_chain_invalid",
            GateError::StoredReceiptUnverifiable { .. } => "stored_receipt_unverifiable",
        }
    }

    /// HTTP status.
    pub fn status(&self) -> u16 {
        match self {
            GateError::UnknownDevice(_) | GateError::NotFound { .. } => 404,
            GateError::Malformed { .. } => 400,
            GateError::Rejected(_) => 422,
            GateError::Equivocation { .. } => 409,
            GateError::Checkpoint { code, .. }
                if *code == "records_missing" || *code == "equivocation" =>
            {
                409
            }
            GateError::Checkpoint { .. } => 422,
            GateError::Blob { code, .. }
                if *code == "blob_too_large" || *code == "body_too_large" =>
            {
                413
            }
            GateError::Blob { code, .. } if *code == "chunk_cut" => 400,
            GateError::Blob { code, .. } if *code == "blob_not_referenced" => 409,
            GateError::Blob { code, .. } if *code == "over_quota" => 429,
            GateError::Blob { .. } => 422,
            GateError::Uplink { code, .. } => match *code {
                "truncated" | "trailing_bytes" | "malformed" => 400,
                "unknown_device_tag" => 404,
                "equivocation" | "beacon_mismatch" => 409,
                _ => 422,
            },
            GateError::Store(_) => 503,
            GateError::StoredChainInvalid { .. } | GateError::StoredReceiptUnverifiable { .. } => {
                500
            }
        }
    }

    /// Position of the offending record in the batch, when there is one.
    pub fn index(&self) -> Option<usize> {
        match self {
            GateError::Malformed { index, .. } | GateError::Equivocation { index, .. } => {
                Some(*index)
            }
            GateError::Rejected(e) => Some(e.index),
            GateError::Uplink { index, .. } => *index,
            _ => None,
        }
    }

    /// Sequence of the offending record, when known.
    pub fn sequence(&self) -> Option<u64> {
        match self {
            GateError::Equivocation { sequence, .. } => Some(*sequence),
            GateError::Rejected(e) => e.sequence,
            GateError::Uplink { sequence, .. } => *sequence,
            _ => None,
        }
    }
}

/// What happened to one record of a batch.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct RecordResult {
    /// Sequence number.
    pub sequence: u64,
    /// Record hash, hex.
    pub record_hash: String,
    /// `stored` (written now) or `duplicate` (already stored, identical).
    pub status: &'static str,
}

/// The answer to a batch.
#[derive(Debug, Clone, Serialize)]
pub struct BatchOutcome {
    /// Per record, in batch order.
    pub results: Vec<RecordResult>,
    /// Records written now.
    pub stored: usize,
    /// Records that were already stored.
    pub duplicates: usize,
    /// The device head after the batch.
    pub head: Option<Head>,
}

/// A device's stored head.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Head {
    /// Sequence of the last stored record.
    pub sequence: u64,
    /// Its record hash, hex.
    pub record_hash: String,
    /// Number of stored records.
    pub records: u64,
}

type DeviceSlot = Arc<Mutex<Option<ChainVerifier>>>;

/// Per device, what batches held for an earlier one wait on: the next expected sequence as this
/// replica last saw it (a watch, moved whenever the device's state moves here) and how many
/// batches are held.
#[derive(Debug)]
struct DeviceProgress {
    next: tokio::sync::watch::Sender<u64>,
    held: std::sync::atomic::AtomicUsize,
}

/// A batch's place among its device's held batches; given back on drop.
struct Held(Arc<DeviceProgress>);

impl Drop for Held {
    fn drop(&mut self) {
        self.0
            .held
            .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
    }
}

/// Most batches of one device held at once (`limits.out_of_order_hold_ms`); a batch beyond
/// them is answered `sequence_gap` at once.
pub const MAX_HELD_BATCHES: usize = 16;

/// How often a held batch re-checks the store for the records it waits for (another replica
/// may store them: its batches do not wake this replica's held ones).
const HOLD_RECHECK: std::time::Duration = std::time::Duration::from_secs(1);

/// Longest wait for a device's state before a request is answered `503`.
const SLOT_WAIT: std::time::Duration = std::time::Duration::from_secs(20);

/// The gate. Cheap to share (`Arc`).
#[derive(Debug)]
pub struct Gate {
    pub(crate) store: Arc<dyn ObjectStore>,
    pub(crate) registry: Registry,
    pub(crate) cloud_key: SigningKey,
    pub(crate) cloud_name: String,
    pub(crate) cloud_previous_keys: Vec<ed25519_dalek::VerifyingKey>,
    pub(crate) outbox: Option<Arc<Outbox>>,
    pub(crate) metrics: Arc<Metrics>,
    pub(crate) max_blob_bytes: u64,
    /// Longest wait of a batch that starts beyond its device's next sequence (zero: none).
    out_of_order_hold: std::time::Duration,
    /// Per device, the state held batches wait on.
    progress: std::sync::Mutex<HashMap<String, Arc<DeviceProgress>>>,
    /// Beacon device tag → the registered devices that have it (computed once, at start).
    pub(crate) device_tags: HashMap<eds_proto::frames::DeviceTag, Vec<String>>,
    devices: std::sync::Mutex<HashMap<String, DeviceSlot>>,
    /// Per device, the newest side-effect marker this replica wrote or read (`next`).
    effects_done: std::sync::Mutex<HashMap<String, u64>>,
    /// Single flight (and spacing) of [`Gate::recover_all_effects`]: when it last finished.
    recover_all: Mutex<Option<std::time::Instant>>,
    /// Unauthenticated beacons stored per device per hour at most (`limits.beacons_per_device_per_hour`).
    pub(crate) beacon_quota: u32,
    /// Per device: the start of its current hour and the beacons stored in it (this replica).
    pub(crate) beacon_counts: std::sync::Mutex<HashMap<String, (std::time::Instant, u32)>>,
    /// Caps on pending chunk uploads (`limits.max_pending_uploads`, `…_bytes`).
    pub(crate) uploads: crate::blobs::PendingUploads,
}

/// Shortest spacing of two runs of [`Gate::recover_all_effects`] (it is reachable without
/// authentication, through a blob call for an unreferenced hash).
const RECOVER_ALL_SPACING: std::time::Duration = std::time::Duration::from_secs(2);

impl Gate {
    /// A gate over `store`.
    pub fn new(
        store: Arc<dyn ObjectStore>,
        registry: Registry,
        cloud_key: SigningKey,
        cloud_name: String,
        outbox: Option<Arc<Outbox>>,
        metrics: Arc<Metrics>,
    ) -> Self {
        let device_tags = crate::frames::device_tags(&registry);
        Gate {
            store,
            device_tags,
            registry,
            cloud_key,
            cloud_name,
            cloud_previous_keys: Vec::new(),
            outbox,
            metrics,
            max_blob_bytes: u64::MAX,
            out_of_order_hold: std::time::Duration::ZERO,
            progress: std::sync::Mutex::new(HashMap::new()),
            devices: std::sync::Mutex::new(HashMap::new()),
            effects_done: std::sync::Mutex::new(HashMap::new()),
            recover_all: Mutex::new(None),
            beacon_quota: u32::MAX,
            beacon_counts: std::sync::Mutex::new(HashMap::new()),
            uploads: crate::blobs::PendingUploads::new(usize::MAX, u64::MAX),
        }
    }

    /// Caps the chunk uploads pending on this replica ([`crate::blobs::PendingUploads`]).
    pub fn with_upload_caps(mut self, max_uploads: usize, max_bytes: u64) -> Self {
        self.uploads = crate::blobs::PendingUploads::new(max_uploads, max_bytes);
        self
    }

    /// Stores at most `n` beacons per device per hour that no stored record authenticates
    /// yet (beacons are unauthenticated writes: a stranger can forge them); the rest of an
    /// upload is answered `over_quota` and not stored.
    pub fn with_beacon_quota(mut self, n: u32) -> Self {
        self.beacon_quota = n;
        self
    }

    /// Also accepts countersignatures by these cloud keys on stored checkpoints (an earlier
    /// cloud key after a rotation, or another replica's).
    pub fn with_cloud_previous_keys(mut self, keys: Vec<ed25519_dalek::VerifyingKey>) -> Self {
        self.cloud_previous_keys = keys;
        self
    }

    /// Refuses blob uploads longer than `n` bytes (`blob_too_large`).
    pub fn with_max_blob_bytes(mut self, n: u64) -> Self {
        self.max_blob_bytes = n;
        self
    }

    /// Holds a batch whose first sequence is beyond its device's next one for at most `hold`,
    /// until the records before it are stored (by a batch in flight beside it), instead of
    /// refusing it at once with `sequence_gap` (`limits.out_of_order_hold_ms`; zero, the
    /// default of [`Gate::new`], refuses at once).
    pub fn with_out_of_order_hold(mut self, hold: std::time::Duration) -> Self {
        self.out_of_order_hold = hold;
        self
    }

    /// The store.
    pub fn store(&self) -> &Arc<dyn ObjectStore> {
        &self.store
    }

    pub(crate) fn slot(&self, device: &str) -> Result<DeviceSlot, GateError> {
        if !self.registry.contains(device) {
            return Err(GateError::UnknownDevice(device.to_owned()));
        }
        let mut map = self.devices.lock().expect("device map lock");
        Ok(map.entry(device.to_owned()).or_default().clone())
    }

    /// Rebuilds a device's verifier state from the stored records.
    async fn load(&self, device: &str) -> Result<ChainVerifier, GateError> {
        let trust = self
            .registry
            .replay_trust(device)
            .ok_or_else(|| GateError::UnknownDevice(device.to_owned()))?;
        let mut v = ChainVerifier::new(trust).without_blob_checks();
        self.catch_up(device, &mut v).await?;
        self.recover_effects(device).await?;
        for k in self.registry.revoked(device) {
            v.revoke_key(&k);
        }
        self.metrics.inc("eds_device_state_loads_total");
        self.publish(device, v.next_sequence());
        Ok(v)
    }

    /// Takes a device's state, waiting at most [`SLOT_WAIT`]: a request stuck on the store
    /// must not make every later request of the device hang (they get `503` and retry).
    async fn lock_slot<'s>(
        &self,
        device: &str,
        slot: &'s DeviceSlot,
    ) -> Result<tokio::sync::MutexGuard<'s, Option<ChainVerifier>>, GateError> {
        match tokio::time::timeout(SLOT_WAIT, slot.lock()).await {
            Ok(guard) => Ok(guard),
            Err(_) => {
                self.metrics.inc("eds_device_busy_total");
                tracing::warn!(%device, "device state busy for {SLOT_WAIT:?}: another request holds it");
                Err(GateError::Store(StoreError::Backend(format!(
                    "device {device:?} is busy with another request; retry"
                ))))
            }
        }
    }

    /// Appends to `v` the records stored after its head (by another replica), verifying them
    /// as on load. Returns how many were added.
    async fn catch_up(&self, device: &str, v: &mut ChainVerifier) -> Result<u64, GateError> {
        let invalid = |error: ChainError| GateError::StoredChainInvalid {
            device: device.to_owned(),
            error: Box::new(error),
        };
        let prefix = layout::records_prefix(device);
        let mut after = v
            .next_sequence()
            .checked_sub(1)
            .map(|last| layout::record(device, last));
        let mut added = 0;
        loop {
            let keys = self.store.list(&prefix, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            for key in &keys {
                let bytes =
                    self.store.get(key).await?.ok_or_else(|| {
                        StoreError::Backend(format!("{key} listed but not readable"))
                    })?;
                v.push(&bytes, &NoBlobs).map_err(invalid)?;
                added += 1;
            }
            after = Some(last);
        }
        v.flush().map_err(invalid)?;
        if added > 0 {
            self.metrics
                .add("eds_device_state_catch_up_records_total", added);
        }
        Ok(added)
    }

    /// Makes the slot's state current with the store: loads it, or catches it up. A failed
    /// catch-up leaves the slot empty (reloaded next time), never half-updated.
    async fn refresh(
        &self,
        device: &str,
        state: &mut Option<ChainVerifier>,
    ) -> Result<(), GateError> {
        match state.take() {
            None => *state = Some(self.load(device).await?),
            Some(mut v) => {
                if self.catch_up(device, &mut v).await? > 0 {
                    // Records another replica stored: it may have died before their side
                    // effects.
                    self.recover_effects(device).await?;
                    self.publish(device, v.next_sequence());
                }
                *state = Some(v);
            }
        }
        Ok(())
    }

    /// Runs `f` with the device's verifier state, current with the store.
    pub(crate) async fn with_state<T>(
        &self,
        device: &str,
        f: impl FnOnce(&ChainVerifier) -> T,
    ) -> Result<T, GateError> {
        let slot = self.slot(device)?;
        let mut guard = self.lock_slot(device, &slot).await?;
        self.refresh(device, &mut guard).await?;
        Ok(f(guard.as_ref().expect("loaded")))
    }

    /// The stored head of a device.
    pub async fn head(&self, device: &str) -> Result<Option<Head>, GateError> {
        self.with_state(device, head_of).await
    }

    /// Verifies and stores a batch (a record stream: docs/formats.md §3).
    ///
    /// A batch whose first record is beyond the device's next expected sequence (batches sent
    /// in flight side by side, the earlier one not stored yet) is held, without the device's
    /// state, until that state reaches it (a batch stored here wakes it; the store is
    /// re-checked every [`HOLD_RECHECK`] for records another replica stored), at most
    /// `out_of_order_hold` and at most [`MAX_HELD_BATCHES`] per device; then it is processed
    /// as any batch, which answers `sequence_gap` if it still starts beyond the head.
    pub async fn submit(&self, device: &str, body: &[u8]) -> Result<BatchOutcome, GateError> {
        self.wait_for_turn(device, body).await?;
        self.submit_in_turn(device, body).await
    }

    /// [`submit`](Self::submit) after [`wait_for_turn`](Self::wait_for_turn): verifies and
    /// stores the batch now (`sequence_gap` if it still starts beyond the head).
    pub async fn submit_in_turn(
        &self,
        device: &str,
        body: &[u8],
    ) -> Result<BatchOutcome, GateError> {
        let slot = self.slot(device)?;
        let mut guard = self.lock_slot(device, &slot).await?;
        if guard.is_none() {
            *guard = Some(self.load(device).await?);
        }
        self.submit_current(device, body, &mut guard).await
    }

    /// Waits while the batch starts beyond its device's next expected sequence (see
    /// [`submit`](Self::submit)): at most `out_of_order_hold`, without the device's state.
    /// The API runs this in the request itself, so a held batch whose client went away (a cut
    /// link) is dropped, not stored behind the back of a client that will send it again.
    pub async fn wait_for_turn(&self, device: &str, body: &[u8]) -> Result<(), GateError> {
        let slot = self.slot(device)?;
        let first = if self.out_of_order_hold.is_zero() {
            None
        } else {
            first_sequence(device, body)
        };
        let deadline = std::time::Instant::now() + self.out_of_order_hold;
        let mut held: Option<(Held, tokio::sync::watch::Receiver<u64>)> = None;
        loop {
            let mut guard = self.lock_slot(device, &slot).await?;
            if guard.is_none() {
                *guard = Some(self.load(device).await?);
            }
            if let Some(first) = first {
                let next_of =
                    |g: &Option<ChainVerifier>| g.as_ref().map_or(0, |v| v.next_sequence());
                if first > next_of(&guard)
                    && self
                        .store
                        .exists(&layout::record(device, next_of(&guard)))
                        .await?
                {
                    // Another replica stored the next records: catch up.
                    self.refresh(device, &mut guard).await?;
                }
                if first > next_of(&guard) {
                    if std::time::Instant::now() < deadline {
                        if held.is_none() {
                            held = self.hold(device);
                        }
                        if let Some((_, rx)) = held.as_mut() {
                            drop(guard);
                            let wait = deadline
                                .saturating_duration_since(std::time::Instant::now())
                                .min(HOLD_RECHECK);
                            // Woken early when this replica stores the records before it.
                            let _ = tokio::time::timeout(wait, rx.wait_for(|n| *n >= first)).await;
                            continue;
                        }
                    } else if held.is_some() {
                        self.metrics.inc("eds_batches_held_timeout_total");
                        tracing::info!(%device, first, next = next_of(&guard), "held batch timed out");
                    }
                }
            }
            return Ok(());
        }
    }

    /// Registers a held batch of `device`: `None` when [`MAX_HELD_BATCHES`] are held already.
    fn hold(&self, device: &str) -> Option<(Held, tokio::sync::watch::Receiver<u64>)> {
        use std::sync::atomic::Ordering;
        let p = self.progress(device);
        if p.held.fetch_add(1, Ordering::SeqCst) >= MAX_HELD_BATCHES {
            p.held.fetch_sub(1, Ordering::SeqCst);
            return None;
        }
        self.metrics.inc("eds_batches_held_total");
        let rx = p.next.subscribe();
        Some((Held(p), rx))
    }

    fn progress(&self, device: &str) -> Arc<DeviceProgress> {
        let mut map = self.progress.lock().expect("progress map lock");
        map.entry(device.to_owned())
            .or_insert_with(|| {
                Arc::new(DeviceProgress {
                    next: tokio::sync::watch::channel(0).0,
                    held: std::sync::atomic::AtomicUsize::new(0),
                })
            })
            .clone()
    }

    /// The device's state on this replica reached `next`: wakes the batches held for it.
    fn publish(&self, device: &str, next: u64) {
        let p = self.progress(device);
        p.next.send_if_modified(|n| {
            let moved = next > *n;
            *n = (*n).max(next);
            moved
        });
    }

    /// [`Gate::submit`] on the loaded state: verify and store, once more after catching up
    /// when the store holds the next record already.
    async fn submit_current(
        &self,
        device: &str,
        body: &[u8],
        guard: &mut Option<ChainVerifier>,
    ) -> Result<BatchOutcome, GateError> {
        let mut result = self.submit_locked(device, body, guard).await;
        if matches!(&result, Err(GateError::Rejected(e)) if e.code() == "sequence_gap") {
            // Another replica may have stored the next records in between (this replica's state
            // is stale): if the store holds the next expected record, catch up and retry once.
            let next = guard.as_ref().map_or(0, |v| v.next_sequence());
            if self.store.exists(&layout::record(device, next)).await? {
                self.refresh(device, guard).await?;
                result = self.submit_locked(device, body, guard).await;
            }
        }
        match &result {
            Ok(o) => {
                self.metrics
                    .add("eds_records_stored_total", o.stored as u64);
                self.metrics
                    .add("eds_records_duplicate_total", o.duplicates as u64);
                if let Some(v) = guard.as_ref() {
                    self.publish(device, v.next_sequence());
                }
            }
            Err(e) => self.metrics.inc(&format!(
                "eds_records_rejected_total{{code=\"{}\"}}",
                e.code()
            )),
        }
        result
    }

    async fn submit_locked(
        &self,
        device: &str,
        body: &[u8],
        state: &mut Option<ChainVerifier>,
    ) -> Result<BatchOutcome, GateError> {
        let current = state.as_ref().expect("loaded");
        let frames = parse_frames(body)?;
        // 1. Verify the whole batch on a copy of the state.
        let mut next = current.clone();
        let base = next.next_sequence() as usize;
        let mut pushed_at: Vec<usize> = Vec::new(); // batch index of each record pushed
        let to_batch = |e: ChainError, pushed_at: &[usize]| {
            let mut e = e;
            e.index = pushed_at
                .get(e.index - base)
                .copied()
                .unwrap_or(e.index - base);
            e
        };
        let mut plan: Vec<(u64, Hash, bool, Record)> = Vec::with_capacity(frames.len());
        for (index, bytes) in frames.iter().enumerate() {
            let (record, _) = match Record::decode(bytes) {
                Ok(r) => r,
                Err(e) => {
                    // A bad signature earlier in the batch is reported first.
                    next.flush()
                        .map_err(|e| GateError::Rejected(Box::new(to_batch(e, &pushed_at))))?;
                    return Err(GateError::Malformed {
                        code: e.code(),
                        index,
                        message: e.to_string(),
                    });
                }
            };
            let seq = record.body.sequence;
            if record.body.device_id.as_str() != device {
                return Err(GateError::Rejected(Box::new(ChainError {
                    index,
                    sequence: Some(seq),
                    failure: Failure::DeviceMismatch {
                        expected: device.to_owned(),
                        found: record.body.device_id.to_string(),
                    },
                })));
            }
            if let Some(b) = record
                .body
                .blobs
                .iter()
                .find(|b| b.length > self.max_blob_bytes)
            {
                // Refused before anything is stored: accepting the record would leave a blob
                // this server can never take. Raise `limits.max_blob_bytes` and re-send.
                return Err(GateError::Blob {
                    code: "blob_too_large",
                    message: format!(
                        "record #{index} (sequence {seq}) references blob {:?} of {} bytes, above this server's limit of {}",
                        b.name.as_str(),
                        b.length,
                        self.max_blob_bytes
                    ),
                });
            }
            let hash = record_hash(bytes);
            if seq < next.next_sequence() && next.record_hashes()[seq as usize] == hash {
                plan.push((seq, hash, false, record));
                continue;
            }
            pushed_at.push(index);
            match next.push(bytes, &NoBlobs) {
                Ok(()) => plan.push((seq, hash, true, record)),
                Err(e) if e.failure.code() == "equivocation" => {
                    let first = next.record_hashes()[seq as usize];
                    if seq >= current.next_sequence() {
                        // Both versions arrived in this batch and neither is stored: keep the
                        // first one as evidence too.
                        if let Some(b) = frames.iter().find(|b| record_hash(b) == first) {
                            let key = layout::equivocation(device, seq, &first);
                            self.store
                                .put_if_absent(
                                    &key,
                                    Bytes::copy_from_slice(b),
                                    ObjectClass::Evidence,
                                )
                                .await?;
                        }
                    }
                    return Err(self
                        .equivocation(device, index, seq, first, hash, bytes)
                        .await);
                }
                Err(e) => return Err(GateError::Rejected(Box::new(to_batch(e, &pushed_at)))),
            }
        }
        next.flush()
            .map_err(|e| GateError::Rejected(Box::new(to_batch(e, &pushed_at))))?;

        // 2. Write. Records first (create-if-absent), then their side effects.
        let mut results = Vec::with_capacity(plan.len());
        let (mut stored, mut duplicates) = (0, 0);
        for (index, ((seq, hash, new, record), bytes)) in plan.iter().zip(&frames).enumerate() {
            let mut status = "duplicate";
            if *new {
                let key = layout::record(device, *seq);
                match self
                    .store
                    .put_if_absent(&key, Bytes::copy_from_slice(bytes), ObjectClass::Evidence)
                    .await
                {
                    Ok(PutOutcome::Created) => status = "stored",
                    Ok(PutOutcome::Exists) => {
                        // Another replica (or an earlier, interrupted attempt of this request)
                        // stored this sequence first: the store decides. The same record keeps
                        // this state valid; another one is an equivocation.
                        let other = self.store.get(&key).await?.unwrap_or_default();
                        if record_hash(&other) != *hash {
                            *state = None;
                            let e = self
                                .equivocation(
                                    device,
                                    index,
                                    *seq,
                                    record_hash(&other),
                                    *hash,
                                    bytes,
                                )
                                .await;
                            return Err(e);
                        }
                    }
                    Err(e) => {
                        *state = None;
                        return Err(e.into());
                    }
                }
            }
            if let Err(e) = self.side_effects(device, record, hash).await {
                // The record may be stored without them: reload (and so recover) next time.
                *state = None;
                return Err(e);
            }
            if status == "stored" {
                stored += 1;
            } else {
                duplicates += 1;
            }
            results.push(RecordResult {
                sequence: *seq,
                record_hash: hex::encode(hash),
                status,
            });
        }
        let head = head_of(&next);
        // Every record below `next` has its side effects: those of this batch were just done,
        // those before it when the state was loaded or caught up (or by an earlier batch).
        if let Err(e) = self.advance_effects(device, next.next_sequence()).await {
            // Only the marker is missing: the next load re-checks a longer tail.
            tracing::warn!(%device, error = %e, "could not write the side-effect marker");
        }
        if state.is_some() {
            *state = Some(next);
        }
        Ok(BatchOutcome {
            results,
            stored,
            duplicates,
            head,
        })
    }

    /// Idempotent follow-ups of a stored record: blob references (which authorise uploads) and,
    /// for flags, the outbox entry. Re-run for duplicates so a crash between the record write
    /// and these never loses them.
    async fn side_effects(
        &self,
        device: &str,
        record: &Record,
        hash: &Hash,
    ) -> Result<(), GateError> {
        for b in &record.body.blobs {
            let reference = serde_json::json!({
                "device_id": device,
                "sequence": record.body.sequence,
                "name": b.name,
                "media_type": b.media_type,
                "length": b.length,
            });
            self.store
                .put_if_absent(
                    &layout::blobref(&b.blake3),
                    Bytes::from(reference.to_string()),
                    ObjectClass::Evidence,
                )
                .await?;
        }
        if record.body.kind == RecordKind::Flag {
            if let Some(outbox) = &self.outbox {
                outbox
                    .enqueue(&FlagEvent::from_record(record, hash))
                    .await?;
            }
        }
        Ok(())
    }

    /// Writes the marker "side effects done below `next`" unless this replica knows one at least
    /// as far, then deletes the marker it knew before (older ones left by a race are deleted by
    /// the next [`Gate::recover_effects`]).
    async fn advance_effects(&self, device: &str, next: u64) -> Result<(), GateError> {
        let known = self
            .effects_done
            .lock()
            .expect("effects map lock")
            .get(device)
            .copied();
        if known.is_some_and(|k| k >= next) || next == 0 {
            return Ok(());
        }
        self.store
            .put_if_absent(
                &layout::effects(device, next),
                Bytes::new(),
                ObjectClass::State,
            )
            .await?;
        self.effects_done
            .lock()
            .expect("effects map lock")
            .insert(device.to_owned(), next);
        if let Some(k) = known {
            self.store.delete_state(&layout::effects(device, k)).await?;
        }
        Ok(())
    }

    /// Re-establishes the side effects of the device's stored records at and after its newest
    /// side-effect marker (all of them when there is none), then moves the marker to the end.
    /// Returns how many records were re-checked. Idempotent; safe while another replica writes.
    pub(crate) async fn recover_effects(&self, device: &str) -> Result<u64, GateError> {
        let prefix = layout::effects_prefix(device);
        let mut markers: Vec<u64> = Vec::new();
        let mut after: Option<String> = None;
        loop {
            let keys = self.store.list(&prefix, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            markers.extend(keys.iter().filter_map(|k| layout::record_seq(k)));
            after = Some(last);
        }
        markers.sort_unstable();
        let done = markers.last().copied().unwrap_or(0);
        let records = layout::records_prefix(device);
        let mut after = done.checked_sub(1).map(|last| layout::record(device, last));
        let mut next = done;
        let mut checked = 0;
        loop {
            let keys = self.store.list(&records, after.as_deref(), 1000).await?;
            let Some(last) = keys.last().cloned() else {
                break;
            };
            for key in &keys {
                let Some(seq) = layout::record_seq(key) else {
                    continue;
                };
                let bytes =
                    self.store.get(key).await?.ok_or_else(|| {
                        StoreError::Backend(format!("{key} listed but not readable"))
                    })?;
                let (record, _) = Record::decode(&bytes).map_err(|e| {
                    StoreError::Backend(format!("stored record {key} does not decode: {e}"))
                })?;
                self.side_effects(device, &record, &record_hash(&bytes))
                    .await?;
                next = next.max(seq + 1);
                checked += 1;
            }
            after = Some(last);
        }
        if checked > 0 {
            self.metrics
                .add("eds_side_effects_rechecked_records_total", checked);
            tracing::info!(%device, from = done, to = next, "side effects re-established");
        }
        {
            let mut map = self.effects_done.lock().expect("effects map lock");
            let e = map.entry(device.to_owned()).or_insert(done);
            *e = (*e).max(done);
        }
        self.advance_effects(device, next).await?;
        let newest = self
            .effects_done
            .lock()
            .expect("effects map lock")
            .get(device)
            .copied()
            .unwrap_or(next);
        for m in markers.into_iter().filter(|m| *m < newest) {
            self.store.delete_state(&layout::effects(device, m)).await?;
        }
        Ok(checked)
    }

    /// [`Gate::recover_effects`] for every registered device: what a blob call for a hash no
    /// stored reference names runs before it answers `blob_not_referenced` (the reference may
    /// be derivable from a record stored by a replica that died before writing it). One run at
    /// a time, at most one every [`RECOVER_ALL_SPACING`]; callers that waited on a run share it.
    pub(crate) async fn recover_all_effects(&self) -> Result<(), GateError> {
        let asked = std::time::Instant::now();
        let mut last = self.recover_all.lock().await;
        if last.is_some_and(|t| t >= asked || t.elapsed() < RECOVER_ALL_SPACING) {
            return Ok(());
        }
        let devices: Vec<String> = self.registry.devices().map(str::to_owned).collect();
        for d in devices {
            self.recover_effects(&d).await?;
        }
        *last = Some(std::time::Instant::now());
        Ok(())
    }

    /// Keeps the refused record as evidence, raises the alert and builds the error.
    async fn equivocation(
        &self,
        device: &str,
        index: usize,
        sequence: u64,
        stored: Hash,
        received: Hash,
        bytes: &[u8],
    ) -> GateError {
        let key = layout::equivocation(device, sequence, &received);
        if let Err(e) = self
            .store
            .put_if_absent(&key, Bytes::copy_from_slice(bytes), ObjectClass::Evidence)
            .await
        {
            tracing::error!(%device, sequence, error = %e, "could not store equivocation evidence");
        }
        self.metrics.inc("eds_equivocations_total");
        tracing::error!(
            alert = "equivocation",
            %device,
            sequence,
            stored = %hex::encode(stored),
            received = %hex::encode(received),
            evidence = %key,
            "ALERT: device signed two different records for one sequence"
        );
        GateError::Equivocation {
            index,
            sequence,
            stored,
            received,
        }
    }
}

fn head_of(v: &ChainVerifier) -> Option<Head> {
    v.head_hash().map(|h| Head {
        sequence: v.next_sequence() - 1,
        record_hash: hex::encode(h),
        records: v.next_sequence(),
    })
}

/// The sequence of a batch's first record, when it decodes and names `device`.
fn first_sequence(device: &str, body: &[u8]) -> Option<u64> {
    let first = stream::frames(body).ok()?.next()?.ok()?;
    let (record, _) = Record::decode(first.bytes).ok()?;
    (record.body.device_id.as_str() == device).then_some(record.body.sequence)
}

fn parse_frames(body: &[u8]) -> Result<Vec<&[u8]>, GateError> {
    let malformed = |index: usize, e: eds_proto::DecodeError| GateError::Malformed {
        code: e.code(),
        index,
        message: e.to_string(),
    };
    let mut out = Vec::new();
    for f in stream::frames(body).map_err(|e| malformed(0, e))? {
        out.push(f.map_err(|e| malformed(out.len(), e))?.bytes);
    }
    if out.is_empty() {
        return Err(GateError::Rejected(Box::new(ChainError {
            index: 0,
            sequence: None,
            failure: Failure::Empty,
        })));
    }
    Ok(out)
}
