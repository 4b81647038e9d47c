//! The on-disk layout (sled trees and meta keys), loading the writer state on open, and the
//! tail-consistency check that runs on every open.
//!
//! Trees:
//! - `records`: key = sequence number as 8 bytes big-endian, value = encoded record.
//! - `blobs`: key = BLAKE3-256 of the content (32 bytes), value = the content.
//! - `meta`: the keys below.
//! - `receipts`: the cloud's receipts (reserved; empty for now).
//!
//! Meta keys (all written in the same transaction as the records they describe):
//! - `format`: [`FORMAT`].
//! - `head`: sequence (u64 BE) || record hash (32) || timestamp_ms (u64 BE) of the last record.
//! - `device_id`: the device id bound by the first record (ASCII).
//! - `active_key`: the Ed25519 public key that must sign the next record (32 bytes).
//! - `keys`: every public key the ledger has used, in order of introduction (n × 32 bytes);
//!   the first is the genesis key.
//! - `frontier`: the Merkle frontier (`eds_shared::merkle::Frontier::to_bytes`).
//! - `checkpoint`: the latest signed checkpoint note (UTF-8 text).

use std::path::Path;

use ed25519_dalek::VerifyingKey;
use eds_proto::record::{DeviceId, Hash, KeyRotation, Record, RecordKind, GENESIS_PREV_HASH};
use eds_shared::keys::key_id;
use eds_shared::merkle::Frontier;
use eds_shared::sign::record_hash;

use super::{Head, LedgerError};

/// Value of the `format` meta key.
pub const FORMAT: &[u8] = b"edgesentry-ledger/1";

pub(crate) const META_FORMAT: &str = "format";
pub(crate) const META_HEAD: &str = "head";
pub(crate) const META_DEVICE: &str = "device_id";
pub(crate) const META_ACTIVE_KEY: &str = "active_key";
pub(crate) const META_KEYS: &str = "keys";
pub(crate) const META_FRONTIER: &str = "frontier";
pub(crate) const META_CHECKPOINT: &str = "checkpoint";

/// The writer's view of the ledger, loaded on open and updated after each committed transaction.
#[derive(Debug, Clone)]
pub(crate) struct State {
    pub head: Option<Head>,
    pub device_id: Option<DeviceId>,
    pub active_key: Option<VerifyingKey>,
    pub keys: Vec<VerifyingKey>,
    pub frontier: Frontier,
    pub checkpoint: Option<String>,
}

impl State {
    /// Sequence number of the next record.
    pub fn next_sequence(&self) -> u64 {
        self.head.map_or(0, |h| h.sequence + 1)
    }

    /// Number of records.
    pub fn len(&self) -> u64 {
        self.next_sequence()
    }
}

/// Encodes the `head` meta value.
pub(crate) fn encode_head(h: &Head) -> [u8; 48] {
    let mut out = [0u8; 48];
    out[..8].copy_from_slice(&h.sequence.to_be_bytes());
    out[8..40].copy_from_slice(&h.hash);
    out[40..].copy_from_slice(&h.timestamp_ms.to_be_bytes());
    out
}

fn decode_head(path: &Path, v: &[u8]) -> Result<Head, LedgerError> {
    let v: &[u8; 48] = v.try_into().map_err(|_| LedgerError::BadMeta {
        path: path.to_owned(),
        key: META_HEAD,
        reason: format!("{} bytes, expected 48", v.len()),
    })?;
    let mut hash = [0u8; 32];
    hash.copy_from_slice(&v[8..40]);
    Ok(Head {
        sequence: u64::from_be_bytes(v[..8].try_into().unwrap_or_default()),
        hash,
        timestamp_ms: u64::from_be_bytes(v[40..].try_into().unwrap_or_default()),
    })
}

/// Encodes a list of public keys for the `keys` meta value.
pub(crate) fn encode_keys(keys: &[VerifyingKey]) -> Vec<u8> {
    keys.iter().flat_map(|k| k.to_bytes()).collect()
}

fn decode_key(path: &Path, key: &'static str, v: &[u8]) -> Result<VerifyingKey, LedgerError> {
    let bad = |reason: String| LedgerError::BadMeta {
        path: path.to_owned(),
        key,
        reason,
    };
    let bytes: [u8; 32] = v
        .try_into()
        .map_err(|_| bad(format!("{} bytes, expected 32", v.len())))?;
    VerifyingKey::from_bytes(&bytes).map_err(|e| bad(format!("not an Ed25519 key: {e}")))
}

