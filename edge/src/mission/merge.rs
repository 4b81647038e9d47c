//! The mission's merged view of the route: every sweep's point results thinned to one point
//! per voxel (the one with the largest |deviation| seen there), so the mission report's
//! coverage is the union of what all sweeps saw, its images show the whole route, and memory
//! stays bounded by the surface area, not the number of sweeps.
//!
//! Each sweep's contribution (the voxels it changed) is written to the mission's state folder
//! (`NNNNNN.pts`, through a temporary file and a rename) *before* its record is appended; a
//! resumed mission reads back the files of the sweeps the ledger holds, so a paused or crashed
//! mission's coverage is merged with the rest.
//!
//! File format (little-endian): magic `EDSPTS1\n`, u32 count, then per point: f32 × 3 point,
//! i32 element (−1 none), u32 triangle, f32 × 3 surface point, f32 signed deviation (m).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use eds_inspect::report::PointResult;

const MAGIC: &[u8; 8] = b"EDSPTS1\n";
const ENTRY: usize = 12 + 4 + 4 + 12 + 4;

/// One point per voxel.
#[derive(Debug, Clone)]
pub struct Merged {
    voxel_m: f64,
    map: HashMap<[i32; 3], PointResult>,
}

impl Merged {
    /// Voxels of `voxel_m` metres.
    pub fn new(voxel_m: f64) -> Self {
        Merged {
            voxel_m: voxel_m.max(1e-4),
            map: HashMap::new(),
        }
    }

    fn key(&self, p: [f64; 3]) -> [i32; 3] {
        p.map(|c| (c / self.voxel_m).floor() as i32)
    }

    /// Merges attributed results; returns the ones that changed a voxel (the sweep's delta).
    pub fn merge(&mut self, results: &[PointResult]) -> Vec<PointResult> {
        let mut delta: HashMap<[i32; 3], PointResult> = HashMap::new();
        for r in results.iter().filter(|r| r.element.is_some()) {
            let k = self.key(r.point);
            let better = match self.map.get(&k) {
                Some(old) => r.signed_m.abs() > old.signed_m.abs(),
                None => true,
            };
            if better {
                self.map.insert(k, *r);
                delta.insert(k, *r);
            }
        }
        delta.into_values().collect()
    }

    /// Merges a delta read back from a file (same rule).
    pub fn merge_delta(&mut self, delta: &[PointResult]) {
        self.merge(delta);
    }

    /// The merged points, in a stable order.
    pub fn results(&self) -> Vec<PointResult> {
        let mut v: Vec<(&[i32; 3], &PointResult)> = self.map.iter().collect();
        v.sort_by_key(|(k, _)| **k);
        v.into_iter().map(|(_, r)| *r).collect()
    }

    /// Voxels held.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether nothing was merged.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
}

/// The delta file of sweep `index` in `dir`.
pub fn delta_path(dir: &Path, index: u64) -> PathBuf {
    dir.join(format!("{index:06}.pts"))
}

/// Writes a delta (temporary file, fsync, rename).
pub fn write_delta(path: &Path, delta: &[PointResult]) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(12 + delta.len() * ENTRY);
    buf.extend_from_slice(MAGIC);
    buf.extend_from_slice(&(delta.len() as u32).to_le_bytes());
    for r in delta {
        for c in r.point {
            buf.extend_from_slice(&(c as f32).to_le_bytes());
        }
        let e = r.element.map_or(-1, |e| e as i32);
        buf.extend_from_slice(&e.to_le_bytes());
        buf.extend_from_slice(&r.triangle.to_le_bytes());
        for c in r.surface {
            buf.extend_from_slice(&(c as f32).to_le_bytes());
        }
        buf.extend_from_slice(&(r.signed_m as f32).to_le_bytes());
    }
    let tmp = path.with_extension("pts.tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(&buf)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)
}

/// Reads a delta; `Err` names what is wrong with the file.
pub fn read_delta(path: &Path) -> Result<Vec<PointResult>, String> {
    let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let bad = |what: &str| format!("{}: {what}", path.display());
    if b.len() < 12 || &b[..8] != MAGIC {
        return Err(bad("not a mission points file (magic)"));
    }
    let n = u32::from_le_bytes(b[8..12].try_into().expect("4 bytes")) as usize;
    if b.len() != 12 + n * ENTRY {
        return Err(bad(&format!(
            "{} bytes for {n} points (expected {})",
            b.len(),
            12 + n * ENTRY
        )));
    }
    let f = |o: usize| f32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes")) as f64;
    let u = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"));
    Ok((0..n)
        .map(|i| {
            let o = 12 + i * ENTRY;
            let e = u(o + 12) as i32;
            PointResult {
                point: [f(o), f(o + 4), f(o + 8)],
                element: (e >= 0).then_some(e as u32),
                triangle: u(o + 16),
                surface: [f(o + 20), f(o + 24), f(o + 28)],
                signed_m: f(o + 32),
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(x: f64, d: f64) -> PointResult {
        PointResult {
            point: [x, 0.0, 0.0],
            element: Some(3),
            triangle: 7,
            surface: [x, 0.0, 0.0],
            signed_m: d,
        }
    }

    #[test]
    fn the_largest_deviation_of_a_voxel_is_kept_and_deltas_round_trip() {
        let mut m = Merged::new(0.025);
        let d1 = m.merge(&[r(0.001, 0.002), r(0.002, -0.004), r(0.5, 0.0)]);
        assert_eq!(d1.len(), 2);
        let d2 = m.merge(&[r(0.003, 0.001), r(0.5, 0.01)]);
        assert_eq!(d2.len(), 1, "only the voxel at 0.5 m grew");
        assert_eq!(m.len(), 2);
        let dir = tempfile::tempdir().unwrap();
        let p = delta_path(dir.path(), 1);
        write_delta(&p, &d1).unwrap();
        let back = read_delta(&p).unwrap();
        assert_eq!(back.len(), 2);
        let mut again = Merged::new(0.025);
        again.merge_delta(&back);
        again.merge_delta(&d2);
        assert_eq!(again.len(), 2);
        std::fs::write(&p, b"EDSPTS1\n\x05\x00\x00\x00").unwrap();
        assert!(read_delta(&p).unwrap_err().contains("for 5 points"));
    }
}
