//! Property tests of the uplink frames: every valid flag frame and beacon round-trips
//! byte-exactly within its size bound, and no input makes a decoder panic.

use eds_proto::frames::{
    Beacon, BeaconAlert, FlagFrame, FrameLocation, BEACON_LEN, MAX_FLAG_FRAME_BYTES, MAX_LAT_E7,
    MAX_LON_E7, MIN_FLAG_FRAME_BYTES,
};
use eds_proto::DeviceId;
use proptest::prelude::*;

fn arb_location() -> impl Strategy<Value = FrameLocation> {
    prop_oneof![
        Just(FrameLocation::Unknown),
        (any::<i32>(), any::<i32>(), any::<i32>())
            .prop_map(|(x_mm, y_mm, z_mm)| FrameLocation::Local { x_mm, y_mm, z_mm }),
        (
            -MAX_LAT_E7..=MAX_LAT_E7,
            -MAX_LON_E7..=MAX_LON_E7,
            proptest::option::of(i32::MIN + 1..=i32::MAX),
        )
            .prop_map(|(lat_e7, lon_e7, alt_mm)| FrameLocation::Wgs84 {
                lat_e7,
                lon_e7,
                alt_mm
            }),
    ]
}

fn arb_frame() -> impl Strategy<Value = (FlagFrame, [u8; 64])> {
    (
        (
            "[A-Za-z0-9][A-Za-z0-9._:-]{0,63}",
            any::<[u8; 16]>(),
            any::<u64>(),
            any::<u64>(),
            any::<[u8; 32]>(),
        ),
        (
            proptest::option::of("[a-z0-9_-]{1,32}"),
            proptest::option::of(i32::MIN + 1..=i32::MAX),
            arb_location(),
            any::<[u8; 32]>(),
            any::<[u8; 32]>(),
        ),
    )
        .prop_map(
            |(
                (dev, key_id, sequence, timestamp_ms, record_hash),
                (class, deviation_um, location, s1, s2),
            )| {
                let mut signature = [0u8; 64];
                signature[..32].copy_from_slice(&s1);
                signature[32..].copy_from_slice(&s2);
                (
                    FlagFrame {
                        device_id: DeviceId::new(dev).unwrap(),
                        key_id,
                        sequence,
                        timestamp_ms,
                        record_hash,
                        class,
                        deviation_um,
                        location,
                    },
                    signature,
                )
            },
        )
}

fn arb_beacon() -> impl Strategy<Value = Beacon> {
    (
        any::<[u8; 6]>(),
        any::<u32>(),
        any::<[u8; 8]>(),
        prop::sample::select(BeaconAlert::ALL.to_vec()),
        proptest::option::of(0u16..=0xFFFE),
        any::<u32>(),
    )
        .prop_map(
            |(device_tag, sequence, head_hash_prefix, alert, deviation_mm, timestamp_s)| Beacon {
                device_tag,
                sequence,
                head_hash_prefix,
                alert,
                deviation_mm,
                timestamp_s,
            },
        )
}

proptest! {
    #[test]
    fn flag_frames_round_trip_within_bounds((frame, sig) in arb_frame()) {
        let bytes = frame.encode(&sig).unwrap();
        prop_assert!((MIN_FLAG_FRAME_BYTES..=MAX_FLAG_FRAME_BYTES).contains(&bytes.len()));
        prop_assert_eq!(bytes.len(), frame.encoded_len());
        prop_assert_eq!(FlagFrame::decode(&bytes).unwrap(), (frame, sig));
    }

    #[test]
    fn beacons_round_trip(b in arb_beacon()) {
        let bytes = b.encode();
        prop_assert_eq!(bytes.len(), BEACON_LEN);
        prop_assert_eq!(Beacon::decode(&bytes).unwrap(), b);
    }

    #[test]
    fn decoders_are_total(data in prop::collection::vec(any::<u8>(), 0..300)) {
        if let Ok((f, sig)) = FlagFrame::decode(&data) {
            prop_assert_eq!(f.encode(&sig).unwrap(), data.clone());
        }
        if let Ok(b) = Beacon::decode(&data) {
            prop_assert_eq!(b.encode().to_vec(), data.clone());
        }
        let _ = Beacon::decode_concatenated(&data);
    }

    #[test]
    fn a_flipped_byte_never_decodes_to_the_same_frame(
        (frame, sig) in arb_frame(),
        pos in any::<prop::sample::Index>(),
        bit in 0u8..8,
    ) {
        let mut bytes = frame.encode(&sig).unwrap();
        let i = pos.index(bytes.len());
        bytes[i] ^= 1 << bit;
        if let Ok(decoded) = FlagFrame::decode(&bytes) {
            prop_assert_ne!(decoded, (frame, sig));
        }
    }
}
