//! Ledger record format v1.
//!
//! A record is `body || signature`. The body is the canonical encoding of every field below; the
//! Ed25519 signature covers [`SIGNING_CONTEXT`] followed by the body bytes. The record hash
//! (BLAKE3-256 of the whole record, computed in `eds-shared`) is what the next record's
//! `prev_hash` and the Merkle tree commit to. Byte layout: docs/formats.md §2.
//!
//! Do not add fields, reorder them or change a limit without bumping [`FORMAT_VERSION`].

use crate::codec::{Reader, Writer};
use crate::DecodeError;

/// First four bytes of every record.
pub const RECORD_MAGIC: [u8; 4] = *b"EDSR";
/// The record format version this crate encodes and decodes.
pub const FORMAT_VERSION: u8 = 1;
/// Prefix of the message that the Ed25519 signature covers: `SIGNING_CONTEXT || body`.
pub const SIGNING_CONTEXT: &[u8] = b"edgesentry/record/v1\x00";
/// Length of a BLAKE3 or SHA-256 hash.
pub const HASH_LEN: usize = 32;
/// Length of a key id.
pub const KEY_ID_LEN: usize = 16;
/// Length of an Ed25519 signature.
pub const SIGNATURE_LEN: usize = 64;
/// Upper bound of an encoded record; decoders refuse anything longer.
pub const MAX_RECORD_LEN: usize = 128 * 1024;
/// Most blob descriptors one record may carry.
pub const MAX_BLOBS: usize = 32;
/// Largest inline payload.
pub const MAX_PAYLOAD_LEN: usize = 64 * 1024;

/// A 32-byte hash (BLAKE3 for records and blobs).
pub type Hash = [u8; HASH_LEN];
/// The `prev_hash` of the genesis record (sequence 0): 32 zero bytes.
pub const GENESIS_PREV_HASH: Hash = [0u8; HASH_LEN];

/// What a record reports. The numeric codes are part of the format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum RecordKind {
    /// An inspection report (report.json and its images as blobs).
    Report = 1,
    /// One sweep / scan pass of a mission.
    Sweep = 2,
    /// A structural-change flag.
    Flag = 3,
    /// Start of a mission.
    MissionStart = 4,
    /// End of a mission.
    MissionEnd = 5,
    /// Introduces a new signing key; payload is a [`KeyRotation`].
    KeyRotation = 6,
    /// Free-form operator note.
    Note = 7,
}

impl RecordKind {
    /// Every kind, in code order.
    pub const ALL: [RecordKind; 7] = [
        RecordKind::Report,
        RecordKind::Sweep,
        RecordKind::Flag,
        RecordKind::MissionStart,
        RecordKind::MissionEnd,
        RecordKind::KeyRotation,
        RecordKind::Note,
    ];

