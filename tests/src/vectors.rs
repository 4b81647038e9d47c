//! Golden vectors: a short valid chain with blobs and a key rotation, and one deliberately broken
//! bundle per failure kind. Everything is deterministic (fixed seeds, fixed timestamps), so the
//! committed copy in `tests/vectors/` must equal what [`write_all`] produces byte for byte.
//!
//! Each case is a folder `<name>/` holding `bundle/` (an evidence bundle), `case.json` (what
//! `eds-verify` must say, and with which keys) and, for some, `trusted-keys.txt`.

use std::path::Path;

pub mod sig;

use ed25519_dalek::SigningKey;
use eds_proto::checkpoint::Checkpoint;
use eds_proto::record::{
    BlobDescriptor, DeviceId, KeyRotation, RecordBody, RecordKind, ReferenceModel,
    GENESIS_PREV_HASH,
};
use eds_shared::bundle::{device_origin, BundleWriter};
use eds_shared::keys::key_id;
use eds_shared::merkle;
use eds_shared::note_sig::sign_checkpoint;
use eds_shared::sign::{blob_hash, sign_record, SignedRecord};

/// Seed of the device's first key (trusted by the regulator).
pub const K1_SEED: [u8; 32] = [1; 32];
/// Seed of the key that the rotation record at sequence 2 introduces.
pub const K2_SEED: [u8; 32] = [2; 32];
/// Seed of an attacker's key.
pub const KX_SEED: [u8; 32] = [0x58; 32];
/// Device of the valid chain.
pub const DEVICE: &str = "vessel-01";
const T0: u64 = 1_765_000_000_000;

/// A record under construction, before signing.
#[derive(Debug, Clone)]
pub struct Draft {
    /// Body to sign (key_id is set from the signing key).
    pub body: RecordBody,
    /// Blob contents by name.
    pub blobs: Vec<(String, Vec<u8>)>,
}

fn blob(name: &str, media: &str, content: &[u8]) -> (BlobDescriptor, (String, Vec<u8>)) {
    (
        BlobDescriptor {
            name: name.into(),
            media_type: media.into(),
            length: content.len() as u64,
            blake3: blob_hash(content),
        },
        (name.into(), content.to_vec()),
    )
}

/// The drafts of the valid chain: 5 records, blobs on 0, 1 and 4, rotation K1 → K2 at 2.
pub fn drafts(device: &str) -> Vec<Draft> {
    let k2 = SigningKey::from_bytes(&K2_SEED).verifying_key();
    let report = br#"{"compliant_pct":98.5,"max_deviation_mm":7.2,"mean_deviation_mm":1.1,"point_count":120000,"threshold_mm":10.0}"#;
    let png = b"\x89PNG\r\n\x1a\n-not-a-real-image-but-bytes-are-bytes";
    let mut out = Vec::new();
    for seq in 0..5u64 {
        let (kind, blobs, payload) = match seq {
            0 => (
                RecordKind::MissionStart,
                vec![blob(
                    "mission.json",
                    "application/json",
                    b"{\"mission\":\"hull-2026-12\"}",
                )],
                vec![],
            ),
            1 => (
                RecordKind::Report,
                vec![
                    blob("heatmap.png", "image/png", png),
                    blob("report.json", "application/json", report),
                ],
                vec![],
            ),
            2 => (
                RecordKind::KeyRotation,
                vec![],
                KeyRotation {
                    new_public_key: k2.to_bytes(),
                }
                .encode(),
            ),
            3 => (
                RecordKind::Flag,
                vec![],
                br#"{"deviation_mm":31.0,"class":"dent"}"#.to_vec(),
            ),
            _ => (
                RecordKind::MissionEnd,
                vec![blob("summary.json", "application/json", b"{\"records\":5}")],
                vec![],
            ),
        };
        let (descs, contents): (Vec<_>, Vec<_>) = blobs.into_iter().unzip();
        out.push(Draft {
            body: RecordBody {
                kind,
                device_id: DeviceId::new(device).expect("device id"),
                key_id: [0; 16],
                sequence: seq,
                timestamp_ms: T0 + seq * 1000,
                prev_hash: GENESIS_PREV_HASH,
                sensor_serial: "LIVOX-MID360 4711".into(),
                reference_model: Some(ReferenceModel {
                    name: "AC20-FZK-Haus.ifc".into(),
                    blake3: blob_hash(b"design model placeholder bytes"),
                }),
                software_version: "eds/0.1.0".into(),
                blobs: descs,
                payload,
            },
            blobs: contents,
        });
    }
    out
}