/// Sequence number key of the `records` tree.
pub(crate) fn seq_key(sequence: u64) -> [u8; 8] {
    sequence.to_be_bytes()
}

/// Parses a `records` tree key.
pub(crate) fn parse_seq_key(path: &Path, k: &[u8]) -> Result<u64, LedgerError> {
    let b: [u8; 8] = k.try_into().map_err(|_| LedgerError::Corrupt {
        path: path.to_owned(),
        sequence: 0,
        reason: format!("records tree holds a {}-byte key, expected 8", k.len()),
    })?;
    Ok(u64::from_be_bytes(b))
}

fn storage(path: &Path) -> impl Fn(sled::Error) -> LedgerError + '_ {
    move |source| LedgerError::Storage {
        path: path.to_owned(),
        source,
    }
}

/// Reads the meta tree into a [`State`]. Checks the `format` marker (writing it into an empty
/// store).
pub(crate) fn load_state(path: &Path, meta: &sled::Tree) -> Result<State, LedgerError> {
    let st = storage(path);
    match meta.get(META_FORMAT).map_err(&st)? {
        Some(v) if v.as_ref() == FORMAT => {}
        Some(v) => {
            return Err(LedgerError::BadMeta {
                path: path.to_owned(),
                key: META_FORMAT,
                reason: format!(
                    "{:?}, this build reads {:?}",
                    String::from_utf8_lossy(&v),
                    String::from_utf8_lossy(FORMAT)
                ),
            })
        }
        None => {
            if !meta.is_empty() {
                return Err(LedgerError::BadMeta {
                    path: path.to_owned(),
                    key: META_FORMAT,
                    reason: "missing although other meta entries exist".into(),
                });
            }
            meta.insert(META_FORMAT, FORMAT).map_err(&st)?;
        }
    }
    let head = match meta.get(META_HEAD).map_err(&st)? {
        Some(v) => Some(decode_head(path, &v)?),
        None => None,
    };
    let device_id = match meta.get(META_DEVICE).map_err(&st)? {
        Some(v) => Some(
            std::str::from_utf8(&v)
                .ok()
                .and_then(|s| DeviceId::new(s).ok())
                .ok_or_else(|| LedgerError::BadMeta {
                    path: path.to_owned(),
                    key: META_DEVICE,
                    reason: "not a valid device id".into(),
                })?,
        ),
        None => None,
    };
    let active_key = match meta.get(META_ACTIVE_KEY).map_err(&st)? {
        Some(v) => Some(decode_key(path, META_ACTIVE_KEY, &v)?),
        None => None,
    };
    let mut keys = Vec::new();
    if let Some(v) = meta.get(META_KEYS).map_err(&st)? {
        if v.len() % 32 != 0 {
            return Err(LedgerError::BadMeta {
                path: path.to_owned(),
                key: META_KEYS,
                reason: format!("{} bytes, not a multiple of 32", v.len()),
            });
        }
        for chunk in v.chunks_exact(32) {
            keys.push(decode_key(path, META_KEYS, chunk)?);
        }
    }
    let frontier = match meta.get(META_FRONTIER).map_err(&st)? {
        Some(v) => Frontier::from_bytes(&v).map_err(|e| LedgerError::BadMeta {
            path: path.to_owned(),
            key: META_FRONTIER,
            reason: e.to_string(),
        })?,
        None => Frontier::new(),
    };
    let checkpoint = match meta.get(META_CHECKPOINT).map_err(&st)? {
        Some(v) => Some(
            String::from_utf8(v.to_vec()).map_err(|_| LedgerError::BadMeta {
                path: path.to_owned(),
                key: META_CHECKPOINT,
                reason: "not UTF-8".into(),
            })?,
        ),
        None => None,
    };
    Ok(State {
        head,
        device_id,
        active_key,
        keys,
        frontier,
        checkpoint,
    })
}

