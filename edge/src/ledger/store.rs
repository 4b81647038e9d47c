//! The on-disk layout, loading the writer state on open, and the tail check that runs on every
//! open.
//!
//! A ledger directory holds sled's files (`conf`, `db`, `snap.*`, `blobs/`: see
//! [`super::durable`]) and `objects/`, the blob contents ([`super::blobs`]).
//!
//! sled trees:
//! - `records`: key = sequence number as 8 bytes big-endian, value = encoded record. The write
//!   of a record is the commit point of its append, and the ledger's head *is* the last key of
//!   this tree: there is no separate head entry to keep in step.
//! - `meta`: the keys below.
//! - `receipts`: the cloud's countersigned receipts, stored by `eds push` and `eds sync`.
//!
//! Meta keys. No append uses a transaction; each is ordinary writes, in this order, then one
//! flush: (`keys`,) records, `tip`. sled recovers a prefix of its log, so after a crash these
//! entries can only be *behind* or *ahead* in the ways handled here:
//! - `format`: [`FORMAT`].
//! - `keys`: every public key the ledger has used, in order of introduction (n × 32 bytes);
//!   the first is the genesis key. Written only by the first append and by a key rotation,
//!   *before* the record that needs it, so it can be one key ahead of the records (a crash
//!   before that record): on open, keys after the one in force are dropped.
//! - `tip`: the Merkle frontier over the first N records and the signed checkpoint of that
//!   tree (`u32 BE frontier length || frontier || checkpoint note text`). Written *after* the
//!   records of each append, in the same flush, without atomicity: it can lag the records
//!   (a stale checkpoint is still a valid signed statement about a prefix; the frontier is
//!   extended on open from the records after it, and the next append replaces both), but it
//!   is never ahead: a tip covering more records than the store holds means records were lost,
//!   and open fails naming the first missing sequence.
//!
//! The device id and the key in force are derived from the last record on open.

use std::path::Path;

use ed25519_dalek::VerifyingKey;
use eds_proto::checkpoint::Checkpoint;
use eds_proto::record::{
    DeviceId, Hash, KeyRotation, Record, RecordBody, RecordKind, GENESIS_PREV_HASH,
};
use eds_shared::bundle::device_origin;
use eds_shared::keys::key_id;
use eds_shared::merkle::{leaf_hash, Frontier};
use eds_shared::note_sig::{verify_checkpoint, NoteVerifier};
use eds_shared::sign::record_hash;

use super::blobs::BlobStore;
use super::{Head, LedgerError};

/// Value of the `format` meta key. Version 1 (blobs in a sled tree, head and checkpoint in one
/// transaction with the records) is not read by this build.
pub const FORMAT: &[u8] = b"edgesentry-ledger/2";

pub(crate) const META_FORMAT: &str = "format";
pub(crate) const META_KEYS: &str = "keys";
pub(crate) const META_TIP: &str = "tip";

/// The latest stored signed checkpoint, with what it commits to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct StoredCheckpoint {
    /// The signed note text.
    pub note: String,
    /// The tree size it commits to (at most the number of records).
    pub size: u64,
    /// The Merkle root it commits to.
    pub root: Hash,
}