    /// The one-byte code.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Kind from its code.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.code() == code)
    }

    /// Lower-case name used by the CLI and JSON (`report`, `key_rotation`, ...).
    pub fn name(self) -> &'static str {
        match self {
            RecordKind::Report => "report",
            RecordKind::Sweep => "sweep",
            RecordKind::Flag => "flag",
            RecordKind::MissionStart => "mission_start",
            RecordKind::MissionEnd => "mission_end",
            RecordKind::KeyRotation => "key_rotation",
            RecordKind::Note => "note",
        }
    }

    /// Kind from its name (also accepts `-` for `_`).
    pub fn from_name(name: &str) -> Option<Self> {
        let name = name.replace('-', "_");
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// A field value that the format does not allow.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid {field}: {reason}")]
pub struct InvalidField {
    /// Field name as in docs/formats.md.
    pub field: &'static str,
    /// What is wrong.
    pub reason: String,
}

pub(crate) fn invalid(field: &'static str, reason: impl Into<String>) -> InvalidField {
    InvalidField {
        field,
        reason: reason.into(),
    }
}

/// A device identifier: 1–64 bytes of `[A-Za-z0-9._:-]`, starting with a letter or digit.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct DeviceId(String);

impl DeviceId {
    /// Validates and wraps a device id.
    pub fn new(s: impl Into<String>) -> Result<Self, InvalidField> {
        let s = s.into();
        check_device_id(s.as_bytes())?;
        Ok(DeviceId(s))
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for DeviceId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

pub(crate) fn check_device_id(b: &[u8]) -> Result<(), InvalidField> {
    const F: &str = "device_id";
    if b.is_empty() || b.len() > 64 {
        return Err(invalid(F, format!("length {} not in 1..=64", b.len())));
    }
    if !b[0].is_ascii_alphanumeric() {
        return Err(invalid(F, "must start with a letter or digit"));
    }
    if let Some(c) = b
        .iter()
        .find(|c| !(c.is_ascii_alphanumeric() || b"._:-".contains(c)))
    {
        return Err(invalid(F, format!("byte 0x{c:02x} not in [A-Za-z0-9._:-]")));
    }
    Ok(())
}

/// Identifies a signing key: the first 16 bytes of a BLAKE3 hash of the public key (derived in
/// `eds-shared`, see docs/formats.md).
pub type KeyId = [u8; KEY_ID_LEN];

/// The design model an inspection was compared against.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReferenceModel {
    /// File name, e.g. `AC20-FZK-Haus.ifc` (1–255 bytes UTF-8, no control characters).
    pub name: String,
    /// BLAKE3-256 of the file.
    pub blake3: Hash,
}

/// A content-addressed attachment (report.json, heatmap.png, ...).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlobDescriptor {
    /// 1–128 bytes of `[A-Za-z0-9._-]`, not starting with `.`; unique within the record.
    pub name: String,
    /// Media type, e.g. `application/json` (1–127 bytes, printable ASCII without space).
    pub media_type: String,
    /// Length in bytes.
    pub length: u64,
    /// BLAKE3-256 of the content.
    pub blake3: Hash,
}

/// Everything the signature covers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordBody {
    /// Record kind.
    pub kind: RecordKind,
    /// Device that wrote the chain.
    pub device_id: DeviceId,
    /// Key that signed this record.
    pub key_id: KeyId,
    /// Position in the chain: 0 for genesis, then exactly +1.
    pub sequence: u64,
    /// Milliseconds since the Unix epoch (UTC); never less than the previous record's.
    pub timestamp_ms: u64,
    /// Record hash of the previous record; [`GENESIS_PREV_HASH`] for sequence 0.
    pub prev_hash: Hash,
    /// Serial number of the sensor (0–128 bytes printable ASCII).
    pub sensor_serial: String,
    /// Design model compared against, if any.
    pub reference_model: Option<ReferenceModel>,
    /// Software that produced the record (1–64 bytes printable ASCII without space).
    pub software_version: String,
    /// Attachments, sorted strictly ascending by name bytes.
    pub blobs: Vec<BlobDescriptor>,
    /// Kind-specific inline data (at most 64 KiB).
    pub payload: Vec<u8>,
}

/// A signed record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// The signed fields.
    pub body: RecordBody,
    /// Ed25519 signature over `SIGNING_CONTEXT || body`.
    pub signature: [u8; SIGNATURE_LEN],
}

/// Payload of a [`RecordKind::KeyRotation`] record: the new Ed25519 public key (32 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyRotation {
    /// The key that signs from the next record on.
    pub new_public_key: [u8; 32],
}

impl KeyRotation {
    /// Payload bytes.
    pub fn encode(&self) -> Vec<u8> {
        self.new_public_key.to_vec()
    }

    /// Parses a key-rotation payload (exactly 32 bytes).
    pub fn decode(payload: &[u8]) -> Result<Self, InvalidField> {
        let new_public_key = payload.try_into().map_err(|_| {
            invalid(
                "payload",
                format!("key_rotation payload is {} bytes, not 32", payload.len()),
            )
        })?;
        Ok(KeyRotation { new_public_key })
    }
}

fn check_len(field: &'static str, b: &[u8], min: usize, max: usize) -> Result<(), InvalidField> {
    if b.len() < min || b.len() > max {
        return Err(invalid(
            field,
            format!("length {} not in {min}..={max}", b.len()),
        ));
    }
    Ok(())
}

fn check_ascii(
    field: &'static str,
    b: &[u8],
    min: usize,
    max: usize,
    allow_space: bool,
) -> Result<(), InvalidField> {
    check_len(field, b, min, max)?;
    let lo = if allow_space { 0x20 } else { 0x21 };
    if let Some(c) = b.iter().find(|&&c| c < lo || c > 0x7e) {
        return Err(invalid(field, format!("byte 0x{c:02x} is not allowed")));
    }
    Ok(())
}

