//! The object key layout, shared by every store backend (docs/api.md § Storage layout).
//!
//! ```text
//! records/{device}/{seq:020}                   evidence  one encoded record
//! equivocations/{device}/{seq:020}/{hash}      evidence  a second, different record for a stored sequence
//! blobs/{blake3}                               evidence  blob content
//! blobrefs/{blake3}                            evidence  JSON {device, sequence, name, length}: the record that first referenced it
//! checkpoints/{device}/{size:020}              evidence  device checkpoint countersigned by the cloud
//! uploads/{blake3}/{offset:020}-{len:020}-{chunk blake3}  state  a received chunk of a blob upload
//! outbox/{record_hash}                         state     a flag waiting to be published
//! delivered/{sink}/{record_hash}               state     marker: the flag reached that sink
//! flagframes/{device}/{seq:020}/{record_hash}  evidence  a verified flag frame (VDES), as received
//! beacons/{device}/{seq:020}                   state     an AIS beacon (26 bytes, unauthenticated)
//! effects/{device}/{next:020}                  state     marker: side effects of records 0..next are done
//! leases/{record_hash}/{generation:020}        state     JSON {owner, expires_ms}: a replica publishes that outbox entry
//! ```
//!
//! Sequence numbers and sizes are zero-padded to 20 digits so that lexicographic order is
//! numeric order. Hashes are lower-case hex.

/// Key of a stored record.
pub fn record(device: &str, seq: u64) -> String {
    format!("records/{device}/{seq:020}")
}

/// Prefix of a device's records.
pub fn records_prefix(device: &str) -> String {
    format!("records/{device}/")
}

/// Parses the sequence out of a record key.
pub fn record_seq(key: &str) -> Option<u64> {
    key.rsplit('/').next()?.parse().ok()
}

/// Key of an equivocating record kept as evidence.
pub fn equivocation(device: &str, seq: u64, hash: &[u8; 32]) -> String {
    format!("equivocations/{device}/{seq:020}/{}", hex::encode(hash))
}

/// A device-signed checkpoint whose root contradicts the stored chain (evidence), by its tree
/// size and the BLAKE3 of the signed note.
pub fn checkpoint_equivocation(device: &str, size: u64, note_hash: &[u8; 32]) -> String {
    format!(
        "equivocations/{device}/checkpoints/{size:020}-{}",
        hex::encode(note_hash)
    )
}

/// Key of a blob's content.
pub fn blob(hash: &[u8; 32]) -> String {
    format!("blobs/{}", hex::encode(hash))
}

/// Key of the reference that authorises a blob upload.
pub fn blobref(hash: &[u8; 32]) -> String {
    format!("blobrefs/{}", hex::encode(hash))
}

/// Key of a countersigned checkpoint.
pub fn checkpoint(device: &str, size: u64) -> String {
    format!("checkpoints/{device}/{size:020}")
}

/// Prefix of a device's checkpoints.
pub fn checkpoints_prefix(device: &str) -> String {
    format!("checkpoints/{device}/")
}

/// Key of an uploaded chunk of `len` bytes at `offset` whose content has the BLAKE3
/// `chunk_hash`: two different chunks for one range are two objects.
pub fn upload_chunk(hash: &[u8; 32], offset: u64, len: u64, chunk_hash: &[u8; 32]) -> String {
    format!(
        "uploads/{}/{offset:020}-{len:020}-{}",
        hex::encode(hash),
        hex::encode(chunk_hash)
    )
}

/// Parses `(offset, len, chunk BLAKE3)` out of an upload chunk key (the hash is `None` in a
/// key of the earlier `{offset}-{len}` form).
pub fn upload_chunk_range(key: &str) -> Option<(u64, u64, Option<[u8; 32]>)> {
    let mut parts = key.rsplit('/').next()?.split('-');
    let o = parts.next()?.parse().ok()?;
    let l = parts.next()?.parse().ok()?;
    let h = match parts.next() {
        None => None,
        Some(hex) => {
            let mut h = [0u8; 32];
            hex::decode_to_slice(hex, &mut h).ok()?;
            Some(h)
        }
    };
    if parts.next().is_some() {
        return None;
    }
    Some((o, l, h))
}

