//! Z-buffer depth maps from point clouds, one pose or several fused into one view.
//!
//! Each point is moved into the view's camera frame in `f64` (`Rᵀ (p − t)`: the site origin
//! cancels before any rounding, so a scan 10⁶ m from the world origin projects exactly as
//! one at the origin — the seed's L4), projected with the pinhole model, rounded to the
//! pixel whose centre is nearest ([`Intrinsics::pixel_of`]) and kept when it is the nearest
//! point in that pixel so far. Only the winning camera-frame Z is converted to `f32`.
//!
//! # The leak filter (occluded points never leak through)
//!
//! A scan sampled more sparsely than the pixel grid leaves holes in a near surface, and a
//! background point can land in such a hole: the Z-buffer alone would report the far wall
//! through the near one. After the Z-buffer pass one filter pass, decided on the unfiltered
//! map, clears such pixels. Around a valid pixel of depth `d`, a neighbour of depth `n`
//! within [`LEAK_RADIUS_PX`] pixels (a 5 × 5 window) is *nearer* when
//! `d − n > max(0.05 m, 5 % · n)`. The window minus its centre splits into four quadrants
//! (right-and-below `dx > 0, dy ≥ 0`; below-and-left `dx ≤ 0, dy > 0`; left-and-above
//! `dx < 0, dy ≤ 0`; above-and-right `dx ≥ 0, dy < 0`). The pixel is cleared (`NaN`,
//! counted in [`ProjectionStats::leaked`]) when **every** quadrant holds a nearer
//! neighbour, i.e. a nearer surface surrounds it. A window position beyond the image border
//! counts as nearer, since the near surface may continue outside the view: a sparse near
//! surface's holes on the border rows and columns are cleared, and so is genuine background
//! in a strip up to 2 px wide between a near object and the image border.
//!
//! What it keeps: background next to a silhouette edge (the quadrants on the far side of
//! the edge hold only background), inside an L-shaped corner of a near object, and seen
//! through any gap wider than the window. What it clears: background seen through a gap of
//! the near surface up to 3 px wide (`2·LEAK_RADIUS_PX − 1`), which covers a near surface
//! sampled on a grid up to about 2 px spacing, regular or jittered (`tests/projection.rs`).
//! Through gaps that narrow a sparse scan cannot tell a hole in its sampling from a real
//! slit, and "no data" is the answer that is never wrong.
//!
//! Why not "at least 5 of the 8 neighbours nearer": with a near surface sampled at 1.3 or
//! 1.5 px spacing, the pixels where an empty row crosses an empty column, and their
//! neighbours along that row, have only 4 near neighbours; `tests/projection.rs` measures
//! that rule leaving tens of thousands of background pixels in a 640 × 480 view where the
//! quadrant rule leaves none.

use glam::{DMat3, DVec3};

use crate::camera::{Intrinsics, Pose};

/// How far (pixels, Chebyshev) the leak filter looks for a nearer surface: a 5 × 5 window.
pub const LEAK_RADIUS_PX: i64 = 2;
/// The leak filter's absolute depth margin, metres.
pub const LEAK_MARGIN_M: f64 = 0.05;
/// The leak filter's relative depth margin (fraction of the nearer depth).
pub const LEAK_MARGIN_REL: f64 = 0.05;

/// A depth image: `depth[v * width + u]` is the Z (metres, camera frame) of the nearest
/// point in that pixel, `NaN` where no point fell.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Row-major depths, metres; `NaN` = no data.
    pub depth: Vec<f32>,
}

impl DepthMap {
    /// An all-"no data" map.
    pub fn empty(width: u32, height: u32) -> DepthMap {
        DepthMap {
            width,
            height,
            depth: vec![f32::NAN; width as usize * height as usize],
        }
    }

