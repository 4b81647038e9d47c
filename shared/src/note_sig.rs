//! Ed25519 signatures on C2SP signed notes and checkpoints.
//!
//! * key ID = SHA-256(key name || 0x0A || 0x01 || 32-byte Ed25519 public key)[..4]
//! * signature line = `"\u{2014} " name " " base64(key ID || 64-byte signature) "\n"`
//! * the signature covers the note text (everything before the separating blank line,
//!   including the text's final newline).
//!
//! Verification follows the signed-note rules: signatures whose (name, key ID) match no known
//! verifier are ignored, a matching signature that fails to verify rejects the whole note, and
//! at least one known signature must verify. Ed25519 verification is the one rule of
//! [`crate::eddsa`] (docs/formats.md §2).
//! The text format itself lives in [`eds_proto::note`] and [`eds_proto::checkpoint`].

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use eds_proto::checkpoint::{Checkpoint, CheckpointError};
use eds_proto::note::{
    is_valid_key_name, validate_text, NoteFormatError, NoteSignature, SignedNote, NOTE_KEY_ID_LEN,
};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::eddsa::{self, CheckedKey};

/// Signature type identifier byte for Ed25519 in the key ID derivation.
pub const ED25519_SIGNATURE_TYPE: u8 = 0x01;

/// Why a note could not be signed or verified.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum NoteError {
    /// The note text or layout is malformed (see the inner error).
    #[error("malformed note: {0}")]
    Format(#[from] NoteFormatError),
    /// The note text is not a valid checkpoint body (see the inner error).
    #[error("malformed checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    /// A key name is empty or contains a Unicode space or a `+`.
    #[error("invalid key name {name:?}")]
    InvalidKeyName {
        /// The rejected name.
        name: String,
    },
    /// A verifier was configured with a weak (small-order) public key.
    #[error("verifier {name:?} has a weak public key")]
    WeakKey {
        /// Verifier name.
        name: String,
    },
    /// Two verifiers with different keys share both name and key ID, so a signature cannot
    /// be attributed.
    #[error("more than one verifier has name {name:?} and the same key ID")]
    AmbiguousVerifier {
        /// Verifier name.
        name: String,
    },
    /// A signature from a known key (name and key ID match) does not verify.
    #[error("signature by known key {name:?} does not verify")]
    InvalidSignature {
        /// Key name of the bad signature.
        name: String,
    },
    /// No signature on the note is from a known key.
    #[error("no signature from a known key")]
    NoKnownSignature,
    /// The checkpoint is not signed by a key named like its origin (or signing was asked
    /// with a key name different from the origin).
    #[error("checkpoint origin {origin:?} is not signed by a key of that name")]
    OriginMismatch {
        /// The checkpoint's origin line.
        origin: String,
    },
}

impl NoteError {
    /// Stable machine-readable snake_case code. Format and checkpoint errors report the inner
    /// error's code (prefixed `note_` / `checkpoint_`).
    pub fn code(&self) -> &'static str {
        match self {
            Self::Format(e) => e.code(),
            Self::Checkpoint(e) => e.code(),
            Self::InvalidKeyName { .. } => "invalid_key_name",
            Self::WeakKey { .. } => "weak_key",
            Self::AmbiguousVerifier { .. } => "ambiguous_verifier",
            Self::InvalidSignature { .. } => "invalid_signature",
            Self::NoKnownSignature => "no_known_signature",
            Self::OriginMismatch { .. } => "origin_mismatch",
        }
    }
}

/// Key ID of an Ed25519 note key: SHA-256(name || 0x0A || 0x01 || public key)[..4].
pub fn key_id(name: &str, key: &VerifyingKey) -> [u8; NOTE_KEY_ID_LEN] {
    let mut h = Sha256::new();
    h.update(name.as_bytes());
    h.update([0x0A, ED25519_SIGNATURE_TYPE]);
    h.update(key.as_bytes());
    let digest = h.finalize();
    let mut id = [0u8; NOTE_KEY_ID_LEN];
    id.copy_from_slice(&digest[..NOTE_KEY_ID_LEN]);
    id
}

fn check_name(name: &str) -> Result<(), NoteError> {
    if is_valid_key_name(name) {
        Ok(())
    } else {
        Err(NoteError::InvalidKeyName {
            name: name.to_owned(),
        })
    }
}

/// A trusted note key: a key name and its Ed25519 public key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NoteVerifier {
    name: String,
    key: VerifyingKey,
    checked: CheckedKey,
    key_id: [u8; NOTE_KEY_ID_LEN],
}

impl NoteVerifier {
    /// A verifier for `name`; rejects invalid names and public keys that fail the key rules of
    /// docs/formats.md §2 (non-canonical, small order, torsion component).
    pub fn new(name: impl Into<String>, key: VerifyingKey) -> Result<Self, NoteError> {
        let name = name.into();
        check_name(&name)?;
        let Ok(checked) = CheckedKey::new(&key) else {
            return Err(NoteError::WeakKey { name });
        };
        let key_id = key_id(&name, &key);
        Ok(Self {
            name,
            key,
            checked,
            key_id,
        })
    }

