//! JSON views of records for `eds ledger show`.

use eds_proto::record::{Hash, Record};
use serde_json::{json, Value};

/// A record as JSON: every signed field, the signature and the record hash. Hashes, key ids and
/// signatures are lower-case hex; the payload is hex, plus `payload_utf8` when it is UTF-8.
pub fn record(record: &Record, hash: &Hash) -> Value {
    let b = &record.body;
    let mut v = json!({
        "sequence": b.sequence,
        "kind": b.kind.name(),
        "device_id": b.device_id.as_str(),
        "key_id": hex::encode(b.key_id),
        "timestamp_ms": b.timestamp_ms,
        "prev_hash": hex::encode(b.prev_hash),
        "sensor_serial": b.sensor_serial,
        "reference_model": b.reference_model.as_ref().map(|m| json!({
            "name": m.name,
            "blake3": hex::encode(m.blake3),
        })),
        "software_version": b.software_version,
        "blobs": b.blobs.iter().map(|d| json!({
            "name": d.name,
            "media_type": d.media_type,
            "length": d.length,
            "blake3": hex::encode(d.blake3),
        })).collect::<Vec<_>>(),
        "payload_hex": hex::encode(&b.payload),
        "signature": hex::encode(record.signature),
        "record_hash": hex::encode(hash),
    });
    if let Ok(text) = std::str::from_utf8(&b.payload) {
        v["payload_utf8"] = Value::String(text.to_owned());
    }
    v
}
