//! Signed notes (C2SP `signed-note`): the text format only, no cryptography.
//!
//! A signed note is a UTF-8 text ending in a newline, a blank line, then one or more signature
//! lines `"\u{2014} " <key name> " " base64(key ID (4 bytes) || signature) "\n"`. The text is
//! separated from the signatures by the *last* blank line. This module parses and serializes
//! that layout; computing and checking signatures is done in `eds-shared` (`note_sig`).
//!
//! The parser is strict and total: the whole note is bounded by [`MAX_NOTE_SIZE`], ASCII control
//! characters other than `\n` (including `\r`) are rejected, base64 must be canonical standard
//! padded base64, at most [`MAX_SIGNATURES`] signature lines are accepted and two signature
//! lines with the same key name and key ID are rejected.

use thiserror::Error;

/// Largest signed note accepted by [`SignedNote::parse`] and produced by [`SignedNote::new`].
pub const MAX_NOTE_SIZE: usize = 64 * 1024;
/// Most signature lines accepted in one note (the specification requires at least 16).
pub const MAX_SIGNATURES: usize = 100;
/// Length of a note key ID in bytes (a big-endian `uint32`).
pub const NOTE_KEY_ID_LEN: usize = 4;
/// Prefix of every signature line: U+2014 EM DASH followed by a space.
pub const SIGNATURE_PREFIX: &str = "\u{2014} ";

/// Why a signed note (or a part of one) is not well formed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum NoteFormatError {
    /// The note (or note text) is larger than [`MAX_NOTE_SIZE`].
    #[error("note is {len} bytes, more than the limit of {max}")]
    TooLarge {
        /// Size found.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The note is not valid UTF-8.
    #[error("note is not valid UTF-8")]
    InvalidUtf8,
    /// The note contains an ASCII control character other than newline (e.g. `\r`, tab, NUL).
    #[error("forbidden control character {byte:#04x} at byte {offset}")]
    ControlCharacter {
        /// Offset of the character in the input.
        offset: usize,
        /// The offending byte.
        byte: u8,
    },
    /// The note text is empty or does not end in a newline.
    #[error("note text must be non-empty and end with a newline")]
    BadText,
    /// There is no blank line separating the text from the signatures.
    #[error("no blank line separating the note text from its signatures")]
    MissingSeparator,
    /// The note has no signature lines.
    #[error("note has no signature lines")]
    NoSignatures,
    /// The signature block does not end with a newline.
    #[error("signature block does not end with a newline")]
    UnterminatedSignature,
    /// A signature line does not have the form `— <name> <base64>`.
    #[error("signature line {line} is malformed")]
    MalformedSignatureLine {
        /// 1-based index of the signature line.
        line: usize,
    },
    /// A key name is empty or contains a Unicode space or a `+`.
    #[error("invalid key name {name:?}")]
    InvalidKeyName {
        /// The rejected name.
        name: String,
    },
    /// A signature is not canonical standard padded base64.
    #[error("signature line {line}: invalid base64")]
    InvalidBase64 {
        /// 1-based index of the signature line.
        line: usize,
    },
    /// A decoded signature is too short to hold a key ID and at least one signature byte.
    #[error("signature line {line}: decoded signature is {len} bytes, need at least 5")]
    SignatureTooShort {
        /// 1-based index of the signature line.
        line: usize,
        /// Decoded length.
        len: usize,
    },
    /// More than [`MAX_SIGNATURES`] signature lines.
    #[error("more than {max} signature lines")]
    TooManySignatures {
        /// Limit.
        max: usize,
    },
    /// Two signature lines carry the same key name and key ID.
    #[error("duplicate signature for key {name:?}")]
    DuplicateSignature {
        /// Key name of the duplicated signature.
        name: String,
    },
}

