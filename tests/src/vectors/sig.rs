//! Crafted signatures for the golden vectors: what a malicious device holding its own secret key
//! can produce to make verifiers disagree ("Taming the many EdDSAs", Chalkias et al. 2020), each
//! with the verdict of the rule in docs/formats.md §2 (cofactored, canonical encodings, no
//! small-order `R` or key).
//!
//! Signatures are made from the raw scalar of a seed (RFC 8032 §5.1.5 key expansion) with a
//! chosen `R`, so every case is deterministic.

use curve25519_dalek::constants::{ED25519_BASEPOINT_POINT, EIGHT_TORSION};
use curve25519_dalek::edwards::{CompressedEdwardsY, EdwardsPoint};
use curve25519_dalek::scalar::Scalar;
use ed25519_dalek::SigningKey;
use eds_proto::record::{Record, RecordBody};
use eds_shared::keys::key_id;
use eds_shared::sign::{record_hash, SignedRecord};
use sha2::{Digest, Sha512};

/// How the signature's `R` is chosen.
#[derive(Debug, Clone, Copy)]
pub enum Nonce {
    /// `R = [r]B + T` for the 8-torsion point `EIGHT_TORSION[t]` (t = 0: an honest `R`).
    Torsioned(usize),
    /// `R` is the small-order point `EIGHT_TORSION[t]` itself (t = 0: the identity), `S = k·a`:
    /// the cofactorless and the cofactored equations both hold.
    SmallOrder(usize),
    /// `R` is the identity encoded with the sign bit set (x = 0, non-canonical), `S = k·a`.
    NonCanonicalIdentity,
}

/// The secret scalar `a` of a seed (SHA-512, clamped).
pub fn secret_scalar(seed: &[u8; 32]) -> Scalar {
    let h = Sha512::digest(seed);
    let mut a: [u8; 32] = h[..32].try_into().expect("32");
    a[0] &= 248;
    a[31] &= 127;
    a[31] |= 64;
    Scalar::from_bytes_mod_order(a)
}

/// Signs `message` with the key of `seed` and an `R` chosen by `nonce`; `tag` makes `r` unique.
pub fn sign_crafted(seed: &[u8; 32], message: &[u8], nonce: Nonce, tag: &[u8]) -> [u8; 64] {
    let a = secret_scalar(seed);
    let public = SigningKey::from_bytes(seed).verifying_key().to_bytes();
    let r = Scalar::from_bytes_mod_order_wide(
        &Sha512::new()
            .chain_update(b"edgesentry vector nonce")
            .chain_update(tag)
            .chain_update(message)
            .finalize()
            .into(),
    );
    let (r_bytes, r_scalar) = match nonce {
        Nonce::Torsioned(t) => (
            (ED25519_BASEPOINT_POINT * r + EIGHT_TORSION[t])
                .compress()
                .to_bytes(),
            r,
        ),
        Nonce::SmallOrder(t) => (EIGHT_TORSION[t].compress().to_bytes(), Scalar::ZERO),
        Nonce::NonCanonicalIdentity => {
            let mut b = EdwardsPoint::default().compress().to_bytes();
            b[31] |= 0x80;
            debug_assert!(CompressedEdwardsY(b).decompress().is_some());
            (b, Scalar::ZERO)
        }
    };
    let k = Scalar::from_bytes_mod_order_wide(
        &Sha512::new()
            .chain_update(r_bytes)
            .chain_update(public)
            .chain_update(message)
            .finalize()
            .into(),
    );
    let s = r_scalar + k * a;
    let mut sig = [0u8; 64];
    sig[..32].copy_from_slice(&r_bytes);
    sig[32..].copy_from_slice(s.as_bytes());
    sig
}

/// Signs `body` (key_id set from the seed) with a crafted signature.
pub fn sign_record_crafted(body: &RecordBody, seed: &[u8; 32], nonce: Nonce) -> SignedRecord {
    let mut body = body.clone();
    body.key_id = key_id(&SigningKey::from_bytes(seed).verifying_key());
    let mut bytes = body.encode().expect("valid body");
    let tag = body.sequence.to_be_bytes();
    let signature = sign_crafted(seed, &RecordBody::signing_message(&bytes), nonce, &tag);
    bytes.extend_from_slice(&signature);
    let hash = record_hash(&bytes);
    SignedRecord {
        record: Record { body, signature },
        bytes,
        hash,
    }
}

