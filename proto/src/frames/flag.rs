//! The VDES flag frame, version 1 (docs/formats.md §12.2).
//!
//! `frame = body || signature`; the 64-byte Ed25519 signature covers
//! [`FLAG_FRAME_SIGNING_CONTEXT`] followed by the body bytes, made with the key named by
//! `key_id` (the same key that signs the device's records).

use crate::codec::{Reader, Writer};
use crate::record::{check_device_id, invalid, short_str, Hash, InvalidField};
use crate::{DecodeError, DeviceId, KeyId, SIGNATURE_LEN};

/// First four bytes of every flag frame.
pub const FLAG_FRAME_MAGIC: [u8; 4] = *b"EDSF";
/// The flag frame version this crate encodes and decodes.
pub const FLAG_FRAME_VERSION: u8 = 1;
/// Prefix of the message the signature covers: `FLAG_FRAME_SIGNING_CONTEXT || body`.
pub const FLAG_FRAME_SIGNING_CONTEXT: &[u8] = b"edgesentry/flag-frame/v1\x00";
/// Longest `class`, in bytes.
pub const MAX_CLASS_LEN: usize = 32;
/// `deviation_um` value meaning "unknown".
pub const UNKNOWN_DEVIATION: i32 = i32::MIN;
/// `alt_mm` value meaning "unknown".
pub const UNKNOWN_ALTITUDE: i32 = i32::MIN;
/// Largest latitude magnitude, in 1e-7 degrees (90°).
pub const MAX_LAT_E7: i32 = 900_000_000;
/// Largest longitude magnitude, in 1e-7 degrees (180°).
pub const MAX_LON_E7: i32 = 1_800_000_000;
/// The longest flag frame: a 64-byte device id, a 32-byte class and a WGS84 location.
///
/// 4 magic + 1 version + 65 device id + 16 key id + 8 sequence + 8 timestamp + 32 record hash
/// + 33 class + 4 deviation + 13 location + 64 signature.
pub const MAX_FLAG_FRAME_BYTES: usize = 4 + 1 + (1 + 64) + 16 + 8 + 8 + 32 + (1 + 32) + 4 + 13 + 64;
/// The shortest flag frame: a 1-byte device id, no class, no location.
pub const MIN_FLAG_FRAME_BYTES: usize = 4 + 1 + (1 + 1) + 16 + 8 + 8 + 32 + 1 + 4 + 1 + 64;

const TAG_NONE: u8 = 0;
const TAG_LOCAL: u8 = 1;
const TAG_WGS84: u8 = 2;

/// Where a flagged deviation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameLocation {
    /// Not known (tag 0).
    Unknown,
    /// Site-local coordinates (the inspection's frame), in millimetres (tag 1).
    Local {
        /// x, mm.
        x_mm: i32,
        /// y, mm.
        y_mm: i32,
        /// z, mm.
        z_mm: i32,
    },
    /// WGS84 position (tag 2).
    Wgs84 {
        /// Latitude in 1e-7 degrees, north positive, at most [`MAX_LAT_E7`] in magnitude.
        lat_e7: i32,
        /// Longitude in 1e-7 degrees, east positive, at most [`MAX_LON_E7`] in magnitude.
        lon_e7: i32,
        /// Altitude above the WGS84 ellipsoid in millimetres; `None` when unknown (encoded as
        /// [`UNKNOWN_ALTITUDE`]).
        alt_mm: Option<i32>,
    },
}

/// A structural-change flag summarised for a VDES message. What it says is signed by the
/// device; that it matches the full record it names is only known once that record arrives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlagFrame {
    /// Device that raised the flag (the rules of the record's `device_id`).
    pub device_id: DeviceId,
    /// Key that signed the frame (the same key id as in records).
    pub key_id: KeyId,
    /// Sequence of the flag record in the device chain.
    pub sequence: u64,
    /// The flag record's timestamp, ms since the Unix epoch (UTC).
    pub timestamp_ms: u64,
    /// Record hash (BLAKE3 of the whole encoded record) of the flag record summarised.
    pub record_hash: Hash,
    /// Classification, 1–32 bytes of `[a-z0-9_-]`; `None` when unknown (encoded as an empty
    /// string). `Some("")` is invalid.
    pub class: Option<String>,
    /// Signed deviation in micrometres (negative: depression); `None` when unknown (encoded as
    /// [`UNKNOWN_DEVIATION`]). `Some(i32::MIN)` is invalid.
    pub deviation_um: Option<i32>,
    /// Where the deviation is.
    pub location: FrameLocation,
}

