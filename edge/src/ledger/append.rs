//! Appending: signing records, writing blobs then records, group commit, and key rotation.
//!
//! An append (one entry or a batch) runs in three steps:
//! 1. *Prepare*, without locks: sort and describe the blobs, check every field rule. Then a short
//!    look at the writer state (if no other append holds it) refuses a wrong key or device
//!    before anything is written.
//! 2. *Blobs*, on a helper thread: every blob is written to its content-addressed file and made
//!    durable ([`super::blobs`]). Concurrent appenders do this in parallel.
//! 3. *Records*, meanwhile, under the writer state lock: re-check against the current state,
//!    assign sequence numbers, sign the records and the checkpoint (CPU work that overlaps the
//!    blob syncs), wait for step 2 to succeed, then write the records (one sled insert each, no
//!    transaction) and the `tip` (Merkle frontier and the checkpoint; [`super::store`]).
//!
//! Durability is a separate step: after its records are written a caller waits until a flush
//! that *started after they were written* has completed. The flush mutex guards the
//! durable-record counter; the caller that takes it first (the leader) reads how many records
//! have been written, flushes sled, `fdatasync`s sled's files ([`super::durable`]) and publishes
//! that count, so every follower whose records were already written returns without flushing
//! again.
//!
//! A refused entry writes no record; it can leave blob files that no record names, which are
//! harmless.

use std::collections::HashSet;
use std::sync::atomic::Ordering;
use std::sync::{MutexGuard, TryLockError};
use std::time::{SystemTime, UNIX_EPOCH};

use ed25519_dalek::{SigningKey, VerifyingKey};
use eds_proto::checkpoint::Checkpoint;
use eds_proto::record::{
    BlobDescriptor, DeviceId, Hash, KeyId, KeyRotation, RecordBody, RecordKind, GENESIS_PREV_HASH,
};
use eds_shared::bundle::device_origin;
use eds_shared::keys::key_id;
use eds_shared::sign::{blob_hash, sign_record};
use eds_shared::{merkle, note_sig};
use sled::IVec;

use super::store::{self, encode_keys, encode_tip, StoredCheckpoint};
use super::{Appended, Entry, Head, Ledger, LedgerError};

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// An entry checked against the format rules, its body complete except for sequence number,
/// timestamp and previous hash.
struct Prepared {
    body: RecordBody,
    timestamp_ms: Option<u64>,
}

/// Distinct blob contents with their hashes.
type Contents = Vec<(Hash, Vec<u8>)>;

/// Checks `entries` against everything that does not depend on the ledger's state; returns the
/// record bodies and the distinct blob contents.
fn prepare(
    entries: Vec<Entry>,
    kid: KeyId,
    rotation: bool,
) -> Result<(Vec<Prepared>, Contents), LedgerError> {
    let mut prepared = Vec::with_capacity(entries.len());
    let mut contents = Vec::new();
    let mut seen: HashSet<Hash> = HashSet::new();
    for (index, entry) in entries.into_iter().enumerate() {
        if entry.kind == RecordKind::KeyRotation && !rotation {
            return Err(LedgerError::RotationViaAppend { index });
        }
        let mut blobs = entry.blobs;
        blobs.sort_by(|a, b| a.0.as_bytes().cmp(b.0.as_bytes()));
        if let Some(w) = blobs.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(LedgerError::DuplicateBlobName {
                index,
                name: w[0].0.clone(),
            });
        }
        let mut descriptors = Vec::with_capacity(blobs.len());
        for (name, media_type, content) in blobs {
            let blake3 = blob_hash(&content);
            descriptors.push(BlobDescriptor {
                name,
                media_type,
                length: content.len() as u64,
                blake3,
            });
            if seen.insert(blake3) {
                contents.push((blake3, content));
            }
        }
        let body = RecordBody {
            kind: entry.kind,
            device_id: entry.device_id,
            key_id: kid,
            sequence: 0,
            timestamp_ms: 0,
            prev_hash: GENESIS_PREV_HASH,
            sensor_serial: entry.sensor_serial,
            reference_model: entry.reference_model,
            software_version: entry.software_version,
            blobs: descriptors,
            payload: entry.payload,
        };
        body.validate()
            .map_err(|source| LedgerError::InvalidEntry { index, source })?;
        prepared.push(Prepared {
            body,
            timestamp_ms: entry.timestamp_ms,
        });
    }
    Ok((prepared, contents))
}

/// The checks against the writer state that do not depend on sequence or time: signing key,
/// rotation target, device id.
fn check_state(
    st: &store::State,
    vk: &VerifyingKey,
    rotation: Option<&VerifyingKey>,
    entries: &[Prepared],
) -> Result<(), LedgerError> {
    if let Some(active) = st.active_key {
        if active != *vk {
            return Err(LedgerError::WrongKey {
                expected: hex::encode(key_id(&active)),
                given: hex::encode(key_id(vk)),
            });
        }
    }
    if let Some(new) = rotation {
        if new.is_weak() {
            return Err(LedgerError::WeakKey {
                key_id: hex::encode(key_id(new)),
            });
        }
        if new == vk || st.keys.contains(new) {
            return Err(LedgerError::KeyReused {
                key_id: hex::encode(key_id(new)),
            });
        }
    }
    let device = device_of(st, entries);
    if let Some(p) = entries.iter().find(|p| p.body.device_id != *device) {
        return Err(LedgerError::DeviceMismatch {
            expected: device.to_string(),
            given: p.body.device_id.to_string(),
        });
    }
    Ok(())
}

