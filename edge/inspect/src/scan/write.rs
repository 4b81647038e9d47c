//! Binary little-endian PLY writer (`x y z` as `double`), for simulated scans.

use std::io::{self, Write};

/// Writes `points` as a binary little-endian PLY with `double x y z`.
pub fn write_ply(out: &mut dyn Write, points: &[[f64; 3]]) -> io::Result<()> {
    let _ = (out, points);
    todo!()
}
