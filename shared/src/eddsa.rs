//! The one Ed25519 verification rule of EdgeSentry (docs/formats.md §2 "Signature validity"),
//! used for records, signed notes (checkpoints, receipts) and flag frames, by the edge, the
//! cloud and `eds-verify` alike.
//!
//! The rule is **cofactored** (the equation `[8][S]B = [8]R + [8][k]A`, as in ZIP-215), with
//! canonical encodings required and small-order points refused:
//!
//! 1. `S < L` (`NonCanonicalS`);
//! 2. `R` is a canonical point encoding (`y < p`, not `x = 0` with the sign bit set) that decodes
//!    (`NonCanonicalR`, `RNotOnCurve`) and is not of small order (`SmallOrderR`);
//! 3. the public key `A` was vetted by [`CheckedKey::new`]: canonical, not of small order, and in
//!    the prime-order subgroup (no torsion component);
//! 4. `[8]([S]B − R − [k]A)` is the identity, `k = SHA-512(R || A || message) mod L`.
//!
//! Why cofactored: a batch check (a random linear combination of many equations) is only
//! guaranteed to agree with the one-by-one check when both kill the torsion subgroup. With the
//! cofactorless equation a torsion component in `R` makes the batch verdict depend on the random
//! coefficients, i.e. on which other records share the batch (ed25519-dalek's `verify_batch`
//! accepted 2–4 of 16 such signatures that its `verify_strict` rejects). Refusing every `R` with
//! a torsion component instead would cost a full scalar multiplication per signature, more than
//! the batch check itself. Under this rule [`verify_batch`] accepts a set exactly when
//! [`verify`] accepts each member (up to a 2⁻¹²⁸ chance per batch that an invalid set passes),
//! whatever the batch's size or neighbours.
//!
//! EdgeSentry's signer (RFC 8032 deterministic signing) always produces signatures that pass
//! both this rule and the cofactorless one.

use curve25519_dalek::constants::ED25519_BASEPOINT_POINT;
use curve25519_dalek::edwards::{CompressedEdwardsY, EdwardsPoint};
use curve25519_dalek::scalar::Scalar;
use curve25519_dalek::traits::{IsIdentity, VartimeMultiscalarMul};
use ed25519_dalek::VerifyingKey;
use sha2::{Digest, Sha512};

/// Why a signature or a public key is refused. [`Rejection::reason`] is a stable phrase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Rejection {
    /// `S` is not below the group order `L`.
    #[error("S is not reduced (S >= L)")]
    NonCanonicalS,
    /// `R` is not the canonical encoding of a point.
    #[error("R is not a canonical point encoding")]
    NonCanonicalR,
    /// `R` does not decode to a curve point.
    #[error("R is not a curve point")]
    RNotOnCurve,
    /// `R` is of small order (the identity among them).
    #[error("R is a point of small order")]
    SmallOrderR,
    /// The equation does not hold.
    #[error("the signature equation does not hold")]
    Equation,
    /// The public key is not the canonical encoding of a point.
    #[error("the public key is not a canonical point encoding")]
    NonCanonicalKey,
    /// The public key does not decode to a curve point.
    #[error("the public key is not a curve point")]
    KeyNotOnCurve,
    /// The public key is of small order (a weak key).
    #[error("the public key is a point of small order (weak key)")]
    SmallOrderKey,
    /// The public key has a torsion component (mixed order).
    #[error("the public key has a torsion component (not in the prime-order subgroup)")]
    MixedOrderKey,
}

/// True when `bytes` is the canonical encoding of a field element `y` with sign bit `s`: `y < p`
/// and not `x = 0` with the sign bit set (`x = 0` exactly when `y = 1` or `y = p − 1`).
/// Checked on the bytes, without decoding.
pub fn is_canonical_encoding(bytes: &[u8; 32]) -> bool {
    let sign = bytes[31] >> 7;
    let mut y = *bytes;
    y[31] &= 0x7f;
    // y >= p = 2^255 - 19: bytes 1..31 all 0xff (top byte 0x7f) and byte 0 >= 0xed.
    let high_all_ones = y[1..31].iter().all(|&b| b == 0xff) && y[31] == 0x7f;
    if high_all_ones && y[0] >= 0xed {
        return false;
    }
    if sign == 1 {
        let one = y[0] == 1 && y[1..].iter().all(|&b| b == 0);
        let p_minus_one = high_all_ones && y[0] == 0xec;
        if one || p_minus_one {
            return false;
        }
    }
    true
}

