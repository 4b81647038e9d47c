//! Property tests: every valid record round-trips byte-exactly, and no input makes the decoder
//! panic.

use eds_proto::record::{BlobDescriptor, DeviceId, Record, RecordBody, RecordKind, ReferenceModel};
use proptest::prelude::*;

fn arb_record() -> impl Strategy<Value = Record> {
    let blob = (
        "[a-z][a-z0-9_.-]{0,20}",
        "[a-z]{1,10}/[a-z0-9.+-]{1,20}",
        any::<u64>(),
        any::<[u8; 32]>(),
    )
        .prop_map(|(name, media_type, length, blake3)| BlobDescriptor {
            name,
            media_type,
            length,
            blake3,
        });
    (
        (
            prop::sample::select(RecordKind::ALL.to_vec()),
            "[A-Za-z0-9][A-Za-z0-9._:-]{0,63}",
            any::<[u8; 16]>(),
            any::<u64>(),
            any::<u64>(),
            any::<[u8; 32]>(),
        ),
        (
            "[ -~]{0,128}",
            proptest::option::of(("[^\\p{Cc}]{1,60}", any::<[u8; 32]>())),
            "[!-~]{1,64}",
            prop::collection::vec(blob, 0..6),
            prop::collection::vec(any::<u8>(), 0..300),
            any::<[u8; 32]>(),
            any::<[u8; 32]>(),
        ),
    )
        .prop_map(
            |(
                (kind, dev, key_id, sequence, timestamp_ms, prev_hash),
                (serial, model, sw, mut blobs, payload, s1, s2),
            )| {
                blobs.sort_by(|a, b| a.name.cmp(&b.name));
                blobs.dedup_by(|a, b| a.name == b.name);
                let payload = if kind == RecordKind::KeyRotation {
                    vec![7; 32]
                } else {
                    payload
                };
                let mut signature = [0u8; 64];
                signature[..32].copy_from_slice(&s1);
                signature[32..].copy_from_slice(&s2);
                Record {
                    body: RecordBody {
                        kind,
                        device_id: DeviceId::new(dev).unwrap(),
                        key_id,
                        sequence,
                        timestamp_ms,
                        prev_hash,
                        sensor_serial: serial,
                        reference_model: model
                            .filter(|(n, _)| n.len() <= 255)
                            .map(|(name, blake3)| ReferenceModel { name, blake3 }),
                        software_version: sw,
                        blobs,
                        payload,
                    },
                    signature,
                }
            },
        )
}

proptest! {
    #[test]
    fn valid_records_round_trip(rec in arb_record()) {
        let bytes = rec.encode().unwrap();
        let (back, body_len) = Record::decode(&bytes).unwrap();
        prop_assert_eq!(&back, &rec);
        prop_assert_eq!(body_len + 64, bytes.len());
        prop_assert_eq!(back.encode().unwrap(), bytes);
    }

    #[test]
    fn decoder_is_total(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
        let _ = Record::decode(&bytes);
    }

    #[test]
    fn mutated_records_never_panic_and_reencode_canonically(rec in arb_record(), pos in any::<prop::sample::Index>(), val in any::<u8>()) {
        let mut bytes = rec.encode().unwrap();
        let i = pos.index(bytes.len());
        bytes[i] = val;
        if let Ok((back, _)) = Record::decode(&bytes) {
            // Whatever decodes re-encodes to the same bytes: the encoding is canonical.
            prop_assert_eq!(back.encode().unwrap(), bytes);
        }
    }
}
