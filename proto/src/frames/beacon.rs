//! The AIS beacon, version 1 (docs/formats.md §12.3): 26 bytes, unsigned.

use crate::codec::{Reader, Writer};
use crate::record::{invalid, InvalidField};
use crate::DecodeError;

/// Byte 0 of every beacon: type `0xE` (EdgeSentry beacon) in the high nibble, version 1 in the
/// low nibble.
pub const BEACON_TYPE_VERSION: u8 = 0xE1;
/// Length of an encoded beacon.
pub const BEACON_LEN: usize = 26;
/// Length of a device tag.
pub const DEVICE_TAG_LEN: usize = 6;
/// Domain prefix of the device tag hash:
/// `device_tag = BLAKE3(DEVICE_TAG_CONTEXT || device_id)[..6]` (computed in `eds-shared`).
pub const DEVICE_TAG_CONTEXT: &[u8] = b"edgesentry/device-tag/v1\x00";
/// Length of the record hash prefix a beacon carries.
pub const HEAD_HASH_PREFIX_LEN: usize = 8;
/// `deviation_mm` value meaning "unknown".
pub const UNKNOWN_BEACON_DEVIATION: u16 = 0xFFFF;
/// Largest deviation a beacon can state; larger ones saturate to it.
pub const MAX_BEACON_DEVIATION_MM: u16 = 0xFFFE;

/// Six bytes naming a device in a beacon.
pub type DeviceTag = [u8; DEVICE_TAG_LEN];

/// Why a beacon was sent. The numeric codes are part of the format; codes 4–255 are reserved
/// (a decoder rejects them as `malformed`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum BeaconAlert {
    /// Alive; the record named is the device's head.
    Heartbeat = 0,
    /// The record named is a structural-change flag.
    Flag = 1,
    /// The record named starts a mission.
    MissionStart = 2,
    /// The record named ends a mission.
    MissionEnd = 3,
}

impl BeaconAlert {
    /// Every alert, in code order.
    pub const ALL: [BeaconAlert; 4] = [
        BeaconAlert::Heartbeat,
        BeaconAlert::Flag,
        BeaconAlert::MissionStart,
        BeaconAlert::MissionEnd,
    ];

    /// The one-byte code.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Alert from its code; `None` for a reserved code.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.code() == code)
    }

    /// Lower-case name used in JSON (`heartbeat`, `flag`, `mission_start`, `mission_end`).
    pub fn name(self) -> &'static str {
        match self {
            BeaconAlert::Heartbeat => "heartbeat",
            BeaconAlert::Flag => "flag",
            BeaconAlert::MissionStart => "mission_start",
            BeaconAlert::MissionEnd => "mission_end",
        }
    }
}

/// A beacon: which device, which record (low 32 bits of its sequence and the first 8 bytes of
/// its hash), why, and when. Nothing in it is authenticated; the signed record it names
/// authenticates it once that record is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Beacon {
    /// `BLAKE3(DEVICE_TAG_CONTEXT || device_id)[..6]`.
    pub device_tag: DeviceTag,
    /// Low 32 bits of the record's sequence.
    pub sequence: u32,
    /// First 8 bytes of the record's hash.
    pub head_hash_prefix: [u8; HEAD_HASH_PREFIX_LEN],
    /// Why the beacon was sent.
    pub alert: BeaconAlert,
    /// Deviation magnitude in whole millimetres, at most [`MAX_BEACON_DEVIATION_MM`] (larger
    /// values are encoded as that); `None` when unknown (encoded as 0xFFFF).
    pub deviation_mm: Option<u16>,
    /// Unix time in seconds (the record's timestamp).
    pub timestamp_s: u32,
}

impl Beacon {
    /// The 26-byte encoding. A `deviation_mm` above [`MAX_BEACON_DEVIATION_MM`] is encoded as
    /// that maximum.
    pub fn encode(&self) -> [u8; BEACON_LEN] {
        let mut w = Writer::with_capacity(BEACON_LEN);
        w.u8(BEACON_TYPE_VERSION);
        w.bytes(&self.device_tag);
        w.u32(self.sequence);
        w.bytes(&self.head_hash_prefix);
        w.u8(self.alert.code());
        w.u16(
            self.deviation_mm
                .map_or(UNKNOWN_BEACON_DEVIATION, |d| d.min(MAX_BEACON_DEVIATION_MM)),
        );
        w.u32(self.timestamp_s);
        w.buf.try_into().expect("a beacon is 26 bytes")
    }

    /// Decodes one beacon occupying all of `bytes`.
    pub fn decode(bytes: &[u8]) -> Result<Beacon, DecodeError> {
        let mut r = Reader::new(bytes);
        let b = Self::decode_from(&mut r)?;
        r.finish("beacon")?;
        Ok(b)
    }

    /// Decodes back-to-back beacons (an upload body): at least one, each exactly
    /// [`BEACON_LEN`] bytes. On failure, the index of the offending beacon and the error with
    /// its offset counted from the start of `bytes`.
    pub fn decode_concatenated(bytes: &[u8]) -> Result<Vec<Beacon>, (usize, DecodeError)> {
        if bytes.is_empty() {
            return Err((0, Self::decode(bytes).expect_err("empty input")));
        }
        bytes
            .chunks(BEACON_LEN)
            .enumerate()
            .map(|(i, chunk)| Self::decode(chunk).map_err(|e| (i, e.shifted(i * BEACON_LEN))))
            .collect()
    }

