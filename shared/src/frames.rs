//! The uplink frames' cryptography (docs/formats.md §12): device tags, signing and verifying
//! flag frames, and building a flag frame or a beacon from a record of the ledger.
//!
//! The byte formats are in `eds_proto::frames`; this module adds what needs BLAKE3 or Ed25519.

use ed25519_dalek::{Signer, SigningKey};
use eds_proto::frames::{
    Beacon, BeaconAlert, DeviceTag, FlagFrame, FrameLocation, DEVICE_TAG_CONTEXT, DEVICE_TAG_LEN,
    HEAD_HASH_PREFIX_LEN, MAX_CLASS_LEN, MAX_LAT_E7, MAX_LON_E7,
};
use eds_proto::record::{Hash, InvalidField, Record, RecordKind};
use eds_proto::{DecodeError, DeviceId, KeyId, SIGNATURE_LEN};
use serde_json::Value;

use crate::eddsa::{self, CheckedKey};
use crate::keys::{key_id, KeyStatus, TrustedKeys};

/// `BLAKE3(DEVICE_TAG_CONTEXT || device_id)[..6]`: how a beacon names its device.
pub fn device_tag(device_id: &DeviceId) -> DeviceTag {
    let mut h = blake3::Hasher::new();
    h.update(DEVICE_TAG_CONTEXT);
    h.update(device_id.as_str().as_bytes());
    let mut tag = [0u8; DEVICE_TAG_LEN];
    tag.copy_from_slice(&h.finalize().as_bytes()[..DEVICE_TAG_LEN]);
    tag
}

/// Signs `frame` with `key` and returns the encoded frame. The caller sets `frame.key_id` to
/// the key's id ([`crate::keys::key_id`]); this function checks it.
pub fn sign_flag_frame(frame: &FlagFrame, key: &SigningKey) -> Result<Vec<u8>, InvalidField> {
    if frame.key_id != key_id(&key.verifying_key()) {
        return Err(InvalidField {
            field: "key_id",
            reason: "does not match the signing key".into(),
        });
    }
    let signature = key.sign(&frame.signing_bytes()?).to_bytes();
    frame.encode(&signature)
}

/// Why a flag frame is not accepted. [`FrameError::code`] gives the stable code.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// The bytes are not a flag frame (`truncated`, `trailing_bytes`, `malformed`).
    #[error("{0}")]
    Decode(DecodeError),
    /// The key id names no trusted key.
    #[error("key {} is not trusted", hex::encode(.0))]
    UnknownKey(KeyId),
    /// The key is revoked (or retired for this sequence).
    #[error("key {} is revoked", hex::encode(.0))]
    RevokedKey(KeyId),
    /// The signature does not verify (formats §2 "Signature validity").
    #[error("the flag frame's signature does not verify")]
    BadSignature,
}

impl FrameError {
    /// Stable machine-readable code: the decode error's code, `unknown_key`, `revoked_key` or
    /// `bad_signature`.
    pub fn code(&self) -> &'static str {
        match self {
            FrameError::Decode(e) => e.code(),
            FrameError::UnknownKey(_) => "unknown_key",
            FrameError::RevokedKey(_) => "revoked_key",
            FrameError::BadSignature => "bad_signature",
        }
    }
}

/// Decodes a flag frame and verifies its signature (the rule of [`crate::eddsa`]) with the key of `keys`
/// its `key_id` names, which must be active. Checks run in that order: decoding, key known,
/// key not revoked, signature.
pub fn verify_flag_frame(bytes: &[u8], keys: &TrustedKeys) -> Result<FlagFrame, FrameError> {
    let (frame, signature) = FlagFrame::decode(bytes).map_err(FrameError::Decode)?;
    let (key, status) = keys
        .get(&frame.key_id)
        .ok_or(FrameError::UnknownKey(frame.key_id))?;
    if status == KeyStatus::Revoked {
        return Err(FrameError::RevokedKey(frame.key_id));
    }
    let body = &bytes[..bytes.len() - SIGNATURE_LEN];
    let key = CheckedKey::new(&key).map_err(|_| FrameError::BadSignature)?;
    eddsa::verify(&key, &FlagFrame::signing_message(body), &signature)
        .map_err(|_| FrameError::BadSignature)?;
    Ok(frame)
}

