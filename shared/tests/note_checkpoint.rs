//! Signed notes and checkpoints: round trips, known answers (including the Go
//! `golang.org/x/mod/sumdb/note` reference note) and rejection of malformed or forged input.

use base64::engine::general_purpose::STANDARD;
use base64::Engine as _;
use ed25519_dalek::{SigningKey, VerifyingKey};
use eds_proto::checkpoint::{Checkpoint, CheckpointError};
use eds_proto::note::{NoteFormatError, SignedNote};
use eds_shared::merkle::{consistency_proof, inclusion_proof, leaf_hash, root, Hash};
use eds_shared::note_sig::{
    add_signature, key_id, sign_checkpoint, sign_note, verify_checkpoint, verify_note, NoteError,
    NoteVerifier,
};
use sha2::{Digest, Sha256};

const DEMO_NAME: &str = "edgesentry/device/demo-01";

fn demo_key() -> SigningKey {
    SigningKey::from_bytes(&[7u8; 32])
}

fn verifier(name: &str, key: &SigningKey) -> NoteVerifier {
    NoteVerifier::new(name, key.verifying_key()).expect("valid verifier")
}

fn demo_checkpoint() -> Checkpoint {
    let leaves: Vec<Hash> = (0u8..3).map(|i| leaf_hash(&[i; 32])).collect();
    Checkpoint::new(DEMO_NAME, 3, root(&leaves)).expect("valid checkpoint")
}

/// The worked example of docs/formats-merkle-checkpoint.md, byte for byte.
const DEMO_SIGNED: &str = "edgesentry/device/demo-01\n\
3\n\
uo2Ut/vOyue4HEyAV0/iRzSmkXv5wezWb/Pgw06tRiA=\n\
\n\
\u{2014} edgesentry/device/demo-01 \
oeoPOhb9LU3OH8PrxbmUpcTVNjoGC+700HsOReIH5nu9UgRyTl5fDe2OAWy2o+YshNuxjJpRpeMSJjdOtOcTEdJcWgg=\n";

#[test]
fn worked_example_is_stable() {
    let key = demo_key();
    let signed = sign_checkpoint(&demo_checkpoint(), DEMO_NAME, &key).expect("sign");
    println!("--- worked example ---\n{signed}--- end ---");
    println!(
        "public key (hex): {}",
        hex::encode(key.verifying_key().as_bytes())
    );
    println!(
        "key id (hex): {}",
        hex::encode(key_id(DEMO_NAME, &key.verifying_key()))
    );
    for i in 0u8..3 {
        println!("leaf {i}: {}", hex::encode(leaf_hash(&[i; 32])));
    }
    println!("root (hex): {}", hex::encode(demo_checkpoint().root_hash()));
    assert_eq!(signed, DEMO_SIGNED);
    // The proofs quoted in the document.
    let leaves: Vec<Hash> = (0u8..3).map(|i| leaf_hash(&[i; 32])).collect();
    let hex_all = |v: Vec<Hash>| v.iter().map(hex::encode).collect::<Vec<_>>();
    let h01 = "28fb81e496897e0ce886f08602392e9239b65c659041e5202163e58ad898f444";
    assert_eq!(hex::encode(root(&leaves[..2])), h01);
    assert_eq!(
        hex_all(inclusion_proof(&leaves, 0).expect("proof")),
        [hex::encode(leaves[1]), hex::encode(leaves[2])]
    );
    assert_eq!(hex_all(inclusion_proof(&leaves, 2).expect("proof")), [h01]);
    assert_eq!(
        hex_all(consistency_proof(&leaves, 2).expect("proof")),
        [hex::encode(leaves[2])]
    );
    let cp = verify_checkpoint(&signed, &[verifier(DEMO_NAME, &key)]).expect("verify");
    assert_eq!(cp, demo_checkpoint());
}

#[test]
fn key_id_known_answer_independent_computation() {
    let key = demo_key().verifying_key();
    let mut h = Sha256::new();
    h.update(DEMO_NAME.as_bytes());
    h.update([0x0A]);
    h.update([0x01]);
    h.update(key.to_bytes());
    let expected = h.finalize();
    assert_eq!(key_id(DEMO_NAME, &key), expected[..4]);
    assert_eq!(verifier(DEMO_NAME, &demo_key()).key_id(), expected[..4]);
    // A different name gives a different ID for the same key.
    assert_ne!(key_id("edgesentry/device/demo-02", &key), expected[..4]);
}

