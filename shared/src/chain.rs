//! Chain verification: the one path by which records become trusted, used by `eds-verify`, by
//! `eds ledger verify` and (later) by the cloud ingest gate.
//!
//! Records are pushed in order. For each record the checks run in this order, and the first
//! failing one is reported (docs/formats.md §5 lists the codes):
//!
//! 1. decoding (`malformed`, `truncated`, `trailing_bytes`);
//! 2. device id equals the chain's (`device_mismatch`);
//! 3. sequence: genesis is 0 (`wrong_genesis`), then exactly +1 (`sequence_gap`); a sequence
//!    already seen with the same record is `sequence_regression`, with a different validly
//!    signed record `equivocation`;
//! 4. key: known and trusted (`unknown_key`), not revoked or retired by rotation
//!    (`revoked_key`);
//! 5. signature (`bad_signature`);
//! 6. genesis `prev_hash` is zero (`wrong_genesis`), later ones equal the previous record hash
//!    (`prev_hash_mismatch`);
//! 7. timestamp not below the previous one (`timestamp_regression`);
//! 8. every blob present (`blob_missing`) with its length (`blob_length_mismatch`) and BLAKE3
//!    (`blob_hash_mismatch`).
//!
//! Signatures follow the one rule of [`crate::eddsa`] (cofactored, canonical encodings, no
//! small-order `R` or key). They are checked in batches ([`eddsa::verify_batch`], which under
//! that rule accepts a batch exactly when each signature holds alone); when a batch fails, each of
//! its signatures is checked alone to find the first bad one, so the verdict and the report are
//! those of one-by-one verification, however the records are split into batches and however many
//! follow.

use ed25519_dalek::VerifyingKey;
use eds_proto::record::{Hash, KeyRotation, Record, RecordBody, RecordKind, GENESIS_PREV_HASH};
use eds_proto::{DecodeError, DeviceId, KeyId};

use crate::eddsa::{self, CheckedKey, Rejection};
use crate::keys::{key_id, KeyStatus, TrustedKeys};
use crate::sign::record_hash;

/// Signatures collected before a batch verification.
const BATCH: usize = 2048;
/// Below this many pending signatures a batch is verified on the calling thread only.
const PARALLEL_MIN: usize = 256;

/// Where blob contents are found (a bundle's `blobs/` folder, the ledger's blob tree, S3).
pub trait BlobSource {
    /// Length and actual BLAKE3 of the stored content addressed by `hash`, or `None` when absent.
    fn stat(&self, hash: &Hash) -> std::io::Result<Option<(u64, Hash)>>;
}

/// A source with no blobs at all (every referenced blob is missing).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoBlobs;

impl BlobSource for NoBlobs {
    fn stat(&self, _: &Hash) -> std::io::Result<Option<(u64, Hash)>> {
        Ok(None)
    }
}

