//! PCD v0.7 (Point Cloud Library): `DATA ascii`, `binary` and `binary_compressed`.
//!
//! Header keys, one per line in this order: `VERSION`, `FIELDS`, `SIZE`, `TYPE`, `COUNT`,
//! `WIDTH`, `HEIGHT`, `VIEWPOINT`, `POINTS`, `DATA` (`#` lines are comments). A binary
//! record is the fields' bytes in `FIELDS` order, little-endian. A `binary_compressed`
//! body is `u32` compressed size, `u32` decompressed size (both little-endian), then one
//! LZF block that decompresses to the fields column-major: all points' first field, then
//! all points' second field, and so on. `rgb` / `rgba` is a packed `0x00RRGGBB` in 4 bytes
//! (stored as `F` or `U`).

use super::io::{fill, read_header_line, read_line, Line, ScalarType};
use super::{
    lzf, Decoder, Encoding, Format, Input, Layout, Point, Position, ScanError, ScanHeader,
};
use std::io::Read;

#[derive(Debug, Clone)]
struct Field {
    name: String,
    ty: ScalarType,
    count: usize,
    /// Byte offset in a row-major record.
    offset: usize,
    /// Index of the first value among a record's values.
    column: usize,
}

/// Decoder of a PCD body.
pub(crate) struct PcdDecoder {
    r: Input,
    name: String,
    encoding: Encoding,
    fields: Vec<Field>,
    points: u64,
    index: u64,
    record_size: usize,
    layout: Layout,
    /// Field holding packed colour.
    packed_rgb: Option<usize>,
    offset: u64,
    line: u64,
    vals: Vec<f64>,
    rgb_bits: u32,
    rec: Vec<u8>,
    /// The decompressed block of a `binary_compressed` body, once read.
    block: Option<Vec<u8>>,
    raw: Vec<u8>,
    text: String,
}

/// The largest decompressed block accepted (4 GiB), whatever the header says.
const MAX_BLOCK: u64 = 1 << 32;