/// `name+hex key id+base64(0x01 || public key)` verifier keys from other implementations.
fn parse_go_vkey(vkey: &str) -> (String, [u8; 4], VerifyingKey) {
    let mut parts = vkey.splitn(3, '+');
    let name = parts.next().expect("name").to_owned();
    let id: [u8; 4] = hex::decode(parts.next().expect("id"))
        .expect("hex")
        .try_into()
        .expect("4 bytes");
    let raw = STANDARD.decode(parts.next().expect("key")).expect("base64");
    assert_eq!(raw[0], 0x01, "Ed25519 type byte");
    let pk: [u8; 32] = raw[1..].try_into().expect("32 bytes");
    (name, id, VerifyingKey::from_bytes(&pk).expect("point"))
}

const GO_TEXT: &str = "If you think cryptography is the answer to your problem,\n\
then you don't know what your problem is.\n";
const GO_NOTE: &str = "If you think cryptography is the answer to your problem,\n\
then you don't know what your problem is.\n\
\n\
\u{2014} PeterNeumann x08go/ZJkuBS9UG/SffcvIAQxVBtiFupLLr8pAcElZInNIuGUgYN1FFYC2pZSNXgKvqfqdngotpRZb6KE6RyyBwJnAM=\n";

#[test]
fn go_sumdb_note_known_answer() {
    let (name, id, vk) =
        parse_go_vkey("PeterNeumann+c74f20a3+ARpc2QcUPDhMQegwxbzhKqiBfsVkmqq/LDE4izWy10TW");
    assert_eq!(key_id(&name, &vk), id);
    let v = NoteVerifier::new(name.clone(), vk).expect("verifier");
    let verified = verify_note(GO_NOTE, std::slice::from_ref(&v)).expect("Go note verifies");
    assert_eq!(verified.text(), GO_TEXT);
    assert_eq!(verified.verified_by(), std::slice::from_ref(&name));
    // Ed25519 is deterministic: signing with the published private key reproduces the note.
    let skey = STANDARD
        .decode("AYEKFALVFGyNhPJEMzD1QIDr+Y7hfZx09iUvxdXHKDFz")
        .expect("base64");
    assert_eq!(skey[0], 0x01);
    let seed: [u8; 32] = skey[1..].try_into().expect("32-byte seed");
    let sk = SigningKey::from_bytes(&seed);
    assert_eq!(sk.verifying_key(), vk);
    assert_eq!(sign_note(GO_TEXT, &name, &sk).expect("sign"), GO_NOTE);
    let tampered = GO_NOTE.replace("cryptography", "cryptographY");
    assert!(matches!(
        verify_note(&tampered, &[v]),
        Err(NoteError::InvalidSignature { .. })
    ));
    // The example key of the signed-note specification.
    let (name, id, vk) =
        parse_go_vkey("example.com/foo+530d903a+AekyeRrm56hApGFkyQR4ZCbV54Id2LKaANYcrnKv3U2k");
    assert_eq!(key_id(&name, &vk), id);
}

#[test]
fn sign_verify_round_trip_and_cosignature() {
    let key = demo_key();
    let witness = SigningKey::from_bytes(&[9u8; 32]);
    let text = "hello\n\nworld\n";
    let signed = sign_note(text, DEMO_NAME, &key).expect("sign");
    let note = verify_note(&signed, &[verifier(DEMO_NAME, &key)]).expect("verify");
    assert_eq!(note.text(), text);
    // The same verifier listed twice is not ambiguous.
    let twice = [verifier(DEMO_NAME, &key), verifier(DEMO_NAME, &key)];
    assert_eq!(verify_note(&signed, &twice).expect("verify").text(), text);
    let cosigned = add_signature(&signed, "witness.example/w1", &witness).expect("cosign");
    let both = [
        verifier(DEMO_NAME, &key),
        verifier("witness.example/w1", &witness),
    ];
    assert_eq!(
        verify_note(&cosigned, &both)
            .expect("verify")
            .verified_by()
            .len(),
        2
    );
    // Unknown signatures are ignored, and reported.
    let only_device = verify_note(&cosigned, &both[..1]).expect("verify");
    assert_eq!(only_device.unknown_signatures().len(), 1);
    // Same key under another name is "unknown", not a failure, and alone it is not enough.
    assert_eq!(
        verify_note(&signed, &[verifier("other/name", &key)]),
        Err(NoteError::NoKnownSignature)
    );
    // Signing twice with the same name and key is a duplicate.
    assert!(add_signature(&signed, DEMO_NAME, &key).is_err());
}