/// The (unsigned) flag frame summarising a flag record; `None` for a record of another kind.
///
/// The payload is by convention JSON `{"deviation_mm": number, "class": string, "location":
/// {"x_m", "y_m", "z_m"} or {"lat", "lon", "alt_m"?}}`. A field that is missing, malformed or
/// out of the frame's range becomes unknown: a class that is not 1–32 bytes of `[a-z0-9_-]`, a
/// coordinate that does not fit (local coordinates beyond ±2147 km, latitude beyond ±90°,
/// longitude beyond ±180°). A deviation beyond ±2147 m saturates.
pub fn flag_frame_from_record(record: &Record, record_hash: &Hash) -> Option<FlagFrame> {
    let body = &record.body;
    if body.kind != RecordKind::Flag {
        return None;
    }
    let payload = serde_json::from_slice::<Value>(&body.payload).ok();
    let field = |name: &str| payload.as_ref().and_then(|v| v.get(name));
    Some(FlagFrame {
        device_id: body.device_id.clone(),
        key_id: body.key_id,
        sequence: body.sequence,
        timestamp_ms: body.timestamp_ms,
        record_hash: *record_hash,
        class: field("class")
            .and_then(Value::as_str)
            .filter(|c| is_frame_class(c))
            .map(str::to_owned),
        deviation_um: field("deviation_mm")
            .and_then(Value::as_f64)
            .filter(|d| d.is_finite())
            .map(|d| {
                (d * 1000.0)
                    .round()
                    .clamp(-(i32::MAX as f64), i32::MAX as f64) as i32
            }),
        location: field("location").map_or(FrameLocation::Unknown, location_from_json),
    })
}

/// The beacon naming `record`: the low 32 bits of its sequence, the first 8 bytes of its hash,
/// its timestamp in seconds (saturating in 2106) and, when its payload is JSON with a finite
/// `deviation_mm`, the magnitude of that deviation ([`Beacon::deviation_from_mm`]).
pub fn beacon_from_record(record: &Record, record_hash: &Hash, alert: BeaconAlert) -> Beacon {
    let body = &record.body;
    let deviation_mm = serde_json::from_slice::<Value>(&body.payload)
        .ok()
        .and_then(|v| v.get("deviation_mm").and_then(Value::as_f64))
        .and_then(Beacon::deviation_from_mm);
    let mut head_hash_prefix = [0u8; HEAD_HASH_PREFIX_LEN];
    head_hash_prefix.copy_from_slice(&record_hash[..HEAD_HASH_PREFIX_LEN]);
    Beacon {
        device_tag: device_tag(&body.device_id),
        sequence: body.sequence as u32,
        head_hash_prefix,
        alert,
        deviation_mm,
        timestamp_s: u32::try_from(body.timestamp_ms / 1000).unwrap_or(u32::MAX),
    }
}