/// Signs drafts in order, chaining prev_hash, with the key schedule of the valid chain (K1 up to
/// and including the rotation at 2, K2 after) unless `key_for` overrides it.
pub fn sign_chain(drafts: &[Draft], key_for: &dyn Fn(u64) -> SigningKey) -> Vec<SignedRecord> {
    let mut prev = GENESIS_PREV_HASH;
    drafts
        .iter()
        .map(|d| {
            let key = key_for(d.body.sequence);
            let mut body = d.body.clone();
            body.key_id = key_id(&key.verifying_key());
            body.prev_hash = prev;
            let s = sign_record(body, &key).expect("valid draft");
            prev = s.hash;
            s
        })
        .collect()
}

/// Signs one body as is (prev_hash and sequence untouched).
pub fn sign_one(body: &RecordBody, key: &SigningKey) -> SignedRecord {
    let mut body = body.clone();
    body.key_id = key_id(&key.verifying_key());
    sign_record(body, key).expect("valid body")
}

/// The valid chain's key schedule.
pub fn schedule(seq: u64) -> SigningKey {
    SigningKey::from_bytes(if seq <= 2 { &K1_SEED } else { &K2_SEED })
}

/// Signed checkpoint over `records` (the first `size` of them), by `key`.
pub fn checkpoint(device: &str, records: &[SignedRecord], size: usize, key: &SigningKey) -> String {
    let leaves: Vec<_> = records[..size]
        .iter()
        .map(|r| merkle::leaf_hash(&r.hash))
        .collect();
    let origin = device_origin(device);
    let cp =
        Checkpoint::new(origin.clone(), size as u64, merkle::root(&leaves)).expect("checkpoint");
    sign_checkpoint(&cp, &origin, key).expect("sign checkpoint")
}

/// Writes a bundle with `records` (raw encoded bytes, in the given order), the blobs of `drafts`
/// and `checkpoint`.
pub fn write_bundle(dir: &Path, records: &[Vec<u8>], drafts: &[Draft], checkpoint: Option<&str>) {
    let mut w = BundleWriter::create(dir).expect("create bundle");
    for r in records {
        w.add_record(r).expect("add record");
    }
    for d in drafts {
        for (_, content) in &d.blobs {
            w.add_blob(content).expect("add blob");
        }
    }
    for seed in [K1_SEED, K2_SEED] {
        w.add_public_key(&SigningKey::from_bytes(&seed).verifying_key())
            .expect("key");
    }
    if let Some(cp) = checkpoint {
        w.set_checkpoint(cp).expect("checkpoint");
    }
    w.finish().expect("finish bundle");
}

/// What `eds-verify` must answer for a case.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Expect {
    /// Human-readable description of the tampering.
    pub description: String,
    /// Public keys (hex) to pass as `--pubkey`.
    pub pubkeys: Vec<String>,
    /// Whether `trusted-keys.txt` (beside `bundle/`) is passed as `--trusted-keys`.
    pub trusted_keys_file: bool,
    /// Expected exit status.
    pub exit: i32,
    /// Expected reason code (None when valid).
    pub code: Option<String>,
    /// Expected sequence of the failing record.
    pub sequence: Option<u64>,
    /// Expected position of the failing record in records.bin.
    pub index: Option<usize>,
    /// Files beside `bundle/` passed as `--checkpoint` (later checkpoints or receipts), in order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<String>,
    /// Values passed as `--witness-key` (`[NAME=]HEX`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub witness_keys: Vec<String>,
}

fn hexkey(seed: [u8; 32]) -> String {
    hex::encode(SigningKey::from_bytes(&seed).verifying_key().as_bytes())
}