    /// The key name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The public key.
    pub fn key(&self) -> &VerifyingKey {
        &self.key
    }

    /// The derived key ID.
    pub fn key_id(&self) -> [u8; NOTE_KEY_ID_LEN] {
        self.key_id
    }
}

/// A note whose signatures were checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VerifiedNote {
    text: String,
    verified: Vec<String>,
    unknown: Vec<NoteSignature>,
}

impl VerifiedNote {
    /// The note text (including its final newline); trustworthy only because verification
    /// succeeded.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Names of the known keys whose signatures verified, in note order (at least one).
    pub fn verified_by(&self) -> &[String] {
        &self.verified
    }

    /// Signatures from unknown keys, ignored by verification.
    pub fn unknown_signatures(&self) -> &[NoteSignature] {
        &self.unknown
    }
}

fn signature_for(text: &str, name: &str, key: &SigningKey) -> Result<NoteSignature, NoteError> {
    check_name(name)?;
    validate_text(text)?;
    let sig: Signature = key.sign(text.as_bytes());
    Ok(NoteSignature {
        name: name.to_owned(),
        key_id: key_id(name, &key.verifying_key()),
        signature: sig.to_bytes().to_vec(),
    })
}

/// Sign `text` (non-empty, ending in `\n`, no control characters other than `\n`) with `key`
/// under `name`, returning the complete signed note.
pub fn sign_note(text: &str, name: &str, key: &SigningKey) -> Result<String, NoteError> {
    let sig = signature_for(text, name, key)?;
    Ok(SignedNote::new(text.to_owned(), vec![sig])?.to_text())
}

/// Add a signature by `key` under `name` to an existing signed note (e.g. a cosignature),
/// without checking the existing signatures. Fails if that (name, key ID) already signed.
pub fn add_signature(signed: &str, name: &str, key: &SigningKey) -> Result<String, NoteError> {
    let note = SignedNote::parse(signed)?;
    let sig = signature_for(note.text(), name, key)?;
    let mut sigs = note.signatures().to_vec();
    sigs.push(sig);
    Ok(SignedNote::new(note.text().to_owned(), sigs)?.to_text())
}

/// Parse `signed` and check its signatures against `verifiers`.
///
/// Signatures whose name and key ID match no verifier are ignored; a signature that matches a
/// verifier must verify (otherwise [`NoteError::InvalidSignature`]); at least one must match and
/// verify (otherwise [`NoteError::NoKnownSignature`]).
pub fn verify_note(signed: &str, verifiers: &[NoteVerifier]) -> Result<VerifiedNote, NoteError> {
    let note = SignedNote::parse(signed)?;
    let mut verified = Vec::new();
    let mut unknown = Vec::new();
    for sig in note.signatures() {
        let mut matching = verifiers
            .iter()
            .filter(|v| v.name == sig.name && v.key_id == sig.key_id);
        let Some(v) = matching.next() else {
            unknown.push(sig.clone());
            continue;
        };
        if matching.any(|other| other.key != v.key) {
            return Err(NoteError::AmbiguousVerifier {
                name: sig.name.clone(),
            });
        }
        let bad = || NoteError::InvalidSignature {
            name: sig.name.clone(),
        };
        let bytes: [u8; 64] = sig.signature.as_slice().try_into().map_err(|_| bad())?;
        eddsa::verify(&v.checked, note.text().as_bytes(), &bytes).map_err(|_| bad())?;
        verified.push(sig.name.clone());
    }
    if verified.is_empty() {
        return Err(NoteError::NoKnownSignature);
    }
    Ok(VerifiedNote {
        text: note.text().to_owned(),
        verified,
        unknown,
    })
}

/// Sign a checkpoint. `name` must equal the checkpoint's origin (the signed-note key name of a
/// log is its origin), so that [`verify_checkpoint`] accepts the result.
pub fn sign_checkpoint(
    checkpoint: &Checkpoint,
    name: &str,
    key: &SigningKey,
) -> Result<String, NoteError> {
    if name != checkpoint.origin() {
        return Err(NoteError::OriginMismatch {
            origin: checkpoint.origin().to_owned(),
        });
    }
    sign_note(&checkpoint.to_body(), name, key)
}

/// Verify a signed checkpoint and parse its body.
///
/// Besides the [`verify_note`] rules, at least one verified signature must come from a verifier
/// whose name equals the checkpoint origin; this stops a key trusted for one log from vouching
/// for another log's checkpoint.
pub fn verify_checkpoint(
    signed: &str,
    verifiers: &[NoteVerifier],
) -> Result<Checkpoint, NoteError> {
    let note = verify_note(signed, verifiers)?;
    let checkpoint = Checkpoint::parse(note.text())?;
    if !note.verified.iter().any(|n| n == checkpoint.origin()) {
        return Err(NoteError::OriginMismatch {
            origin: checkpoint.origin().to_owned(),
        });
    }
    Ok(checkpoint)
}