fn is_frame_class(c: &str) -> bool {
    (1..=MAX_CLASS_LEN).contains(&c.len())
        && c.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

/// `v × scale`, rounded, when it is finite and fits in an i32 other than `i32::MIN` (the
/// frames' "unknown").
fn scaled(v: Option<&Value>, scale: f64) -> Option<i32> {
    let x = (v?.as_f64()? * scale).round();
    (x.is_finite() && x.abs() <= i32::MAX as f64).then_some(x as i32)
}

fn location_from_json(v: &Value) -> FrameLocation {
    let get = |name: &str| v.get(name);
    if let (Some(x_mm), Some(y_mm), Some(z_mm)) = (
        scaled(get("x_m"), 1e3),
        scaled(get("y_m"), 1e3),
        scaled(get("z_m"), 1e3),
    ) {
        return FrameLocation::Local { x_mm, y_mm, z_mm };
    }
    match (scaled(get("lat"), 1e7), scaled(get("lon"), 1e7)) {
        (Some(lat_e7), Some(lon_e7))
            if lat_e7.abs() <= MAX_LAT_E7 && lon_e7.abs() <= MAX_LON_E7 =>
        {
            FrameLocation::Wgs84 {
                lat_e7,
                lon_e7,
                alt_mm: scaled(get("alt_m"), 1e3),
            }
        }
        _ => FrameLocation::Unknown,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use eds_proto::record::{RecordBody, GENESIS_PREV_HASH};

    fn key() -> SigningKey {
        SigningKey::from_bytes(&[7; 32])
    }

    fn flag(payload: &str) -> (Record, Hash) {
        let body = RecordBody {
            kind: RecordKind::Flag,
            device_id: DeviceId::new("vessel-01").unwrap(),
            key_id: key_id(&key().verifying_key()),
            sequence: 3,
            timestamp_ms: 1_765_000_003_456,
            prev_hash: GENESIS_PREV_HASH,
            sensor_serial: String::new(),
            reference_model: None,
            software_version: "eds/test".into(),
            blobs: vec![],
            payload: payload.as_bytes().to_vec(),
        };
        let r = crate::sign::sign_record(body, &key()).unwrap();
        (r.record, r.hash)
    }

    fn trusted(status: KeyStatus) -> TrustedKeys {
        let mut t = TrustedKeys::new();
        t.insert(key().verifying_key(), status);
        t
    }

    #[test]
    fn signed_frames_verify_and_every_rejection_has_its_code() {
        let (rec, hash) = flag(r#"{"deviation_mm": 31.5, "class": "crack"}"#);
        let frame = flag_frame_from_record(&rec, &hash).unwrap();
        let bytes = sign_flag_frame(&frame, &key()).unwrap();
        assert_eq!(
            verify_flag_frame(&bytes, &trusted(KeyStatus::Active)),
            Ok(frame.clone())
        );
        let code = |b: &[u8], t: &TrustedKeys| verify_flag_frame(b, t).unwrap_err().code();
        assert_eq!(code(&bytes, &TrustedKeys::new()), "unknown_key");
        assert_eq!(code(&bytes, &trusted(KeyStatus::Revoked)), "revoked_key");
        let active = trusted(KeyStatus::Active);
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            assert!(verify_flag_frame(&b, &active).is_err(), "byte {i} flipped");
        }
        let mut b = bytes.clone();
        b[50] ^= 0x01; // inside the record hash
        assert_eq!(code(&b, &active), "bad_signature");
        assert_eq!(code(&bytes[..100], &active), "truncated");
        let other = SigningKey::from_bytes(&[8; 32]);
        assert!(sign_flag_frame(&frame, &other).is_err());
    }

    #[test]
    fn frames_from_payloads_keep_what_fits_and_drop_the_rest() {
        let frame = |p: &str| {
            let (rec, hash) = flag(p);
            flag_frame_from_record(&rec, &hash).unwrap()
        };
        let f = frame(
            r#"{"deviation_mm": -31.5004, "class": "crack", "location": {"x_m": 1.5, "y_m": -2.0, "z_m": 0.3}}"#,
        );
        assert_eq!(
            (f.deviation_um, f.class.as_deref(), f.location),
            (
                Some(-31_500),
                Some("crack"),
                FrameLocation::Local {
                    x_mm: 1500,
                    y_mm: -2000,
                    z_mm: 300
                }
            )
        );
        assert_eq!((f.sequence, f.timestamp_ms), (3, 1_765_000_003_456));
        let f = frame(r#"{"location": {"lat": 53.5462, "lon": -9.9857, "alt_m": 12.25}}"#);
        assert_eq!(
            f.location,
            FrameLocation::Wgs84 {
                lat_e7: 535_462_000,
                lon_e7: -99_857_000,
                alt_mm: Some(12_250)
            }
        );
        let f =
            frame(r#"{"location": {"lat": 91, "lon": 0}, "class": "Crack", "deviation_mm": 1e12}"#);
        assert_eq!(
            (f.location, f.class, f.deviation_um),
            (FrameLocation::Unknown, None, Some(i32::MAX))
        );
        let f = frame(r#"{"location": {"lat": 1, "lon": 2}, "deviation_mm": "7"}"#);
        assert_eq!(
            (f.location, f.deviation_um),
            (
                FrameLocation::Wgs84 {
                    lat_e7: 10_000_000,
                    lon_e7: 20_000_000,
                    alt_mm: None
                },
                None
            )
        );
        let f = frame("not json");
        assert_eq!(
            (f.location, f.class, f.deviation_um),
            (FrameLocation::Unknown, None, None)
        );
        let f = frame(r#"{"location": {"x_m": 1e7, "y_m": 0, "z_m": 0}}"#);
        assert_eq!(f.location, FrameLocation::Unknown);
        let (mut rec, hash) = flag("{}");
        rec.body.kind = RecordKind::Report;
        assert_eq!(flag_frame_from_record(&rec, &hash), None);
    }

    #[test]
    fn a_rotation_retires_the_old_key_for_frames_after_it() {
        use crate::chain::{ChainVerifier, NoBlobs};
        use eds_proto::record::KeyRotation;
        let (k1, k2) = (key(), SigningKey::from_bytes(&[8; 32]));
        let body = |seq: u64, prev: Hash, kind, payload: Vec<u8>| RecordBody {
            kind,
            sequence: seq,
            prev_hash: prev,
            payload,
            ..flag("").0.body
        };
        let genesis = crate::sign::sign_record(
            body(0, GENESIS_PREV_HASH, RecordKind::MissionStart, vec![]),
            &k1,
        )
        .unwrap();
        let rotation = KeyRotation {
            new_public_key: k2.verifying_key().to_bytes(),
        };
        let rotate = crate::sign::sign_record(
            body(1, genesis.hash, RecordKind::KeyRotation, rotation.encode()),
            &k1,
        )
        .unwrap();
        let mut v = ChainVerifier::new(trusted(KeyStatus::Active)).without_blob_checks();
        v.push(&genesis.bytes, &NoBlobs).unwrap();
        v.push(&rotate.bytes, &NoBlobs).unwrap();
        v.flush().unwrap();
        let (id1, id2) = (key_id(&k1.verifying_key()), key_id(&k2.verifying_key()));
        let status = |seq: u64, id: &KeyId| v.trusted_keys_at(seq).get(id).map(|(_, s)| s);
        assert_eq!(status(1, &id1), Some(KeyStatus::Active));
        assert_eq!(status(2, &id1), Some(KeyStatus::Revoked));
        assert_eq!(status(2, &id2), Some(KeyStatus::Active));
        assert_eq!(status(0, &id2), Some(KeyStatus::Active));
    }

    #[test]
    fn beacons_name_the_record_by_tag_sequence_and_hash_prefix() {
        let (rec, hash) = flag(r#"{"deviation_mm": -31.5}"#);
        let b = beacon_from_record(&rec, &hash, BeaconAlert::Flag);
        assert_eq!(b.device_tag, device_tag(&rec.body.device_id));
        assert_eq!(b.head_hash_prefix, hash[..8]);
        assert_eq!(
            (b.sequence, b.deviation_mm, b.timestamp_s),
            (3, Some(32), 1_765_000_003)
        );
        let (rec, hash) = flag("");
        assert_eq!(
            beacon_from_record(&rec, &hash, BeaconAlert::Heartbeat).deviation_mm,
            None
        );
        assert_ne!(
            device_tag(&DeviceId::new("vessel-01").unwrap()),
            device_tag(&DeviceId::new("vessel-02").unwrap())
        );
    }
}