/// A public key that passed the key rules (canonical, not small order, prime order), with its
/// decoded point. The only way to verify a signature is with one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckedKey {
    bytes: [u8; 32],
    point: EdwardsPoint,
}

impl CheckedKey {
    /// Vets 32 bytes as an EdgeSentry public key.
    pub fn from_bytes(bytes: &[u8; 32]) -> Result<Self, Rejection> {
        if !is_canonical_encoding(bytes) {
            return Err(Rejection::NonCanonicalKey);
        }
        let point = CompressedEdwardsY(*bytes)
            .decompress()
            .ok_or(Rejection::KeyNotOnCurve)?;
        if point.is_small_order() {
            return Err(Rejection::SmallOrderKey);
        }
        if !point.is_torsion_free() {
            return Err(Rejection::MixedOrderKey);
        }
        Ok(CheckedKey {
            bytes: *bytes,
            point,
        })
    }

    /// Vets an ed25519-dalek key.
    pub fn new(key: &VerifyingKey) -> Result<Self, Rejection> {
        Self::from_bytes(key.as_bytes())
    }

    /// The 32-byte encoding.
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.bytes
    }
}

/// A signature that passed the per-signature checks (1 and 2), ready for the equation.
#[derive(Debug, Clone, Copy)]
pub struct Prepared {
    r_bytes: [u8; 32],
    r: EdwardsPoint,
    s: Scalar,
    k: Scalar,
    key: CheckedKey,
}

/// Applies the per-signature checks and computes `k`.
pub fn prepare(
    key: &CheckedKey,
    message: &[u8],
    signature: &[u8; 64],
) -> Result<Prepared, Rejection> {
    let r_bytes: [u8; 32] = signature[..32].try_into().expect("32 bytes");
    let s_bytes: [u8; 32] = signature[32..].try_into().expect("32 bytes");
    let s = Option::<Scalar>::from(Scalar::from_canonical_bytes(s_bytes))
        .ok_or(Rejection::NonCanonicalS)?;
    if !is_canonical_encoding(&r_bytes) {
        return Err(Rejection::NonCanonicalR);
    }
    let r = CompressedEdwardsY(r_bytes)
        .decompress()
        .ok_or(Rejection::RNotOnCurve)?;
    if r.is_small_order() {
        return Err(Rejection::SmallOrderR);
    }
    let mut h = Sha512::new();
    h.update(r_bytes);
    h.update(key.bytes);
    h.update(message);
    let k = Scalar::from_bytes_mod_order_wide(&h.finalize().into());
    Ok(Prepared {
        r_bytes,
        r,
        s,
        k,
        key: *key,
    })
}

impl Prepared {
    /// The cofactored equation for this one signature.
    pub fn holds(&self) -> bool {
        // [S]B − [k]A − R, times the cofactor.
        let sb_minus_ka =
            EdwardsPoint::vartime_double_scalar_mul_basepoint(&self.k, &(-self.key.point), &self.s);
        (sb_minus_ka - self.r).mul_by_cofactor().is_identity()
    }
}

/// Verifies one signature by the rule of the module docs.
pub fn verify(key: &CheckedKey, message: &[u8], signature: &[u8; 64]) -> Result<(), Rejection> {
    if prepare(key, message, signature)?.holds() {
        Ok(())
    } else {
        Err(Rejection::Equation)
    }
}