impl PcdDecoder {
    /// Reads and checks the header.
    pub(crate) fn new(mut r: Input, name: &str) -> Result<(ScanHeader, PcdDecoder), ScanError> {
        let (mut raw, mut text) = (Vec::new(), String::new());
        let (mut offset, mut line) = (0u64, 0u64);
        let mut keys: Vec<(String, Vec<String>, u64)> = Vec::new();
        let data = loop {
            let at = Position::Line(line + 1);
            let n = read_header_line(
                &mut r,
                &mut raw,
                &mut text,
                name,
                at,
                "file ends inside the PCD header (expected a DATA line)",
            )?;
            offset += n as u64;
            line += 1;
            let t = text.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            let mut words = t.split_whitespace();
            let key = words.next().unwrap_or("").to_owned();
            let rest: Vec<String> = words.map(str::to_owned).collect();
            if key == "DATA" {
                break match rest.first().map(String::as_str) {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary") => Encoding::BinaryLittleEndian,
                    Some("binary_compressed") => Encoding::BinaryCompressed,
                    _ => {
                        return Err(ScanError::unsupported(
                            name,
                            at,
                            format!("unknown PCD DATA type {:?} (expected ascii, binary or binary_compressed)", rest.join(" ")),
                        ))
                    }
                };
            }
            let known = [
                "VERSION",
                "FIELDS",
                "SIZE",
                "TYPE",
                "COUNT",
                "WIDTH",
                "HEIGHT",
                "VIEWPOINT",
                "POINTS",
            ];
            if !known.contains(&key.as_str()) {
                return Err(ScanError::malformed(
                    name,
                    at,
                    format!("expected a PCD header key (FIELDS, SIZE, …, DATA), found {key:?}"),
                ));
            }
            keys.push((key, rest, line));
        };
        let get = |k: &str| keys.iter().find(|(key, _, _)| key == k);
        let at_of = |k: &str| Position::Line(get(k).map_or(line, |(_, _, l)| *l));
        let need = |k: &str| {
            get(k).map(|(_, v, _)| v.clone()).ok_or_else(|| {
                ScanError::malformed(
                    name,
                    Position::Line(line),
                    format!("the PCD header has no {k} line"),
                )
            })
        };
        let names = need("FIELDS")?;
        let sizes = need("SIZE")?;
        let types = need("TYPE")?;
        let counts =
            get("COUNT").map_or_else(|| vec!["1".to_owned(); names.len()], |(_, v, _)| v.clone());
        for (k, v) in [("SIZE", &sizes), ("TYPE", &types), ("COUNT", &counts)] {
            if v.len() != names.len() {
                return Err(ScanError::malformed(
                    name,
                    at_of(k),
                    format!(
                        "expected {} {k} entries (FIELDS {}), found {}",
                        names.len(),
                        names.join(" "),
                        v.len()
                    ),
                ));
            }
        }
        let number = |k: &str| -> Result<Option<u64>, ScanError> {
            match get(k) {
                None => Ok(None),
                Some((_, v, l)) => match v.as_slice() {
                    [n] => n.parse().map(Some).map_err(|_| {
                        ScanError::malformed(
                            name,
                            Position::Line(*l),
                            format!("expected one integer after {k}, found {n:?}"),
                        )
                    }),
                    _ => Err(ScanError::malformed(
                        name,
                        Position::Line(*l),
                        format!("expected one integer after {k}, found {}", v.len()),
                    )),
                },
            }
        };
        let width = number("WIDTH")?;
        let height = number("HEIGHT")?.unwrap_or(1);
        let points = match (number("POINTS")?, width) {
            (Some(p), Some(w)) if w.checked_mul(height) != Some(p) => {
                return Err(ScanError::malformed(
                    name,
                    at_of("POINTS"),
                    format!("POINTS {p} is not WIDTH {w} × HEIGHT {height}"),
                ))
            }
            (Some(p), _) => p,
            (None, Some(w)) => w.saturating_mul(height),
            (None, None) => {
                return Err(ScanError::malformed(
                    name,
                    Position::Line(line),
                    "the PCD header has neither POINTS nor WIDTH",
                ))
            }
        };
        let mut fields = Vec::with_capacity(names.len());
        let (mut record_size, mut columns) = (0usize, 0usize);
        for i in 0..names.len() {
            let size: usize = sizes[i].parse().map_err(|_| {
                ScanError::malformed(
                    name,
                    at_of("SIZE"),
                    format!(
                        "expected a byte size for field {}, found {:?}",
                        names[i], sizes[i]
                    ),
                )
            })?;
            let count: usize = counts[i]
                .parse()
                .ok()
                .filter(|c| (1..=1 << 20).contains(c))
                .ok_or_else(|| {
                    ScanError::malformed(
                        name,
                        at_of("COUNT"),
                        format!(
                            "expected a count of 1 or more for field {}, found {:?}",
                            names[i], counts[i]
                        ),
                    )
                })?;
            let ty = ScalarType::from_pcd(&types[i], size).ok_or_else(|| {
                ScanError::unsupported(
                    name,
                    at_of("TYPE"),
                    format!(
                        "unsupported PCD type {} of size {size} for field {}",
                        types[i], names[i]
                    ),
                )
            })?;
            fields.push(Field {
                name: names[i].clone(),
                ty,
                count,
                offset: record_size,
                column: columns,
            });
            record_size += size * count;
            columns += count;
        }
        // Values are laid out one per column; a field's name marks its first column.
        let mut col_names = vec![""; columns];
        for f in &fields {
            col_names[f.column] = f.name.as_str();
        }
        let packed_rgb = fields
            .iter()
            .position(|f| (f.name == "rgb" || f.name == "rgba") && f.ty.size() == 4);
        let Some(mut layout) = Layout::find(&col_names, |_| false) else {
            return Err(ScanError::malformed(
                name,
                at_of("FIELDS"),
                format!(
                    "expected fields x, y and z, found FIELDS {}",
                    names.join(" ")
                ),
            ));
        };
        layout.rgb = None;
        // VIEWPOINT tx ty tz qw qx qy qz: the sensor pose; the default (origin) says nothing.
        let mut stations = Vec::new();
        if let Some((_, v, l)) = get("VIEWPOINT") {
            let nums: Vec<f64> = v.iter().filter_map(|w| w.parse().ok()).collect();
            if nums.len() != 7 || nums.iter().any(|c| !c.is_finite()) {
                return Err(ScanError::malformed(
                    name,
                    Position::Line(*l),
                    format!(
                        "expected VIEWPOINT with 7 numbers (tx ty tz qw qx qy qz), found {:?}",
                        v.join(" ")
                    ),
                ));
            }
            if nums[..3] != [0.0, 0.0, 0.0] {
                stations.push([nums[0], nums[1], nums[2]]);
            }
        }
        let header = ScanHeader {
            format: Format::Pcd,
            encoding: data,
            declared_points: Some(points),
            properties: names.clone(),
            stations,
        };
        let decoder = PcdDecoder {
            r,
            name: name.to_owned(),
            encoding: data,
            fields,
            points,
            index: 0,
            record_size,
            layout,
            packed_rgb,
            offset,
            line,
            vals: vec![0.0; columns],
            rgb_bits: 0,
            rec: vec![0; record_size],
            block: None,
            raw,
            text,
        };
        Ok((header, decoder))
    }