fn check_blob_name(b: &[u8]) -> Result<(), InvalidField> {
    const F: &str = "blob.name";
    check_len(F, b, 1, 128)?;
    if b[0] == b'.' {
        return Err(invalid(F, "must not start with '.'"));
    }
    if let Some(c) = b
        .iter()
        .find(|c| !(c.is_ascii_alphanumeric() || b"._-".contains(c)))
    {
        return Err(invalid(F, format!("byte 0x{c:02x} not in [A-Za-z0-9._-]")));
    }
    Ok(())
}

fn check_model_name(b: &[u8]) -> Result<&str, InvalidField> {
    const F: &str = "reference_model.name";
    check_len(F, b, 1, 255)?;
    let s = std::str::from_utf8(b).map_err(|_| invalid(F, "not UTF-8"))?;
    if s.chars().any(char::is_control) {
        return Err(invalid(F, "contains a control character"));
    }
    Ok(s)
}

impl RecordBody {
    /// Checks every field against the format's rules.
    pub fn validate(&self) -> Result<(), InvalidField> {
        check_device_id(self.device_id.as_str().as_bytes())?;
        check_ascii("sensor_serial", self.sensor_serial.as_bytes(), 0, 128, true)?;
        if let Some(m) = &self.reference_model {
            check_model_name(m.name.as_bytes())?;
        }
        check_ascii(
            "software_version",
            self.software_version.as_bytes(),
            1,
            64,
            false,
        )?;
        if self.blobs.len() > MAX_BLOBS {
            return Err(invalid(
                "blob_count",
                format!("{} blobs, at most {MAX_BLOBS}", self.blobs.len()),
            ));
        }
        for (i, b) in self.blobs.iter().enumerate() {
            check_blob_name(b.name.as_bytes())?;
            check_ascii("blob.media_type", b.media_type.as_bytes(), 1, 127, false)?;
            if i > 0 && self.blobs[i - 1].name.as_bytes() >= b.name.as_bytes() {
                return Err(invalid(
                    "blob.name",
                    format!("blob names must be strictly ascending: {:?}", b.name),
                ));
            }
        }
        if self.payload.len() > MAX_PAYLOAD_LEN {
            return Err(invalid(
                "payload",
                format!("{} bytes, at most {MAX_PAYLOAD_LEN}", self.payload.len()),
            ));
        }
        if self.kind == RecordKind::KeyRotation {
            KeyRotation::decode(&self.payload)?;
        }
        Ok(())
    }

    /// The canonical encoding (docs/formats.md §2). Fails only if a field breaks a rule.
    pub fn encode(&self) -> Result<Vec<u8>, InvalidField> {
        self.validate()?;
        let mut w = Writer::with_capacity(256 + self.payload.len() + 200 * self.blobs.len());
        w.bytes(&RECORD_MAGIC);
        w.u8(FORMAT_VERSION);
        w.u8(self.kind.code());
        w.short_bytes(self.device_id.as_str().as_bytes());
        w.bytes(&self.key_id);
        w.u64(self.sequence);
        w.u64(self.timestamp_ms);
        w.bytes(&self.prev_hash);
        w.short_bytes(self.sensor_serial.as_bytes());
        match &self.reference_model {
            None => w.u8(0),
            Some(m) => {
                w.u8(1);
                w.short_bytes(m.name.as_bytes());
                w.bytes(&m.blake3);
            }
        }
        w.short_bytes(self.software_version.as_bytes());
        w.u8(self.blobs.len() as u8);
        for b in &self.blobs {
            w.short_bytes(b.name.as_bytes());
            w.short_bytes(b.media_type.as_bytes());
            w.u64(b.length);
            w.bytes(&b.blake3);
        }
        w.u32(self.payload.len() as u32);
        w.bytes(&self.payload);
        Ok(w.buf)
    }

    /// The message the Ed25519 signature covers: `SIGNING_CONTEXT || encoded body`.
    pub fn signing_message(encoded_body: &[u8]) -> Vec<u8> {
        let mut m = Vec::with_capacity(SIGNING_CONTEXT.len() + encoded_body.len());
        m.extend_from_slice(SIGNING_CONTEXT);
        m.extend_from_slice(encoded_body);
        m
    }

