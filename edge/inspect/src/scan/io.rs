//! Scalar types and the small reading helpers shared by the decoders.

use std::io::{self, BufRead, Read};

/// A numeric type of a PLY property or PCD field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    /// Signed 8-bit integer (`char`, `int8`, PCD `I 1`).
    I8,
    /// Unsigned 8-bit integer (`uchar`, `uint8`, PCD `U 1`).
    U8,
    /// Signed 16-bit integer.
    I16,
    /// Unsigned 16-bit integer.
    U16,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 32-bit integer.
    U32,
    /// Signed 64-bit integer (PCD `I 8` only).
    I64,
    /// Unsigned 64-bit integer (PCD `U 8` only).
    U64,
    /// IEEE 754 binary32.
    F32,
    /// IEEE 754 binary64.
    F64,
}

impl ScalarType {
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::I64 | ScalarType::U64 | ScalarType::F64 => 8,
        }
    }

    /// Whether the type is a floating-point type.
    pub fn is_float(self) -> bool {
        matches!(self, ScalarType::F32 | ScalarType::F64)
    }

    /// The PLY type name (`char` … `double` or `int8` … `float64`).
    pub(crate) fn from_ply(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    /// The PCD `TYPE` letter with its `SIZE`.
    pub(crate) fn from_pcd(kind: &str, size: usize) -> Option<Self> {
        Some(match (kind, size) {
            ("I", 1) => ScalarType::I8,
            ("U", 1) => ScalarType::U8,
            ("I", 2) => ScalarType::I16,
            ("U", 2) => ScalarType::U16,
            ("I", 4) => ScalarType::I32,
            ("U", 4) => ScalarType::U32,
            ("I", 8) => ScalarType::I64,
            ("U", 8) => ScalarType::U64,
            ("F", 4) => ScalarType::F32,
            ("F", 8) => ScalarType::F64,
            _ => return None,
        })
    }

    /// Decodes one value from the first `self.size()` bytes of `b` (the caller guarantees
    /// the length).
    pub(crate) fn decode(self, b: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        match self {
            ScalarType::I8 => f64::from(b[0] as i8),
            ScalarType::U8 => f64::from(b[0]),
            ScalarType::I16 => f64::from(num!(i16, 2)),
            ScalarType::U16 => f64::from(num!(u16, 2)),
            ScalarType::I32 => f64::from(num!(i32, 4)),
            ScalarType::U32 => f64::from(num!(u32, 4)),
            ScalarType::I64 => num!(i64, 8) as f64,
            ScalarType::U64 => num!(u64, 8) as f64,
            ScalarType::F32 => f64::from(num!(f32, 4)),
            ScalarType::F64 => num!(f64, 8),
        }
    }
}

/// Reads into `buf` until it is full or the input ends; returns the bytes read.
pub(crate) fn fill(r: &mut dyn Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// The longest text line accepted, in bytes; longer lines are malformed input.
pub(crate) const MAX_LINE: usize = 1 << 16;

/// The outcome of [`read_line`].
pub(crate) enum Line {
    /// A line was read (without its `\n` / `\r\n`); its length in bytes including the
    /// line ending is `.1`.
    Text(usize),
    /// The input ended.
    End,
    /// The line is longer than [`MAX_LINE`] or not UTF-8.
    Bad(&'static str),
}

/// Reads one line into `out` (cleared first), bounded by [`MAX_LINE`].
pub(crate) fn read_line(
    r: &mut dyn BufRead,
    raw: &mut Vec<u8>,
    out: &mut String,
) -> io::Result<Line> {
    raw.clear();
    out.clear();
    let n = r.take(MAX_LINE as u64 + 1).read_until(b'\n', raw)?;
    if n == 0 {
        return Ok(Line::End);
    }
    if n > MAX_LINE {
        return Ok(Line::Bad("line longer than 65536 bytes"));
    }
    let mut body: &[u8] = raw;
    if let Some(b) = body.strip_suffix(b"\n") {
        body = b;
    }
    if let Some(b) = body.strip_suffix(b"\r") {
        body = b;
    }
    match std::str::from_utf8(body) {
        Ok(s) => {
            out.push_str(s);
            Ok(Line::Text(n))
        }
        Err(_) => Ok(Line::Bad("line is not valid UTF-8 text")),
    }
}

/// Reads one header line (of a PLY or PCD file) into `text`, returning its length in bytes with
/// the line ending. A header line always ends with a newline: an input that ends before one is
/// cut, reported as `truncated` with `cut` (what the header still lacked) at line `at`.
pub(crate) fn read_header_line(
    r: &mut dyn BufRead,
    raw: &mut Vec<u8>,
    text: &mut String,
    name: &str,
    at: super::Position,
    cut: &str,
) -> Result<usize, super::ScanError> {
    use super::ScanError;
    match read_line(r, raw, text).map_err(|e| ScanError::io(name, at, e))? {
        Line::Text(n) if raw.last() == Some(&b'\n') => Ok(n),
        Line::Text(_) | Line::End => Err(ScanError::truncated(name, at, cut)),
        Line::Bad(why) => Err(ScanError::malformed(name, at, why)),
    }
}