fn check_class(b: &[u8]) -> Result<(), InvalidField> {
    const F: &str = "class";
    if b.len() > MAX_CLASS_LEN {
        return Err(invalid(
            F,
            format!("length {} not in 0..={MAX_CLASS_LEN}", b.len()),
        ));
    }
    if let Some(c) = b
        .iter()
        .find(|c| !(c.is_ascii_lowercase() || c.is_ascii_digit() || b"_-".contains(c)))
    {
        return Err(invalid(F, format!("byte 0x{c:02x} not in [a-z0-9_-]")));
    }
    Ok(())
}

fn check_lat_lon(lat_e7: i32, lon_e7: i32) -> Result<(), InvalidField> {
    if lat_e7.unsigned_abs() > MAX_LAT_E7.unsigned_abs() {
        return Err(invalid(
            "location.lat_e7",
            format!("{lat_e7} is beyond ±90°"),
        ));
    }
    if lon_e7.unsigned_abs() > MAX_LON_E7.unsigned_abs() {
        return Err(invalid(
            "location.lon_e7",
            format!("{lon_e7} is beyond ±180°"),
        ));
    }
    Ok(())
}

impl FlagFrame {
    /// Checks every field against the format's rules.
    pub fn validate(&self) -> Result<(), InvalidField> {
        check_device_id(self.device_id.as_str().as_bytes())?;
        match &self.class {
            Some(c) if c.is_empty() => {
                return Err(invalid("class", "use None for an unknown class, not \"\""))
            }
            Some(c) => check_class(c.as_bytes())?,
            None => {}
        }
        if self.deviation_um == Some(UNKNOWN_DEVIATION) {
            return Err(invalid("deviation_um", "i32::MIN means unknown; use None"));
        }
        if let FrameLocation::Wgs84 {
            lat_e7,
            lon_e7,
            alt_mm,
        } = self.location
        {
            check_lat_lon(lat_e7, lon_e7)?;
            if alt_mm == Some(UNKNOWN_ALTITUDE) {
                return Err(invalid(
                    "location.alt_mm",
                    "i32::MIN means unknown; use None",
                ));
            }
        }
        Ok(())
    }

    /// Length of the encoded frame, signature included.
    pub fn encoded_len(&self) -> usize {
        let location = match self.location {
            FrameLocation::Unknown => 1,
            FrameLocation::Local { .. } | FrameLocation::Wgs84 { .. } => 13,
        };
        4 + 1
            + 1
            + self.device_id.as_str().len()
            + 16
            + 8
            + 8
            + 32
            + 1
            + self.class.as_ref().map_or(0, String::len)
            + 4
            + location
            + SIGNATURE_LEN
    }

    /// The body: every byte of the frame before the signature. Fails only if a field breaks a
    /// rule.
    pub fn body(&self) -> Result<Vec<u8>, InvalidField> {
        self.validate()?;
        let mut w = Writer::with_capacity(self.encoded_len());
        w.bytes(&FLAG_FRAME_MAGIC);
        w.u8(FLAG_FRAME_VERSION);
        w.short_bytes(self.device_id.as_str().as_bytes());
        w.bytes(&self.key_id);
        w.u64(self.sequence);
        w.u64(self.timestamp_ms);
        w.bytes(&self.record_hash);
        w.short_bytes(self.class.as_deref().unwrap_or("").as_bytes());
        w.i32(self.deviation_um.unwrap_or(UNKNOWN_DEVIATION));
        match self.location {
            FrameLocation::Unknown => w.u8(TAG_NONE),
            FrameLocation::Local { x_mm, y_mm, z_mm } => {
                w.u8(TAG_LOCAL);
                w.i32(x_mm);
                w.i32(y_mm);
                w.i32(z_mm);
            }
            FrameLocation::Wgs84 {
                lat_e7,
                lon_e7,
                alt_mm,
            } => {
                w.u8(TAG_WGS84);
                w.i32(lat_e7);
                w.i32(lon_e7);
                w.i32(alt_mm.unwrap_or(UNKNOWN_ALTITUDE));
            }
        }
        Ok(w.buf)
    }

    /// The message the Ed25519 signature covers: `FLAG_FRAME_SIGNING_CONTEXT || body`.
    pub fn signing_bytes(&self) -> Result<Vec<u8>, InvalidField> {
        Ok(Self::signing_message(&self.body()?))
    }

    /// `FLAG_FRAME_SIGNING_CONTEXT || body` for an already encoded body (for a decoded frame:
    /// every byte but the last 64).
    pub fn signing_message(body: &[u8]) -> Vec<u8> {
        let mut m = Vec::with_capacity(FLAG_FRAME_SIGNING_CONTEXT.len() + body.len());
        m.extend_from_slice(FLAG_FRAME_SIGNING_CONTEXT);
        m.extend_from_slice(body);
        m
    }