/// The device bound by the ledger's first record, or (for an empty ledger) the first entry's.
fn device_of<'a>(st: &'a store::State, entries: &'a [Prepared]) -> &'a DeviceId {
    st.device_id
        .as_ref()
        .unwrap_or_else(|| &entries[0].body.device_id)
}

impl Ledger {
    /// Appends one record signed by `key` and returns once it is durable.
    ///
    /// Fails with no record written when `key` is not the ledger's active key, the device id
    /// differs from the one bound by the first record, or the entry breaks a format rule.
    pub fn append(&self, key: &SigningKey, entry: Entry) -> Result<Appended, LedgerError> {
        let mut done = self.append_batch(key, vec![entry])?;
        done.pop().ok_or(LedgerError::Poisoned)
    }

    /// Appends several records with one blob sync and one flush (group commit), in order. If
    /// any entry is refused, no record is written. (A crash during the call can leave a prefix
    /// of the batch, never acknowledged; each record of it is complete and chained.)
    pub fn append_batch(
        &self,
        key: &SigningKey,
        entries: Vec<Entry>,
    ) -> Result<Vec<Appended>, LedgerError> {
        let (done, count) = self.commit(key, entries, None)?;
        self.wait_durable(count)?;
        Ok(done)
    }

    /// Appends a [`RecordKind::KeyRotation`] record signed by `old` (the active key) that
    /// introduces `new`; from then on only `new` may append. `new` must never have been used by
    /// this ledger and must not be a weak (small-order) key.
    pub fn rotate_key(
        &self,
        old: &SigningKey,
        new: &VerifyingKey,
        device_id: DeviceId,
    ) -> Result<Appended, LedgerError> {
        let payload = KeyRotation {
            new_public_key: new.to_bytes(),
        }
        .encode();
        let entry = Entry::new(RecordKind::KeyRotation, device_id).with_payload(payload);
        let (mut done, count) = self.commit(old, vec![entry], Some(*new))?;
        self.wait_durable(count)?;
        done.pop().ok_or(LedgerError::Poisoned)
    }

    /// How many flushes this handle has issued (group commit makes this smaller than the number
    /// of appends when callers run concurrently).
    pub fn flush_count(&self) -> u64 {
        self.flushes.load(Ordering::Relaxed)
    }

    /// Prepares `entries`, makes their blobs durable, signs and writes the records and the tip.
    /// Returns the appended records and the record count that must become durable before they
    /// may be acknowledged.
    fn commit(
        &self,
        key: &SigningKey,
        entries: Vec<Entry>,
        rotation: Option<VerifyingKey>,
    ) -> Result<(Vec<Appended>, u64), LedgerError> {
        if entries.is_empty() {
            return Ok((Vec::new(), self.lock_state()?.len()));
        }
        if self.reserve_released {
            return Err(LedgerError::DiskFull {
                path: self.path.clone(),
            });
        }
        let vk = key.verifying_key();
        let kid = key_id(&vk);
        let (prepared, contents) = prepare(entries, kid, rotation.is_some())?;
        // Refuse early what the state already refuses, unless another append holds the state
        // (waiting would serialize our blob syncs behind its own; the check is repeated under
        // the lock anyway).
        match self.state.try_lock() {
            _ if self.failed.load(Ordering::Acquire) => return Err(LedgerError::Poisoned),
            Ok(st) => check_state(&st, &vk, rotation.as_ref(), &prepared)?,
            Err(TryLockError::WouldBlock) => {}
            Err(TryLockError::Poisoned(_)) => return Err(LedgerError::Poisoned),
        }
        std::thread::scope(|scope| {
            // The blobs become durable while the records are signed; the records are written
            // only once that has succeeded.
            let blobs = (!contents.is_empty()).then(|| scope.spawn(|| self.blobs.put(&contents)));
            let blobs_durable = move || match blobs {
                Some(h) => h.join().unwrap_or(Err(LedgerError::Poisoned)),
                None => Ok(()),
            };
            self.sign_and_write(key, prepared, rotation, blobs_durable)
        })
    }

