//! Appending: signing records, the single sled transaction per append or batch, group commit,
//! and key rotation.
//!
//! Writers are serialized by the state mutex around read-head / sign / insert. Durability is a
//! separate step: after its transaction a caller waits until a flush that *started after its
//! transaction committed* has completed. The flush mutex guards the durable-record counter; the
//! caller that takes it first (the leader) reads how many records have been written, flushes once
//! and publishes that count, so every follower whose records were already written returns
//! without flushing again.

use std::collections::HashSet;
use std::convert::Infallible;
use std::sync::atomic::Ordering;
use std::time::{SystemTime, UNIX_EPOCH};

use ed25519_dalek::{SigningKey, VerifyingKey};
use eds_proto::checkpoint::Checkpoint;
use eds_proto::record::{
    BlobDescriptor, Hash, KeyRotation, RecordBody, RecordKind, GENESIS_PREV_HASH,
};
use eds_shared::bundle::device_origin;
use eds_shared::keys::key_id;
use eds_shared::sign::{blob_hash, sign_record};
use eds_shared::{merkle, note_sig};
use sled::transaction::TransactionError;
use sled::{IVec, Transactional};

use super::store::{self, encode_head, encode_keys};
use super::{Appended, Entry, Head, Ledger, LedgerError};

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl Ledger {
    /// Appends one record signed by `key` and returns once it is durable.
    ///
    /// Fails with nothing written when `key` is not the ledger's active key, the device id
    /// differs from the one bound by the first record, or the entry breaks a format rule.
    pub fn append(&self, key: &SigningKey, entry: Entry) -> Result<Appended, LedgerError> {
        let mut done = self.append_batch(key, vec![entry])?;
        done.pop().ok_or(LedgerError::Poisoned)
    }

    /// Appends several records in one transaction and one flush (group commit), in order.
    /// All or nothing: if any entry is refused, none is written.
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
        device_id: eds_proto::record::DeviceId,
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

    /// Signs and writes `entries` in one transaction. Returns the appended records and the
    /// record count that must become durable before they may be acknowledged.
    fn commit(
        &self,
        key: &SigningKey,
        entries: Vec<Entry>,
        rotation: Option<VerifyingKey>,
    ) -> Result<(Vec<Appended>, u64), LedgerError> {
        let mut st = self.lock_state()?;
        if entries.is_empty() {
            return Ok((Vec::new(), st.len()));
        }
        let vk = key.verifying_key();
        let kid = key_id(&vk);
        if let Some(active) = st.active_key {
            if active != vk {
                return Err(LedgerError::WrongKey {
                    expected: hex::encode(key_id(&active)),
                    given: hex::encode(kid),
                });
            }
        }
        if let Some(new) = rotation {
            if new.is_weak() {
                return Err(LedgerError::WeakKey {
                    key_id: hex::encode(key_id(&new)),
                });
            }
            if new == vk || st.keys.contains(&new) {
                return Err(LedgerError::KeyReused {
                    key_id: hex::encode(key_id(&new)),
                });
            }
        }
        let device = st
            .device_id
            .clone()
            .unwrap_or_else(|| entries[0].device_id.clone());
        let mut seq = st.next_sequence();
        let mut prev = st.head.map_or(GENESIS_PREV_HASH, |h| h.hash);
        let mut prev_ts = st.head.map_or(0, |h| h.timestamp_ms);
        let mut frontier = st.frontier.clone();
        let now = now_ms();
        let n = entries.len();
        let mut records: Vec<(u64, IVec)> = Vec::with_capacity(n);
        let mut done = Vec::with_capacity(n);
        let mut new_blobs: Vec<(Hash, IVec)> = Vec::new();
        let mut seen: HashSet<Hash> = HashSet::new();
        for (index, entry) in entries.into_iter().enumerate() {
            if entry.device_id != device {
                return Err(LedgerError::DeviceMismatch {
                    expected: device.to_string(),
                    given: entry.device_id.to_string(),
                });
            }
            if entry.kind == RecordKind::KeyRotation && rotation.is_none() {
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
                if seen.insert(blake3)
                    && !self.blobs.contains_key(blake3).map_err(self.storage())?
                {
                    new_blobs.push((blake3, IVec::from(content)));
                }
            }
            let timestamp_ms = match entry.timestamp_ms {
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
            let body = RecordBody {
                kind: entry.kind,
                device_id: device.clone(),
                key_id: kid,
                sequence: seq,
                timestamp_ms,
                prev_hash: prev,
                sensor_serial: entry.sensor_serial,
                reference_model: entry.reference_model,
                software_version: entry.software_version,
                blobs: descriptors,
                payload: entry.payload,
            };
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
        let cp =
            Checkpoint::new(origin.clone(), frontier.size(), frontier.root()).map_err(|e| {
                LedgerError::Checkpoint {
                    reason: e.to_string(),
                }
            })?;
        let note =
            note_sig::sign_checkpoint(&cp, &origin, key).map_err(|e| LedgerError::Checkpoint {
                reason: e.to_string(),
            })?;

        let mut keys = st.keys.clone();
        if keys.is_empty() {
            keys.push(vk);
        }
        let mut active = vk;
        if let Some(new) = rotation {
            keys.push(new);
            active = new;
        }
        let mut meta: Vec<(&'static str, IVec)> = vec![
            (store::META_HEAD, IVec::from(&encode_head(&head)[..])),
            (store::META_FRONTIER, IVec::from(frontier.to_bytes())),
            (store::META_CHECKPOINT, IVec::from(note.as_bytes())),
        ];
        if st.device_id.is_none() {
            meta.push((store::META_DEVICE, IVec::from(device.as_str())));
        }
        if keys.len() != st.keys.len() {
            meta.push((store::META_KEYS, IVec::from(encode_keys(&keys))));
        }
        if st.active_key != Some(active) {
            meta.push((store::META_ACTIVE_KEY, IVec::from(&active.to_bytes()[..])));
        }

        let result: Result<(), TransactionError<Infallible>> =
            (&self.records, &self.blobs, &self.meta).transaction(|(r, b, m)| {
                for (s, bytes) in &records {
                    r.insert(&store::seq_key(*s)[..], bytes.clone())?;
                }
                for (h, content) in &new_blobs {
                    b.insert(&h[..], content.clone())?;
                }
                for (k, v) in &meta {
                    m.insert(*k, v.clone())?;
                }
                Ok(())
            });
        match result {
            Ok(()) => {}
            Err(TransactionError::Storage(source)) => {
                return Err(LedgerError::Storage {
                    path: self.path.clone(),
                    source,
                })
            }
            Err(TransactionError::Abort(never)) => match never {},
        }

        st.head = Some(head);
        st.frontier = frontier;
        st.checkpoint = Some(note);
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
        let mut durable = self.durable.lock().map_err(|_| LedgerError::Poisoned)?;
        if *durable >= count {
            return Ok(());
        }
        let target = self.written.load(Ordering::Acquire);
        self.db.flush().map_err(self.storage())?;
        self.flushes.fetch_add(1, Ordering::Relaxed);
        *durable = (*durable).max(target);
        Ok(())
    }
}