/// Writes every case into `out/<case>/`.
pub fn write_all(out: &Path) {
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    let k1 = SigningKey::from_bytes(&K1_SEED);
    let k2 = SigningKey::from_bytes(&K2_SEED);
    let kx = SigningKey::from_bytes(&KX_SEED);
    let raw = |c: &[SignedRecord]| c.iter().map(|r| r.bytes.clone()).collect::<Vec<_>>();
    let good_cp = checkpoint(DEVICE, &chain, 5, &k2);

    let case = |name: &str,
                desc: &str,
                records: Vec<Vec<u8>>,
                cp: Option<String>,
                code: Option<(&str, Option<usize>, Option<u64>)>| {
        let dir = out.join(name);
        write_bundle(&dir.join("bundle"), &records, &d, cp.as_deref());
        let e = Expect {
            description: desc.into(),
            pubkeys: vec![hexkey(K1_SEED)],
            trusted_keys_file: false,
            exit: if code.is_some() { 1 } else { 0 },
            code: code.map(|c| c.0.to_string()),
            index: code.and_then(|c| c.1),
            sequence: code.and_then(|c| c.2),
            checkpoints: Vec::new(),
            witness_keys: Vec::new(),
        };
        write_expect(&dir, &e);
        dir
    };

    case(
        "valid",
        "5 records with blobs and a key rotation K1 -> K2 at sequence 2; trust K1 only",
        raw(&chain),
        Some(good_cp.clone()),
        None,
    );

    // bad_signature: a signature byte flipped; and a field changed without re-signing.
    let mut r = raw(&chain);
    let n = r[1].len();
    r[1][n - 10] ^= 0x01;
    case(
        "bad_signature",
        "one bit of record 1's signature flipped",
        r,
        Some(good_cp.clone()),
        Some(("bad_signature", Some(1), Some(1))),
    );
    let mut r = raw(&chain);
    let pos = find(&r[3], b"LIVOX");
    r[3][pos] = b'X';
    case(
        "bad_signature_field_edit",
        "sensor serial of record 3 edited without re-signing",
        r,
        Some(good_cp.clone()),
        Some(("bad_signature", Some(3), Some(3))),
    );

    // unknown / re-signed / revoked / retired keys.
    let dir = case(
        "unknown_key",
        "the regulator trusts another key",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("unknown_key", Some(0), Some(0))),
    );
    let mut e = read_expect(&dir);
    e.pubkeys = vec![hexkey(KX_SEED)];
    write_expect(&dir, &e);
    let forged = sign_chain(&d, &|_| kx.clone());
    let forged_cp = checkpoint(DEVICE, &forged, 5, &kx);
    let dir = case("resigned_other_key", "the whole chain re-signed end to end with an attacker key, whose public key is in the bundle", raw(&forged), Some(forged_cp), Some(("unknown_key", Some(0), Some(0))));
    std::fs::write(
        dir.join("bundle/keys")
            .join(format!("{}.pub", hex::encode(key_id(&kx.verifying_key())))),
        format!("{}\n", hexkey(KX_SEED)),
    )
    .expect("write attacker key");
    let dir = case(
        "revoked_key",
        "K1 is revoked in the trusted-keys file",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("revoked_key", Some(0), Some(0))),
    );
    std::fs::write(
        dir.join("trusted-keys.txt"),
        format!(
            "# revoked after a device theft\n{} revoked\n",
            hexkey(K1_SEED)
        ),
    )
    .expect("trusted keys");
    let mut e = read_expect(&dir);
    e.pubkeys = vec![];
    e.trusted_keys_file = true;
    write_expect(&dir, &e);
    let retired = sign_chain(&d, &|s| {
        if s <= 3 {
            schedule(s.min(2))
        } else {
            k2.clone()
        }
    });
    case(
        "retired_key",
        "record 3 signed with K1 after the rotation to K2 at sequence 2",
        raw(&retired),
        Some(checkpoint(DEVICE, &retired, 5, &k2)),
        Some(("revoked_key", Some(3), Some(3))),
    );

    // genesis
    case(
        "wrong_genesis_missing",
        "record 0 removed: the chain starts at sequence 1",
        raw(&chain[1..]),
        Some(good_cp.clone()),
        Some(("wrong_genesis", Some(0), Some(1))),
    );
    let mut body0 = chain[0].record.body.clone();
    body0.prev_hash = [0xab; 32];
    let mut c = chain.clone();
    c[0] = sign_one(&body0, &k1);
    case(
        "wrong_genesis_prev",
        "sequence 0 carries a non-zero prev_hash (validly signed)",
        raw(&c),
        Some(good_cp.clone()),
        Some(("wrong_genesis", Some(0), Some(0))),
    );

    // links and order
    let mut body3 = chain[3].record.body.clone();
    body3.prev_hash = chain[1].hash;
    let mut c = chain.clone();
    c[3] = sign_one(&body3, &k2);
    case(
        "prev_hash_mismatch",
        "record 3 validly signed but linked to record 1",
        raw(&c),
        Some(good_cp.clone()),
        Some(("prev_hash_mismatch", Some(3), Some(3))),
    );
    let mut r = raw(&chain);
    r.remove(2);
    case(
        "sequence_gap",
        "record 2 withheld from the middle",
        r,
        Some(good_cp.clone()),
        Some(("sequence_gap", Some(2), Some(3))),
    );
    let mut r = raw(&chain);
    r.swap(2, 3);
    case(
        "reordered",
        "records 2 and 3 swapped",
        r,
        Some(good_cp.clone()),
        Some(("sequence_gap", Some(2), Some(3))),
    );
    let mut r = raw(&chain);
    r.insert(3, r[2].clone());
    case(
        "duplicate",
        "record 2 duplicated",
        r,
        Some(good_cp.clone()),
        Some(("sequence_regression", Some(3), Some(2))),
    );
    let mut r = raw(&chain);
    r.push(r[1].clone());
    case(
        "replay",
        "an old record (1) replayed after the head",
        r,
        Some(good_cp.clone()),
        Some(("sequence_regression", Some(5), Some(1))),
    );
    let mut body3 = chain[3].record.body.clone();
    body3.timestamp_ms = chain[2].record.body.timestamp_ms - 1;
    let mut c = chain.clone();
    c[3] = sign_one(&body3, &k2);
    c[4] = sign_chain_from(&d[4], c[3].hash, &k2);
    case(
        "timestamp_regression",
        "record 3's timestamp is 1 ms before record 2's (validly signed)",
        raw(&c),
        Some(checkpoint(DEVICE, &c, 5, &k2)),
        Some(("timestamp_regression", Some(3), Some(3))),
    );
    let mut body2 = chain[2].record.body.clone();
    body2.kind = RecordKind::Note;
    body2.payload = b"a second story".to_vec();
    let fork = sign_one(&body2, &k1);
    let mut r = raw(&chain);
    r.insert(3, fork.bytes.clone());
    case(
        "equivocation",
        "a second, different, validly signed record with sequence 2",
        r,
        Some(good_cp.clone()),
        Some(("equivocation", Some(3), Some(2))),
    );
    let other = sign_chain(&drafts("vessel-02"), &schedule);
    let mut r = raw(&chain[..3]);
    r.extend(raw(&other[3..]));
    case(
        "spliced_device",
        "records 3-4 taken from another device's chain",
        r,
        Some(good_cp.clone()),
        Some(("device_mismatch", Some(3), Some(3))),
    );

    // blobs
    let report_hash = hex::encode(d[1].body.blobs[1].blake3);
    let dir = case(
        "blob_missing",
        "report.json of record 1 removed",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("blob_missing", Some(1), Some(1))),
    );
    std::fs::remove_file(dir.join("bundle/blobs").join(&report_hash)).expect("rm blob");
    let dir = case(
        "blob_hash_mismatch",
        "one byte of report.json changed (same length)",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("blob_hash_mismatch", Some(1), Some(1))),
    );
    let p = dir.join("bundle/blobs").join(&report_hash);
    let mut b = std::fs::read(&p).expect("blob");
    b[20] ^= 0x20;
    std::fs::write(&p, b).expect("blob");
    let dir = case(
        "blob_length_mismatch",
        "a byte appended to report.json",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("blob_length_mismatch", Some(1), Some(1))),
    );
    let mut b = d[1].blobs[1].1.clone();
    b.push(b'\n');
    std::fs::write(dir.join("bundle/blobs").join(&report_hash), b).expect("blob");

    // bytes
    let mut r = raw(&chain);
    r[1][0] = b'X';
    case(
        "malformed",
        "record 1's magic changed",
        r,
        Some(good_cp.clone()),
        Some(("malformed", Some(1), None)),
    );
    let mut r = raw(&chain);
    r[1].push(0);
    case(
        "trailing_bytes",
        "one byte appended inside record 1's frame",
        r,
        Some(good_cp.clone()),
        Some(("trailing_bytes", Some(1), None)),
    );
    let dir = case(
        "truncated",
        "records.bin cut in the middle of the last record",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("truncated", Some(4), None)),
    );
    let p = dir.join("bundle/records.bin");
    let b = std::fs::read(&p).expect("records");
    std::fs::write(&p, &b[..b.len() - 30]).expect("records");
    case(
        "empty_chain",
        "records.bin holds no record",
        vec![],
        Some(good_cp.clone()),
        Some(("empty_chain", Some(0), None)),
    );

    // signature and key edge cases
    let mut r = raw(&chain);
    add_order_to_s(&mut r[1]);
    case(
        "non_reduced_s",
        "record 1's S replaced by S + L (same signature modulo L, not reduced)",
        r,
        Some(good_cp.clone()),
        Some(("bad_signature", Some(1), Some(1))),
    );
    let dir = case(
        "not_current_key",
        "record 3 signed by a key the regulator trusts (KX) that is not the chain's current key",
        raw(&sign_chain(&d, &|s| {
            if s == 3 {
                kx.clone()
            } else {
                schedule(s)
            }
        })),
        Some(good_cp.clone()),
        Some(("unknown_key", Some(3), Some(3))),
    );
    let mut e = read_expect(&dir);
    e.pubkeys.push(hexkey(KX_SEED));
    write_expect(&dir, &e);
    let mut dr = d.clone();
    dr[2].body.payload = vec![0u8; 32]; // y = 0: a point of small order
    let weak = sign_chain(&dr, &schedule);
    case(
        "rotation_weak_key",
        "the rotation at sequence 2 introduces a small-order (weak) key",
        raw(&weak),
        Some(good_cp.clone()),
        Some(("malformed", Some(2), Some(2))),
    );
    let mut dr = d.clone();
    dr[2].body.payload = SigningKey::from_bytes(&K1_SEED)
        .verifying_key()
        .to_bytes()
        .to_vec();
    let selfrot = sign_chain(&dr, &|s| schedule(s.min(2)));
    case(
        "rotation_to_same_key",
        "the rotation at sequence 2 introduces the key already in force",
        raw(&selfrot),
        Some(good_cp.clone()),
        Some(("malformed", Some(2), Some(2))),
    );
    let mut r = raw(&chain);
    let n = r[3].len();
    r[3][n - 1] ^= 0x01;
    let dir = case(
        "bad_signature_then_truncated",
        "record 3's signature broken and the last record cut: the earlier failure is reported",
        r,
        Some(good_cp.clone()),
        Some(("bad_signature", Some(3), Some(3))),
    );
    let p = dir.join("bundle/records.bin");
    let b = std::fs::read(&p).expect("records");
    std::fs::write(&p, &b[..b.len() - 30]).expect("records");
    let dir = case(
        "frame_length_out_of_range",
        "record 2's frame length prefix set to 200000",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("malformed", Some(2), None)),
    );
    let p = dir.join("bundle/records.bin");
    let mut b = std::fs::read(&p).expect("records");
    let off = 8 + 4 + chain[0].bytes.len() + 4 + chain[1].bytes.len();
    b[off..off + 4].copy_from_slice(&200_000u32.to_be_bytes());
    std::fs::write(&p, &b).expect("records");
    let dir = case(
        "bad_stream_magic",
        "records.bin does not start with EDSRECS1",
        raw(&chain),
        Some(good_cp.clone()),
        Some(("malformed", None, None)),
    );
    let p = dir.join("bundle/records.bin");
    let mut b = std::fs::read(&p).expect("records");
    b[7] = b'2';
    std::fs::write(&p, &b).expect("records");
    case("valid_stale_checkpoint", "valid: the checkpoint covers only the first 4 of 5 records (the last one is not protected against withholding)", raw(&chain), Some(checkpoint(DEVICE, &chain, 4, &k2)), None);
    let last_rot = sign_chain(&d[..3], &schedule);
    let dir = case("valid_rotation_last", "valid: the chain ends with the rotation; the checkpoint is signed by the new key K2, which has signed no record yet", raw(&last_rot), Some(checkpoint(DEVICE, &last_rot, 3, &k2)), None);
    // Only the blobs its three records reference (an unreferenced blob is `unknown_file`).
    let summary = hex::encode(d[4].body.blobs[0].blake3);
    std::fs::remove_file(dir.join("bundle/blobs").join(summary)).expect("rm blob");

    // checkpoint
    case(
        "records_withheld",
        "the last record withheld (the checkpoint commits to 5)",
        raw(&chain[..4]),
        Some(good_cp.clone()),
        Some(("records_withheld", None, None)),
    );
    case(
        "checkpoint_missing",
        "no checkpoint.txt",
        raw(&chain),
        None,
        Some(("checkpoint_missing", None, None)),
    );
    case(
        "checkpoint_invalid",
        "checkpoint signed by an attacker key",
        raw(&chain),
        Some(checkpoint(DEVICE, &chain, 5, &kx)),
        Some(("checkpoint_invalid", None, None)),
    );
    case(
        "checkpoint_mismatch",
        "checkpoint validly signed over a different 5-record history",
        raw(&chain),
        Some(checkpoint(DEVICE, &c, 5, &k2)),
        Some(("checkpoint_mismatch", None, None)),
    );

    case(
        "checkpoint_retired_key",
        "checkpoint of all 5 records signed by K1, which the rotation at sequence 2 retired (K1 is still trusted by the regulator): a retired key cannot vouch for a later tree",
        raw(&chain),
        Some(checkpoint(DEVICE, &chain, 5, &k1)),
        Some(("checkpoint_invalid", None, None)),
    );
    case(
        "valid_checkpoint_before_rotation",
        "valid: the checkpoint covers the first 2 records and is signed by K1, the key in force for them",
        raw(&chain),
        Some(checkpoint(DEVICE, &chain, 2, &k1)),
        None,
    );

    // crafted signatures (formats.md §2 "Signature validity")
    for (name, desc, records, cp, code) in sig::cases(&d) {
        case(name, desc, raw(&records), Some(cp), code);
    }
    write_unsigned_part_cases(out);
    write_later_checkpoint_cases(out);
}