    fn decode_from(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        let at = |r: &Reader<'_>| r.pos();
        let bad = |offset: usize, e: InvalidField| DecodeError::Invalid {
            offset,
            field: e.field,
            reason: e.reason,
        };
        let magic_at = at(r);
        if r.array::<4>("magic")? != RECORD_MAGIC {
            return Err(DecodeError::BadMagic {
                offset: magic_at,
                expected: "EDSR",
            });
        }
        let version_at = at(r);
        let version = r.u8("format_version")?;
        if version != FORMAT_VERSION {
            return Err(DecodeError::UnsupportedVersion {
                offset: version_at,
                version,
            });
        }
        let kind_at = at(r);
        let code = r.u8("kind")?;
        let kind = RecordKind::from_code(code).ok_or_else(|| {
            bad(
                kind_at,
                invalid("kind", format!("unknown record kind code {code}")),
            )
        })?;
        let field_at = at(r);
        let device = short_str(r, "device_id")?;
        check_device_id(device.as_bytes()).map_err(|e| bad(field_at, e))?;
        let device_id = DeviceId(device.to_owned());
        let key_id = r.array("key_id")?;
        let sequence = r.u64("sequence")?;
        let timestamp_ms = r.u64("timestamp_ms")?;
        let prev_hash = r.array("prev_hash")?;
        let field_at = at(r);
        let serial = short_str(r, "sensor_serial")?;
        check_ascii("sensor_serial", serial.as_bytes(), 0, 128, true)
            .map_err(|e| bad(field_at, e))?;
        let flag_at = at(r);
        let reference_model = match r.u8("reference_model.present")? {
            0 => None,
            1 => {
                let field_at = at(r);
                let len = r.u8("reference_model.name")? as usize;
                let name = r.take(len, "reference_model.name")?;
                let name = check_model_name(name).map_err(|e| bad(field_at, e))?;
                Some(ReferenceModel {
                    name: name.to_owned(),
                    blake3: r.array("reference_model.blake3")?,
                })
            }
            f => {
                return Err(bad(
                    flag_at,
                    invalid("reference_model.present", format!("flag {f} is not 0 or 1")),
                ))
            }
        };
        let field_at = at(r);
        let software_version = short_str(r, "software_version")?;
        check_ascii(
            "software_version",
            software_version.as_bytes(),
            1,
            64,
            false,
        )
        .map_err(|e| bad(field_at, e))?;
        let count_at = at(r);
        let count = r.u8("blob_count")? as usize;
        if count > MAX_BLOBS {
            return Err(bad(
                count_at,
                invalid("blob_count", format!("{count} blobs, at most {MAX_BLOBS}")),
            ));
        }
        let mut blobs: Vec<BlobDescriptor> = Vec::with_capacity(count);
        for _ in 0..count {
            let name_at = at(r);
            let name = short_str(r, "blob.name")?;
            check_blob_name(name.as_bytes()).map_err(|e| bad(name_at, e))?;
            if let Some(last) = blobs.last() {
                if last.name.as_bytes() >= name.as_bytes() {
                    return Err(bad(
                        name_at,
                        invalid("blob.name", "blob names must be strictly ascending"),
                    ));
                }
            }
            let mt_at = at(r);
            let media_type = short_str(r, "blob.media_type")?;
            check_ascii("blob.media_type", media_type.as_bytes(), 1, 127, false)
                .map_err(|e| bad(mt_at, e))?;
            blobs.push(BlobDescriptor {
                name: name.to_owned(),
                media_type: media_type.to_owned(),
                length: r.u64("blob.length")?,
                blake3: r.array("blob.blake3")?,
            });
        }
        let len_at = at(r);
        let len = r.u32("payload_length")? as usize;
        if len > MAX_PAYLOAD_LEN {
            return Err(bad(
                len_at,
                invalid("payload_length", format!("{len} > {MAX_PAYLOAD_LEN}")),
            ));
        }
        let payload = r.take(len, "payload")?.to_vec();
        if kind == RecordKind::KeyRotation {
            KeyRotation::decode(&payload).map_err(|e| bad(len_at, e))?;
        }
        Ok(RecordBody {
            kind,
            device_id,
            key_id,
            sequence,
            timestamp_ms,
            prev_hash,
            sensor_serial: serial.to_owned(),
            reference_model,
            software_version: software_version.to_owned(),
            blobs,
            payload,
        })
    }
}

