//! STEP physical-file framing checks done before any geometry: the `ISO-10303-21;` magic, the
//! header's `FILE_SCHEMA`, the `DATA;` section, the closing `END-ISO-10303-21;`, and the
//! positions (lines) used in error messages.

use super::{IfcError, IfcErrorKind};
use ifc_lite_core::SchemaVersion;

const MAGIC: &[u8] = b"ISO-10303-21;";
const END: &[u8] = b"END-ISO-10303-21;";

/// 1-based line number of byte `offset`.
pub(crate) fn line_of(bytes: &[u8], offset: usize) -> usize {
    1 + bytes[..offset.min(bytes.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
}

/// Offset of the first occurrence of `needle` in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// A short printable excerpt of `bytes` for messages.
fn excerpt(bytes: &[u8]) -> String {
    let s: String = bytes
        .iter()
        .take(24)
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '.'
            }
        })
        .collect();
    format!("{s:?}")
}

/// What the framing checks learnt.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Header {
    /// The recognised `FILE_SCHEMA` label, upper case (`IFC4`, `IFC2X3`, `IFC4X3_ADD2`).
    pub schema: String,
}

/// Checks the framing of a STEP file; `name` goes into errors.
pub(crate) fn check(bytes: &[u8], name: &str) -> Result<Header, IfcError> {
    let err = |kind, message: String| IfcError::new(name, kind, None, message);
    let mut start = 0;
    if bytes.starts_with(&[0xEF, 0xBB, 0xBF]) {
        start = 3;
    }
    while start < bytes.len() && bytes[start].is_ascii_whitespace() {
        start += 1;
    }
    if !bytes[start..].starts_with(MAGIC) {
        return Err(err(
            IfcErrorKind::NotStep,
            format!(
                "not a STEP file: line {} starts with {}, expected \"ISO-10303-21;\"",
                line_of(bytes, start),
                excerpt(&bytes[start..])
            ),
        ));
    }
    let Some(data_at) = find(bytes, b"DATA;") else {
        return Err(err(
            IfcErrorKind::Truncated,
            format!(
                "no DATA; section (file ends at line {})",
                line_of(bytes, bytes.len())
            ),
        ));
    };
    let header = &bytes[..data_at];
    let schemas = ifc_lite_core::parser::header::declared_schemas_bounded(header);
    let schema_line = find(header, b"FILE_SCHEMA").map_or(0, |at| line_of(bytes, at));
    if schemas.is_empty() {
        return Err(err(
            IfcErrorKind::UnknownSchema,
            "no FILE_SCHEMA in the header".to_string(),
        ));
    }
    let Some(schema) = schemas
        .iter()
        .find(|s| SchemaVersion::from_file_schema(s).is_some())
    else {
        return Err(err(
            IfcErrorKind::UnknownSchema,
            format!(
                "line {schema_line}: unknown schema {:?} in FILE_SCHEMA (supported: IFC2X3, IFC4, IFC4X1, IFC4X2, IFC4X3)",
                schemas.join(", ")
            ),
        ));
    };
    let mut end = bytes.len();
    while end > 0 && bytes[end - 1].is_ascii_whitespace() {
        end -= 1;
    }
    if !bytes[..end].ends_with(END) {
        return Err(err(
            IfcErrorKind::Truncated,
            format!(
                "truncated: the file ends at line {} without END-ISO-10303-21;",
                line_of(bytes, end)
            ),
        ));
    }
    Ok(Header {
        schema: schema.trim().to_ascii_uppercase(),
    })
}
