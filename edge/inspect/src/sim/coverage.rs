//! Ground-truth coverage: the share of each design element's surface that some station sees.
//!
//! Each triangle of the DESIGN mesh is sampled on a square grid of pitch
//! [`SimConfig::coverage_spacing_m`] laid in the triangle's plane (first axis along its
//! longest edge, cell centres inside the triangle; a triangle smaller than a cell gets its
//! centroid), and each sample carries `triangle area / samples in the triangle`, so every
//! triangle counts with exactly its area. A sample `p` with outward normal `n` is covered when
//! at least one station `s` satisfies all of:
//!
//! * `min_range ≤ |p − s| ≤ max_range`;
//! * the direction `s → p` is in the field of view (elevation ≥ [`super::MIN_ELEVATION_DEG`]);
//! * the incidence angle between `n` and `s − p` is ≤ `max_incidence_deg` (so it faces `s`);
//! * nothing of the as-built scene is in the way: the first hit of
//!   `scene.cast(s, dir, d − 1 cm)` is none, or, for a tilted element, it is the element
//!   itself no nearer than `d − 1 cm − 1.25 m / cos i` (its surface moves by up to
//!   `m = 2 ρ sin(θ/2)`, ρ its largest distance from the axis, i the incidence angle).
//!
//! A missing element has coverage 0. Coverage = covered sample weight / element area.
//!
//! Coverage is geometric: it ignores the angular grid, range dropout and noise of the scan.
//! The 1 cm line-of-sight slack lets samples within about 1 cm of an occluding edge count as
//! seen (measured: +0.3 % on a 4 × 3 m wall face behind two abutting walls).

use super::defect::{self, Change, Resolved, SIGHT_SLACK_M};
use super::{Defect, SimConfig, SimError, MIN_ELEVATION_DEG};
use crate::geom::{add, dot, norm, normalize, scale, sub, RayCast, TriMesh, V3};
use crate::model::Model;
use rayon::prelude::*;

/// Grid rows handled by one parallel task.
const ROWS_PER_TASK: usize = 32;

/// Ground-truth coverage of every design element (same order) for the stations of `cfg`,
/// against `scene` (the as-built model of `defects`).
pub fn coverage_truth(
    design: &Model,
    scene: &dyn RayCast,
    cfg: &SimConfig,
    defects: &[Defect],
) -> Result<Vec<f64>, SimError> {
    cfg.validate()?;
    let r = defect::resolve(design, defects)?;
    Ok(coverage_with(design, scene, cfg, &r))
}

/// A triangle's sampling grid in its own plane.
struct Grid {
    origin: V3,
    u: V3,
    v: V3,
    /// Length of the longest edge (along `u`).
    len: f64,
    /// The third corner in (u, v); `apex[1] > 0`.
    apex: [f64; 2],
    rows: usize,
    step: f64,
}

impl Grid {
    fn new(tri: [V3; 3], step: f64) -> Option<Grid> {
        let edges = [(0, 1, 2), (1, 2, 0), (2, 0, 1)];
        let (i, j, k) = edges
            .into_iter()
            .max_by(|a, b| {
                let la = norm(sub(tri[a.1], tri[a.0]));
                let lb = norm(sub(tri[b.1], tri[b.0]));
                la.total_cmp(&lb)
            })
            .expect("three edges");
        let origin = tri[i];
        let e = sub(tri[j], origin);
        let len = norm(e);
        let u = normalize(e);
        let w = sub(tri[k], origin);
        let along = dot(w, u);
        let perp = sub(w, scale(u, along));
        let h = norm(perp);
        if !(len > 0.0 && h > len * 1e-12) {
            return None;
        }
        let v = scale(perp, 1.0 / h);
        let rows = (h / step - 0.5).ceil().max(0.0) as usize;
        Some(Grid {
            origin,
            u,
            v,
            len,
            apex: [along, h],
            rows,
            step,
        })
    }

    /// The column range of row `j` (inclusive low, exclusive high).
    fn columns(&self, j: usize) -> (i64, i64) {
        let y = (j as f64 + 0.5) * self.step;
        let f = y / self.apex[1];
        let x_lo = self.apex[0] * f;
        let x_hi = self.len + (self.apex[0] - self.len) * f;
        let lo = (x_lo / self.step - 0.5).ceil() as i64;
        let hi = (x_hi / self.step - 0.5).floor() as i64 + 1;
        (lo, hi.max(lo))
    }

    fn point(&self, i: i64, j: usize) -> V3 {
        let x = (i as f64 + 0.5) * self.step;
        let y = (j as f64 + 0.5) * self.step;
        add(self.origin, add(scale(self.u, x), scale(self.v, y)))
    }

