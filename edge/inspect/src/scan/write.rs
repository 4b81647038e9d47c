//! Binary little-endian PLY writer (`x y z` as `double`), for simulated scans.
//!
//! The file is the header
//!
//! ```text
//! ply
//! format binary_little_endian 1.0
//! comment eds-inspect
//! element vertex N
//! property double x
//! property double y
//! property double z
//! end_header
//! ```
//!
//! (each line ending in `\n`) followed by `N` records of 24 bytes: x, y, z as IEEE-754
//! binary64, little-endian.

use std::io::{self, Write};

/// Points encoded per `write_all` call (24 bytes each, so 1.5 MiB).
const CHUNK_POINTS: usize = 1 << 16;

/// Writes `points` as a binary little-endian PLY with `double x y z`.
pub fn write_ply(out: &mut dyn Write, points: &[[f64; 3]]) -> io::Result<()> {
    write_ply_with_stations(out, points, &[])
}

/// [`write_ply`] with the scanner positions as `comment station X Y Z` header lines (after
/// `comment eds-inspect`), which the reader returns in [`crate::scan::ScanHeader::stations`].
pub fn write_ply_with_stations(
    out: &mut dyn Write,
    points: &[[f64; 3]],
    stations: &[[f64; 3]],
) -> io::Result<()> {
    let comments: String = stations
        .iter()
        .map(|s| format!("comment station {} {} {}\n", s[0], s[1], s[2]))
        .collect();
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment eds-inspect\n{comments}element vertex {}\n\
         property double x\nproperty double y\nproperty double z\nend_header\n",
        points.len()
    );
    out.write_all(header.as_bytes())?;
    let mut buf = Vec::with_capacity(CHUNK_POINTS.min(points.len()) * 24);
    for chunk in points.chunks(CHUNK_POINTS) {
        buf.clear();
        for p in chunk {
            for v in p {
                buf.extend_from_slice(&v.to_le_bytes());
            }
        }
        out.write_all(&buf)?;
    }
    out.flush()
}

#[cfg(test)]
mod tests {
    use super::write_ply;
    use crate::scan::{Encoding, Format, Point, ScanReader};
    use std::io::Cursor;

    fn read_back(bytes: Vec<u8>) -> (ScanReader, Vec<Point>) {
        let mut r = ScanReader::from_reader(Cursor::new(bytes), Format::Ply, "sim.ply").unwrap();
        let mut pts = Vec::new();
        while r.next_chunk(&mut pts, 1000).unwrap() > 0 {}
        (r, pts)
    }

    #[test]
    fn stations_round_trip_through_the_header() {
        let mut bytes = Vec::new();
        let st = [[1.5, -2.25, 1.5], [10.0, 3.0, 4.125]];
        super::write_ply_with_stations(&mut bytes, &[[0.0, 1.0, 2.0]], &st).unwrap();
        let (r, pts) = read_back(bytes);
        assert_eq!(r.header().stations, st.to_vec());
        assert_eq!(pts.len(), 1);
    }

    #[test]
    fn write_ply_round_trips_exactly_through_the_reader() {
        let points: Vec<[f64; 3]> = (0..150_000)
            .map(|i| {
                let f = i as f64;
                [f * 1e-3, -f.sqrt(), 1.0 / (f + 1.0) + 1e6]
            })
            .chain([[f64::MIN_POSITIVE, f64::MAX, -0.0]])
            .collect();
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &points).unwrap();
        let header_len = bytes.len() - points.len() * 24;
        assert!(bytes[..header_len].ends_with(b"end_header\n"));
        let (r, back) = read_back(bytes);
        assert_eq!(r.header().encoding, Encoding::BinaryLittleEndian);
        assert_eq!(r.header().declared_points, Some(points.len() as u64));
        assert_eq!(r.header().properties, ["x", "y", "z"]);
        assert_eq!(back.len(), points.len());
        for (p, q) in points.iter().zip(&back) {
            assert_eq!(
                [q.x.to_bits(), q.y.to_bits(), q.z.to_bits()],
                p.map(f64::to_bits)
            );
        }
    }

    #[test]
    fn write_ply_of_no_points_is_a_valid_empty_cloud() {
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &[]).unwrap();
        assert!(std::str::from_utf8(&bytes)
            .unwrap()
            .contains("element vertex 0\n"));
        let (r, back) = read_back(bytes);
        assert!(back.is_empty());
        assert_eq!(r.header().declared_points, Some(0));
    }

    #[test]
    fn write_ply_reports_a_failing_writer() {
        struct Full;
        impl std::io::Write for Full {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::Error::new(
                    std::io::ErrorKind::StorageFull,
                    "disk full",
                ))
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let err = write_ply(&mut Full, &[[1.0, 2.0, 3.0]]).unwrap_err();
        assert_eq!(err.kind(), std::io::ErrorKind::StorageFull);
    }
}
