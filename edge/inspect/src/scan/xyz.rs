//! XYZ text: one point per line, `x y z [more columns]`, separated by whitespace, commas or
//! semicolons. Empty lines and `#` comments (whole-line or trailing) are skipped; columns
//! after the third are ignored.

use super::io::{read_line, Line};
use super::{Decoder, Encoding, Format, Input, Point, Position, ScanError, ScanHeader};

/// Decoder of an XYZ file.
pub(crate) struct XyzDecoder {
    r: Input,
    name: String,
    line: u64,
    raw: Vec<u8>,
    text: String,
}

impl XyzDecoder {
    /// XYZ has no header.
    pub(crate) fn new(r: Input, name: &str) -> (ScanHeader, XyzDecoder) {
        let header = ScanHeader {
            format: Format::Xyz,
            encoding: Encoding::Ascii,
            declared_points: None,
            properties: Vec::new(),
            stations: Vec::new(),
        };
        let d = XyzDecoder {
            r,
            name: name.to_owned(),
            line: 0,
            raw: Vec::new(),
            text: String::new(),
        };
        (header, d)
    }
}

impl Decoder for XyzDecoder {
    fn next_point(&mut self) -> Result<Option<Point>, ScanError> {
        loop {
            let at = Position::Line(self.line + 1);
            match read_line(&mut self.r, &mut self.raw, &mut self.text)
                .map_err(|e| ScanError::io(&self.name, at, e))?
            {
                Line::End => return Ok(None),
                Line::Bad(why) => return Err(ScanError::malformed(&self.name, at, why)),
                Line::Text(_) => self.line += 1,
            }
            let body = self.text.split('#').next().unwrap_or("");
            let mut toks = body
                .split(|c: char| c.is_whitespace() || c == ',' || c == ';')
                .filter(|t| !t.is_empty());
            let mut xyz = [0.0; 3];
            let mut found = 0;
            for (i, v) in xyz.iter_mut().enumerate() {
                let Some(tok) = toks.next() else { break };
                *v = super::parse_number(tok).ok_or_else(|| {
                    let axis = ["x", "y", "z"][i];
                    ScanError::malformed(
                        &self.name,
                        at,
                        format!("expected a number for {axis}, found {tok:?}"),
                    )
                })?;
                found += 1;
            }
            match found {
                0 => continue,
                3 => return Ok(Some(Point::new(xyz[0], xyz[1], xyz[2]))),
                n => {
                    return Err(ScanError::malformed(
                        &self.name,
                        at,
                        format!("expected 3 numbers (x y z), found {n}"),
                    ))
                }
            }
        }
    }
}