/// True when every prepared signature holds (cofactored batch check: one multiscalar
/// multiplication `[8](−[Σ zᵢSᵢ]B + Σ [zᵢ]Rᵢ + Σ_A [Σ_{i: Aᵢ = A} zᵢkᵢ]A)` with 128-bit
/// coefficients `zᵢ` derived from every input by BLAKE3, and one term per distinct key).
///
/// The coefficients are a deterministic function of the batch (so a run is reproducible), and
/// unpredictable to whoever chose the signatures before seeing them (Fiat–Shamir).
pub fn verify_batch(items: &[Prepared]) -> bool {
    match items {
        [] => return true,
        [one] => return one.holds(),
        _ => {}
    }
    let mut transcript = blake3::Hasher::new_derive_key("edgesentry ed25519 batch v1");
    for p in items {
        transcript.update(&p.r_bytes);
        transcript.update(p.key.as_bytes());
        transcript.update(p.k.as_bytes());
        transcript.update(p.s.as_bytes());
    }
    let mut xof = transcript.finalize_xof();
    let mut b_coefficient = Scalar::ZERO;
    let mut scalars = Vec::with_capacity(items.len() + 2);
    let mut points = Vec::with_capacity(items.len() + 2);
    let mut keys: Vec<(CheckedKey, Scalar)> = Vec::new();
    for p in items {
        let mut z = [0u8; 32];
        xof.fill(&mut z[..16]);
        let z = Scalar::from_bytes_mod_order(z);
        b_coefficient += z * p.s;
        scalars.push(z);
        points.push(p.r);
        let zk = z * p.k;
        match keys.iter_mut().find(|(k, _)| k.bytes == p.key.bytes) {
            Some((_, c)) => *c += zk,
            None => keys.push((p.key, zk)),
        }
    }
    scalars.push(-b_coefficient);
    points.push(ED25519_BASEPOINT_POINT);
    for (key, c) in keys {
        scalars.push(c);
        points.push(key.point);
    }
    EdwardsPoint::vartime_multiscalar_mul(scalars, points)
        .mul_by_cofactor()
        .is_identity()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ed25519_dalek::{Signer, SigningKey};

    fn key(seed: u8) -> (SigningKey, CheckedKey) {
        let sk = SigningKey::from_bytes(&[seed; 32]);
        let ck = CheckedKey::new(&sk.verifying_key()).unwrap();
        (sk, ck)
    }

    #[test]
    fn honest_signatures_verify_alone_and_in_batches() {
        let (sk, ck) = key(1);
        let (sk2, ck2) = key(2);
        let mut items = Vec::new();
        for i in 0..20u8 {
            let (s, c) = if i % 3 == 0 { (&sk2, &ck2) } else { (&sk, &ck) };
            let msg = [i; 40];
            let sig = s.sign(&msg).to_bytes();
            verify(c, &msg, &sig).unwrap();
            items.push(prepare(c, &msg, &sig).unwrap());
        }
        assert!(verify_batch(&items));
        for n in 0..items.len() {
            assert!(verify_batch(&items[..n]));
        }
        // One wrong message anywhere fails the batch.
        let bad = prepare(&ck, b"other", &sk.sign(b"msg").to_bytes()).unwrap();
        assert!(!bad.holds());
        for at in [0, 7, 19] {
            let mut v = items.clone();
            v[at] = bad;
            assert!(!verify_batch(&v));
        }
    }

    #[test]
    fn encodings_are_checked_on_the_bytes() {
        let mut p = [0xffu8; 32];
        p[31] = 0x7f;
        p[0] = 0xed; // p itself
        assert!(!is_canonical_encoding(&p));
        p[0] = 0xec; // p − 1, sign 0
        assert!(is_canonical_encoding(&p));
        p[31] |= 0x80; // p − 1 with the sign bit: x = 0
        assert!(!is_canonical_encoding(&p));
        let mut one = [0u8; 32];
        one[0] = 1;
        assert!(is_canonical_encoding(&one));
        one[31] = 0x80;
        assert!(!is_canonical_encoding(&one));
    }

    #[test]
    fn small_order_and_mixed_order_keys_are_refused() {
        let mut identity = [0u8; 32];
        identity[0] = 1;
        assert_eq!(
            CheckedKey::from_bytes(&identity),
            Err(Rejection::SmallOrderKey)
        );
        let (_, ck) = key(1);
        let torsion = curve25519_dalek::constants::EIGHT_TORSION[1];
        let mixed = (ck.point + torsion).compress().to_bytes();
        assert_eq!(
            CheckedKey::from_bytes(&mixed),
            Err(Rejection::MixedOrderKey)
        );
    }
}