    /// The depth in column `u`, row `v`: `None` outside the image or where there is no data.
    pub fn get(&self, u: u32, v: u32) -> Option<f32> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let d = *self
            .depth
            .get(v as usize * self.width as usize + u as usize)?;
        (!d.is_nan()).then_some(d)
    }

    /// Number of pixels with data.
    pub fn valid_count(&self) -> usize {
        self.depth.iter().filter(|d| !d.is_nan()).count()
    }

    /// How densely the surfaces the map sees are sampled: the valid pixels over all the pixels
    /// of the `cell` × `cell` blocks that hold at least one (1.0 when every pixel of a covered
    /// block has a point; about 1 / s² when points land s pixels apart). 0 for an empty map.
    pub fn fill_in_footprint(&self, cell: u32) -> f64 {
        let (w, h, c) = (
            self.width as usize,
            self.height as usize,
            cell.max(1) as usize,
        );
        let (bw, bh) = (w.div_ceil(c), h.div_ceil(c));
        let mut counts = vec![0u32; bw * bh];
        for (i, d) in self.depth.iter().enumerate() {
            if !d.is_nan() {
                counts[(i / w) / c * bw + (i % w) / c] += 1;
            }
        }
        let mut footprint = 0usize;
        for by in 0..bh {
            for bx in 0..bw {
                if counts[by * bw + bx] > 0 {
                    footprint += (c.min(w - bx * c)) * (c.min(h - by * c));
                }
            }
        }
        if footprint == 0 {
            return 0.0;
        }
        counts.iter().map(|&n| n as usize).sum::<usize>() as f64 / footprint as f64
    }

    /// Share of pixels without data, in [0, 1] (the seed's L1 monitor).
    pub fn nan_fraction(&self) -> f64 {
        if self.depth.is_empty() {
            return 1.0;
        }
        1.0 - self.valid_count() as f64 / self.depth.len() as f64
    }
}

/// Where every input point went. `input = projected + occluded + behind + outside +
/// non_finite + leaked`, and `projected` equals the map's [`DepthMap::valid_count`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ProjectionStats {
    /// Points given.
    pub input: u64,
    /// Points kept: the nearest in their pixel, after the leak filter.
    pub projected: u64,
    /// Points that lost the Z test to a nearer point in the same pixel (ties: the first wins).
    pub occluded: u64,
    /// Points at or behind the camera plane (`z ≤ 0`).
    pub behind: u64,
    /// Points in front of the camera projecting outside the image.
    pub outside: u64,
    /// Points with a NaN or infinite coordinate.
    pub non_finite: u64,
    /// Pixels (each one winning point) cleared by the leak filter.
    pub leaked: u64,
}

impl ProjectionStats {
    fn add(&mut self, o: &ProjectionStats) {
        self.input += o.input;
        self.projected += o.projected;
        self.occluded += o.occluded;
        self.behind += o.behind;
        self.outside += o.outside;
        self.non_finite += o.non_finite;
        self.leaked += o.leaked;
    }
}

/// Z-buffer under construction: `+∞` = empty (turned into `NaN` at the end).
struct ZBuffer {
    w: usize,
    h: usize,
    z: Vec<f32>,
    stats: ProjectionStats,
}

impl ZBuffer {
    fn new(intr: &Intrinsics) -> ZBuffer {
        let (w, h) = (intr.width as usize, intr.height as usize);
        ZBuffer {
            w,
            h,
            z: vec![f32::INFINITY; w * h],
            stats: ProjectionStats::default(),
        }
    }