/// Seed of the cloud's countersigning (witness) key.
pub const CLOUD_SEED: [u8; 32] = [0x0c; 32];
/// The cloud's signed-note key name.
pub const CLOUD_NAME: &str = "edgesentry/cloud";

/// Writes the valid bundle into `out/<name>/bundle` and its `case.json`; returns the case folder.
fn valid_case(out: &Path, name: &str, desc: &str, code: Option<&str>) -> std::path::PathBuf {
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    let raw: Vec<Vec<u8>> = chain.iter().map(|r| r.bytes.clone()).collect();
    let cp = checkpoint(DEVICE, &chain, 5, &SigningKey::from_bytes(&K2_SEED));
    let dir = out.join(name);
    write_bundle(&dir.join("bundle"), &raw, &d, Some(&cp));
    write_expect(
        &dir,
        &Expect {
            description: desc.into(),
            pubkeys: vec![hexkey(K1_SEED)],
            trusted_keys_file: false,
            exit: if code.is_some() { 1 } else { 0 },
            code: code.map(str::to_string),
            sequence: None,
            index: None,
            checkpoints: Vec::new(),
            witness_keys: Vec::new(),
        },
    );
    dir
}

/// The bundle's unsigned parts (manifest.json, keys/, README.txt) altered, and files that do
/// not belong in a bundle: each is cross-checked against the verified chain (docs/formats.md §6).
pub fn write_unsigned_part_cases(out: &Path) {
    let manifest = |dir: &Path| dir.join("bundle").join(eds_shared::bundle::MANIFEST_FILE);
    let edit_manifest = |dir: &Path, f: &dyn Fn(&mut serde_json::Value)| {
        let p = manifest(dir);
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&p).expect("manifest")).expect("json");
        f(&mut v);
        std::fs::write(&p, serde_json::to_string_pretty(&v).expect("json") + "\n")
            .expect("manifest");
    };
    let dir = valid_case(
        out,
        "manifest_records_mismatch",
        "manifest.json states 6 records; the chain holds 5",
        Some("manifest_mismatch"),
    );
    edit_manifest(&dir, &|v| v["records"] = 6.into());
    let dir = valid_case(
        out,
        "manifest_not_json",
        "manifest.json is not JSON",
        Some("manifest_mismatch"),
    );
    std::fs::write(manifest(&dir), "records: 5\n").expect("manifest");
    let dir = valid_case(
        out,
        "manifest_foreign_key",
        "manifest.json lists the attacker key KX among public_keys (and keys/ holds it)",
        Some("manifest_mismatch"),
    );
    edit_manifest(&dir, &|v| {
        v["public_keys"]
            .as_array_mut()
            .expect("array")
            .push(hexkey(KX_SEED).into())
    });
    let kx = SigningKey::from_bytes(&KX_SEED).verifying_key();
    let kx_file = format!("{}.pub", hex::encode(key_id(&kx)));
    std::fs::write(
        dir.join("bundle/keys").join(&kx_file),
        format!("{}\n", hexkey(KX_SEED)),
    )
    .expect("key");
    let dir = valid_case(
        out,
        "manifest_unknown_field",
        "manifest.json gains a field eds-verify cannot check (\"device_id\": \"vessel-99\")",
        Some("manifest_mismatch"),
    );
    edit_manifest(&dir, &|v| v["device_id"] = "vessel-99".into());
    let dir = valid_case(
        out,
        "key_file_altered",
        "keys/<K2 id>.pub holds the attacker key KX instead of K2",
        Some("key_file_mismatch"),
    );
    let k2 = SigningKey::from_bytes(&K2_SEED).verifying_key();
    std::fs::write(
        dir.join("bundle/keys")
            .join(format!("{}.pub", hex::encode(key_id(&k2)))),
        format!("{}\n", hexkey(KX_SEED)),
    )
    .expect("key");
    let dir = valid_case(
        out,
        "key_file_extra",
        "keys/ holds the attacker key KX (under its own key id), the manifest does not list it",
        Some("key_file_mismatch"),
    );
    std::fs::write(
        dir.join("bundle/keys").join(&kx_file),
        format!("{}\n", hexkey(KX_SEED)),
    )
    .expect("key");
    let dir = valid_case(
        out,
        "readme_altered",
        "README.txt tells the regulator to verify with the attacker key",
        Some("readme_mismatch"),
    );
    std::fs::write(
        dir.join("bundle/README.txt"),
        format!(
            "Verify with: eds-verify THIS_FOLDER --pubkey {}\n",
            hexkey(KX_SEED)
        ),
    )
    .expect("readme");
    let dir = valid_case(
        out,
        "unknown_file",
        "an unexplained file notes.txt beside records.bin",
        Some("unknown_file"),
    );
    std::fs::write(dir.join("bundle/notes.txt"), "all fine\n").expect("extra file");
    let dir = valid_case(
        out,
        "unknown_blob",
        "blobs/ holds a blob no record references",
        Some("unknown_file"),
    );
    let extra = b"an attachment no record commits to";
    std::fs::write(
        dir.join("bundle/blobs").join(hex::encode(blob_hash(extra))),
        extra,
    )
    .expect("extra blob");
    let dir = valid_case(
        out,
        "valid_minimal",
        "valid: only records.bin, blobs/ and checkpoint.txt (manifest.json, keys/ and README.txt are optional)",
        None,
    );
    let b = dir.join("bundle");
    std::fs::remove_file(b.join("manifest.json")).expect("rm");
    std::fs::remove_file(b.join("README.txt")).expect("rm");
    std::fs::remove_dir_all(b.join("keys")).expect("rm");
}