/// Why a chain is invalid. [`Failure::code`] gives the stable reason code.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Failure {
    /// The record bytes do not decode.
    #[error("{0}")]
    Decode(DecodeError),
    /// The record belongs to another device's chain.
    #[error("record is for device {found:?}, chain is {expected:?}")]
    DeviceMismatch {
        /// Chain's device.
        expected: String,
        /// Record's device.
        found: String,
    },
    /// The chain does not start with a proper genesis record.
    #[error("wrong genesis: {0}")]
    WrongGenesis(String),
    /// A sequence number was skipped (a record is missing or the chain was reordered).
    #[error("sequence gap: expected {expected}, found {found}")]
    SequenceGap {
        /// Sequence expected.
        expected: u64,
        /// Sequence found.
        found: u64,
    },
    /// A sequence number went back: the same record replayed or duplicated.
    #[error(
        "sequence regression: expected {expected}, found {found} (a copy of an earlier record)"
    )]
    SequenceRegression {
        /// Sequence expected.
        expected: u64,
        /// Sequence found.
        found: u64,
    },
    /// Two different validly signed records carry one sequence number.
    #[error("equivocation: a second, different record for sequence {sequence} (first {}, second {})", hex::encode(.first), hex::encode(.second))]
    Equivocation {
        /// Sequence number.
        sequence: u64,
        /// Hash of the record seen first.
        first: Hash,
        /// Hash of the conflicting record.
        second: Hash,
    },
    /// The signing key is not trusted.
    #[error("unknown key {}", hex::encode(.0))]
    UnknownKey(KeyId),
    /// The signing key is revoked, or was retired by a key rotation.
    #[error("revoked key {}: {why}", hex::encode(.key_id))]
    RevokedKey {
        /// Key id.
        key_id: KeyId,
        /// Revoked in the trust set, or retired at which sequence.
        why: String,
    },
    /// The signature does not verify (formats.md §2 "Signature validity"); the rule it broke.
    #[error("bad signature: {0}")]
    BadSignature(Rejection),
    /// `prev_hash` is not the previous record's hash.
    #[error("prev_hash mismatch: expected {}, found {}", hex::encode(.expected), hex::encode(.found))]
    PrevHashMismatch {
        /// Hash of the previous record.
        expected: Hash,
        /// Hash in the record.
        found: Hash,
    },
    /// The timestamp is earlier than the previous record's.
    #[error("timestamp regression: {found} ms < previous {previous} ms")]
    TimestampRegression {
        /// Previous timestamp.
        previous: u64,
        /// This record's timestamp.
        found: u64,
    },
    /// A referenced blob is not present.
    #[error("blob {name:?} ({}) is missing", hex::encode(.hash))]
    BlobMissing {
        /// Blob name.
        name: String,
        /// Its BLAKE3.
        hash: Hash,
    },
    /// A blob has another length than its descriptor says.
    #[error("blob {name:?} is {found} bytes, the record says {expected}")]
    BlobLengthMismatch {
        /// Blob name.
        name: String,
        /// Length in the descriptor.
        expected: u64,
        /// Length found.
        found: u64,
    },
    /// A blob's content does not hash to its descriptor's BLAKE3.
    #[error("blob {name:?} content does not match its BLAKE3 {}", hex::encode(.expected))]
    BlobHashMismatch {
        /// Blob name.
        name: String,
        /// Hash in the descriptor.
        expected: Hash,
    },
    /// There are no records at all.
    #[error("the chain is empty")]
    Empty,
    /// Reading a blob failed (an environment problem, not evidence of tampering).
    #[error("cannot read blob: {0}")]
    Io(String),
}

impl Failure {
    /// Stable machine-readable reason code.
    pub fn code(&self) -> &'static str {
        match self {
            Failure::Decode(e) => e.code(),
            Failure::DeviceMismatch { .. } => "device_mismatch",
            Failure::WrongGenesis(_) => "wrong_genesis",
            Failure::SequenceGap { .. } => "sequence_gap",
            Failure::SequenceRegression { .. } => "sequence_regression",
            Failure::Equivocation { .. } => "equivocation",
            Failure::UnknownKey(_) => "unknown_key",
            Failure::RevokedKey { .. } => "revoked_key",
            Failure::BadSignature(_) => "bad_signature",
            Failure::PrevHashMismatch { .. } => "prev_hash_mismatch",
            Failure::TimestampRegression { .. } => "timestamp_regression",
            Failure::BlobMissing { .. } => "blob_missing",
            Failure::BlobLengthMismatch { .. } => "blob_length_mismatch",
            Failure::BlobHashMismatch { .. } => "blob_hash_mismatch",
            Failure::Empty => "empty_chain",
            Failure::Io(_) => "io_error",
        }
    }
}

/// Batch-verifies the signatures of `jobs` ([`eddsa::verify_batch`]); false as soon as one
/// fails its per-signature checks.
fn batch_ok(jobs: &[Pending]) -> bool {
    let prepared: Result<Vec<_>, _> = jobs
        .iter()
        .map(|p| eddsa::prepare(&p.key, &p.message, &p.signature))
        .collect();
    prepared.is_ok_and(|v| eddsa::verify_batch(&v))
}

/// The first failure of a chain: where and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("record #{index}{}: {failure}", .sequence.map(|s| format!(" (sequence {s})")).unwrap_or_default())]
pub struct ChainError {
    /// Zero-based position of the record in the input.
    pub index: usize,
    /// Its sequence number, when it could be decoded.
    pub sequence: Option<u64>,
    /// What is wrong.
    pub failure: Failure,
}

impl ChainError {
    /// Stable machine-readable reason code.
    pub fn code(&self) -> &'static str {
        self.failure.code()
    }
}

