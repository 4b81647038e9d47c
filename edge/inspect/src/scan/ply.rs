//! PLY (Stanford polygon file): `ascii`, `binary_little_endian`, `binary_big_endian`.
//!
//! The header lists elements in file order, each with its count and properties (scalars of
//! any PLY type, or lists). Points come from `element vertex`; elements before it are read
//! and skipped, elements after it (faces, edges) are not read at all. Vertex properties
//! other than x/y/z, normals, intensity and colour are skipped. An ASCII body is read one
//! record per line.

use super::io::{fill, read_header_line, read_line, Line, ScalarType};
use super::{Decoder, Encoding, Format, Input, Layout, Point, Position, ScanError, ScanHeader};
use std::io::{self, Read};

#[derive(Debug, Clone)]
enum Kind {
    Scalar(ScalarType),
    List { count: ScalarType, item: ScalarType },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

impl Element {
    /// The record size when the element has no list property.
    fn fixed_size(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) => Some(t.size()),
                Kind::List { .. } => None,
            })
            .sum()
    }

    fn names(&self) -> String {
        let names: Vec<&str> = self.props.iter().map(|p| p.name.as_str()).collect();
        names.join(" ")
    }
}

/// Decoder of a PLY body.
pub(crate) struct PlyDecoder {
    r: Input,
    name: String,
    encoding: Encoding,
    elements: Vec<Element>,
    vertex: usize,
    current: usize,
    index: u64,
    layout: Layout,
    offset: u64,
    line: u64,
    vals: Vec<f64>,
    rec: Vec<u8>,
    raw: Vec<u8>,
    text: String,
}

