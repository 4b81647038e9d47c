//! Decode errors shared by every decoder in this crate.

use thiserror::Error;

/// Why a byte string is not a valid encoding. Every variant carries the byte offset (from the
/// start of the decoded item) where the problem was found.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The input ended before a field was complete.
    #[error("truncated at byte {offset}: {field} needs {needed} more byte(s)")]
    Truncated {
        /// Offset where the incomplete field starts.
        offset: usize,
        /// Field being read.
        field: &'static str,
        /// Bytes missing.
        needed: usize,
    },
    /// Bytes remain after a complete item.
    #[error("{extra} trailing byte(s) after the end of the {item} at byte {offset}")]
    TrailingBytes {
        /// Offset of the first trailing byte.
        offset: usize,
        /// Number of trailing bytes.
        extra: usize,
        /// What was decoded.
        item: &'static str,
    },
    /// A magic number did not match.
    #[error("bad magic at byte {offset}: expected {expected:?}")]
    BadMagic {
        /// Offset of the magic.
        offset: usize,
        /// Expected magic bytes, as text.
        expected: &'static str,
    },
    /// The format version is not one this decoder knows.
    #[error("unsupported format version {version} at byte {offset}")]
    UnsupportedVersion {
        /// Offset of the version byte.
        offset: usize,
        /// Version found.
        version: u8,
    },
    /// A field holds a value outside its domain (unknown enum code, bad flag, bad length,
    /// forbidden character, wrong order).
    #[error("invalid {field} at byte {offset}: {reason}")]
    Invalid {
        /// Offset of the field.
        offset: usize,
        /// Field name as in docs/formats.md.
        field: &'static str,
        /// Human-readable reason.
        reason: String,
    },
}

impl DecodeError {
    /// Stable machine-readable code: `truncated`, `trailing_bytes` or `malformed`.
    pub fn code(&self) -> &'static str {
        match self {
            DecodeError::Truncated { .. } => "truncated",
            DecodeError::TrailingBytes { .. } => "trailing_bytes",
            _ => "malformed",
        }
    }

    /// Byte offset of the problem, relative to the start of the decoded item.
    pub fn offset(&self) -> usize {
        match self {
            DecodeError::Truncated { offset, .. }
            | DecodeError::TrailingBytes { offset, .. }
            | DecodeError::BadMagic { offset, .. }
            | DecodeError::UnsupportedVersion { offset, .. }
            | DecodeError::Invalid { offset, .. } => *offset,
        }
    }

    /// The same error with its offset moved by `base` (for items nested in a larger stream).
    pub fn shifted(mut self, base: usize) -> Self {
        match &mut self {
            DecodeError::Truncated { offset, .. }
            | DecodeError::TrailingBytes { offset, .. }
            | DecodeError::BadMagic { offset, .. }
            | DecodeError::UnsupportedVersion { offset, .. }
            | DecodeError::Invalid { offset, .. } => *offset += base,
        }
        self
    }
}