impl NoteFormatError {
    /// Stable machine-readable snake_case code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } => "note_too_large",
            Self::InvalidUtf8 => "note_invalid_utf8",
            Self::ControlCharacter { .. } => "note_control_character",
            Self::BadText => "note_bad_text",
            Self::MissingSeparator => "note_missing_separator",
            Self::NoSignatures => "note_no_signatures",
            Self::UnterminatedSignature => "note_unterminated_signature",
            Self::MalformedSignatureLine { .. } => "note_malformed_signature_line",
            Self::InvalidKeyName { .. } => "note_invalid_key_name",
            Self::InvalidBase64 { .. } => "note_invalid_base64",
            Self::SignatureTooShort { .. } => "note_signature_too_short",
            Self::TooManySignatures { .. } => "note_too_many_signatures",
            Self::DuplicateSignature { .. } => "note_duplicate_signature",
        }
    }
}

/// One signature line of a note, decoded but not verified.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NoteSignature {
    /// Key name (validated by [`is_valid_key_name`]).
    pub name: String,
    /// Key ID: the first four decoded bytes (a big-endian `uint32`).
    pub key_id: [u8; NOTE_KEY_ID_LEN],
    /// The signature bytes after the key ID (64 bytes for Ed25519; at least 1 byte).
    pub signature: Vec<u8>,
}

impl NoteSignature {
    /// Serialize as a signature line, including the final newline.
    pub fn to_line(&self) -> String {
        let mut raw = Vec::with_capacity(NOTE_KEY_ID_LEN + self.signature.len());
        raw.extend_from_slice(&self.key_id);
        raw.extend_from_slice(&self.signature);
        format!("{SIGNATURE_PREFIX}{} {}\n", self.name, base64_encode(&raw))
    }

    fn validate(&self, line: usize) -> Result<(), NoteFormatError> {
        if !is_valid_key_name(&self.name) {
            return Err(NoteFormatError::InvalidKeyName {
                name: self.name.clone(),
            });
        }
        if self.signature.is_empty() {
            return Err(NoteFormatError::SignatureTooShort {
                line,
                len: NOTE_KEY_ID_LEN,
            });
        }
        Ok(())
    }
}

/// A parsed signed note: its text (with the final newline) and its signature lines, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SignedNote {
    text: String,
    signatures: Vec<NoteSignature>,
}

impl SignedNote {
    /// Build a signed note from a text and signatures, checking every rule [`parse`] checks.
    ///
    /// [`parse`]: SignedNote::parse
    pub fn new(text: String, signatures: Vec<NoteSignature>) -> Result<Self, NoteFormatError> {
        validate_text(&text)?;
        if signatures.is_empty() {
            return Err(NoteFormatError::NoSignatures);
        }
        if signatures.len() > MAX_SIGNATURES {
            return Err(NoteFormatError::TooManySignatures {
                max: MAX_SIGNATURES,
            });
        }
        for (i, sig) in signatures.iter().enumerate() {
            sig.validate(i + 1)?;
            if signatures[..i]
                .iter()
                .any(|s| s.name == sig.name && s.key_id == sig.key_id)
            {
                return Err(NoteFormatError::DuplicateSignature {
                    name: sig.name.clone(),
                });
            }
        }
        let note = Self { text, signatures };
        let len = note.serialized_len();
        if len > MAX_NOTE_SIZE {
            return Err(NoteFormatError::TooLarge {
                len,
                max: MAX_NOTE_SIZE,
            });
        }
        Ok(note)
    }

    /// Parse a signed note from bytes (must be UTF-8).
    pub fn parse_bytes(input: &[u8]) -> Result<Self, NoteFormatError> {
        if input.len() > MAX_NOTE_SIZE {
            return Err(NoteFormatError::TooLarge {
                len: input.len(),
                max: MAX_NOTE_SIZE,
            });
        }
        let s = std::str::from_utf8(input).map_err(|_| NoteFormatError::InvalidUtf8)?;
        Self::parse(s)
    }

