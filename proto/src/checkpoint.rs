//! Checkpoints (C2SP `tlog-checkpoint`): the note text that commits to a Merkle tree head.
//!
//! ```text
//! <origin>\n
//! <tree size, decimal, no leading zeros>\n
//! <root hash, standard padded base64 of 32 bytes>\n
//! [<extension line>\n]*
//! ```
//!
//! Parsing is strict: the body must end with `\n`, every line is non-empty, no line contains a
//! control character (`\r`, tab, DEL, C1 controls...), the size is canonical decimal that fits a
//! `u64`, the root hash is canonical base64 of exactly 32 bytes, and the body is at most
//! [`MAX_CHECKPOINT_SIZE`] bytes. [`Checkpoint::to_body`] is the exact inverse of
//! [`Checkpoint::parse`].

use thiserror::Error;

use crate::note::{base64_decode, base64_encode};

/// Largest checkpoint body accepted or produced.
pub const MAX_CHECKPOINT_SIZE: usize = 64 * 1024;
/// Length of the Merkle root hash (SHA-256).
pub const ROOT_HASH_LEN: usize = 32;

/// Why a checkpoint body is not well formed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// The body is larger than [`MAX_CHECKPOINT_SIZE`].
    #[error("checkpoint is {len} bytes, more than the limit of {max}")]
    TooLarge {
        /// Size found.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The body is not valid UTF-8.
    #[error("checkpoint is not valid UTF-8")]
    InvalidUtf8,
    /// The body does not end with a newline.
    #[error("checkpoint body does not end with a newline")]
    MissingFinalNewline,
    /// Fewer than the three mandatory lines.
    #[error("checkpoint has {lines} line(s), needs at least 3")]
    TooFewLines {
        /// Number of lines found.
        lines: usize,
    },
    /// A line is empty (the body contains a blank line).
    #[error("line {line} is empty")]
    EmptyLine {
        /// 1-based line number.
        line: usize,
    },
    /// A line contains a control character (including `\r`).
    #[error("line {line} contains a control character")]
    ControlCharacter {
        /// 1-based line number.
        line: usize,
    },
    /// The tree size is not canonical ASCII decimal (digits only, no leading zeros).
    #[error("tree size {text:?} is not canonical decimal")]
    BadSize {
        /// The rejected line (truncated to 32 bytes).
        text: String,
    },
    /// The tree size does not fit in a `u64`.
    #[error("tree size does not fit in 64 bits")]
    SizeOverflow,
    /// The root hash is not canonical standard padded base64.
    #[error("root hash is not canonical base64")]
    BadRootEncoding,
    /// The root hash does not decode to exactly 32 bytes.
    #[error("root hash is {len} bytes, expected 32")]
    BadRootLength {
        /// Decoded length.
        len: usize,
    },
}

impl CheckpointError {
    /// Stable machine-readable snake_case code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } => "checkpoint_too_large",
            Self::InvalidUtf8 => "checkpoint_invalid_utf8",
            Self::MissingFinalNewline => "checkpoint_missing_final_newline",
            Self::TooFewLines { .. } => "checkpoint_too_few_lines",
            Self::EmptyLine { .. } => "checkpoint_empty_line",
            Self::ControlCharacter { .. } => "checkpoint_control_character",
            Self::BadSize { .. } => "checkpoint_bad_size",
            Self::SizeOverflow => "checkpoint_size_overflow",
            Self::BadRootEncoding => "checkpoint_bad_root_encoding",
            Self::BadRootLength { .. } => "checkpoint_bad_root_length",
        }
    }
}

/// A checkpoint: origin, tree size, root hash and optional extension lines.
///
/// Construct with [`Checkpoint::new`] / [`Checkpoint::with_extensions`] (validated) or
/// [`Checkpoint::parse`]; every value of this type serializes to a body that parses back to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checkpoint {
    origin: String,
    size: u64,
    root_hash: [u8; ROOT_HASH_LEN],
    extensions: Vec<String>,
}

impl Checkpoint {
    /// A checkpoint without extension lines. The origin must be non-empty and free of newlines
    /// and control characters.
    pub fn new(
        origin: impl Into<String>,
        size: u64,
        root_hash: [u8; ROOT_HASH_LEN],
    ) -> Result<Self, CheckpointError> {
        Self::with_extensions(origin, size, root_hash, Vec::new())
    }

    /// A checkpoint with extension lines (each non-empty, no newline or control characters).
    pub fn with_extensions(
        origin: impl Into<String>,
        size: u64,
        root_hash: [u8; ROOT_HASH_LEN],
        extensions: Vec<String>,
    ) -> Result<Self, CheckpointError> {
        let cp = Self {
            origin: origin.into(),
            size,
            root_hash,
            extensions,
        };
        check_line(&cp.origin, 1)?;
        for (i, ext) in cp.extensions.iter().enumerate() {
            check_line(ext, i + 4)?;
        }
        let len = cp.body_len();
        if len > MAX_CHECKPOINT_SIZE {
            return Err(CheckpointError::TooLarge {
                len,
                max: MAX_CHECKPOINT_SIZE,
            });
        }
        Ok(cp)
    }