/// Reads a one-byte-length-prefixed field that must be ASCII or UTF-8 text. Character rules are
/// checked by the caller; here only UTF-8 validity.
pub(crate) fn short_str<'a>(
    r: &mut Reader<'a>,
    field: &'static str,
) -> Result<&'a str, DecodeError> {
    let at = r.pos();
    let len = r.u8(field)? as usize;
    let b = r.take(len, field)?;
    std::str::from_utf8(b).map_err(|_| DecodeError::Invalid {
        offset: at,
        field,
        reason: "not UTF-8".into(),
    })
}

impl Record {
    /// The canonical encoding: `body || signature`.
    pub fn encode(&self) -> Result<Vec<u8>, InvalidField> {
        let mut out = self.body.encode()?;
        out.extend_from_slice(&self.signature);
        Ok(out)
    }

    /// Decodes one record occupying all of `bytes`. Returns the record and the length of its
    /// body (the signed part is `bytes[..body_len]`).
    pub fn decode(bytes: &[u8]) -> Result<(Record, usize), DecodeError> {
        if bytes.len() > MAX_RECORD_LEN {
            return Err(DecodeError::Invalid {
                offset: 0,
                field: "record",
                reason: format!("{} bytes, at most {MAX_RECORD_LEN}", bytes.len()),
            });
        }
        let mut r = Reader::new(bytes);
        let body = RecordBody::decode_from(&mut r)?;
        let body_len = r.pos();
        let signature = r.array("signature")?;
        r.finish("record")?;
        Ok((Record { body, signature }, body_len))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample() -> Record {
        Record {
            body: RecordBody {
                kind: RecordKind::Report,
                device_id: DeviceId::new("robot-7").unwrap(),
                key_id: [9; 16],
                sequence: 3,
                timestamp_ms: 1_765_000_000_000,
                prev_hash: [1; 32],
                sensor_serial: "LIDAR 0001".into(),
                reference_model: Some(ReferenceModel {
                    name: "AC20-FZK-Haus.ifc".into(),
                    blake3: [2; 32],
                }),
                software_version: "eds/0.1.0".into(),
                blobs: vec![
                    BlobDescriptor {
                        name: "heatmap.png".into(),
                        media_type: "image/png".into(),
                        length: 10,
                        blake3: [3; 32],
                    },
                    BlobDescriptor {
                        name: "report.json".into(),
                        media_type: "application/json".into(),
                        length: 20,
                        blake3: [4; 32],
                    },
                ],
                payload: b"{}".to_vec(),
            },
            signature: [5; 64],
        }
    }

    #[test]
    fn round_trip_and_every_truncation_fails() {
        let rec = sample();
        let bytes = rec.encode().unwrap();
        let (back, body_len) = Record::decode(&bytes).unwrap();
        assert_eq!(back, rec);
        assert_eq!(body_len, bytes.len() - 64);
        for n in 0..bytes.len() {
            let e = Record::decode(&bytes[..n]).unwrap_err();
            assert_eq!(e.code(), "truncated", "prefix {n}: {e}");
        }
        let mut long = bytes.clone();
        long.push(0);
        assert_eq!(Record::decode(&long).unwrap_err().code(), "trailing_bytes");
    }

    #[test]
    fn unsorted_blobs_and_bad_fields_are_refused() {
        let mut rec = sample();
        rec.body.blobs.swap(0, 1);
        assert_eq!(rec.encode().unwrap_err().field, "blob.name");
        let mut rec = sample();
        rec.body.kind = RecordKind::KeyRotation;
        assert_eq!(rec.encode().unwrap_err().field, "payload");
        assert!(DeviceId::new("-x").is_err());
        assert!(DeviceId::new("a b").is_err());
        assert!(DeviceId::new("").is_err());
    }

    #[test]
    fn decode_rejects_unknown_kind_and_version() {
        let bytes = sample().encode().unwrap();
        let mut b = bytes.clone();
        b[4] = 2;
        assert!(matches!(
            Record::decode(&b),
            Err(DecodeError::UnsupportedVersion { offset: 4, .. })
        ));
        let mut b = bytes.clone();
        b[5] = 99;
        assert_eq!(Record::decode(&b).unwrap_err().offset(), 5);
        let mut b = bytes;
        b[0] = b'X';
        assert!(matches!(
            Record::decode(&b),
            Err(DecodeError::BadMagic { .. })
        ));
    }
}