    /// Parse a signed note. The text is everything up to and including the newline before the
    /// last blank line; every following line must be a signature line.
    pub fn parse(input: &str) -> Result<Self, NoteFormatError> {
        if input.len() > MAX_NOTE_SIZE {
            return Err(NoteFormatError::TooLarge {
                len: input.len(),
                max: MAX_NOTE_SIZE,
            });
        }
        check_control_chars(input)?;
        let split = input
            .rfind("\n\n")
            .ok_or(NoteFormatError::MissingSeparator)?;
        let text = &input[..split + 1];
        let sigs = &input[split + 2..];
        if sigs.is_empty() {
            return Err(NoteFormatError::NoSignatures);
        }
        let body = sigs
            .strip_suffix('\n')
            .ok_or(NoteFormatError::UnterminatedSignature)?;
        let mut signatures: Vec<NoteSignature> = Vec::new();
        for (i, line) in body.split('\n').enumerate() {
            let line_no = i + 1;
            if signatures.len() >= MAX_SIGNATURES {
                return Err(NoteFormatError::TooManySignatures {
                    max: MAX_SIGNATURES,
                });
            }
            let sig = parse_signature_line(line, line_no)?;
            if signatures
                .iter()
                .any(|s| s.name == sig.name && s.key_id == sig.key_id)
            {
                return Err(NoteFormatError::DuplicateSignature { name: sig.name });
            }
            signatures.push(sig);
        }
        Ok(Self {
            text: text.to_owned(),
            signatures,
        })
    }

    /// The note text, including its final newline (this is what signatures cover).
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The signature lines, in the order they appear.
    pub fn signatures(&self) -> &[NoteSignature] {
        &self.signatures
    }

    /// Serialize: text, blank line, signature lines.
    pub fn to_text(&self) -> String {
        let mut out = String::with_capacity(self.serialized_len());
        out.push_str(&self.text);
        out.push('\n');
        for sig in &self.signatures {
            out.push_str(&sig.to_line());
        }
        out
    }

    fn serialized_len(&self) -> usize {
        self.text.len()
            + 1
            + self
                .signatures
                .iter()
                .map(|s| {
                    SIGNATURE_PREFIX.len()
                        + s.name.len()
                        + 2
                        + base64_len(NOTE_KEY_ID_LEN + s.signature.len())
                })
                .sum::<usize>()
    }
}

/// Whether `name` is a valid key name: non-empty, no Unicode whitespace, no `+`, and no control
/// characters.
pub fn is_valid_key_name(name: &str) -> bool {
    !name.is_empty()
        && !name
            .chars()
            .any(|c| c.is_whitespace() || c == '+' || c.is_control())
}

/// Check that `text` can be the text of a signed note: non-empty, ends with a newline, no ASCII
/// control characters other than newline, at most [`MAX_NOTE_SIZE`] bytes.
pub fn validate_text(text: &str) -> Result<(), NoteFormatError> {
    if text.len() > MAX_NOTE_SIZE {
        return Err(NoteFormatError::TooLarge {
            len: text.len(),
            max: MAX_NOTE_SIZE,
        });
    }
    if !text.ends_with('\n') {
        return Err(NoteFormatError::BadText);
    }
    check_control_chars(text)
}

fn check_control_chars(s: &str) -> Result<(), NoteFormatError> {
    match s.bytes().enumerate().find(|&(_, b)| b < 0x20 && b != b'\n') {
        Some((offset, byte)) => Err(NoteFormatError::ControlCharacter { offset, byte }),
        None => Ok(()),
    }
}

fn parse_signature_line(line: &str, line_no: usize) -> Result<NoteSignature, NoteFormatError> {
    let malformed = NoteFormatError::MalformedSignatureLine { line: line_no };
    let rest = line
        .strip_prefix(SIGNATURE_PREFIX)
        .ok_or(malformed.clone())?;
    let (name, b64) = rest.split_once(' ').ok_or(malformed)?;
    if !is_valid_key_name(name) {
        return Err(NoteFormatError::InvalidKeyName {
            name: name.to_owned(),
        });
    }
    let raw = base64_decode(b64).ok_or(NoteFormatError::InvalidBase64 { line: line_no })?;
    if raw.len() <= NOTE_KEY_ID_LEN {
        return Err(NoteFormatError::SignatureTooShort {
            line: line_no,
            len: raw.len(),
        });
    }
    let mut key_id = [0u8; NOTE_KEY_ID_LEN];
    key_id.copy_from_slice(&raw[..NOTE_KEY_ID_LEN]);
    Ok(NoteSignature {
        name: name.to_owned(),
        key_id,
        signature: raw[NOTE_KEY_ID_LEN..].to_vec(),
    })
}