    /// Under the writer state lock: checks `prepared` against the current state, signs the
    /// records and the checkpoint, waits for `blobs_durable`, then writes keys, records and tip.
    fn sign_and_write(
        &self,
        key: &SigningKey,
        prepared: Vec<Prepared>,
        rotation: Option<VerifyingKey>,
        blobs_durable: impl FnOnce() -> Result<(), LedgerError>,
    ) -> Result<(Vec<Appended>, u64), LedgerError> {
        let vk = key.verifying_key();
        let mut st = self.lock_state()?;
        // The state may have moved on since the first check.
        check_state(&st, &vk, rotation.as_ref(), &prepared)?;
        let device = device_of(&st, &prepared).clone();
        let mut seq = st.next_sequence();
        let mut prev = st.head.map_or(GENESIS_PREV_HASH, |h| h.hash);
        let mut prev_ts = st.head.map_or(0, |h| h.timestamp_ms);
        let mut frontier = st.frontier.clone();
        let now = now_ms();
        let n = prepared.len();
        let mut records: Vec<(u64, IVec)> = Vec::with_capacity(n);
        let mut done = Vec::with_capacity(n);
        for (index, p) in prepared.into_iter().enumerate() {
            let timestamp_ms = match p.timestamp_ms {
                Some(t) if t < prev_ts => {
                    return Err(LedgerError::TimestampRegression {
                        index,
                        given: t,
                        previous: prev_ts,
                    })
                }
                Some(t) => t,
                None => now.max(prev_ts),
            };
            let mut body = p.body;
            body.sequence = seq;
            body.timestamp_ms = timestamp_ms;
            body.prev_hash = prev;
            let signed = sign_record(body, key)
                .map_err(|source| LedgerError::InvalidEntry { index, source })?;
            frontier
                .push(merkle::leaf_hash(&signed.hash))
                .map_err(|e| LedgerError::Checkpoint {
                    reason: e.to_string(),
                })?;
            done.push(Appended {
                sequence: seq,
                hash: signed.hash,
            });
            records.push((seq, IVec::from(signed.bytes)));
            prev = signed.hash;
            prev_ts = timestamp_ms;
            seq += 1;
        }
        let head = Head {
            sequence: seq - 1,
            hash: prev,
            timestamp_ms: prev_ts,
        };
        let origin = device_origin(device.as_str());
        let checkpoint_error = |e: &dyn std::fmt::Display| LedgerError::Checkpoint {
            reason: e.to_string(),
        };
        let cp = Checkpoint::new(origin.clone(), frontier.size(), frontier.root())
            .map_err(|e| checkpoint_error(&e))?;
        let note =
            note_sig::sign_checkpoint(&cp, &origin, key).map_err(|e| checkpoint_error(&e))?;

        let mut keys = st.keys.clone();
        if keys.is_empty() {
            keys.push(vk);
        }
        let mut active = vk;
        if let Some(new) = rotation {
            keys.push(new);
            active = new;
        }

        blobs_durable()?;
        // Order matters (store.rs): keys before the records that need them, the tip after.
        let write = || -> sled::Result<()> {
            if keys.len() != st.keys.len() {
                self.meta.insert(store::META_KEYS, encode_keys(&keys))?;
            }
            for (s, bytes) in records {
                self.records.insert(store::seq_key(s), bytes)?;
            }
            self.meta
                .insert(store::META_TIP, encode_tip(&frontier, &note))?;
            Ok(())
        };
        if let Err(source) = write() {
            // Some records may be in sled already: refuse further use of this handle (reopening
            // loads the state from the store again).
            self.failed.store(true, Ordering::Release);
            return Err(LedgerError::Storage {
                path: self.path.clone(),
                source,
            });
        }

        st.checkpoint = Some(StoredCheckpoint {
            note,
            size: frontier.size(),
            root: frontier.root(),
        });
        st.head = Some(head);
        st.frontier = frontier;
        st.device_id = Some(device);
        st.keys = keys;
        st.active_key = Some(active);
        let count = st.len();
        self.written.store(count, Ordering::Release);
        Ok((done, count))
    }

    /// Returns once the first `count` records are durable, flushing unless a flush that started
    /// after they were written has already completed.
    fn wait_durable(&self, count: u64) -> Result<(), LedgerError> {
        let durable = self.durable.lock().map_err(|_| LedgerError::Poisoned)?;
        if *durable >= count {
            return Ok(());
        }
        self.flush_locked(durable)
    }

    /// Makes everything written to the store so far durable: sled's flush, then an `fdatasync`
    /// of sled's files ([`super::durable`]). Appends do this themselves; this is for other
    /// writes, such as receipts stored in [`Ledger::receipts`] (a `Tree::flush` alone reaches
    /// the disk's cache, not its platter).
    pub fn sync(&self) -> Result<(), LedgerError> {
        let durable = self.durable.lock().map_err(|_| LedgerError::Poisoned)?;
        self.flush_locked(durable)
    }

    /// Flushes and syncs, holding the flush lock; publishes the records written before it.
    fn flush_locked(&self, mut durable: MutexGuard<'_, u64>) -> Result<(), LedgerError> {
        let target = self.written.load(Ordering::Acquire);
        self.db.flush().map_err(self.storage())?;
        self.files.sync()?;
        self.flushes.fetch_add(1, Ordering::Relaxed);
        *durable = (*durable).max(target);
        self.durable_len.store(*durable, Ordering::Release);
        Ok(())
    }
}