/// Checks that the stored tail is consistent with the meta data: the meta head is the last
/// record, that record decodes, has the head's hash, sequence and timestamp, and chains to the
/// record before it; the Merkle frontier covers exactly the records; device and active key
/// agree with the last record. Any mismatch is [`LedgerError::Corrupt`] naming the sequence.
pub(crate) fn check_tail(
    path: &Path,
    records: &sled::Tree,
    state: &State,
) -> Result<(), LedgerError> {
    let st = storage(path);
    let corrupt = |sequence: u64, reason: String| LedgerError::Corrupt {
        path: path.to_owned(),
        sequence,
        reason,
    };
    let last = records.last().map_err(&st)?;
    let (head, (last_key, last_bytes)) = match (state.head, last) {
        (None, None) => {
            if state.frontier.size() != 0 || state.device_id.is_some() || !state.keys.is_empty() {
                return Err(corrupt(
                    0,
                    "the store has no records but its meta data describes some".into(),
                ));
            }
            return Ok(());
        }
        (Some(h), None) => {
            return Err(corrupt(
                h.sequence,
                format!(
                    "meta head names sequence {} but the records tree is empty",
                    h.sequence
                ),
            ))
        }
        (None, Some((k, _))) => {
            let seq = parse_seq_key(path, &k)?;
            return Err(corrupt(
                seq,
                format!("the records tree ends at sequence {seq} but meta has no head"),
            ));
        }
        (Some(h), Some(kv)) => (h, kv),
    };
    let last_seq = parse_seq_key(path, &last_key)?;
    if last_seq != head.sequence {
        return Err(corrupt(
            last_seq.max(head.sequence),
            format!(
                "the records tree ends at sequence {last_seq} but the meta head is sequence {}",
                head.sequence
            ),
        ));
    }
    let s = head.sequence;
    let (record, _) = Record::decode(&last_bytes)
        .map_err(|e| corrupt(s, format!("the head record does not decode: {e}")))?;
    if record.body.sequence != s {
        return Err(corrupt(
            s,
            format!(
                "the record stored under sequence {s} says sequence {}",
                record.body.sequence
            ),
        ));
    }
    let hash = record_hash(&last_bytes);
    if hash != head.hash {
        return Err(corrupt(
            s,
            format!(
                "the head record's hash is {} but meta head records {}",
                hex::encode(hash),
                hex::encode(head.hash)
            ),
        ));
    }
    if record.body.timestamp_ms != head.timestamp_ms {
        return Err(corrupt(
            s,
            "the head record's timestamp differs from meta head".into(),
        ));
    }
    let expected_prev: Hash = if s == 0 {
        GENESIS_PREV_HASH
    } else {
        let prev = records
            .get(seq_key(s - 1))
            .map_err(&st)?
            .ok_or_else(|| corrupt(s - 1, format!("record {} is missing", s - 1)))?;
        record_hash(&prev)
    };
    if record.body.prev_hash != expected_prev {
        return Err(corrupt(
            s,
            format!(
                "the head record's prev_hash does not match record {}",
                s.wrapping_sub(1)
            ),
        ));
    }
    match records.first().map_err(&st)? {
        Some((k, _)) if parse_seq_key(path, &k)? == 0 => {}
        _ => return Err(corrupt(0, "record 0 is missing".into())),
    }
    if state.frontier.size() != s + 1 {
        return Err(corrupt(
            s,
            format!(
                "the Merkle frontier covers {} records, the store holds {}",
                state.frontier.size(),
                s + 1
            ),
        ));
    }
    if state.device_id.as_ref() != Some(&record.body.device_id) {
        return Err(corrupt(
            s,
            "meta device id differs from the head record's".into(),
        ));
    }
    let active = state
        .active_key
        .ok_or_else(|| corrupt(s, "meta has records but no active key".into()))?;
    let expected_active = if record.body.kind == RecordKind::KeyRotation {
        KeyRotation::decode(&record.body.payload)
            .ok()
            .map(|r| r.new_public_key)
    } else {
        state
            .keys
            .iter()
            .find(|k| key_id(k) == record.body.key_id)
            .map(|k| k.to_bytes())
    };
    if expected_active != Some(active.to_bytes()) {
        return Err(corrupt(
            s,
            "meta active key does not follow from the head record".into(),
        ));
    }
    if !state.keys.contains(&active) {
        return Err(corrupt(s, "meta active key is not in the key list".into()));
    }
    Ok(())
}