    /// Parse a checkpoint body given as bytes (must be UTF-8).
    pub fn parse_bytes(body: &[u8]) -> Result<Self, CheckpointError> {
        if body.len() > MAX_CHECKPOINT_SIZE {
            return Err(CheckpointError::TooLarge {
                len: body.len(),
                max: MAX_CHECKPOINT_SIZE,
            });
        }
        let s = std::str::from_utf8(body).map_err(|_| CheckpointError::InvalidUtf8)?;
        Self::parse(s)
    }

    /// Parse a checkpoint body (the note text, including its final newline).
    pub fn parse(body: &str) -> Result<Self, CheckpointError> {
        if body.len() > MAX_CHECKPOINT_SIZE {
            return Err(CheckpointError::TooLarge {
                len: body.len(),
                max: MAX_CHECKPOINT_SIZE,
            });
        }
        let content = body
            .strip_suffix('\n')
            .ok_or(CheckpointError::MissingFinalNewline)?;
        let lines: Vec<&str> = content.split('\n').collect();
        for (i, line) in lines.iter().enumerate() {
            check_line(line, i + 1)?;
        }
        let (origin, size_line, root_line, extensions) = match lines.as_slice() {
            [origin, size, root, ext @ ..] => (*origin, *size, *root, ext),
            _ => return Err(CheckpointError::TooFewLines { lines: lines.len() }),
        };
        Ok(Self {
            origin: origin.to_owned(),
            size: parse_size(size_line)?,
            root_hash: parse_root(root_line)?,
            extensions: extensions.iter().map(|s| (*s).to_owned()).collect(),
        })
    }

    /// Serialize to the canonical body: origin, size, root and extension lines, each ending
    /// in `\n`.
    pub fn to_body(&self) -> String {
        let mut out = String::with_capacity(self.body_len());
        out.push_str(&self.origin);
        out.push('\n');
        out.push_str(&self.size.to_string());
        out.push('\n');
        out.push_str(&base64_encode(&self.root_hash));
        out.push('\n');
        for ext in &self.extensions {
            out.push_str(ext);
            out.push('\n');
        }
        out
    }

    /// The origin line (log identity).
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The tree size (number of leaves).
    pub fn size(&self) -> u64 {
        self.size
    }

    /// The RFC 6962 Merkle root hash of the tree at [`size`](Checkpoint::size).
    pub fn root_hash(&self) -> &[u8; ROOT_HASH_LEN] {
        &self.root_hash
    }

    /// The extension lines, without their newlines.
    pub fn extensions(&self) -> &[String] {
        &self.extensions
    }

    fn body_len(&self) -> usize {
        self.origin.len()
            + 1
            + self.size.to_string().len()
            + 1
            + 45
            + self.extensions.iter().map(|e| e.len() + 1).sum::<usize>()
    }
}

fn check_line(line: &str, line_no: usize) -> Result<(), CheckpointError> {
    if line.is_empty() {
        return Err(CheckpointError::EmptyLine { line: line_no });
    }
    if line.chars().any(char::is_control) {
        return Err(CheckpointError::ControlCharacter { line: line_no });
    }
    Ok(())
}

fn parse_size(s: &str) -> Result<u64, CheckpointError> {
    let bad = || CheckpointError::BadSize {
        text: s.chars().take(32).collect(),
    };
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) || (s.len() > 1 && s.starts_with('0'))
    {
        return Err(bad());
    }
    s.bytes().try_fold(0u64, |acc, b| {
        acc.checked_mul(10)
            .and_then(|v| v.checked_add(u64::from(b - b'0')))
            .ok_or(CheckpointError::SizeOverflow)
    })
}

fn parse_root(s: &str) -> Result<[u8; ROOT_HASH_LEN], CheckpointError> {
    let raw = base64_decode(s).ok_or(CheckpointError::BadRootEncoding)?;
    <[u8; ROOT_HASH_LEN]>::try_from(raw.as_slice())
        .map_err(|_| CheckpointError::BadRootLength { len: raw.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let cp = Checkpoint::with_extensions("example.com/log", 42, [7u8; 32], vec!["x y".into()])
            .expect("valid");
        let body = cp.to_body();
        assert_eq!(Checkpoint::parse(&body), Ok(cp));
        assert!(body.ends_with("\nx y\n"));
    }

    #[test]
    fn sizes() {
        let root = base64_encode(&[0u8; 32]);
        let p = |s: &str| Checkpoint::parse(&format!("o\n{s}\n{root}\n")).map(|c| c.size());
        assert_eq!(p("0"), Ok(0));
        assert_eq!(p("18446744073709551615"), Ok(u64::MAX));
        assert_eq!(
            p("18446744073709551616"),
            Err(CheckpointError::SizeOverflow)
        );
        for bad in ["01", "00", "+1", "-1", " 1", "1 ", "1_0", "0x1", "١"] {
            assert!(
                matches!(p(bad), Err(CheckpointError::BadSize { .. })),
                "{bad}"
            );
        }
    }
}