const B64_ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

fn base64_len(n: usize) -> usize {
    n.div_ceil(3) * 4
}

/// Encode `data` as standard (RFC 4648 §4) base64 with padding.
pub(crate) fn base64_encode(data: &[u8]) -> String {
    let mut out = String::with_capacity(base64_len(data.len()));
    for chunk in data.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                let idx = ((n >> (18 - 6 * i)) & 0x3f) as usize;
                out.push(char::from(B64_ALPHABET[idx]));
            } else {
                out.push('=');
            }
        }
    }
    out
}

fn b64_value(c: u8) -> Option<u32> {
    let v = match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => return None,
    };
    Some(u32::from(v))
}

/// Decode canonical standard padded base64. Returns `None` unless the input is exactly what
/// [`base64_encode`] produces for some byte string (length a multiple of 4, padding only at the
/// end, unused bits zero). The empty string decodes to no bytes.
pub(crate) fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let bytes = s.as_bytes();
    let groups = bytes.chunks_exact(4);
    if !groups.remainder().is_empty() {
        return None;
    }
    let chunks = groups.len();
    let mut out = Vec::with_capacity(chunks * 3);
    for (ci, chunk) in groups.enumerate() {
        let last = ci + 1 == chunks;
        let pad = match (chunk[2], chunk[3]) {
            (b'=', b'=') if last => 2,
            (_, b'=') if last => 1,
            _ => 0,
        };
        let mut n: u32 = 0;
        for &c in &chunk[..4 - pad] {
            n = (n << 6) | b64_value(c)?;
        }
        n <<= 6 * pad as u32;
        let produced = 3 - pad;
        // Canonical: the bits that padding hides must be zero.
        if pad > 0 && (n & ((1u32 << (8 * pad as u32)) - 1)) != 0 {
            return None;
        }
        let b = n.to_be_bytes();
        out.extend_from_slice(&b[1..1 + produced]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_round_trip_and_strictness() {
        for len in 0..20usize {
            let data: Vec<u8> = (0..len).map(|i| (i * 37 + 11) as u8).collect();
            let enc = base64_encode(&data);
            assert_eq!(base64_decode(&enc).as_deref(), Some(&data[..]));
        }
        assert_eq!(base64_encode(b"foobar"), "Zm9vYmFy");
        assert_eq!(base64_encode(b"fo"), "Zm8=");
        assert!(base64_decode("Zm9=").is_none()); // non-zero hidden bits
        assert!(base64_decode("Zm8").is_none()); // unpadded
        assert!(base64_decode("Zm==Zm8=").is_none()); // padding in the middle
        assert!(base64_decode("Zm8=\n").is_none());
        assert!(base64_decode("Z-8=").is_none()); // URL alphabet
        assert!(base64_decode("===").is_none());
        assert!(base64_decode("a===").is_none());
    }

    #[test]
    fn parse_spec_example_shape() {
        let note = "a\n\nb\n\n\u{2014} example.com/k AAAAAQI=\n";
        let n = SignedNote::parse(note).expect("parse");
        assert_eq!(n.text(), "a\n\nb\n");
        assert_eq!(n.signatures()[0].key_id, [0, 0, 0, 1]);
        assert_eq!(n.signatures()[0].signature, vec![2]);
        assert_eq!(n.to_text(), note);
    }

    #[test]
    fn rejects() {
        let bad = [
            "a\n\u{2014} k AAAAAQI=\n",
            "a\n\n",
            "a\n\n\u{2014} k AAAAAQI=",
            "a\r\n\n\u{2014} k AAAAAQI=\n",
            "a\n\n- k AAAAAQI=\n",
            "a\n\n\u{2014} k+x AAAAAQI=\n",
            "a\n\n\u{2014} k AAAAAQ==\n",
            "a\n\n\u{2014} k AAAAAQI=\n\u{2014} k AAAAAQI=\n",
            "a\n\n\u{2014} kAAAAAQI=\n",
            "a\n\n\u{2014} k AAAAAQI= \n",
        ];
        for b in bad {
            assert!(SignedNote::parse(b).is_err(), "{b:?}");
        }
    }
}