/// Prefix of a blob's uploaded chunks.
pub fn upload_prefix(hash: &[u8; 32]) -> String {
    format!("uploads/{}/", hex::encode(hash))
}

/// Key of a pending flag.
pub fn outbox(record_hash: &[u8; 32]) -> String {
    format!("outbox/{}", hex::encode(record_hash))
}

/// Prefix of all pending flags.
pub const OUTBOX_PREFIX: &str = "outbox/";

/// Key of a delivery marker.
pub fn delivered(sink: &str, record_hash: &[u8; 32]) -> String {
    format!("delivered/{sink}/{}", hex::encode(record_hash))
}

/// Key of the marker "the side effects (blob references, outbox entry) of every record below
/// `next` are done".
pub fn effects(device: &str, next: u64) -> String {
    format!("effects/{device}/{next:020}")
}

/// Prefix of a device's side-effect markers.
pub fn effects_prefix(device: &str) -> String {
    format!("effects/{device}/")
}

/// Key of generation `generation` of the publishing lease of an outbox entry.
pub fn lease(record_hash: &[u8; 32], generation: u64) -> String {
    format!("leases/{}/{generation:020}", hex::encode(record_hash))
}

/// Prefix of the leases of an outbox entry.
pub fn lease_prefix(record_hash: &[u8; 32]) -> String {
    format!("leases/{}/", hex::encode(record_hash))
}

/// Key of a verified flag frame kept as evidence.
pub fn flag_frame(device: &str, seq: u64, record_hash: &[u8; 32]) -> String {
    format!("flagframes/{device}/{seq:020}/{}", hex::encode(record_hash))
}

/// Key of a received beacon naming the record `seq`.
pub fn beacon(device: &str, seq: u64) -> String {
    format!("beacons/{device}/{seq:020}")
}

/// Prefix of a device's beacons.
pub fn beacons_prefix(device: &str) -> String {
    format!("beacons/{device}/")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_keys_sort_numerically_and_parse_back() {
        let a = record("d", 9);
        let b = record("d", 10);
        assert!(a < b);
        assert_eq!(record_seq(&b), Some(10));
        crate::store::validate_key(&a).unwrap();
        crate::store::validate_key(&equivocation("d", 1, &[0xab; 32])).unwrap();
        crate::store::validate_key(&flag_frame("d", 1, &[0xab; 32])).unwrap();
        let b = beacon("d", 7);
        crate::store::validate_key(&b).unwrap();
        assert!(b.starts_with(&beacons_prefix("d")));
        assert_eq!(record_seq(&b), Some(7));
        assert!(!crate::store::is_evidence_key(&b));
        assert!(crate::store::is_evidence_key(&flag_frame("d", 1, &[0; 32])));
        let e = effects("d", 12);
        crate::store::validate_key(&e).unwrap();
        assert!(e.starts_with(&effects_prefix("d")));
        assert_eq!(record_seq(&e), Some(12));
        assert!(!crate::store::is_evidence_key(&e));
        let c = upload_chunk(&[1; 32], 5, 7, &[0xcd; 32]);
        crate::store::validate_key(&c).unwrap();
        assert!(c.starts_with(&upload_prefix(&[1; 32])));
        assert_eq!(upload_chunk_range(&c), Some((5, 7, Some([0xcd; 32]))));
        assert_eq!(
            upload_chunk_range("uploads/x/00005-00007"),
            Some((5, 7, None))
        );
        let l = lease(&[0xab; 32], 3);
        crate::store::validate_key(&l).unwrap();
        assert!(l.starts_with(&lease_prefix(&[0xab; 32])));
        assert_eq!(record_seq(&l), Some(3));
        assert!(!crate::store::is_evidence_key(&l));
    }
}