#[test]
fn forged_or_mismatched_signatures_are_rejected() {
    let key = demo_key();
    let other = SigningKey::from_bytes(&[8u8; 32]);
    let signed = sign_checkpoint(&demo_checkpoint(), DEMO_NAME, &key).expect("sign");
    let good = [verifier(DEMO_NAME, &key)];

    // Wrong key: key ID does not match, so the only signature is unknown.
    let err = verify_checkpoint(&signed, &[verifier(DEMO_NAME, &other)]).unwrap_err();
    assert_eq!(err.code(), "no_known_signature");

    // Tampered body (size 3 -> 4): the known signature fails.
    let tampered = signed.replacen("\n3\n", "\n4\n", 1);
    let err = verify_checkpoint(&tampered, &good).unwrap_err();
    assert_eq!(err.code(), "invalid_signature");

    // Right name and key ID, signature bytes from a different key (forged key ID).
    let forged = sign_note(&demo_checkpoint().to_body(), DEMO_NAME, &other).expect("sign");
    let mut parsed = SignedNote::parse(&forged)
        .expect("parse")
        .signatures()
        .to_vec();
    parsed[0].key_id = key_id(DEMO_NAME, &key.verifying_key());
    let forged = SignedNote::new(demo_checkpoint().to_body(), parsed)
        .expect("note")
        .to_text();
    assert_eq!(
        verify_checkpoint(&forged, &good).unwrap_err().code(),
        "invalid_signature"
    );

    // A valid signature by a key trusted for another origin does not vouch for this one.
    let foreign =
        sign_note(&demo_checkpoint().to_body(), "edgesentry/device/x", &other).expect("sign");
    let err = verify_checkpoint(&foreign, &[verifier("edgesentry/device/x", &other)]).unwrap_err();
    assert_eq!(err.code(), "origin_mismatch");
    assert_eq!(
        sign_checkpoint(&demo_checkpoint(), "edgesentry/device/x", &other)
            .unwrap_err()
            .code(),
        "origin_mismatch"
    );
}

fn expect_format_err(signed: &str, code: &str) {
    let v = [verifier(DEMO_NAME, &demo_key())];
    let err = verify_checkpoint(signed, &v).expect_err(signed);
    assert_eq!(err.code(), code, "{signed:?}: {err}");
}

#[test]
fn malformed_notes_are_rejected_with_clear_errors() {
    let signed = sign_checkpoint(&demo_checkpoint(), DEMO_NAME, &demo_key()).expect("sign");
    let (body, sig_line) = signed.split_once("\n\n").expect("separator");
    let body = format!("{body}\n");

    expect_format_err(&body, "note_missing_separator");
    expect_format_err(&format!("{body}\n"), "note_no_signatures");
    expect_format_err(&signed.replace('\n', "\r\n"), "note_control_character");
    expect_format_err(&signed[..signed.len() - 1], "note_unterminated_signature");
    expect_format_err(&format!("{signed}{sig_line}"), "note_duplicate_signature");
    expect_format_err(
        &signed.replace('\u{2014}', "-"),
        "note_malformed_signature_line",
    );
    expect_format_err(
        &signed.replace(&format!("{DEMO_NAME} "), "demo+01 "),
        "note_invalid_key_name",
    );
    let b64 = sig_line.rsplit(' ').next().expect("b64").trim_end();
    expect_format_err(
        &signed.replace(b64, &b64[..b64.len() - 1]),
        "note_invalid_base64",
    );
    expect_format_err(
        &signed.replace(b64, &b64.replace('=', "")),
        "note_invalid_base64",
    );
    expect_format_err(&signed.replace(b64, "AAAA"), "note_signature_too_short");
    expect_format_err(&signed.replace(b64, "AAAAAAA="), "no_known_signature");
    let huge = format!("{}\n{signed}", "x".repeat(70_000));
    expect_format_err(&huge, "note_too_large");
    assert!(matches!(
        SignedNote::parse_bytes(b"\xff\n\n\xe2\x80\x94 k AAAAAQI=\n"),
        Err(NoteFormatError::InvalidUtf8)
    ));
    assert_eq!(
        sign_note("no newline", DEMO_NAME, &demo_key())
            .unwrap_err()
            .code(),
        "note_bad_text"
    );
    assert_eq!(
        sign_note("a\n", "bad name", &demo_key())
            .unwrap_err()
            .code(),
        "invalid_key_name"
    );
    assert!(NoteVerifier::new("", demo_key().verifying_key()).is_err());
}