    fn decode_from(r: &mut Reader<'_>) -> Result<Beacon, DecodeError> {
        let bad = |offset: usize, e: InvalidField| DecodeError::Invalid {
            offset,
            field: e.field,
            reason: e.reason,
        };
        let at = r.pos();
        let tv = r.u8("type_version")?;
        if tv != BEACON_TYPE_VERSION {
            return Err(if tv >> 4 == BEACON_TYPE_VERSION >> 4 {
                DecodeError::UnsupportedVersion {
                    offset: at,
                    version: tv & 0x0f,
                }
            } else {
                DecodeError::BadMagic {
                    offset: at,
                    expected: "0xE1",
                }
            });
        }
        let device_tag = r.array("device_tag")?;
        let sequence = r.u32("sequence")?;
        let head_hash_prefix = r.array("head_hash_prefix")?;
        let at = r.pos();
        let code = r.u8("alert")?;
        let alert = BeaconAlert::from_code(code)
            .ok_or_else(|| bad(at, invalid("alert", format!("code {code} is reserved"))))?;
        let deviation = r.u16("deviation_mm")?;
        let timestamp_s = r.u32("timestamp_s")?;
        Ok(Beacon {
            device_tag,
            sequence,
            head_hash_prefix,
            alert,
            deviation_mm: (deviation != UNKNOWN_BEACON_DEVIATION).then_some(deviation),
            timestamp_s,
        })
    }

    /// A deviation in millimetres as a beacon states it: the magnitude rounded to whole
    /// millimetres, saturating at [`MAX_BEACON_DEVIATION_MM`]; `None` when not finite.
    pub fn deviation_from_mm(deviation_mm: f64) -> Option<u16> {
        deviation_mm.is_finite().then(|| {
            deviation_mm
                .abs()
                .round()
                .min(f64::from(MAX_BEACON_DEVIATION_MM)) as u16
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Beacon {
        Beacon {
            device_tag: [1, 2, 3, 4, 5, 6],
            sequence: 0x0102_0304,
            head_hash_prefix: [0xab; 8],
            alert: BeaconAlert::Flag,
            deviation_mm: Some(32),
            timestamp_s: 1_765_000_003,
        }
    }

    #[test]
    fn round_trip_and_every_truncation_fails() {
        for alert in BeaconAlert::ALL {
            for deviation_mm in [None, Some(0), Some(MAX_BEACON_DEVIATION_MM)] {
                let b = Beacon {
                    alert,
                    deviation_mm,
                    ..sample()
                };
                let bytes = b.encode();
                assert_eq!(Beacon::decode(&bytes).unwrap(), b);
                for n in 0..bytes.len() {
                    let e = Beacon::decode(&bytes[..n]).unwrap_err();
                    assert_eq!(e.code(), "truncated", "prefix {n}: {e}");
                }
                let mut long = bytes.to_vec();
                long.push(0);
                assert_eq!(Beacon::decode(&long).unwrap_err().code(), "trailing_bytes");
            }
        }
    }

    #[test]
    fn size_fits_the_ais_profile() {
        let len = sample().encode().len();
        assert_eq!((len, BEACON_LEN), (26, 26));
        // The AIS link profile's max_message_bytes: a 3-slot message 8.
        assert!(len <= 68);
    }

    #[test]
    fn bad_type_version_and_reserved_alerts_are_malformed() {
        let bytes = sample().encode();
        let flip = |i: usize, v: u8| {
            let mut b = bytes;
            b[i] = v;
            Beacon::decode(&b).unwrap_err()
        };
        assert!(matches!(
            flip(0, 0x21),
            DecodeError::BadMagic { offset: 0, .. }
        ));
        assert!(matches!(
            flip(0, 0xE2),
            DecodeError::UnsupportedVersion {
                offset: 0,
                version: 2
            }
        ));
        for code in 4..=255 {
            let e = flip(19, code);
            assert_eq!((e.code(), e.offset()), ("malformed", 19), "{e}");
        }
    }

    #[test]
    fn deviation_saturates_and_unknown_round_trips() {
        assert_eq!(Beacon::deviation_from_mm(-31.5), Some(32));
        assert_eq!(
            Beacon::deviation_from_mm(1e9),
            Some(MAX_BEACON_DEVIATION_MM)
        );
        assert_eq!(Beacon::deviation_from_mm(f64::NAN), None);
        let b = Beacon {
            deviation_mm: Some(u16::MAX),
            ..sample()
        };
        let back = Beacon::decode(&b.encode()).unwrap();
        assert_eq!(back.deviation_mm, Some(MAX_BEACON_DEVIATION_MM));
    }

    #[test]
    fn concatenated_beacons_report_the_offending_one() {
        let one = sample().encode();
        let mut body = [one, one, one].concat();
        assert_eq!(Beacon::decode_concatenated(&body).unwrap().len(), 3);
        body[2 * BEACON_LEN + 19] = 9;
        let (i, e) = Beacon::decode_concatenated(&body).unwrap_err();
        assert_eq!(
            (i, e.code(), e.offset()),
            (2, "malformed", 2 * BEACON_LEN + 19)
        );
        let (i, e) = Beacon::decode_concatenated(&body[..BEACON_LEN + 5]).unwrap_err();
        assert_eq!((i, e.code()), (1, "truncated"));
        let (i, e) = Beacon::decode_concatenated(&[]).unwrap_err();
        assert_eq!((i, e.code()), (0, "truncated"));
    }
}