/// A public key with a torsion component: `A + EIGHT_TORSION[1]` for the key of `seed`.
pub fn mixed_order_key(seed: &[u8; 32]) -> [u8; 32] {
    let a = SigningKey::from_bytes(seed).verifying_key().to_edwards();
    (a + EIGHT_TORSION[1]).compress().to_bytes()
}

/// Signs drafts in order like [`super::sign_chain`] with the valid chain's key schedule, the
/// records for which `crafted` gives a nonce signed with it.
fn sign_chain_crafted(
    drafts: &[super::Draft],
    crafted: &dyn Fn(u64) -> Option<Nonce>,
) -> Vec<SignedRecord> {
    let mut prev = eds_proto::record::GENESIS_PREV_HASH;
    drafts
        .iter()
        .map(|d| {
            let seq = d.body.sequence;
            let seed = if seq <= 2 {
                super::K1_SEED
            } else {
                super::K2_SEED
            };
            let mut body = d.body.clone();
            body.prev_hash = prev;
            let s = match crafted(seq) {
                Some(n) => sign_record_crafted(&body, &seed, n),
                None => super::sign_one(&body, &SigningKey::from_bytes(&seed)),
            };
            prev = s.hash;
            s
        })
        .collect()
}

/// A case: name, description, records, checkpoint, expected failure (code, index, sequence).
pub type Case = (
    &'static str,
    &'static str,
    Vec<SignedRecord>,
    String,
    Option<(&'static str, Option<usize>, Option<u64>)>,
);

/// The signature cases of the golden vectors (formats.md §2 "Signature validity").
pub fn cases(d: &[super::Draft]) -> Vec<Case> {
    let k1 = SigningKey::from_bytes(&super::K1_SEED);
    let k2 = SigningKey::from_bytes(&super::K2_SEED);
    let cp = |c: &[SignedRecord]| {
        let key = if c.len() > 2 { &k2 } else { &k1 };
        super::checkpoint(super::DEVICE, c, c.len(), key)
    };
    let at1 = |n: Nonce| move |s: u64| (s == 1).then_some(n);
    let mut out: Vec<Case> = Vec::new();
    let mut add = |name, desc, chain: Vec<SignedRecord>, code| {
        let c = cp(&chain);
        out.push((name, desc, chain, c, code));
    };
    add(
        "sig_identity_r",
        "record 1 signed with R = the identity and S = k·a: both Ed25519 equations hold, but R is of small order",
        sign_chain_crafted(d, &at1(Nonce::SmallOrder(0))),
        Some(("bad_signature", Some(1), Some(1))),
    );
    add(
        "sig_identity_r_single",
        "a one-record chain whose only signature has R = the identity and S = k·a",
        sign_chain_crafted(&d[..1], &|_| Some(Nonce::SmallOrder(0))),
        Some(("bad_signature", Some(0), Some(0))),
    );
    add(
        "sig_small_order_r",
        "record 1 signed with R = a point of order 8 and S = k·a",
        sign_chain_crafted(d, &at1(Nonce::SmallOrder(1))),
        Some(("bad_signature", Some(1), Some(1))),
    );
    add(
        "sig_non_canonical_r",
        "record 1 signed with R = the identity encoded with the sign bit set (x = 0: not canonical)",
        sign_chain_crafted(d, &at1(Nonce::NonCanonicalIdentity)),
        Some(("bad_signature", Some(1), Some(1))),
    );
    add(
        "sig_torsioned_r_valid",
        "valid: every record's R carries an 8-torsion component (R = [r]B + T, S = r + k·a); the cofactored rule of §2 accepts it whatever the batch, a cofactorless verifier (OpenSSL, libsodium, verify_strict) rejects it",
        sign_chain_crafted(d, &|s| Some(Nonce::Torsioned(1 + (s as usize % 7)))),
        None,
    );
    add(
        "sig_torsioned_r_then_bad",
        "record 0's R carries a torsion component (valid by §2), record 3's signature is broken: record 3 is reported",
        {
            let mut c = sign_chain_crafted(d, &|s| (s == 0).then_some(Nonce::Torsioned(4)));
            let n = c[3].bytes.len();
            c[3].bytes[n - 1] ^= 0x01;
            c
        },
        Some(("bad_signature", Some(3), Some(3))),
    );
    let mut dr = d.to_vec();
    dr[2].body.payload = mixed_order_key(&super::K2_SEED).to_vec();
    add(
        "sig_rotation_mixed_order_key",
        "the rotation at sequence 2 introduces K2 + T (a key with an 8-torsion component)",
        sign_chain_crafted(&dr, &|_| None),
        Some(("malformed", Some(2), Some(2))),
    );
    out
}
