//! [`ScanError`]: what went wrong reading a scan, and where.

use std::fmt;
use std::io;

/// Where in the input a problem was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Position {
    /// A 1-based line number (text headers and ASCII bodies).
    Line(u64),
    /// A 0-based byte offset from the start of the file (binary bodies).
    Byte(u64),
    /// No useful position (for example the file could not be opened).
    Unknown,
}

impl fmt::Display for Position {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Position::Line(n) => write!(f, "line {n}"),
            Position::Byte(n) => write!(f, "byte {n}"),
            Position::Unknown => f.write_str("unknown position"),
        }
    }
}

/// An error reading a point cloud. Every variant names the file and, where it can, the
/// line or byte at which the input went wrong, and what was expected there.
#[derive(Debug)]
#[non_exhaustive]
pub enum ScanError {
    /// The operating system refused a read (or the open).
    Io {
        /// The file (or reader name) being read.
        file: String,
        /// Where the read failed.
        at: Position,
        /// The underlying error.
        source: io::Error,
    },
    /// The input ends before the data its header declares.
    Truncated {
        /// The file (or reader name) being read.
        file: String,
        /// Where the input ends.
        at: Position,
        /// What was still expected.
        detail: String,
    },
    /// The input is not valid for its format (bad number, wrong count, bad header, bad LZF).
    Malformed {
        /// The file (or reader name) being read.
        file: String,
        /// Where the bad input starts.
        at: Position,
        /// What was expected and what was found.
        detail: String,
    },
    /// The input is valid-looking but uses something this reader does not support
    /// (unknown format, PCD `DATA` type, property type).
    Unsupported {
        /// The file (or reader name) being read.
        file: String,
        /// Where the unsupported construct is.
        at: Position,
        /// What is not supported.
        detail: String,
    },
}

impl ScanError {
    /// A stable, machine-readable code: `io`, `truncated`, `malformed` or `unsupported`.
    pub fn code(&self) -> &'static str {
        match self {
            ScanError::Io { .. } => "io",
            ScanError::Truncated { .. } => "truncated",
            ScanError::Malformed { .. } => "malformed",
            ScanError::Unsupported { .. } => "unsupported",
        }
    }

    /// The file (or reader name) the error is about.
    pub fn file(&self) -> &str {
        match self {
            ScanError::Io { file, .. }
            | ScanError::Truncated { file, .. }
            | ScanError::Malformed { file, .. }
            | ScanError::Unsupported { file, .. } => file,
        }
    }

    /// Where in the input the error is.
    pub fn position(&self) -> Position {
        match self {
            ScanError::Io { at, .. }
            | ScanError::Truncated { at, .. }
            | ScanError::Malformed { at, .. }
            | ScanError::Unsupported { at, .. } => *at,
        }
    }

    pub(crate) fn truncated(file: &str, at: Position, detail: impl Into<String>) -> Self {
        ScanError::Truncated {
            file: file.to_owned(),
            at,
            detail: detail.into(),
        }
    }

    pub(crate) fn malformed(file: &str, at: Position, detail: impl Into<String>) -> Self {
        ScanError::Malformed {
            file: file.to_owned(),
            at,
            detail: detail.into(),
        }
    }

    pub(crate) fn unsupported(file: &str, at: Position, detail: impl Into<String>) -> Self {
        ScanError::Unsupported {
            file: file.to_owned(),
            at,
            detail: detail.into(),
        }
    }

    pub(crate) fn io(file: &str, at: Position, source: io::Error) -> Self {
        ScanError::Io {
            file: file.to_owned(),
            at,
            source,
        }
    }
}

impl fmt::Display for ScanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (file, at) = (self.file(), self.position());
        f.write_str(file)?;
        if at != Position::Unknown {
            write!(f, ": {at}")?;
        }
        match self {
            ScanError::Io { source, .. } => write!(f, ": {source}"),
            ScanError::Truncated { detail, .. }
            | ScanError::Malformed { detail, .. }
            | ScanError::Unsupported { detail, .. } => write!(f, ": {detail}"),
        }
    }
}

impl std::error::Error for ScanError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ScanError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
