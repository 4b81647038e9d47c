//! The control-point file.
//!
//! UTF-8 text, one marker per line, seven comma-separated fields:
//!
//! ```text
//! # name, scan_x, scan_y, scan_z, design_x, design_y, design_z   (metres)
//! name, scan_x, scan_y, scan_z, design_x, design_y, design_z
//! M1, 0.512, 1.020, 0.003, 1000.512, 2001.020, 100.003
//! M2, 4.870, 0.994, 0.010, 1004.870, 2000.994, 100.010   # trailing comment
//! ```
//!
//! * `#` starts a comment that runs to the end of the line; blank lines are skipped; a
//!   leading UTF-8 byte-order mark and `\r\n` line ends are accepted.
//! * The first data line may be a header: it starts with the word `name` (any case); it is
//!   skipped.
//! * Fields are trimmed. The name is non-empty, unique (case-sensitive) and contains no comma.
//!   The six numbers are finite decimal `f64` in metres (`1e-3` accepted).
//! * At least three markers, else `too_few_control_points`.
//!
//! Errors carry `file:line:` and a stable code: `wrong_field_count`, `empty_name`,
//! `not_a_number`, `non_finite`, `duplicate_name`, `too_few_control_points`.

use super::{ControlPair, RegisterError};
use std::collections::HashMap;

/// Names of the seven fields, in file order (for messages).
const FIELDS: [&str; 7] = [
    "name", "scan_x", "scan_y", "scan_z", "design_x", "design_y", "design_z",
];

/// Fewest pairs a fit accepts.
pub const MIN_CONTROL_POINTS: usize = 3;

/// Parses a control-point file (format in this module's docs); `file` names it in messages.
pub fn parse_control_points(text: &str, file: &str) -> Result<Vec<ControlPair>, RegisterError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut pairs: Vec<ControlPair> = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut first_data_line = true;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let is_first = std::mem::replace(&mut first_data_line, false);
        let first_word = fields[0].split_whitespace().next().unwrap_or("");
        if is_first && first_word.eq_ignore_ascii_case("name") {
            continue;
        }
        let err = |code: &'static str, what: String| RegisterError {
            code,
            message: format!("{file}:{line_no}: {what}"),
        };
        if fields.len() != FIELDS.len() {
            return Err(err(
                "wrong_field_count",
                format!(
                    "expected 7 comma-separated fields ({}), found {}",
                    FIELDS.join(", "),
                    fields.len()
                ),
            ));
        }
        let name = fields[0];
        if name.is_empty() {
            return Err(err("empty_name", "the marker name is empty".into()));
        }
        let mut v = [0.0f64; 6];
        for (k, slot) in v.iter_mut().enumerate() {
            let s = fields[k + 1];
            let x: f64 = s.parse().map_err(|_| {
                err(
                    "not_a_number",
                    format!("{} of marker {name} is not a number: {s:?}", FIELDS[k + 1]),
                )
            })?;
            if !x.is_finite() {
                return Err(err(
                    "non_finite",
                    format!("{} of marker {name} is not finite: {s:?}", FIELDS[k + 1]),
                ));
            }
            *slot = x;
        }
        if let Some(prev) = seen.insert(name.to_string(), line_no) {
            return Err(err(
                "duplicate_name",
                format!("marker {name} is already defined on line {prev}"),
            ));
        }
        pairs.push(ControlPair {
            name: name.to_string(),
            scan: [v[0], v[1], v[2]],
            design: [v[3], v[4], v[5]],
        });
    }
    if pairs.len() < MIN_CONTROL_POINTS {
        return Err(too_few(pairs.len(), file));
    }
    Ok(pairs)
}

/// The `too_few_control_points` error; `source` names the file or the caller.
pub(crate) fn too_few(n: usize, source: &str) -> RegisterError {
    RegisterError {
        code: "too_few_control_points",
        message: format!(
            "{source}: {n} control point pair{} given, at least {MIN_CONTROL_POINTS} are needed",
            if n == 1 { "" } else { "s" }
        ),
    }
}