    fn count(&self) -> u64 {
        (0..self.rows)
            .map(|j| {
                let (lo, hi) = self.columns(j);
                (hi - lo) as u64
            })
            .sum()
    }
}

/// Visibility test shared by every sample.
struct Seer<'a> {
    scene: &'a dyn RayCast,
    cfg: &'a SimConfig,
    cos_max: f64,
    sin_min_el: f64,
}

impl Seer<'_> {
    fn sees(&self, p: V3, n: V3, element: u32, moved: f64) -> bool {
        self.cfg.stations.iter().any(|&s| {
            let w = sub(p, s);
            let d = norm(w);
            if d < self.cfg.min_range_m || d > self.cfg.max_range_m || d == 0.0 {
                return false;
            }
            let dir = scale(w, 1.0 / d);
            let cos_i = -dot(dir, n);
            if dir[2] < self.sin_min_el || cos_i < self.cos_max {
                return false;
            }
            match self.scene.cast(s, dir, d - SIGHT_SLACK_M) {
                None => true,
                Some(h) => {
                    moved > 0.0
                        && h.element == element
                        && h.t >= d - SIGHT_SLACK_M - 1.25 * moved / cos_i
                }
            }
        })
    }
}

/// Coverage of every design element with the defects already resolved.
pub(crate) fn coverage_with(
    design: &Model,
    scene: &dyn RayCast,
    cfg: &SimConfig,
    r: &Resolved,
) -> Vec<f64> {
    let step = cfg.coverage_spacing_m;
    // Work items: (element, triangle, first row, weight per sample); a triangle too small for
    // one grid cell is one item with row usize::MAX (its centroid).
    let mut tasks: Vec<(u32, u32, usize, f64)> = Vec::new();
    let mut grids: Vec<Option<Grid>> = Vec::new();
    let mut grid_of: Vec<usize> = Vec::new();
    for (ei, e) in design.elements.iter().enumerate() {
        if matches!(r.change[ei], Some(Change::Missing)) {
            continue;
        }
        for t in 0..e.mesh.triangles.len() {
            let area = e.mesh.triangle_area(t);
            if area.is_nan() || area <= 0.0 {
                continue;
            }
            let g = Grid::new(e.mesh.triangle(t), step);
            let count = g.as_ref().map_or(0, Grid::count);
            let gi = grids.len();
            if count == 0 {
                tasks.push((ei as u32, t as u32, usize::MAX, area));
                grid_of.push(gi);
            } else {
                let rows = g.as_ref().map_or(0, |g| g.rows);
                for first in (0..rows).step_by(ROWS_PER_TASK) {
                    tasks.push((ei as u32, t as u32, first, area / count as f64));
                    grid_of.push(gi);
                }
            }
            grids.push(g);
        }
    }
    let seer = Seer {
        scene,
        cfg,
        cos_max: cfg.max_incidence_deg.to_radians().cos(),
        sin_min_el: MIN_ELEVATION_DEG.to_radians().sin(),
    };
    let covered: Vec<f64> = tasks
        .par_iter()
        .zip(grid_of.par_iter())
        .map(|(&(ei, t, first, weight), &gi)| {
            let mesh: &TriMesh = &design.elements[ei as usize].mesh;
            let n = mesh.normal(t as usize);
            let tol = r.moved_m[ei as usize];
            if first == usize::MAX {
                let [a, b, c] = mesh.triangle(t as usize);
                let p = scale(add(add(a, b), c), 1.0 / 3.0);
                return if seer.sees(p, n, ei, tol) {
                    weight
                } else {
                    0.0
                };
            }
            let g = grids[gi].as_ref().expect("grid of a row task");
            let mut hits = 0u64;
            for j in first..(first + ROWS_PER_TASK).min(g.rows) {
                let (lo, hi) = g.columns(j);
                for i in lo..hi {
                    if seer.sees(g.point(i, j), n, ei, tol) {
                        hits += 1;
                    }
                }
            }
            hits as f64 * weight
        })
        .collect();
    let mut acc = vec![0.0; design.elements.len()];
    for (&(ei, ..), c) in tasks.iter().zip(covered) {
        acc[ei as usize] += c;
    }
    design
        .elements
        .iter()
        .zip(acc)
        .enumerate()
        .map(|(ei, (e, c))| {
            let area = e.area();
            if matches!(r.change[ei], Some(Change::Missing)) || area.is_nan() || area <= 0.0 {
                0.0
            } else {
                (c / area).clamp(0.0, 1.0)
            }
        })
        .collect()
}
