//! Tiny writers of PLY, PCD and LZF, for generating test inputs.

/// PLY body encoding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlyEnc {
    Ascii,
    Le,
    Be,
}

/// PCD `DATA` type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PcdData {
    Ascii,
    Binary,
    Compressed,
}

/// Encodes `v` as PLY/PCD type `ty` (PLY names, or `I1`..`F8` for PCD).
fn encode(ty: &str, v: f64, big: bool, out: &mut Vec<u8>) {
    macro_rules! put {
        ($t:ty) => {{
            let x = v as $t;
            out.extend_from_slice(&if big {
                x.to_be_bytes()
            } else {
                x.to_le_bytes()
            });
        }};
    }
    match ty {
        "char" | "int8" | "I1" => put!(i8),
        "uchar" | "uint8" | "U1" => put!(u8),
        "short" | "int16" | "I2" => put!(i16),
        "ushort" | "uint16" | "U2" => put!(u16),
        "int" | "int32" | "I4" => put!(i32),
        "uint" | "uint32" | "U4" => put!(u32),
        "I8" => put!(i64),
        "U8" => put!(u64),
        "float" | "float32" | "F4" => put!(f32),
        "double" | "float64" | "F8" => put!(f64),
        _ => panic!("unknown type {ty}"),
    }
}

/// Text of `v` as type `ty`.
fn text(ty: &str, v: f64) -> String {
    match ty {
        "float" | "float32" | "F4" => format!("{}", v as f32),
        "double" | "float64" | "F8" => format!("{v}"),
        _ => format!("{}", v as i64),
    }
}