    fn field_list(&self) -> String {
        let names: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
        names.join(" ")
    }

    /// Decodes `self.rec` (one row-major record) into values.
    fn decode_record(&mut self) {
        for f in &self.fields {
            let size = f.ty.size();
            for k in 0..f.count {
                let b = &self.rec[f.offset + k * size..];
                self.vals[f.column + k] = f.ty.decode(b, false);
            }
        }
        if let Some(i) = self.packed_rgb {
            let o = self.fields[i].offset;
            let mut b = [0u8; 4];
            b.copy_from_slice(&self.rec[o..o + 4]);
            self.rgb_bits = u32::from_le_bytes(b);
        }
    }

    fn binary_record(&mut self) -> Result<(), ScanError> {
        let got = fill(&mut self.r, &mut self.rec)
            .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
        self.offset += got as u64;
        if got < self.record_size {
            let word = if got > 0 { "inside" } else { "before" };
            return Err(ScanError::truncated(
                &self.name,
                Position::Byte(self.offset),
                format!("file ends {word} point {} of {}", self.index, self.points),
            ));
        }
        self.decode_record();
        Ok(())
    }

    /// Reads and decompresses the LZF block.
    fn read_block(&mut self) -> Result<Vec<u8>, ScanError> {
        let mut sizes = [0u8; 8];
        let got = fill(&mut self.r, &mut sizes)
            .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
        if got < 8 {
            return Err(ScanError::truncated(
                &self.name,
                Position::Byte(self.offset + got as u64),
                "file ends inside the binary_compressed sizes (expected two u32)",
            ));
        }
        let compressed = u64::from(u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]));
        let expanded = u64::from(u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]));
        let sizes_at = Position::Byte(self.offset);
        self.offset += 8;
        let want = self.points.saturating_mul(self.record_size as u64);
        if expanded != want || want > MAX_BLOCK {
            return Err(ScanError::malformed(
                &self.name,
                sizes_at,
                format!(
                    "decompressed size {expanded} is not POINTS {} × {} bytes per point ({})",
                    self.points,
                    self.record_size,
                    self.field_list()
                ),
            ));
        }
        // LZF expands at most 264 bytes from 3, so a tiny block cannot claim a huge output.
        if expanded > compressed.saturating_mul(88).saturating_add(264) {
            return Err(ScanError::malformed(
                &self.name,
                sizes_at,
                format!("decompressed size {expanded} is impossible for {compressed} LZF bytes"),
            ));
        }
        let mut data = Vec::new();
        let got = Read::take(&mut self.r, compressed)
            .read_to_end(&mut data)
            .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
        let start = self.offset;
        self.offset += got as u64;
        if (got as u64) < compressed {
            return Err(ScanError::truncated(
                &self.name,
                Position::Byte(self.offset),
                format!("file ends inside the LZF block ({got} of {compressed} bytes)"),
            ));
        }
        lzf::decompress(&data, expanded as usize).map_err(|e| {
            ScanError::malformed(
                &self.name,
                Position::Byte(start + e.offset as u64),
                format!("bad LZF data: {}", e.detail),
            )
        })
    }

    fn compressed_record(&mut self) -> Result<(), ScanError> {
        let block = match self.block.take() {
            Some(b) => b,
            None => self.read_block()?,
        };
        let n = self.points as usize;
        let i = self.index as usize;
        let mut base = 0;
        for f in &self.fields {
            let w = f.ty.size() * f.count;
            let from = base + i * w;
            self.rec[f.offset..f.offset + w].copy_from_slice(&block[from..from + w]);
            base += n * w;
        }
        self.block = Some(block);
        self.decode_record();
        Ok(())
    }

    fn ascii_record(&mut self) -> Result<(), ScanError> {
        let at = loop {
            let at = Position::Line(self.line + 1);
            match read_line(&mut self.r, &mut self.raw, &mut self.text)
                .map_err(|e| ScanError::io(&self.name, at, e))?
            {
                Line::Text(_) => {
                    self.line += 1;
                    if !self.text.trim().is_empty() {
                        break at;
                    }
                }
                Line::End => {
                    return Err(ScanError::truncated(
                        &self.name,
                        at,
                        format!("file ends before point {} of {}", self.index, self.points),
                    ))
                }
                Line::Bad(why) => return Err(ScanError::malformed(&self.name, at, why)),
            }
        };
        let n = self.text.split_whitespace().count();
        if n != self.vals.len() {
            return Err(ScanError::malformed(
                &self.name,
                at,
                format!(
                    "expected {} numbers (FIELDS {}), found {n}",
                    self.vals.len(),
                    self.field_list()
                ),
            ));
        }
        for (c, tok) in self.text.split_whitespace().enumerate() {
            self.vals[c] = super::parse_number(tok).ok_or_else(|| {
                let f = self
                    .fields
                    .iter()
                    .rev()
                    .find(|f| f.column <= c)
                    .map_or("", |f| f.name.as_str());
                ScanError::malformed(
                    &self.name,
                    at,
                    format!(
                        "expected a number for field {f} (column {}), found {tok:?}",
                        c + 1
                    ),
                )
            })?;
        }
        if let Some(i) = self.packed_rgb {
            let f = &self.fields[i];
            let v = self.vals[f.column];
            let tok = self.text.split_whitespace().nth(f.column).unwrap_or("");
            // PCL writes a float `rgb` in ASCII as the integer of its bits; other writers
            // write the float itself.
            let as_bits = tok.bytes().all(|b| b.is_ascii_digit());
            self.rgb_bits = match (f.ty.is_float() && !as_bits, tok.parse::<u32>()) {
                (false, Ok(bits)) => bits,
                _ => (v as f32).to_bits(),
            };
        }
        Ok(())
    }
}

impl Decoder for PcdDecoder {
    fn next_point(&mut self) -> Result<Option<Point>, ScanError> {
        if self.index >= self.points {
            return Ok(None);
        }
        match self.encoding {
            Encoding::Ascii => self.ascii_record()?,
            Encoding::BinaryCompressed => self.compressed_record()?,
            _ => self.binary_record()?,
        }
        self.index += 1;
        let mut p = self.layout.point(&self.vals);
        if self.packed_rgb.is_some() {
            let b = self.rgb_bits;
            p.rgb = Some([(b >> 16) as u8, (b >> 8) as u8, b as u8]);
        }
        Ok(Some(p))
    }
}