    /// Splats `points` mapped to the camera frame by `c = m (p − o)`.
    fn splat(&mut self, points: &[[f64; 3]], m: DMat3, o: DVec3, intr: &Intrinsics) {
        let (r0, r1, r2) = (m.row(0), m.row(1), m.row(2));
        let (fx, fy) = (intr.fx, intr.fy);
        // Shift by ½ so that truncation of a non-negative value is `floor(u + ½)`.
        let (cx, cy) = (intr.cx + 0.5, intr.cy + 0.5);
        let (wf, hf) = (self.w as f64, self.h as f64);
        let mut st = ProjectionStats {
            input: points.len() as u64,
            ..ProjectionStats::default()
        };
        for p in points {
            let d = DVec3::new(p[0] - o.x, p[1] - o.y, p[2] - o.z);
            let z = r2.dot(d);
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                st.non_finite += 1;
                continue;
            }
            // z is finite here (finite point, finite transform).
            if z <= 0.0 {
                st.behind += 1;
                continue;
            }
            let inv = 1.0 / z;
            let us = fx * r0.dot(d) * inv + cx;
            let vs = fy * r1.dot(d) * inv + cy;
            if !(us >= 0.0 && us < wf && vs >= 0.0 && vs < hf) {
                st.outside += 1;
                continue;
            }
            let idx = vs as usize * self.w + us as usize;
            let zf = z as f32;
            let cell = &mut self.z[idx];
            if zf < *cell {
                if cell.is_finite() {
                    st.occluded += 1;
                }
                *cell = zf;
            } else {
                st.occluded += 1;
            }
        }
        self.stats.add(&st);
    }

    fn finish(mut self) -> (DepthMap, ProjectionStats) {
        let leaked = leak_filter(&mut self.z, self.w, self.h);
        let mut valid = 0u64;
        for z in &mut self.z {
            if z.is_finite() {
                valid += 1;
            } else {
                *z = f32::NAN;
            }
        }
        self.stats.leaked = leaked;
        self.stats.projected = valid;
        (
            DepthMap {
                width: self.w as u32,
                height: self.h as u32,
                depth: self.z,
            },
            self.stats,
        )
    }
}

/// The leak filter (module doc) on a buffer where `+∞` = empty. Returns the pixels cleared.
fn leak_filter(z: &mut [f32], w: usize, h: usize) -> u64 {
    const R: i64 = LEAK_RADIUS_PX;
    // The window's offsets by quadrant (module doc), nearest first for an early hit.
    let mut quadrants: [Vec<(i64, i64)>; 4] = Default::default();
    for dy in -R..=R {
        for dx in -R..=R {
            let q = match (dx, dy) {
                (0, 0) => continue,
                _ if dx > 0 && dy >= 0 => 0,
                _ if dx <= 0 && dy > 0 => 1,
                _ if dx < 0 && dy <= 0 => 2,
                _ => 3,
            };
            quadrants[q].push((dx, dy));
        }
    }
    for q in &mut quadrants {
        q.sort_by_key(|(dx, dy)| dx.abs().max(dy.abs()));
    }
    let (wi, hi) = (w as i64, h as i64);
    let mut clear = Vec::new();
    for y in 0..hi {
        for x in 0..wi {
            let d = z[(y * wi + x) as usize];
            if !d.is_finite() {
                continue;
            }
            let d = f64::from(d);
            let surrounded = quadrants.iter().all(|q| {
                q.iter().any(|&(dx, dy)| {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= wi || ny >= hi {
                        return true; // beyond the border: may be the near surface
                    }
                    let n = z[(ny * wi + nx) as usize];
                    n.is_finite() && {
                        let n = f64::from(n);
                        d - n > LEAK_MARGIN_M.max(LEAK_MARGIN_REL * n)
                    }
                })
            });
            if surrounded {
                clear.push((y * wi + x) as usize);
            }
        }
    }
    for &i in &clear {
        z[i] = f32::INFINITY;
    }
    clear.len() as u64
}

/// Projects world points seen from `pose` (camera-to-world) into a depth map of `intr`'s
/// size: per pixel the camera-frame Z of the nearest point, `NaN` where none fell, after
/// the leak filter (module doc). Intrinsics are expected valid ([`Intrinsics::validate`]);
/// a zero-sized image yields an empty map with every point counted `outside`.
pub fn project_to_depth_map(
    points: &[[f64; 3]],
    intr: &Intrinsics,
    pose: &Pose,
) -> (DepthMap, ProjectionStats) {
    let mut zb = ZBuffer::new(intr);
    let m = pose.rotation_matrix().transpose();
    zb.splat(points, m, pose.translation, intr);
    zb.finish()
}