/// A chain that passed every check. Only [`ChainVerifier::finish`] makes one.
#[derive(Debug, Clone)]
pub struct VerifiedChain {
    device_id: DeviceId,
    hashes: Vec<Hash>,
    first_sequence: u64,
    last_timestamp_ms: u64,
    keys: Vec<VerifyingKey>,
    active_key: VerifyingKey,
    schedule: Vec<(u64, VerifyingKey)>,
}

impl VerifiedChain {
    /// Device that wrote the chain.
    pub fn device_id(&self) -> &DeviceId {
        &self.device_id
    }
    /// Number of records.
    pub fn len(&self) -> u64 {
        self.hashes.len() as u64
    }
    /// Always false: an empty chain does not verify.
    pub fn is_empty(&self) -> bool {
        self.hashes.is_empty()
    }
    /// Sequence of the first record.
    pub fn first_sequence(&self) -> u64 {
        self.first_sequence
    }
    /// Sequence of the last record.
    pub fn head_sequence(&self) -> u64 {
        self.first_sequence + self.len() - 1
    }
    /// Hash of the last record.
    pub fn head_hash(&self) -> Hash {
        *self.hashes.last().expect("non-empty")
    }
    /// Timestamp of the last record.
    pub fn last_timestamp_ms(&self) -> u64 {
        self.last_timestamp_ms
    }
    /// Record hashes in order (the Merkle leaves' data).
    pub fn record_hashes(&self) -> &[Hash] {
        &self.hashes
    }
    /// Every key that signed a record of the chain, in order of first use.
    pub fn signing_keys(&self) -> &[VerifyingKey] {
        &self.keys
    }
    /// The key allowed to sign the next record.
    pub fn active_key(&self) -> &VerifyingKey {
        &self.active_key
    }
    /// The keys that may sign a checkpoint of `size` records (formats.md §5): see
    /// [`ChainVerifier::checkpoint_signers`].
    pub fn checkpoint_signers(&self, size: u64) -> Vec<VerifyingKey> {
        checkpoint_signers(&self.schedule, size)
    }
}

/// The key in force for record `sequence` by the chain's key schedule (entries `(first
/// sequence, key)`), or the last key for a sequence beyond it.
fn key_in_force(schedule: &[(u64, VerifyingKey)], sequence: u64) -> Option<VerifyingKey> {
    schedule
        .iter()
        .rev()
        .find(|(from, _)| *from <= sequence)
        .map(|(_, k)| *k)
}

fn checkpoint_signers(schedule: &[(u64, VerifyingKey)], size: u64) -> Vec<VerifyingKey> {
    let mut keys = Vec::new();
    for seq in [size.saturating_sub(1), size] {
        if let Some(k) = key_in_force(schedule, seq) {
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
    }
    keys
}

/// A record that failed a check: its sequence, the failure and, for failures ordered after the
/// signature check, the record's own signature job (which must pass for the failure to count).
struct Rejected {
    sequence: Option<u64>,
    failure: Failure,
    own_signature: Option<Pending>,
}

impl Rejected {
    fn new(sequence: Option<u64>, failure: Failure, own_signature: Option<Pending>) -> Box<Self> {
        Box::new(Rejected {
            sequence,
            failure,
            own_signature,
        })
    }
}

#[derive(Clone)]
struct Pending {
    index: usize,
    sequence: u64,
    key: CheckedKey,
    message: Vec<u8>,
    signature: [u8; 64],
}

/// Verifies a chain record by record; see the module docs for the order of checks.
///
/// Cloning is cheap enough to verify a batch tentatively (the clone holds the record hashes).
#[derive(Clone)]
pub struct ChainVerifier {
    check_blobs: bool,
    threads: usize,
    trust: TrustedKeys,
    /// Keys retired by rotation: key id → sequence of the rotation record.
    retired: Vec<(KeyId, u64)>,
    used_keys: Vec<VerifyingKey>,
    /// Keys introduced by rotation records, in order.
    rotated_keys: Vec<VerifyingKey>,
    /// Keys that passed the key rules of [`crate::eddsa`] (vetted once each).
    checked_keys: Vec<CheckedKey>,
    /// The key schedule: (first sequence, key in force from it), one entry per key.
    schedule: Vec<(u64, VerifyingKey)>,
    active: Option<KeyId>,
    device: Option<DeviceId>,
    hashes: Vec<Hash>,
    next_index: usize,
    last_ts: u64,
    pending: Vec<Pending>,
    failed: Option<ChainError>,
}

impl std::fmt::Debug for ChainVerifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChainVerifier")
            .field("device", &self.device)
            .field("records", &self.hashes.len())
            .finish_non_exhaustive()
    }
}

