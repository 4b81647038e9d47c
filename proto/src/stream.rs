//! Record streams: the `records.bin` file of an evidence bundle.
//!
//! A stream is the 8-byte magic [`STREAM_MAGIC`] followed by frames; a frame is a `u32`
//! big-endian length `L` (1 ≤ L ≤ [`MAX_RECORD_LEN`]) and `L` bytes holding exactly one encoded
//! record. Byte layout: docs/formats.md §3.

use crate::codec::Reader;
use crate::record::MAX_RECORD_LEN;
use crate::DecodeError;

/// First eight bytes of a record stream.
pub const STREAM_MAGIC: [u8; 8] = *b"EDSRECS1";

/// Appends the stream header to `out`.
pub fn write_header(out: &mut Vec<u8>) {
    out.extend_from_slice(&STREAM_MAGIC);
}

/// Appends one frame holding `record` (an encoded record) to `out`.
pub fn write_frame(out: &mut Vec<u8>, record: &[u8]) {
    debug_assert!(!record.is_empty() && record.len() <= MAX_RECORD_LEN);
    out.extend_from_slice(&(record.len() as u32).to_be_bytes());
    out.extend_from_slice(record);
}

/// One frame of a stream: where it starts and the record bytes it holds (not yet decoded).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// Zero-based position of the frame in the stream.
    pub index: usize,
    /// Byte offset of the frame's length prefix in the stream.
    pub offset: usize,
    /// The record bytes.
    pub bytes: &'a [u8],
}

/// Iterates over the frames of a stream. Yields an error (and then stops) at the first framing
/// problem: a bad header, a length prefix out of range, or a frame cut short.
#[derive(Debug)]
pub struct Frames<'a> {
    buf: &'a [u8],
    pos: usize,
    index: usize,
    failed: bool,
}

/// Starts reading a stream; checks the header.
pub fn frames(stream: &[u8]) -> Result<Frames<'_>, DecodeError> {
    let mut r = Reader::new(stream);
    if r.array::<8>("stream_magic")? != STREAM_MAGIC {
        return Err(DecodeError::BadMagic {
            offset: 0,
            expected: "EDSRECS1",
        });
    }
    Ok(Frames {
        buf: stream,
        pos: STREAM_MAGIC.len(),
        index: 0,
        failed: false,
    })
}

impl<'a> Iterator for Frames<'a> {
    type Item = Result<Frame<'a>, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.pos == self.buf.len() {
            return None;
        }
        let offset = self.pos;
        let mut r = Reader::new(&self.buf[offset..]);
        let item = (|| {
            let len = r.u32("frame_length")? as usize;
            if len == 0 || len > MAX_RECORD_LEN {
                return Err(DecodeError::Invalid {
                    offset: 0,
                    field: "frame_length",
                    reason: format!("{len} not in 1..={MAX_RECORD_LEN}"),
                });
            }
            r.take(len, "frame")
        })();
        match item {
            Ok(bytes) => {
                self.pos += 4 + bytes.len();
                self.index += 1;
                Some(Ok(Frame {
                    index: self.index - 1,
                    offset,
                    bytes,
                }))
            }
            Err(e) => {
                self.failed = true;
                Some(Err(e.shifted(offset)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_cut_stream_is_truncated() {
        let mut s = Vec::new();
        write_header(&mut s);
        write_frame(&mut s, b"abc");
        write_frame(&mut s, b"defg");
        let got: Vec<_> = frames(&s).unwrap().map(|f| f.unwrap().bytes).collect();
        assert_eq!(got, vec![&b"abc"[..], &b"defg"[..]]);
        for cut in 9..s.len() {
            if cut == 8 + 7 {
                continue; // a clean frame boundary
            }
            let last = frames(&s[..cut]).unwrap().last().unwrap();
            assert_eq!(last.unwrap_err().code(), "truncated", "cut at {cut}");
        }
        assert!(frames(b"EDSRECS2").is_err());
        let mut zero = STREAM_MAGIC.to_vec();
        zero.extend_from_slice(&0u32.to_be_bytes());
        assert_eq!(
            frames(&zero).unwrap().next().unwrap().unwrap_err().code(),
            "malformed"
        );
    }
}