impl PlyDecoder {
    /// Reads and checks the header.
    pub(crate) fn new(mut r: Input, name: &str) -> Result<(ScanHeader, PlyDecoder), ScanError> {
        let (mut raw, mut text) = (Vec::new(), String::new());
        let (mut offset, mut line) = (0u64, 0u64);
        let mut encoding = None;
        let mut stations = Vec::new();
        let mut elements: Vec<Element> = Vec::new();
        loop {
            let at = Position::Line(line + 1);
            let n = read_header_line(
                &mut r,
                &mut raw,
                &mut text,
                name,
                at,
                "file ends inside the PLY header (expected end_header)",
            )?;
            offset += n as u64;
            line += 1;
            let words: Vec<&str> = text.split_whitespace().collect();
            if line == 1 {
                if words != ["ply"] {
                    return Err(ScanError::malformed(
                        name,
                        at,
                        "expected the PLY magic line \"ply\"",
                    ));
                }
                continue;
            }
            let bad = |what: &str| {
                ScanError::malformed(name, at, format!("{what}, found {:?}", text.trim()))
            };
            match words.first().copied() {
                Some("comment") if words.get(1) == Some(&"station") => {
                    let v: Vec<f64> = words[2..].iter().filter_map(|w| w.parse().ok()).collect();
                    match v.as_slice() {
                        [x, y, z] if v.iter().all(|c| c.is_finite()) => stations.push([*x, *y, *z]),
                        _ => {
                            return Err(bad(
                                "expected \"comment station X Y Z\" with three finite numbers",
                            ))
                        }
                    }
                }
                None | Some("comment") | Some("obj_info") => {}
                Some("format") => {
                    encoding = Some(match words.get(1).copied() {
                        Some("ascii") => Encoding::Ascii,
                        Some("binary_little_endian") => Encoding::BinaryLittleEndian,
                        Some("binary_big_endian") => Encoding::BinaryBigEndian,
                        _ => {
                            return Err(ScanError::unsupported(
                                name,
                                at,
                                format!("unknown PLY format {:?} (expected ascii, binary_little_endian or binary_big_endian)", text.trim()),
                            ))
                        }
                    });
                }
                Some("element") => {
                    let (Some(el), Some(count), 3) = (words.get(1), words.get(2), words.len())
                    else {
                        return Err(bad("expected \"element NAME COUNT\""));
                    };
                    let count = count
                        .parse()
                        .map_err(|_| bad("expected \"element NAME COUNT\""))?;
                    elements.push(Element {
                        name: (*el).to_owned(),
                        count,
                        props: Vec::new(),
                    });
                }
                Some("property") => {
                    let Some(el) = elements.last_mut() else {
                        return Err(bad("expected an element line before the first property"));
                    };
                    let ty = |w: &str| {
                        ScalarType::from_ply(w).ok_or_else(|| {
                            ScanError::unsupported(
                                name,
                                at,
                                format!("unknown PLY property type {w:?}"),
                            )
                        })
                    };
                    let prop = match words[1..] {
                        ["list", c, i, n] => Property {
                            name: n.to_owned(),
                            kind: Kind::List { count: ty(c)?, item: ty(i)? },
                        },
                        [t, n] if t != "list" => Property {
                            name: n.to_owned(),
                            kind: Kind::Scalar(ty(t)?),
                        },
                        _ => return Err(bad("expected \"property TYPE NAME\" or \"property list COUNT_TYPE ITEM_TYPE NAME\"")),
                    };
                    if let Kind::List { count, .. } = prop.kind {
                        if count.is_float() {
                            return Err(ScanError::malformed(
                                name,
                                at,
                                "a PLY list count type must be an integer type",
                            ));
                        }
                    }
                    el.props.push(prop);
                }
                Some("end_header") => break,
                Some(_) => return Err(bad(
                    "expected a PLY header line (format, element, property, comment, end_header)",
                )),
            }
        }
        let at = Position::Line(line);
        let Some(encoding) = encoding else {
            return Err(ScanError::malformed(
                name,
                at,
                "the PLY header has no format line",
            ));
        };
        let Some(vertex) = elements.iter().position(|e| e.name == "vertex") else {
            return Err(ScanError::malformed(
                name,
                at,
                "the PLY header has no \"element vertex\"",
            ));
        };
        let el = &elements[vertex];
        let names: Vec<&str> = el
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(_) => p.name.as_str(),
                Kind::List { .. } => "",
            })
            .collect();
        let float_colour = |i: usize| matches!(el.props[i].kind, Kind::Scalar(t) if t.is_float());
        let Some(layout) = Layout::find(&names, float_colour) else {
            return Err(ScanError::malformed(
                name,
                at,
                format!(
                    "element vertex has no scalar x, y and z properties (it has: {})",
                    el.names()
                ),
            ));
        };
        let header = ScanHeader {
            format: Format::Ply,
            encoding,
            declared_points: Some(el.count),
            properties: el.props.iter().map(|p| p.name.clone()).collect(),
            stations,
        };
        let vals = vec![f64::NAN; el.props.len()];
        let decoder = PlyDecoder {
            r,
            name: name.to_owned(),
            encoding,
            elements,
            vertex,
            current: 0,
            index: 0,
            layout,
            offset,
            line,
            vals,
            rec: Vec::new(),
            raw,
            text,
        };
        Ok((header, decoder))
    }

    fn big_endian(&self) -> bool {
        self.encoding == Encoding::BinaryBigEndian
    }

    fn ends(&self, at: Position, inside: bool) -> ScanError {
        let el = &self.elements[self.current];
        let word = if inside { "inside" } else { "before" };
        ScanError::truncated(
            &self.name,
            at,
            format!(
                "file ends {word} {} {} of {}",
                el.name, self.index, el.count
            ),
        )
    }

    /// Reads `n` bytes into `self.rec`.
    fn read_bytes(&mut self, n: usize, record_start: u64) -> Result<(), ScanError> {
        self.rec.resize(n, 0);
        let got = fill(&mut self.r, &mut self.rec)
            .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
        self.offset += got as u64;
        if got < n {
            let inside = self.offset > record_start;
            return Err(self.ends(Position::Byte(self.offset), inside));
        }
        Ok(())
    }

    /// Reads one binary record of the current element into `self.vals`.
    fn binary_record(&mut self) -> Result<(), ScanError> {
        let big = self.big_endian();
        let start = self.offset;
        let el = self.current;
        if let Some(size) = self.elements[el].fixed_size() {
            self.read_bytes(size, start)?;
            let mut at = 0;
            for (i, p) in self.elements[el].props.iter().enumerate() {
                if let Kind::Scalar(t) = p.kind {
                    if el == self.vertex {
                        self.vals[i] = t.decode(&self.rec[at..], big);
                    }
                    at += t.size();
                }
            }
            return Ok(());
        }
        for i in 0..self.elements[el].props.len() {
            match self.elements[el].props[i].kind {
                Kind::Scalar(t) => {
                    self.read_bytes(t.size(), start)?;
                    if el == self.vertex {
                        self.vals[i] = t.decode(&self.rec, big);
                    }
                }
                Kind::List { count, item } => {
                    self.read_bytes(count.size(), start)?;
                    let n = count.decode(&self.rec, big);
                    if n < 0.0 {
                        return Err(ScanError::malformed(
                            &self.name,
                            Position::Byte(self.offset - count.size() as u64),
                            format!(
                                "negative list length {n} in {} {}",
                                self.elements[el].name, self.index
                            ),
                        ));
                    }
                    let bytes = n as u64 * item.size() as u64;
                    let copied = io::copy(&mut Read::take(&mut self.r, bytes), &mut io::sink())
                        .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
                    self.offset += copied;
                    if copied < bytes {
                        return Err(self.ends(Position::Byte(self.offset), true));
                    }
                }
            }
        }
        Ok(())
    }

    /// Reads one ASCII record (one line) of the current element into `self.vals`.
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
                Line::End => return Err(self.ends(at, false)),
                Line::Bad(why) => return Err(ScanError::malformed(&self.name, at, why)),
            }
        };
        let el = &self.elements[self.current];
        let tokens: Vec<&str> = self.text.split_whitespace().collect();
        let fixed = el.fixed_size().is_some();
        if fixed && tokens.len() != el.props.len() {
            return Err(ScanError::malformed(
                &self.name,
                at,
                format!(
                    "expected {} numbers ({} {}: {}), found {}",
                    el.props.len(),
                    el.name,
                    self.index,
                    el.names(),
                    tokens.len()
                ),
            ));
        }
        let mut next = tokens.iter();
        let mut take = |what: &str| -> Result<f64, ScanError> {
            let Some(tok) = next.next() else {
                return Err(ScanError::malformed(
                    &self.name,
                    at,
                    format!(
                        "expected {what} of {} {}, found the end of the line",
                        el.name, self.index
                    ),
                ));
            };
            super::parse_number(tok).ok_or_else(|| {
                ScanError::malformed(
                    &self.name,
                    at,
                    format!(
                        "expected a number for {what} of {} {}, found {tok:?}",
                        el.name, self.index
                    ),
                )
            })
        };
        for (i, p) in el.props.iter().enumerate() {
            match p.kind {
                Kind::Scalar(_) => {
                    let v = take(&format!("property {}", p.name))?;
                    if self.current == self.vertex {
                        self.vals[i] = v;
                    }
                }
                Kind::List { .. } => {
                    let n = take(&format!("the length of list {}", p.name))?;
                    if n < 0.0 || n.fract() != 0.0 {
                        return Err(ScanError::malformed(
                            &self.name,
                            at,
                            format!("bad list length {n} for {}", p.name),
                        ));
                    }
                    for _ in 0..n as u64 {
                        take(&format!("an item of list {}", p.name))?;
                    }
                }
            }
        }
        if next.next().is_some() {
            return Err(ScanError::malformed(
                &self.name,
                at,
                format!(
                    "expected {} {} to end after its properties ({}), found more numbers",
                    el.name,
                    self.index,
                    el.names()
                ),
            ));
        }
        Ok(())
    }

    fn record(&mut self) -> Result<(), ScanError> {
        if self.encoding == Encoding::Ascii {
            self.ascii_record()
        } else {
            self.binary_record()
        }
    }

    /// Skips the whole current element (one that precedes the vertices).
    fn skip_element(&mut self) -> Result<(), ScanError> {
        let el = &self.elements[self.current];
        if let (Some(size), false) = (el.fixed_size(), self.encoding == Encoding::Ascii) {
            let bytes = el.count.saturating_mul(size as u64);
            let start = self.offset;
            let copied = io::copy(&mut Read::take(&mut self.r, bytes), &mut io::sink())
                .map_err(|e| ScanError::io(&self.name, Position::Byte(self.offset), e))?;
            self.offset += copied;
            if copied < bytes {
                self.index = if size == 0 { 0 } else { copied / size as u64 };
                let inside = (self.offset - start) % size as u64 != 0;
                return Err(self.ends(Position::Byte(self.offset), inside));
            }
            return Ok(());
        }
        while self.index < self.elements[self.current].count {
            self.record()?;
            self.index += 1;
        }
        Ok(())
    }
}

impl Decoder for PlyDecoder {
    fn next_point(&mut self) -> Result<Option<Point>, ScanError> {
        while self.current < self.vertex {
            self.skip_element()?;
            self.current += 1;
            self.index = 0;
        }
        if self.current > self.vertex || self.index >= self.elements[self.vertex].count {
            self.current = self.vertex + 1;
            return Ok(None);
        }
        self.record()?;
        self.index += 1;
        Ok(Some(self.layout.point(&self.vals)))
    }
}