/// A receipt as the cloud answers `POST /v1/devices/{device}/checkpoints`: the device's
/// checkpoint with the cloud's signature added.
pub fn receipt(device: &str, records: &[SignedRecord], size: usize, key: &SigningKey) -> String {
    let note = checkpoint(device, records, size, key);
    let cloud = SigningKey::from_bytes(&CLOUD_SEED);
    let cosigned = eds_shared::note_sig::add_signature(&note, CLOUD_NAME, &cloud).expect("cosign");
    let leaves: Vec<_> = records[..size]
        .iter()
        .map(|r| merkle::leaf_hash(&r.hash))
        .collect();
    let v = serde_json::json!({
        "device_id": device,
        "size": size,
        "root": hex::encode(merkle::root(&leaves)),
        "checkpoint": cosigned,
        "cloud_public_key": hex::encode(cloud.verifying_key().as_bytes()),
        "cloud_name": CLOUD_NAME,
    });
    serde_json::to_string_pretty(&v).expect("json") + "\n"
}

/// A bundle checked against later checkpoints and receipts given with `--checkpoint`.
pub fn write_later_checkpoint_cases(out: &Path) {
    let d = drafts(DEVICE);
    let chain = sign_chain(&d, &schedule);
    let k2 = SigningKey::from_bytes(&K2_SEED);
    let witness = format!(
        "{CLOUD_NAME}={}",
        hex::encode(
            SigningKey::from_bytes(&CLOUD_SEED)
                .verifying_key()
                .as_bytes()
        )
    );
    let set_later = |dir: &Path, files: &[(&str, String)], witnesses: Vec<String>| {
        for (name, text) in files {
            std::fs::write(dir.join(name), text).expect("later checkpoint");
        }
        let mut e = read_expect(dir);
        e.checkpoints = files.iter().map(|(n, _)| n.to_string()).collect();
        e.witness_keys = witnesses;
        write_expect(dir, &e);
    };
    let dir = valid_case(
        out,
        "valid_later_checkpoints",
        "valid: consistent with a countersigned checkpoint of size 3 (the note) and the cloud's receipt of size 5 (the JSON answer), witness key given",
        None,
    );
    set_later(
        &dir,
        &[
            (
                "later-checkpoint.txt",
                eds_shared::note_sig::add_signature(
                    &checkpoint(DEVICE, &chain, 3, &k2),
                    CLOUD_NAME,
                    &SigningKey::from_bytes(&CLOUD_SEED),
                )
                .expect("cosign"),
            ),
            ("receipt.json", receipt(DEVICE, &chain, 5, &k2)),
        ],
        vec![witness.clone()],
    );

    // Withheld: a bundle of the first 4 records with its own (older) checkpoint of size 4 is
    // valid on its own; the receipt of size 5 shows the fifth record was withheld.
    let dir = out.join("later_checkpoint_withheld");
    let raw: Vec<Vec<u8>> = chain[..4].iter().map(|r| r.bytes.clone()).collect();
    write_bundle(
        &dir.join("bundle"),
        &raw,
        &d[..4],
        Some(&checkpoint(DEVICE, &chain, 4, &k2)),
    );
    write_expect(
        &dir,
        &Expect {
            description: "the last record withheld and the bundle's own checkpoint rolled back to size 4; the cloud's receipt of size 5 reveals it".into(),
            pubkeys: vec![hexkey(K1_SEED)],
            trusted_keys_file: false,
            exit: 1,
            code: Some("records_withheld".into()),
            sequence: None,
            index: None,
            checkpoints: Vec::new(),
            witness_keys: Vec::new(),
        },
    );
    set_later(
        &dir,
        &[("receipt.json", receipt(DEVICE, &chain, 5, &k2))],
        vec![witness.clone()],
    );

    // Forked: a validly signed other history (record 3 differs) in a later checkpoint of size 4.
    let mut body3 = chain[3].record.body.clone();
    body3.payload = br#"{"deviation_mm":3.0,"class":"none"}"#.to_vec();
    let mut other = chain.clone();
    other[3] = sign_one(&body3, &k2);
    let dir = valid_case(
        out,
        "later_checkpoint_fork",
        "a later device checkpoint of size 4 over another history (record 3 differs): the bundle is not the history the checkpoint saw",
        Some("checkpoint_mismatch"),
    );
    set_later(
        &dir,
        &[("later-checkpoint.txt", checkpoint(DEVICE, &other, 4, &k2))],
        Vec::new(),
    );
}

