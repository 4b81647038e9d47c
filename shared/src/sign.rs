//! Signing records; record and blob hashes.

use ed25519_dalek::{Signer, SigningKey};
use eds_proto::record::{Hash, InvalidField, Record, RecordBody};

/// BLAKE3-256 of the whole encoded record (`body || signature`): what `prev_hash` and the Merkle
/// leaves commit to.
pub fn record_hash(encoded_record: &[u8]) -> Hash {
    *blake3::hash(encoded_record).as_bytes()
}

/// BLAKE3-256 of a blob's content.
pub fn blob_hash(content: &[u8]) -> Hash {
    *blake3::hash(content).as_bytes()
}

/// A record together with its encoding and hash.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SignedRecord {
    /// The decoded record.
    pub record: Record,
    /// Its canonical encoding.
    pub bytes: Vec<u8>,
    /// [`record_hash`] of `bytes`.
    pub hash: Hash,
}

/// Signs `body` with `key`. The caller sets `body.key_id` to the key's id
/// ([`crate::keys::key_id`]); this function checks it.
pub fn sign_record(body: RecordBody, key: &SigningKey) -> Result<SignedRecord, InvalidField> {
    if body.key_id != crate::keys::key_id(&key.verifying_key()) {
        return Err(InvalidField {
            field: "key_id",
            reason: "does not match the signing key".into(),
        });
    }
    let mut bytes = body.encode()?;
    let signature = key.sign(&RecordBody::signing_message(&bytes)).to_bytes();
    bytes.extend_from_slice(&signature);
    let hash = record_hash(&bytes);
    Ok(SignedRecord {
        record: Record { body, signature },
        bytes,
        hash,
    })
}
