//! LZF decompression (the block format of PCD `binary_compressed`, from liblzf).
//!
//! A block is a sequence of runs, each starting with a control byte `c`:
//! - `c < 32`: a literal run of `c + 1` bytes follows;
//! - otherwise a back reference: length `(c >> 5) + 2`, where a length field of 7 is
//!   extended by the next byte; the offset is `((c & 0x1f) << 8 | next byte) + 1` bytes
//!   back from the current output position. References may overlap the output being
//!   written (that is how runs are encoded).

/// Why a block is not valid LZF of the expected size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LzfError {
    /// Offset in the compressed block where decoding failed.
    pub offset: usize,
    /// What went wrong.
    pub detail: String,
}

/// Decompresses `input` into exactly `expected_len` bytes.
pub fn decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, LzfError> {
    let mut out: Vec<u8> = Vec::with_capacity(expected_len);
    let mut ip = 0;
    let err = |offset: usize, detail: String| Err(LzfError { offset, detail });
    while ip < input.len() {
        let start = ip;
        let ctrl = usize::from(input[ip]);
        ip += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            if ip + len > input.len() {
                return err(
                    start,
                    format!("literal run of {len} bytes passes the end of the block"),
                );
            }
            if out.len() + len > expected_len {
                return err(
                    start,
                    format!("output exceeds the declared {expected_len} bytes"),
                );
            }
            out.extend_from_slice(&input[ip..ip + len]);
            ip += len;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let Some(&b) = input.get(ip) else {
                    return err(start, "back reference cut by the end of the block".into());
                };
                len += usize::from(b);
                ip += 1;
            }
            len += 2;
            let Some(&b) = input.get(ip) else {
                return err(start, "back reference cut by the end of the block".into());
            };
            ip += 1;
            let back = ((ctrl & 0x1f) << 8 | usize::from(b)) + 1;
            if back > out.len() {
                return err(
                    start,
                    format!(
                        "back reference {back} bytes before output position {}",
                        out.len()
                    ),
                );
            }
            if out.len() + len > expected_len {
                return err(
                    start,
                    format!("output exceeds the declared {expected_len} bytes"),
                );
            }
            let from = out.len() - back;
            for k in 0..len {
                let byte = out[from + k];
                out.push(byte);
            }
        }
    }
    if out.len() != expected_len {
        return err(
            input.len(),
            format!(
                "block decompresses to {} bytes, header declares {expected_len}",
                out.len()
            ),
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literal_and_overlapping_reference() {
        // "ab" literal, then a reference 2 back, 6 long: "abababab".
        let block = [1, b'a', b'b', (4 << 5), 1];
        assert_eq!(decompress(&block, 8).unwrap(), b"abababab");
    }

    #[test]
    fn long_reference_uses_extension_byte() {
        // "x", then length 7 + 3 + 2 = 12 at offset 1.
        let block = [0, b'x', (7 << 5), 3, 0];
        assert_eq!(decompress(&block, 13).unwrap(), vec![b'x'; 13]);
    }

    #[test]
    fn bad_blocks_fail() {
        assert!(decompress(&[5, 1, 2], 6).is_err(), "literal past end");
        assert!(
            decompress(&[0, 1, (1 << 5), 5], 4).is_err(),
            "reference before start"
        );
        assert!(decompress(&[0, 1], 2).is_err(), "short output");
        assert!(decompress(&[1, 1, 2], 1).is_err(), "long output");
        assert!(decompress(&[0, 1, (7 << 5)], 9).is_err(), "cut reference");
    }
}