/// A PLY file with `props` (type, name) for the vertices and `faces` triangles after them.
pub fn ply(enc: PlyEnc, props: &[(&str, &str)], rows: &[Vec<f64>], faces: usize) -> Vec<u8> {
    let format = match enc {
        PlyEnc::Ascii => "ascii",
        PlyEnc::Le => "binary_little_endian",
        PlyEnc::Be => "binary_big_endian",
    };
    let mut h = format!("ply\nformat {format} 1.0\ncomment written by the eds-inspect tests\nobj_info none\nelement vertex {}\n", rows.len());
    for (t, n) in props {
        h += &format!("property {t} {n}\n");
    }
    if faces > 0 {
        h += &format!("element face {faces}\nproperty list uchar int vertex_indices\n");
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    let big = enc == PlyEnc::Be;
    for row in rows {
        if enc == PlyEnc::Ascii {
            let cells: Vec<String> = props
                .iter()
                .zip(row)
                .map(|((t, _), v)| text(t, *v))
                .collect();
            out.extend_from_slice(cells.join(" ").as_bytes());
            out.push(b'\n');
        } else {
            for ((t, _), v) in props.iter().zip(row) {
                encode(t, *v, big, &mut out);
            }
        }
    }
    for f in 0..faces {
        if enc == PlyEnc::Ascii {
            out.extend_from_slice(format!("3 0 1 {}\n", f % 3).as_bytes());
        } else {
            out.push(3);
            for i in [0.0, 1.0, (f % 3) as f64] {
                encode("int", i, big, &mut out);
            }
        }
    }
    out
}

/// A PLY whose face element (with a list and a scalar) comes before two vertices.
pub fn ply_with_leading_face(enc: PlyEnc) -> Vec<u8> {
    let format = match enc {
        PlyEnc::Ascii => "ascii",
        PlyEnc::Le => "binary_little_endian",
        PlyEnc::Be => "binary_big_endian",
    };
    let h = format!(
        "ply\r\nformat {format} 1.0\r\ncomment faces first\r\nelement face 2\r\nproperty list uchar int vertex_indices\r\nproperty uchar flags\r\nelement vertex 2\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\nend_header\r\n"
    );
    let mut out = h.into_bytes();
    if enc == PlyEnc::Ascii {
        out.extend_from_slice(b"3 0 1 1 9\n4 0 1 1 1 9\n1 2 3\n4 5 6\n");
        return out;
    }
    let big = enc == PlyEnc::Be;
    for n in [3u8, 4] {
        out.push(n);
        for _ in 0..n {
            encode("int", 1.0, big, &mut out);
        }
        out.push(9);
    }
    for v in [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] {
        encode("float", v, big, &mut out);
    }
    out
}

/// A PCD file with `fields` (name, size, type, count) and `rows` (values per column).
pub fn pcd(
    data: PcdData,
    fields: &[(&str, usize, &str, usize)],
    rows: &[Vec<f64>],
    (w, h): (usize, usize),
) -> Vec<u8> {
    let col = |f: fn(&(&str, usize, &str, usize)) -> String| {
        fields.iter().map(f).collect::<Vec<_>>().join(" ")
    };
    let kind = match data {
        PcdData::Ascii => "ascii",
        PcdData::Binary => "binary",
        PcdData::Compressed => "binary_compressed",
    };
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}\nDATA {kind}\n",
        col(|f| f.0.to_owned()),
        col(|f| f.1.to_string()),
        col(|f| f.2.to_owned()),
        col(|f| f.3.to_string()),
        rows.len()
    );
    let mut out = header.into_bytes();
    // Column types and, per field, the range of columns.
    let mut types = Vec::new();
    let mut spans = Vec::new();
    for (_, size, t, count) in fields {
        spans.push((types.len(), *count, format!("{t}{size}")));
        for _ in 0..*count {
            types.push(format!("{t}{size}"));
        }
    }
    match data {
        PcdData::Ascii => {
            for row in rows {
                let cells: Vec<String> = types
                    .iter()
                    .zip(row)
                    .map(|(t, v)| {
                        if v.is_nan() {
                            "nan".into()
                        } else {
                            text(t, *v)
                        }
                    })
                    .collect();
                out.extend_from_slice(cells.join(" ").as_bytes());
                out.push(b'\n');
            }
        }
        PcdData::Binary => {
            for row in rows {
                for (t, v) in types.iter().zip(row) {
                    encode(t, *v, false, &mut out);
                }
            }
        }
        PcdData::Compressed => {
            let mut block = Vec::new();
            for (first, count, t) in &spans {
                for row in rows {
                    for v in &row[*first..first + count] {
                        encode(t, *v, false, &mut block);
                    }
                }
            }
            let c = lzf_compress(&block);
            out.extend_from_slice(&(c.len() as u32).to_le_bytes());
            out.extend_from_slice(&(block.len() as u32).to_le_bytes());
            out.extend_from_slice(&c);
        }
    }
    out
}

/// A greedy LZF compressor (slow, small, good enough for tests).
pub fn lzf_compress(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut lit: Vec<u8> = Vec::new();
    let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
        if !lit.is_empty() {
            out.push((lit.len() - 1) as u8);
            out.append(lit);
        }
    };
    let mut i = 0;
    while i < data.len() {
        let (mut best_len, mut best_back) = (0, 0);
        for j in i.saturating_sub(2048)..i {
            let mut l = 0;
            while i + l < data.len() && l < 264 && data[j + l] == data[i + l] {
                l += 1;
            }
            if l > best_len {
                (best_len, best_back) = (l, i - j);
            }
            if l == 264 {
                break;
            }
        }
        if best_len >= 3 {
            flush(&mut lit, &mut out);
            let (len, off) = (best_len - 2, best_back - 1);
            if len < 7 {
                out.push((len << 5 | off >> 8) as u8);
            } else {
                out.push((7 << 5 | off >> 8) as u8);
                out.push((len - 7) as u8);
            }
            out.push((off & 0xff) as u8);
            i += best_len;
        } else {
            lit.push(data[i]);
            if lit.len() == 32 {
                flush(&mut lit, &mut out);
            }
            i += 1;
        }
    }
    flush(&mut lit, &mut out);
    out
}