/// Fuses several sweeps into one view (the seed's L1 remedy): each sweep is `(pose, points)`
/// with `pose` sensor-to-world and `points` in the sensor frame. Every point goes sensor →
/// world → `view` camera frame in `f64` through the composed transform
/// `c = R_vᵀ (R_s p + t_s − t_v)`, with `t_s − t_v` taken first so large world translations
/// cancel before rounding; then one Z-buffer and one leak-filter pass over all sweeps. The stats sum
/// over all sweeps.
pub fn fuse(
    sweeps: &[(Pose, &[[f64; 3]])],
    view: &Pose,
    intr: &Intrinsics,
) -> (DepthMap, ProjectionStats) {
    let mut zb = ZBuffer::new(intr);
    let rv_t = view.rotation_matrix().transpose();
    for (sensor, pts) in sweeps {
        let rs = sensor.rotation_matrix();
        // c = Rvᵀ (Rs p + ts − tv) = (Rvᵀ Rs) (p − o) with o = −Rsᵀ (ts − tv).
        let m = rv_t * rs;
        let o = -(rs.transpose() * (sensor.translation - view.translation));
        zb.splat(pts, m, o, intr);
    }
    zb.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_in_footprint_measures_sampling_not_coverage() {
        // A 10 × 9 map: the left 8 columns sampled every second pixel both ways, the rest
        // empty; blocks of 4 px: the footprint is the 8 × 9 px under the sampled blocks.
        let (w, h) = (10u32, 9u32);
        let mut m = DepthMap::empty(w, h);
        for v in (0..h).step_by(2) {
            for u in (0..8).step_by(2) {
                m.depth[(v * w + u) as usize] = 2.0;
            }
        }
        assert_eq!(m.valid_count(), 20);
        assert!((m.fill_in_footprint(4) - 20.0 / 72.0).abs() < 1e-12);
        // Dense: every pixel of a covered block.
        let mut d = DepthMap::empty(8, 8);
        d.depth[..32].fill(1.0);
        assert_eq!(d.fill_in_footprint(4), 1.0);
        assert_eq!(DepthMap::empty(8, 8).fill_in_footprint(4), 0.0);
    }

    #[test]
    fn counts_add_up() {
        let k = Intrinsics::SEED;
        let pts = vec![
            [0.0, 0.0, 2.0],
            [0.0, 0.0, 3.0],           // occluded
            [0.0, 0.0, -1.0],          // behind
            [0.0, 0.0, 0.0],           // behind (z = 0)
            [100.0, 0.0, 1.0],         // outside
            [f64::NAN, 0.0, 1.0],      // non-finite
            [0.0, f64::INFINITY, 1.0], // non-finite
            [0.01, 0.0, 1.0],
        ];
        let (m, s) = project_to_depth_map(&pts, &k, &Pose::IDENTITY);
        assert_eq!(s.input, 8);
        assert_eq!(s.occluded, 1);
        assert_eq!(s.behind, 2);
        assert_eq!(s.outside, 1);
        assert_eq!(s.non_finite, 2);
        assert_eq!(s.projected, 2);
        assert_eq!(m.valid_count(), 2);
        assert_eq!(m.get(320, 240), Some(2.0));
        assert_eq!(m.get(320 + 5, 240), Some(1.0));
        assert_eq!(m.get(0, 0), None);
        assert_eq!(m.get(640, 0), None);
    }

    #[test]
    fn nearer_replaces_farther() {
        let k = Intrinsics::SEED;
        let pts = vec![[0.0, 0.0, 3.0], [0.0, 0.0, 2.0], [0.0, 0.0, 2.5]];
        let (m, s) = project_to_depth_map(&pts, &k, &Pose::IDENTITY);
        assert_eq!(m.get(320, 240), Some(2.0));
        assert_eq!((s.projected, s.occluded), (1, 2));
    }
}