    /// The canonical encoding `body || signature`.
    pub fn encode(&self, signature: &[u8; SIGNATURE_LEN]) -> Result<Vec<u8>, InvalidField> {
        let mut out = self.body()?;
        out.extend_from_slice(signature);
        Ok(out)
    }

    /// Decodes one frame occupying all of `bytes`: the frame and its signature (not verified;
    /// that is `eds-shared::frames::verify_flag_frame`).
    pub fn decode(bytes: &[u8]) -> Result<(FlagFrame, [u8; SIGNATURE_LEN]), DecodeError> {
        let mut r = Reader::new(bytes);
        let bad = |offset: usize, e: InvalidField| DecodeError::Invalid {
            offset,
            field: e.field,
            reason: e.reason,
        };
        let at = r.pos();
        if r.array::<4>("magic")? != FLAG_FRAME_MAGIC {
            return Err(DecodeError::BadMagic {
                offset: at,
                expected: "EDSF",
            });
        }
        let at = r.pos();
        let version = r.u8("version")?;
        if version != FLAG_FRAME_VERSION {
            return Err(DecodeError::UnsupportedVersion {
                offset: at,
                version,
            });
        }
        let at = r.pos();
        let device = short_str(&mut r, "device_id")?;
        check_device_id(device.as_bytes()).map_err(|e| bad(at, e))?;
        let device_id = DeviceId::new(device).map_err(|e| bad(at, e))?;
        let key_id = r.array("key_id")?;
        let sequence = r.u64("sequence")?;
        let timestamp_ms = r.u64("timestamp_ms")?;
        let record_hash = r.array("record_hash")?;
        let at = r.pos();
        let len = r.u8("class")? as usize;
        let class = r.take(len, "class")?;
        check_class(class).map_err(|e| bad(at, e))?;
        let class =
            (!class.is_empty()).then(|| String::from_utf8(class.to_vec()).expect("checked ASCII"));
        let deviation = r.i32("deviation_um")?;
        let deviation_um = (deviation != UNKNOWN_DEVIATION).then_some(deviation);
        let at = r.pos();
        let location = match r.u8("location.tag")? {
            TAG_NONE => FrameLocation::Unknown,
            TAG_LOCAL => FrameLocation::Local {
                x_mm: r.i32("location.x_mm")?,
                y_mm: r.i32("location.y_mm")?,
                z_mm: r.i32("location.z_mm")?,
            },
            TAG_WGS84 => {
                let lat_at = r.pos();
                let lat_e7 = r.i32("location.lat_e7")?;
                check_lat_lon(lat_e7, 0).map_err(|e| bad(lat_at, e))?;
                let lon_at = r.pos();
                let lon_e7 = r.i32("location.lon_e7")?;
                check_lat_lon(0, lon_e7).map_err(|e| bad(lon_at, e))?;
                let alt = r.i32("location.alt_mm")?;
                FrameLocation::Wgs84 {
                    lat_e7,
                    lon_e7,
                    alt_mm: (alt != UNKNOWN_ALTITUDE).then_some(alt),
                }
            }
            tag => {
                return Err(bad(
                    at,
                    invalid("location.tag", format!("tag {tag} is not 0, 1 or 2")),
                ))
            }
        };
        let signature = r.array("signature")?;
        r.finish("flag frame")?;
        Ok((
            FlagFrame {
                device_id,
                key_id,
                sequence,
                timestamp_ms,
                record_hash,
                class,
                deviation_um,
                location,
            },
            signature,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(location: FrameLocation) -> FlagFrame {
        FlagFrame {
            device_id: DeviceId::new("vessel-01").unwrap(),
            key_id: [0xd8; 16],
            sequence: 3,
            timestamp_ms: 1_765_000_003_000,
            record_hash: [0x0d; 32],
            class: Some("crack".into()),
            deviation_um: Some(31_500),
            location,
        }
    }

    fn locations() -> [FrameLocation; 3] {
        [
            FrameLocation::Unknown,
            FrameLocation::Local {
                x_mm: 1500,
                y_mm: -2000,
                z_mm: 300,
            },
            FrameLocation::Wgs84 {
                lat_e7: 535_462_000,
                lon_e7: 99_857_000,
                alt_mm: None,
            },
        ]
    }

    fn worst_case() -> FlagFrame {
        FlagFrame {
            device_id: DeviceId::new("d".repeat(64)).unwrap(),
            class: Some("c".repeat(MAX_CLASS_LEN)),
            location: FrameLocation::Wgs84 {
                lat_e7: -MAX_LAT_E7,
                lon_e7: MAX_LON_E7,
                alt_mm: Some(-1),
            },
            ..sample(FrameLocation::Unknown)
        }
    }

    #[test]
    fn round_trip_and_every_truncation_fails() {
        for loc in locations() {
            for (class, dev) in [(Some("crack".to_string()), Some(-7)), (None, None)] {
                let f = FlagFrame {
                    class,
                    deviation_um: dev,
                    ..sample(loc)
                };
                let bytes = f.encode(&[5; 64]).unwrap();
                assert_eq!(bytes.len(), f.encoded_len());
                assert_eq!(FlagFrame::decode(&bytes).unwrap(), (f.clone(), [5; 64]));
                assert_eq!(
                    f.signing_bytes().unwrap(),
                    [FLAG_FRAME_SIGNING_CONTEXT, &bytes[..bytes.len() - 64]].concat()
                );
                for n in 0..bytes.len() {
                    let e = FlagFrame::decode(&bytes[..n]).unwrap_err();
                    assert_eq!(e.code(), "truncated", "prefix {n}: {e}");
                }
                let mut long = bytes.clone();
                long.push(0);
                let e = FlagFrame::decode(&long).unwrap_err();
                assert_eq!(e.code(), "trailing_bytes");
                assert_eq!(e.offset(), bytes.len());
            }
        }
    }

    #[test]
    fn sizes_fit_the_vdes_profile() {
        let worst = worst_case().encode(&[0; 64]).unwrap();
        assert_eq!((worst.len(), MAX_FLAG_FRAME_BYTES), (248, 248));
        // The VDES link profile's max_message_bytes.
        assert!(worst.len() <= 256);
        let min = FlagFrame {
            device_id: DeviceId::new("d").unwrap(),
            class: None,
            ..sample(FrameLocation::Unknown)
        };
        assert_eq!(min.encoded_len(), MIN_FLAG_FRAME_BYTES);
        assert_eq!(MIN_FLAG_FRAME_BYTES, 141);
        // Typical: "vessel-01", "crack", a local position.
        assert_eq!(sample(locations()[1]).encoded_len(), 166);
    }

    #[test]
    fn bad_magic_version_tag_class_and_ranges_are_malformed() {
        // Offsets for device id "vessel-01" and class "crack": device id length 5, key id 15,
        // sequence 31, timestamp 39, record hash 47, class length 79, deviation 85, location
        // tag 89, latitude 90, longitude 94, altitude 98, signature 102.
        let bytes = sample(locations()[2]).encode(&[5; 64]).unwrap();
        let flip = |i: usize, v: u8| {
            let mut b = bytes.clone();
            b[i] = v;
            FlagFrame::decode(&b).unwrap_err()
        };
        assert!(matches!(
            flip(0, b'X'),
            DecodeError::BadMagic { offset: 0, .. }
        ));
        assert!(matches!(
            flip(4, 2),
            DecodeError::UnsupportedVersion {
                offset: 4,
                version: 2
            }
        ));
        let malformed_at = |e: DecodeError, offset: usize| {
            assert_eq!((e.code(), e.offset()), ("malformed", offset), "{e}");
        };
        malformed_at(flip(6, b'-'), 5); // a device id starts with a letter or digit
        malformed_at(flip(80, b'C'), 79); // class: upper case
        malformed_at(flip(79, 33), 79); // class longer than 32 bytes
        malformed_at(flip(89, 3), 89); // location tag
        malformed_at(flip(90, 0x7f), 90); // latitude beyond 90°
        malformed_at(flip(94, 0x80), 94); // longitude beyond 180°
        assert_eq!(flip(79, 200).code(), "truncated"); // the class runs past the end
    }

    #[test]
    fn sentinels_decode_to_unknown_and_cannot_be_encoded_as_values() {
        let f = FlagFrame {
            class: None,
            deviation_um: None,
            location: FrameLocation::Wgs84 {
                lat_e7: 0,
                lon_e7: 0,
                alt_mm: None,
            },
            ..sample(FrameLocation::Unknown)
        };
        let (back, _) = FlagFrame::decode(&f.encode(&[0; 64]).unwrap()).unwrap();
        assert_eq!(back, f);
        let bad = [
            FlagFrame {
                class: Some(String::new()),
                ..f.clone()
            },
            FlagFrame {
                deviation_um: Some(i32::MIN),
                ..f.clone()
            },
            FlagFrame {
                location: FrameLocation::Wgs84 {
                    lat_e7: 0,
                    lon_e7: 0,
                    alt_mm: Some(i32::MIN),
                },
                ..f.clone()
            },
            FlagFrame {
                location: FrameLocation::Wgs84 {
                    lat_e7: MAX_LAT_E7 + 1,
                    lon_e7: 0,
                    alt_mm: None,
                },
                ..f.clone()
            },
            FlagFrame {
                class: Some("x".repeat(MAX_CLASS_LEN + 1)),
                ..f.clone()
            },
        ];
        for b in bad {
            assert!(b.encode(&[0; 64]).is_err(), "{b:?}");
        }
    }
}