impl ChainVerifier {
    /// A verifier for a chain that starts at genesis, trusting exactly `trust` (plus keys that
    /// rotation records signed by a trusted key introduce).
    pub fn new(trust: TrustedKeys) -> Self {
        ChainVerifier {
            check_blobs: true,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get().min(8)),
            trust,
            retired: Vec::new(),
            used_keys: Vec::new(),
            rotated_keys: Vec::new(),
            checked_keys: Vec::new(),
            schedule: Vec::new(),
            active: None,
            device: None,
            hashes: Vec::new(),
            next_index: 0,
            last_ts: 0,
            pending: Vec::with_capacity(BATCH),
            failed: None,
        }
    }

    /// Skips step 8 (blob presence, length and hash): for ingest, where records arrive before
    /// their blobs and each blob is checked against its descriptor when it is uploaded.
    pub fn without_blob_checks(mut self) -> Self {
        self.check_blobs = false;
        self
    }

    /// Marks a key revoked from now on: later records signed by it fail with `revoked_key`.
    /// (Ingest replays stored records under the keys valid when they were accepted, then applies
    /// the registry's revocations.)
    pub fn revoke_key(&mut self, key: &VerifyingKey) {
        self.trust.insert(*key, KeyStatus::Revoked);
    }

    /// Verifies signature batches on up to `n` threads (default: the available cores, at most
    /// 8). The verdict does not depend on it.
    pub fn with_threads(mut self, n: usize) -> Self {
        self.threads = n.max(1);
        self
    }

    /// Number of records accepted so far (the next expected sequence).
    pub fn next_sequence(&self) -> u64 {
        self.hashes.len() as u64
    }

    /// Record hashes accepted so far, in sequence order.
    pub fn record_hashes(&self) -> &[Hash] {
        &self.hashes
    }

    /// Every key that signed an accepted record, in order of first use.
    pub fn signing_keys(&self) -> &[VerifyingKey] {
        &self.used_keys
    }

    /// The keys that may sign a statement about this chain's record at `sequence` (a flag
    /// frame, say): the trusted set with its revocations, plus every key a rotation record
    /// accepted so far introduced, with the keys retired by a rotation below `sequence` marked
    /// revoked (a key retired at sequence `r` signed up to and including `r`).
    pub fn trusted_keys_at(&self, sequence: u64) -> TrustedKeys {
        let mut keys = self.trust.clone();
        for (id, at) in &self.retired {
            if sequence > *at {
                if let Some((key, _)) = keys.get(id) {
                    keys.insert(key, KeyStatus::Revoked);
                }
            }
        }
        keys
    }

    /// The keys that may sign a checkpoint of `size` records (formats.md §5): the key in force
    /// for its last record (`size − 1`) and the key in force after it (they differ when that
    /// record is a rotation; the ledger signs with the new key). A key retired earlier in the
    /// chain cannot vouch for a later tree. For a size beyond the records accepted so far, the
    /// current key.
    pub fn checkpoint_signers(&self, size: u64) -> Vec<VerifyingKey> {
        checkpoint_signers(&self.schedule, size)
    }

    /// Hash of the last accepted record.
    pub fn head_hash(&self) -> Option<Hash> {
        self.hashes.last().copied()
    }

    /// Verifies the signatures still pending in the current batch now. After `Ok`, every
    /// record pushed so far is fully verified.
    pub fn flush(&mut self) -> Result<(), ChainError> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        self.flush_signatures()
    }

    fn fail(&mut self, index: usize, sequence: Option<u64>, failure: Failure) -> ChainError {
        let e = ChainError {
            index,
            sequence,
            failure,
        };
        self.failed = Some(e.clone());
        e
    }

    /// Checks the next record. After the first error the verifier keeps returning it.
    pub fn push(&mut self, encoded: &[u8], blobs: &dyn BlobSource) -> Result<(), ChainError> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        let index = self.next_index;
        self.next_index += 1;
        match self.check(index, encoded, blobs) {
            Ok(()) => {
                if self.pending.len() >= BATCH {
                    self.flush_signatures()?;
                }
                Ok(())
            }
            Err(rejected) => {
                let Rejected {
                    sequence,
                    failure,
                    own_signature: own_sig,
                } = *rejected;
                // An earlier bad signature wins; so does this record's own bad signature when
                // the failure comes after the signature check.
                if let Some(p) = own_sig {
                    self.pending.push(p);
                }
                self.flush_signatures()?;
                Err(self.fail(index, sequence, failure))
            }
        }
    }

    /// Finishes: verifies outstanding signatures and returns the verified chain.
    pub fn finish(mut self) -> Result<VerifiedChain, ChainError> {
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        self.flush_signatures()?;
        let Some(device_id) = self.device.clone() else {
            return Err(self.fail(0, None, Failure::Empty));
        };
        let active = self.active.expect("set with device");
        let active_key = self
            .used_keys
            .iter()
            .chain(self.trust.iter().map(|(_, (k, _))| k))
            .find(|k| key_id(k) == active)
            .copied()
            .expect("active key is known");
        Ok(VerifiedChain {
            device_id,
            hashes: self.hashes,
            first_sequence: 0,
            last_timestamp_ms: self.last_ts,
            keys: self.used_keys,
            active_key,
            schedule: self.schedule,
        })
    }

    /// Verifies the pending signatures; on failure reports the first bad one.
    fn flush_signatures(&mut self) -> Result<(), ChainError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        let ok = if self.threads > 1 && pending.len() >= PARALLEL_MIN {
            let per = pending.len().div_ceil(self.threads);
            std::thread::scope(|scope| {
                let jobs: Vec<_> = pending
                    .chunks(per)
                    .map(|chunk| scope.spawn(move || batch_ok(chunk)))
                    .collect();
                jobs.into_iter().all(|j| j.join().unwrap_or(false))
            })
        } else {
            batch_ok(&pending)
        };
        if ok {
            self.pending = pending;
            self.pending.clear();
            return Ok(());
        }
        for p in &pending {
            if let Err(why) = eddsa::verify(&p.key, &p.message, &p.signature) {
                return Err(self.fail(p.index, Some(p.sequence), Failure::BadSignature(why)));
            }
        }
        Ok(())
    }

    /// All checks of one record except the deferred signature. On failure returns the
    /// sequence, the failure and (for failures ordered after the signature) the record's own
    /// signature job, which must be checked first.
    fn check(
        &mut self,
        index: usize,
        encoded: &[u8],
        blobs: &dyn BlobSource,
    ) -> Result<(), Box<Rejected>> {
        let (record, body_len) =
            Record::decode(encoded).map_err(|e| Rejected::new(None, Failure::Decode(e), None))?;
        let Record { body, signature } = record;
        let seq = body.sequence;
        let pre = |f: Failure| Rejected::new(Some(seq), f, None);

        if let Some(dev) = &self.device {
            if *dev != body.device_id {
                return Err(pre(Failure::DeviceMismatch {
                    expected: dev.to_string(),
                    found: body.device_id.to_string(),
                }));
            }
        }
        let expected = self.hashes.len() as u64;
        let hash = record_hash(encoded);
        let mut equivocation = None;
        if seq != expected {
            if self.hashes.is_empty() {
                return Err(pre(Failure::WrongGenesis(format!(
                    "first record has sequence {seq}, not 0"
                ))));
            }
            if seq > expected {
                return Err(pre(Failure::SequenceGap {
                    expected,
                    found: seq,
                }));
            }
            let first = self.hashes[seq as usize];
            if first == hash {
                return Err(pre(Failure::SequenceRegression {
                    expected,
                    found: seq,
                }));
            }
            equivocation = Some(Failure::Equivocation {
                sequence: seq,
                first,
                second: hash,
            });
        }

        let key = self.key_for(&body).map_err(pre)?;
        let checked = self
            .checked(&key)
            .map_err(|why| pre(Failure::BadSignature(why)))?;
        let rotated_in = if body.kind == RecordKind::KeyRotation {
            let rot = KeyRotation::decode(&body.payload).expect("checked by the decoder");
            let bad = |reason: String| {
                pre(Failure::Decode(DecodeError::Invalid {
                    offset: body_len - body.payload.len(),
                    field: "payload",
                    reason,
                }))
            };
            let key = crate::keys::public_key_from_bytes(&rot.new_public_key)
                .map_err(|e| bad(format!("key_rotation key is not usable: {e}")))?;
            let new_id = key_id(&key);
            if new_id == body.key_id {
                return Err(bad(
                    "key_rotation introduces the key already in force".into()
                ));
            }
            if self.retired.iter().any(|(k, _)| *k == new_id) {
                return Err(bad("key_rotation re-introduces a retired key".into()));
            }
            Some(key)
        } else {
            None
        };
        let job = Pending {
            index,
            sequence: seq,
            key: checked,
            message: RecordBody::signing_message(&encoded[..body_len]),
            signature,
        };
        let post = |f: Failure, job: Pending| Err(Rejected::new(Some(seq), f, Some(job)));
        if let Some(f) = equivocation {
            return post(f, job);
        }
        let prev = self.hashes.last().copied().unwrap_or(GENESIS_PREV_HASH);
        if body.prev_hash != prev {
            let f = if seq == 0 {
                Failure::WrongGenesis("prev_hash of sequence 0 is not 32 zero bytes".into())
            } else {
                Failure::PrevHashMismatch {
                    expected: prev,
                    found: body.prev_hash,
                }
            };
            return post(f, job);
        }
        if seq > 0 && body.timestamp_ms < self.last_ts {
            return post(
                Failure::TimestampRegression {
                    previous: self.last_ts,
                    found: body.timestamp_ms,
                },
                job,
            );
        }
        for b in body.blobs.iter().filter(|_| self.check_blobs) {
            let f = match blobs.stat(&b.blake3) {
                Err(e) => Some(Failure::Io(format!("{}: {e}", b.name))),
                Ok(None) => Some(Failure::BlobMissing {
                    name: b.name.clone(),
                    hash: b.blake3,
                }),
                Ok(Some((len, _))) if len != b.length => Some(Failure::BlobLengthMismatch {
                    name: b.name.clone(),
                    expected: b.length,
                    found: len,
                }),
                Ok(Some((_, actual))) if actual != b.blake3 => Some(Failure::BlobHashMismatch {
                    name: b.name.clone(),
                    expected: b.blake3,
                }),
                Ok(Some(_)) => None,
            };
            if let Some(f) = f {
                return post(f, job);
            }
        }

        // Accepted (pending its signature): advance the state.
        if self.device.is_none() {
            self.device = Some(body.device_id.clone());
        }
        if !self.used_keys.contains(&key) {
            self.used_keys.push(key);
        }
        if self.schedule.is_empty() {
            self.schedule.push((seq, key));
        }
        self.active = Some(body.key_id);
        if let Some(new_key) = rotated_in {
            let new_id = key_id(&new_key);
            self.trust.insert(new_key, KeyStatus::Active);
            self.rotated_keys.push(new_key);
            self.schedule.push((seq + 1, new_key));
            self.retired.push((body.key_id, seq));
            self.active = Some(new_id);
        }
        self.hashes.push(hash);
        self.last_ts = body.timestamp_ms;
        self.pending.push(job);
        Ok(())
    }

    /// `key`, vetted by the key rules (once per key and verifier).
    fn checked(&mut self, key: &VerifyingKey) -> Result<CheckedKey, Rejection> {
        if let Some(k) = self
            .checked_keys
            .iter()
            .find(|k| k.as_bytes() == key.as_bytes())
        {
            return Ok(*k);
        }
        let k = CheckedKey::new(key)?;
        self.checked_keys.push(k);
        Ok(k)
    }

    /// The trusted, unrevoked, unretired key of `body.key_id`.
    fn key_for(&self, body: &RecordBody) -> Result<VerifyingKey, Failure> {
        let id = body.key_id;
        let (key, status) = self.trust.get(&id).ok_or(Failure::UnknownKey(id))?;
        if status == KeyStatus::Revoked {
            return Err(Failure::RevokedKey {
                key_id: id,
                why: "revoked in the trusted-key set".into(),
            });
        }
        // A key retired by the rotation at sequence `at` signed up to and including `at`.
        if let Some((_, at)) = self
            .retired
            .iter()
            .find(|(k, at)| *k == id && body.sequence > *at)
        {
            return Err(Failure::RevokedKey {
                key_id: id,
                why: format!("retired by the key rotation at sequence {at}"),
            });
        }
        // After a rotation only the new key signs; before any record, any trusted key may.
        let is_next = body.sequence == self.hashes.len() as u64;
        if let (Some(active), true) = (self.active, is_next) {
            if active != id {
                return Err(Failure::UnknownKey(id));
            }
        }
        Ok(key)
    }
}