/// Signs one draft linked to `prev` (keeps its sequence).
fn sign_chain_from(d: &Draft, prev: [u8; 32], key: &SigningKey) -> SignedRecord {
    let mut body = d.body.clone();
    body.prev_hash = prev;
    sign_one(&body, key)
}

/// Adds the group order L to the signature's S (little-endian, bytes 32..64 of the signature at
/// the record's end): the same value modulo L, but not reduced.
fn add_order_to_s(record: &mut [u8]) {
    const L: [u8; 32] = [
        0xed, 0xd3, 0xf5, 0x5c, 0x1a, 0x63, 0x12, 0x58, 0xd6, 0x9c, 0xf7, 0xa2, 0xde, 0xf9, 0xde,
        0x14, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x10,
    ];
    let n = record.len();
    let s = &mut record[n - 32..];
    let mut carry = 0u16;
    for i in 0..32 {
        let v = s[i] as u16 + L[i] as u16 + carry;
        s[i] = v as u8;
        carry = v >> 8;
    }
}

fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len())
        .position(|w| w == needle)
        .expect("needle present")
}

fn write_expect(dir: &Path, e: &Expect) {
    let text = serde_json::to_string_pretty(e).expect("json") + "\n";
    std::fs::write(dir.join("case.json"), text).expect("case.json");
}

/// Reads a case's `case.json`.
pub fn read_expect(dir: &Path) -> Expect {
    let text = std::fs::read_to_string(dir.join("case.json")).expect("case.json");
    serde_json::from_str(&text).expect("case.json parses")
}