/// The writer's view of the ledger, loaded on open and updated after each append.
#[derive(Debug, Clone, Default)]
pub(crate) struct State {
    pub head: Option<Head>,
    pub device_id: Option<DeviceId>,
    pub active_key: Option<VerifyingKey>,
    pub keys: Vec<VerifyingKey>,
    /// The Merkle frontier over all records.
    pub frontier: Frontier,
    pub checkpoint: Option<StoredCheckpoint>,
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

/// Encodes a list of public keys for the `keys` meta value.
pub(crate) fn encode_keys(keys: &[VerifyingKey]) -> Vec<u8> {
    keys.iter().flat_map(|k| k.to_bytes()).collect()
}

/// Encodes the `tip` meta value.
pub(crate) fn encode_tip(frontier: &Frontier, note: &str) -> Vec<u8> {
    let f = frontier.to_bytes();
    let mut out = Vec::with_capacity(4 + f.len() + note.len());
    out.extend_from_slice(&(f.len() as u32).to_be_bytes());
    out.extend_from_slice(&f);
    out.extend_from_slice(note.as_bytes());
    out
}

fn bad_meta(path: &Path, key: &'static str, reason: impl Into<String>) -> LedgerError {
    LedgerError::BadMeta {
        path: path.to_owned(),
        key,
        reason: reason.into(),
    }
}

fn decode_tip(path: &Path, v: &[u8]) -> Result<(Frontier, String), LedgerError> {
    let bad = |reason: String| bad_meta(path, META_TIP, reason);
    let (len, rest) = v
        .split_first_chunk::<4>()
        .ok_or_else(|| bad(format!("{} bytes, too short", v.len())))?;
    let len = u32::from_be_bytes(*len) as usize;
    if rest.len() < len {
        return Err(bad("frontier length exceeds the value".into()));
    }
    let (f, note) = rest.split_at(len);
    let frontier = Frontier::from_bytes(f).map_err(|e| bad(e.to_string()))?;
    let note =
        String::from_utf8(note.to_vec()).map_err(|_| bad("checkpoint is not UTF-8".into()))?;
    Ok((frontier, note))
}

fn decode_keys(path: &Path, v: &[u8]) -> Result<Vec<VerifyingKey>, LedgerError> {
    let chunks = v.chunks_exact(32);
    if !chunks.remainder().is_empty() {
        return Err(bad_meta(
            path,
            META_KEYS,
            format!("{} bytes, not a multiple of 32", v.len()),
        ));
    }
    chunks
        .map(|c| {
            let b: [u8; 32] = c.try_into().unwrap_or([0; 32]);
            VerifyingKey::from_bytes(&b)
                .map_err(|e| bad_meta(path, META_KEYS, format!("not an Ed25519 key: {e}")))
        })
        .collect()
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

/// Checks the `format` marker, writing it into an empty store. Returns whether it was written
/// (the caller then flushes).
pub(crate) fn init_format(path: &Path, meta: &sled::Tree) -> Result<bool, LedgerError> {
    let st = storage(path);
    match meta.get(META_FORMAT).map_err(&st)? {
        Some(v) if v.as_ref() == FORMAT => Ok(false),
        Some(v) => Err(bad_meta(
            path,
            META_FORMAT,
            format!(
                "{:?}, this build reads {:?}",
                String::from_utf8_lossy(&v),
                String::from_utf8_lossy(FORMAT)
            ),
        )),
        None if !meta.is_empty() => Err(bad_meta(
            path,
            META_FORMAT,
            "missing although other meta entries exist",
        )),
        None => {
            meta.insert(META_FORMAT, FORMAT).map_err(&st)?;
            Ok(true)
        }
    }
}

/// Loads the writer state and checks the tail (every open):
/// - the last record decodes, is stored under its own sequence number, is signed (validly) by a
///   key of the ledger, and chains to the record before it; record 0 exists;
/// - the blobs the last record names are present with their lengths;
/// - the stored checkpoint is never ahead of the records, verifies under a ledger key and
///   matches its stored frontier.
///
/// Any violation is [`LedgerError::Corrupt`] naming the sequence (a torn or altered tail is
/// detected, never repaired) or [`LedgerError::BadMeta`].
pub(crate) fn load_state(
    path: &Path,
    records: &sled::Tree,
    meta: &sled::Tree,
    blobs: &BlobStore,
) -> Result<State, LedgerError> {
    let st = storage(path);
    let corrupt = |sequence: u64, reason: String| LedgerError::Corrupt {
        path: path.to_owned(),
        sequence,
        reason,
    };
    let mut keys = match meta.get(META_KEYS).map_err(&st)? {
        Some(v) => decode_keys(path, &v)?,
        None => Vec::new(),
    };
    let tip = match meta.get(META_TIP).map_err(&st)? {
        Some(v) => Some(decode_tip(path, &v)?),
        None => None,
    };
    let Some((last_key, last_bytes)) = records.last().map_err(&st)? else {
        if let Some((f, _)) = &tip {
            return Err(corrupt(
                0,
                format!(
                    "the stored checkpoint covers {} records but the records tree is empty",
                    f.size()
                ),
            ));
        }
        // Keys written for a first record that never committed are forgotten.
        return Ok(State::default());
    };
    let s = parse_seq_key(path, &last_key)?;
    let (record, body_len) = Record::decode(&last_bytes).map_err(|e| {
        corrupt(
            s,
            format!("the last record (sequence {s}) does not decode: {e}"),
        )
    })?;
    if record.body.sequence != s {
        return Err(corrupt(
            s,
            format!(
                "the record stored under sequence {s} says sequence {}",
                record.body.sequence
            ),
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
                "the last record's prev_hash does not match record {}",
                s.wrapping_sub(1)
            ),
        ));
    }
    match records.first().map_err(&st)? {
        Some((k, _)) if parse_seq_key(path, &k)? == 0 => {}
        _ => return Err(corrupt(0, "record 0 is missing".into())),
    }
    let signer = keys
        .iter()
        .position(|k| key_id(k) == record.body.key_id)
        .ok_or_else(|| {
            corrupt(
                s,
                format!(
                    "the last record is signed by key id {}, which is not a key of this ledger",
                    hex::encode(record.body.key_id)
                ),
            )
        })?;
    let message = RecordBody::signing_message(&last_bytes[..body_len]);
    eds_shared::eddsa::CheckedKey::new(&keys[signer])
        .and_then(|k| eds_shared::eddsa::verify(&k, &message, &record.signature))
        .map_err(|_| {
            corrupt(
                s,
                "the last record's signature does not verify (torn or altered)".into(),
            )
        })?;
    let active = if record.body.kind == RecordKind::KeyRotation {
        let new = KeyRotation::decode(&record.body.payload)
            .ok()
            .and_then(|r| VerifyingKey::from_bytes(&r.new_public_key).ok())
            .ok_or_else(|| {
                corrupt(
                    s,
                    "the last record is a key rotation without a valid key".into(),
                )
            })?;
        if !keys.contains(&new) {
            keys.push(new);
        }
        new
    } else {
        keys[signer]
    };
    // Keys after the one in force were written for a rotation that never committed.
    if let Some(i) = keys.iter().position(|k| *k == active) {
        keys.truncate(i + 1);
    }
    for d in &record.body.blobs {
        let stored = blobs
            .stored_len(&d.blake3)
            .map_err(|source| LedgerError::Io {
                path: blobs.path(&d.blake3),
                source,
            })?;
        match stored {
            Some(n) if n == d.length => {}
            Some(n) => {
                return Err(corrupt(
                    s,
                    format!(
                        "blob {} ({}) of the last record is {n} bytes, the record says {}",
                        d.name,
                        hex::encode(d.blake3),
                        d.length
                    ),
                ))
            }
            None => {
                return Err(corrupt(
                    s,
                    format!(
                        "blob {} ({}) of the last record is missing",
                        d.name,
                        hex::encode(d.blake3)
                    ),
                ))
            }
        }
    }

    let len = s + 1;
    let origin = device_origin(record.body.device_id.as_str());
    let (mut frontier, checkpoint) = match tip {
        None => (Frontier::new(), None),
        Some((f, note)) => {
            if f.size() > len {
                return Err(corrupt(
                    len,
                    format!(
                        "the stored checkpoint covers {} records but the store ends at sequence \
                         {s}: records from sequence {len} on are missing",
                        f.size()
                    ),
                ));
            }
            let verifiers = keys
                .iter()
                .map(|k| NoteVerifier::new(origin.clone(), *k))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| bad_meta(path, META_TIP, e.to_string()))?;
            let cp: Checkpoint = verify_checkpoint(&note, &verifiers)
                .map_err(|e| bad_meta(path, META_TIP, format!("checkpoint: {e}")))?;
            if cp.origin() != origin || cp.size() != f.size() || *cp.root_hash() != f.root() {
                return Err(bad_meta(
                    path,
                    META_TIP,
                    "the checkpoint does not match the stored Merkle frontier",
                ));
            }
            let stored = StoredCheckpoint {
                note,
                size: cp.size(),
                root: *cp.root_hash(),
            };
            (f, Some(stored))
        }
    };
    // A lagging tip: fold in the records after it.
    for kv in records.range(seq_key(frontier.size())..) {
        let (k, v) = kv.map_err(&st)?;
        let seq = parse_seq_key(path, &k)?;
        if seq != frontier.size() {
            return Err(corrupt(
                frontier.size(),
                format!("record {} is missing", frontier.size()),
            ));
        }
        frontier
            .push(leaf_hash(&record_hash(&v)))
            .map_err(|e| corrupt(seq, e.to_string()))?;
    }
    Ok(State {
        head: Some(Head {
            sequence: s,
            hash: record_hash(&last_bytes),
            timestamp_ms: record.body.timestamp_ms,
        }),
        device_id: Some(record.body.device_id),
        active_key: Some(active),
        keys,
        frontier,
        checkpoint,
    })
}
