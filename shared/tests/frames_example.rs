//! The worked examples of docs/formats.md §12 (uplink frames), generated from the code: the
//! flag frame and the beacon of one flag record, field by field. The test fails when the
//! document and the code disagree; it prints the tables to paste (`--nocapture`).

use ed25519_dalek::SigningKey;
use eds_proto::frames::{BeaconAlert, FlagFrame};
use eds_proto::record::{RecordBody, RecordKind};
use eds_proto::DeviceId;
use eds_shared::frames::{
    beacon_from_record, device_tag, flag_frame_from_record, sign_flag_frame, verify_flag_frame,
};
use eds_shared::keys::{key_id, KeyStatus, TrustedKeys};
use eds_shared::sign::{sign_record, SignedRecord};

/// The payload of the example's flag record.
const PAYLOAD: &str =
    r#"{"deviation_mm":31.5,"class":"crack","location":{"x_m":1.5,"y_m":-2.0,"z_m":0.3}}"#;

/// K1 of the golden vectors (formats §10).
fn k1() -> SigningKey {
    SigningKey::from_bytes(&[1; 32])
}

fn flag_record() -> SignedRecord {
    let body = RecordBody {
        kind: RecordKind::Flag,
        device_id: DeviceId::new("vessel-01").unwrap(),
        key_id: key_id(&k1().verifying_key()),
        sequence: 3,
        timestamp_ms: 1_765_000_003_000,
        prev_hash: [0x11; 32],
        sensor_serial: String::new(),
        reference_model: None,
        software_version: "eds/0.1.0".into(),
        blobs: vec![],
        payload: PAYLOAD.as_bytes().to_vec(),
    };
    sign_record(body, &k1()).unwrap()
}

/// `| offset | bytes | field | hex |` rows, cutting `bytes` at the given field lengths.
fn rows(bytes: &[u8], fields: &[(usize, &str)]) -> Vec<String> {
    let mut at = 0;
    let mut out = Vec::new();
    for (len, name) in fields {
        out.push(format!(
            "| {at} | {len} | {name} | `{}` |",
            hex::encode(&bytes[at..at + len])
        ));
        at += len;
    }
    assert_eq!(at, bytes.len(), "the fields cover the whole frame");
    out
}

fn assert_documented(what: &str, lines: &[String]) {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/formats.md"))
        .expect("docs/formats.md");
    println!("--- {what} ---");
    for l in lines {
        println!("{l}");
    }
    let missing: Vec<_> = lines.iter().filter(|l| !doc.contains(l.as_str())).collect();
    assert!(
        missing.is_empty(),
        "docs/formats.md lacks these lines of the {what}: {missing:#?}"
    );
}

#[test]
fn flag_frame_worked_example_is_documented() {
    let rec = flag_record();
    let frame = flag_frame_from_record(&rec.record, &rec.hash).unwrap();
    let bytes = sign_flag_frame(&frame, &k1()).unwrap();
    let mut keys = TrustedKeys::new();
    keys.insert(k1().verifying_key(), KeyStatus::Active);
    assert_eq!(verify_flag_frame(&bytes, &keys).unwrap(), frame);
    assert_eq!(bytes.len(), frame.encoded_len());
    let mut lines = rows(
        &bytes,
        &[
            (4, "magic \"EDSF\""),
            (1, "version = 1"),
            (1, "device_id length"),
            (9, "device_id \"vessel-01\""),
            (16, "key_id (K1)"),
            (8, "sequence = 3"),
            (8, "timestamp_ms = 1765000003000"),
            (32, "record_hash"),
            (1, "class length"),
            (5, "class \"crack\""),
            (4, "deviation_um = 31500"),
            (1, "location tag = 1 (local)"),
            (4, "x_mm = 1500"),
            (4, "y_mm = -2000"),
            (4, "z_mm = 300"),
            (64, "signature"),
        ],
    );
    lines.push(format!(
        "The whole frame ({} bytes): `{}`",
        bytes.len(),
        hex::encode(&bytes)
    ));
    assert_documented("flag frame example", &lines);
    // The frame decodes to what the record's payload said.
    let (decoded, _) = FlagFrame::decode(&bytes).unwrap();
    assert_eq!(decoded.class.as_deref(), Some("crack"));
}

#[test]
fn beacon_worked_example_is_documented() {
    let rec = flag_record();
    let b = beacon_from_record(&rec.record, &rec.hash, BeaconAlert::Flag);
    let bytes = b.encode();
    let mut lines = rows(
        &bytes,
        &[
            (1, "type_version = 0xE1"),
            (6, "device_tag of \"vessel-01\""),
            (4, "sequence = 3"),
            (8, "head_hash_prefix"),
            (1, "alert = 1 (flag)"),
            (2, "deviation_mm = 32"),
            (4, "timestamp_s = 1765000003"),
        ],
    );
    lines.push(format!("The whole beacon: `{}`", hex::encode(bytes)));
    lines.push(format!(
        "`device_tag(\"vessel-01\")` = `{}`",
        hex::encode(device_tag(&DeviceId::new("vessel-01").unwrap()))
    ));
    lines.push(format!(
        "The flag record's hash: `{}`",
        hex::encode(rec.hash)
    ));
    assert_documented("beacon example", &lines);
}