/// Signs `body` as a note (so the signature is valid) and returns the checkpoint error code.
fn body_err(body: &str) -> String {
    let key = demo_key();
    match sign_note(body, DEMO_NAME, &key) {
        Err(e) => e.code().to_owned(),
        Ok(signed) => match verify_checkpoint(&signed, &[verifier(DEMO_NAME, &key)]) {
            Ok(cp) => panic!("{body:?} accepted as {cp:?}"),
            Err(e) => e.code().to_owned(),
        },
    }
}

#[test]
fn malformed_checkpoint_bodies_are_rejected() {
    let root = STANDARD.encode(demo_checkpoint().root_hash());
    let ok = format!("{DEMO_NAME}\n3\n{root}\n");
    assert_eq!(Checkpoint::parse(&ok), Ok(demo_checkpoint()));
    assert_eq!(demo_checkpoint().to_body(), ok);

    let cases = [
        (format!("{DEMO_NAME}\n03\n{root}\n"), "checkpoint_bad_size"),
        (format!("{DEMO_NAME}\n00\n{root}\n"), "checkpoint_bad_size"),
        (format!("{DEMO_NAME}\n+3\n{root}\n"), "checkpoint_bad_size"),
        (format!("{DEMO_NAME}\n3 \n{root}\n"), "checkpoint_bad_size"),
        (
            format!("{DEMO_NAME}\n18446744073709551616\n{root}\n"),
            "checkpoint_size_overflow",
        ),
        (
            format!("{DEMO_NAME}\n3\n{}\n", root.trim_end_matches('=')),
            "checkpoint_bad_root_encoding",
        ),
        (
            format!("{DEMO_NAME}\n3\n{}\n", STANDARD.encode([1u8; 31])),
            "checkpoint_bad_root_length",
        ),
        (
            format!("{DEMO_NAME}\n3\n{}\n", STANDARD.encode([1u8; 33])),
            "checkpoint_bad_root_length",
        ),
        (
            format!("{DEMO_NAME}\n3\n-{}\n", &root[1..]),
            "checkpoint_bad_root_encoding",
        ),
        (
            format!("{DEMO_NAME}\n3\n\n{root}\n"),
            "checkpoint_empty_line",
        ),
        (
            format!("{DEMO_NAME}\n3\n{root}\n\next\n"),
            "checkpoint_empty_line",
        ),
        (format!("{DEMO_NAME}\n3\n"), "checkpoint_too_few_lines"),
        (
            format!("{DEMO_NAME}\n3\n3\n{root}\n"),
            "checkpoint_bad_root_encoding",
        ),
        (
            format!("{DEMO_NAME}\n3\n{root}\n\u{7f}\n"),
            "checkpoint_control_character",
        ),
        (
            format!("{DEMO_NAME}\n3\n{root}\ta\n"),
            "note_control_character",
        ),
        (
            format!("\n{DEMO_NAME}\n3\n{root}\n"),
            "checkpoint_empty_line",
        ),
    ];
    for (body, code) in &cases {
        assert_eq!(body_err(body), *code, "{body:?}");
    }
    assert_eq!(
        Checkpoint::parse(&format!("{DEMO_NAME}\n3\n{root}")),
        Err(CheckpointError::MissingFinalNewline)
    );
    // The origin must equal the signer's name, so a lookalike origin fails.
    let lookalike = format!("{DEMO_NAME}x\n3\n{root}\n");
    assert_eq!(body_err(&lookalike), "origin_mismatch");
    // Extension lines round-trip.
    let ext = Checkpoint::with_extensions(
        DEMO_NAME,
        3,
        *demo_checkpoint().root_hash(),
        vec!["k v".into()],
    )
    .expect("valid");
    let signed = sign_checkpoint(&ext, DEMO_NAME, &demo_key()).expect("sign");
    let back = verify_checkpoint(&signed, &[verifier(DEMO_NAME, &demo_key())]).expect("verify");
    assert_eq!(back.extensions(), ["k v".to_owned()]);
    assert!(Checkpoint::new("", 1, [0; 32]).is_err());
    assert!(Checkpoint::new("a\nb", 1, [0; 32]).is_err());
}
