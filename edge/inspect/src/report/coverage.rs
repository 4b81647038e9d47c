//! Coverage: which share of each element's design surface the scan actually saw.
//!
//! Each triangle is cut into square cells of side `cell_m` on a grid in the triangle's own
//! plane (one axis along its longest edge, the origin at its corner), each square clipped to
//! the triangle. A cell carries its exact clipped area and sits at the centroid of that piece,
//! so the cell areas of an element add up to its design area, slivers get cells only along
//! their length, and a triangle smaller than a cell is one cell. The cells go into a spatial
//! hash (voxels of `max(2 radius, cell)`).
//!
//! A point marks (a) the cell its closest surface point lies in and (b) every cell of the same
//! element within `radius_m` of that surface point whose triangle faces the same way
//! (normals within 60°, so a point near a wall's edge does not cover the top face or, on a
//! thin element, the back face). Covered area / design area is the coverage.
//!
//! Boundary bias: the covered region reaches `radius_m` past the last points, so the covered
//! area is high by about `radius_m × length of the scanned region's open boundary` (a 4 m × 3 m
//! wall scanned over its left half with radius 2 cm reads 50.5 %, with 5 cm 51.25 %). Holes in
//! the scan smaller than about `2 × radius_m` are not seen. Choose the radius about the point
//! spacing (1–2× the spacing keeps random gaps from reading as holes).
//!
//! At most [`MAX_CELLS`] cells: for a larger model the cell side grows to fit
//! ([`CoverageGrid::cell_m`] says what was used).

use super::ReportError;
use crate::geom::{add, cross, dot, norm, normalize, scale, sub, V3};
use crate::model::Model;
use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};

/// Most cells a grid holds (≈ 10,000 m² at 5 cm); larger models get coarser cells.
pub const MAX_CELLS: usize = 4_000_000;
/// A cell counts as facing the point's triangle when the normals' dot product is at least this.
const NORMAL_MIN_DOT: f64 = 0.5;
const NONE: u32 = u32::MAX;

/// One surface cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoverageCell {
    /// Centroid of the cell's piece of surface, metres.
    pub center: V3,
    /// Area of the piece, m².
    pub area_m2: f64,
    /// Element index in the model.
    pub element: u32,
    /// Triangle index within the element's mesh.
    pub triangle: u32,
}

/// The grid of one triangle, in its own plane.
#[derive(Debug, Clone, Copy)]
struct TriGrid {
    origin: V3,
    u: V3,
    v: V3,
    normal: V3,
    umin: f64,
    nu: u32,
    nv: u32,
    /// Offset of this triangle's `nu × nv` slots in `CoverageGrid::slots`.
    slots: usize,
}

/// A small multiplicative hasher for voxel keys (std's SipHash is several times slower here).
#[derive(Default, Clone, Copy)]
pub(crate) struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_i64(&mut self, i: i64) {
        self.write_u64(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

/// Hash map keyed by voxel.
pub(crate) type VoxelMap<V> = HashMap<[i64; 3], V, BuildHasherDefault<VoxelHasher>>;

/// The voxel of `p` for voxels of side `h`.
#[inline]
pub(crate) fn voxel(p: V3, h: f64) -> [i64; 3] {
    [
        (p[0] / h).floor() as i64,
        (p[1] / h).floor() as i64,
        (p[2] / h).floor() as i64,
    ]
}

/// Surface cells of every element, their spatial hash and their covered flags.
pub struct CoverageGrid {
    cell_m: f64,
    radius_m: f64,
    voxel_m: f64,
    cells: Vec<CoverageCell>,
    element_cells: Vec<Range<usize>>,
    tri_base: Vec<usize>,
    tris: Vec<TriGrid>,
    slots: Vec<u32>,
    voxels: VoxelMap<(u32, u32)>,
    by_voxel: Vec<u32>,
    covered: Vec<AtomicBool>,
}

impl std::fmt::Debug for CoverageGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CoverageGrid")
            .field("cell_m", &self.cell_m)
            .field("radius_m", &self.radius_m)
            .field("cells", &self.cells.len())
            .field("elements", &self.element_cells.len())
            .finish()
    }
}

/// A polygon of at most 8 vertices in a triangle's plane.
#[derive(Clone, Copy)]
struct Poly {
    p: [[f64; 2]; 8],
    n: usize,
}

impl Poly {
    /// Keeps the part where `sign * (x[axis] - at) <= 0`.
    fn clip(&self, axis: usize, at: f64, sign: f64) -> Poly {
        let mut out = Poly {
            p: [[0.0; 2]; 8],
            n: 0,
        };
        for i in 0..self.n {
            let a = self.p[i];
            let b = self.p[(i + 1) % self.n];
            let da = sign * (a[axis] - at);
            let db = sign * (b[axis] - at);
            if da <= 0.0 {
                out.push(a);
            }
            if (da < 0.0 && db > 0.0) || (da > 0.0 && db < 0.0) {
                let t = da / (da - db);
                out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
            }
        }
        out
    }
    fn push(&mut self, q: [f64; 2]) {
        if self.n < self.p.len() {
            self.p[self.n] = q;
            self.n += 1;
        }
    }
    /// Area and centroid.
    fn area_centroid(&self) -> (f64, [f64; 2]) {
        let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
        for i in 0..self.n {
            let p = self.p[i];
            let q = self.p[(i + 1) % self.n];
            let c = p[0] * q[1] - q[0] * p[1];
            a2 += c;
            cx += (p[0] + q[0]) * c;
            cy += (p[1] + q[1]) * c;
        }
        if a2.abs() < 1e-300 {
            return (0.0, [0.0, 0.0]);
        }
        (0.5 * a2.abs(), [cx / (3.0 * a2), cy / (3.0 * a2)])
    }
}

impl CoverageGrid {
    /// Cuts every element's surface into cells of side `cell_m` (or coarser, see
    /// [`MAX_CELLS`]) and indexes them for marking within `radius_m`. Errors name the element
    /// and triangle of a bad mesh (vertex index out of range, non-finite vertex).
    pub fn build(model: &Model, cell_m: f64, radius_m: f64) -> Result<CoverageGrid, ReportError> {
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return Err(ReportError::BadOption {
                name: "coverage_cell_m",
                value: cell_m,
                expected: "a finite number > 0",
            });
        }
        if !(radius_m.is_finite() && radius_m >= 0.0) {
            return Err(ReportError::BadOption {
                name: "coverage_radius_m",
                value: radius_m,
                expected: "a finite number >= 0",
            });
        }
        for e in &model.elements {
            let nv = e.mesh.vertices.len();
            for (t, tri) in e.mesh.triangles.iter().enumerate() {
                for &i in tri {
                    let Some(v) = e.mesh.vertices.get(i as usize) else {
                        return Err(ReportError::BadMesh {
                            element: e.global_id.clone(),
                            triangle: t,
                            what: format!("vertex index {i} out of range ({nv} vertices)"),
                        });
                    };
                    if !v.iter().all(|c| c.is_finite()) {
                        return Err(ReportError::BadMesh {
                            element: e.global_id.clone(),
                            triangle: t,
                            what: format!("vertex {i} is not finite"),
                        });
                    }
                }
            }
        }
        let total_area: f64 = model.elements.iter().map(|e| e.area()).sum();
        let cell_m = cell_m.max((total_area / MAX_CELLS as f64).sqrt());
        let mut g = CoverageGrid {
            cell_m,
            radius_m,
            voxel_m: (2.0 * radius_m).max(cell_m),
            cells: Vec::new(),
            element_cells: Vec::with_capacity(model.elements.len()),
            tri_base: Vec::with_capacity(model.elements.len()),
            tris: Vec::with_capacity(model.triangle_count()),
            slots: Vec::new(),
            voxels: VoxelMap::default(),
            by_voxel: Vec::new(),
            covered: Vec::new(),
        };
        for (ei, e) in model.elements.iter().enumerate() {
            let start = g.cells.len();
            g.tri_base.push(g.tris.len());
            for t in 0..e.mesh.triangles.len() {
                g.add_triangle(ei as u32, t as u32, e.mesh.triangle(t));
            }
            g.element_cells.push(start..g.cells.len());
        }
        let mut keyed: Vec<([i64; 3], u32)> = g
            .cells
            .iter()
            .enumerate()
            .map(|(i, c)| (voxel(c.center, g.voxel_m), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut i = 0;
        while i < keyed.len() {
            let mut j = i;
            while j < keyed.len() && keyed[j].0 == keyed[i].0 {
                j += 1;
            }
            g.voxels.insert(keyed[i].0, (i as u32, j as u32));
            i = j;
        }
        g.by_voxel = keyed.into_iter().map(|(_, c)| c).collect();
        g.covered = (0..g.cells.len()).map(|_| AtomicBool::new(false)).collect();
        Ok(g)
    }

    fn add_triangle(&mut self, element: u32, triangle: u32, [a, b, c]: [V3; 3]) {
        let n = cross(sub(b, a), sub(c, a));
        let area = 0.5 * norm(n);
        // Longest edge first: (p0, p1) is the base, p2 the apex.
        let cands = [(a, b, c), (b, c, a), (c, a, b)];
        let (p0, p1, p2) = cands
            .into_iter()
            .max_by(|x, y| norm(sub(x.1, x.0)).total_cmp(&norm(sub(y.1, y.0))))
            .unwrap_or((a, b, c));
        let len = norm(sub(p1, p0));
        let mut tg = TriGrid {
            origin: p0,
            u: [0.0; 3],
            v: [0.0; 3],
            normal: normalize(n),
            umin: 0.0,
            nu: 0,
            nv: 0,
            slots: self.slots.len(),
        };
        if !(area > 1e-15 && len > 0.0) {
            self.tris.push(tg);
            return;
        }
        let u = scale(sub(p1, p0), 1.0 / len);
        let w = sub(p2, p0);
        let cu = dot(w, u);
        let v = normalize(sub(w, scale(u, cu)));
        let cv = dot(w, v);
        let umin = cu.min(0.0);
        let umax = cu.max(len);
        let h = self.cell_m;
        let nu = ((umax - umin) / h).ceil().max(1.0) as u32;
        let nv = (cv / h).ceil().max(1.0) as u32;
        tg.u = u;
        tg.v = v;
        tg.umin = umin;
        tg.nu = nu;
        tg.nv = nv;
        let mut tri = Poly {
            p: [[0.0; 2]; 8],
            n: 0,
        };
        tri.push([0.0, 0.0]);
        tri.push([len, 0.0]);
        tri.push([cu, cv]);
        let min_piece = 1e-9 * h * h;
        for j in 0..nv {
            let v0 = j as f64 * h;
            let row = tri.clip(1, v0, -1.0).clip(1, v0 + h, 1.0);
            for i in 0..nu {
                let u0 = umin + i as f64 * h;
                let piece = row.clip(0, u0, -1.0).clip(0, u0 + h, 1.0);
                let (pa, pc) = if piece.n >= 3 {
                    piece.area_centroid()
                } else {
                    (0.0, [0.0; 2])
                };
                // A triangle inside one square is always kept, however small.
                if pa > min_piece || (nu == 1 && nv == 1) {
                    let (pa, pc) = if nu == 1 && nv == 1 {
                        (area, [(len + cu) / 3.0, cv / 3.0])
                    } else {
                        (pa, pc)
                    };
                    self.slots.push(self.cells.len() as u32);
                    self.cells.push(CoverageCell {
                        center: add(p0, add(scale(u, pc[0]), scale(v, pc[1]))),
                        area_m2: pa,
                        element,
                        triangle,
                    });
                } else {
                    self.slots.push(NONE);
                }
            }
        }
        self.tris.push(tg);
    }

    /// Elements the grid was built for.
    pub fn element_count(&self) -> usize {
        self.element_cells.len()
    }

    /// Clears every covered flag (the grid reused for another scan).
    pub fn reset(&self) {
        for c in &self.covered {
            c.store(false, Relaxed);
        }
    }

    /// Cell side used, metres.
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }
    /// Marking radius, metres.
    pub fn radius_m(&self) -> f64 {
        self.radius_m
    }
    /// Every cell, grouped by element in model order.
    pub fn cells(&self) -> &[CoverageCell] {
        &self.cells
    }
    /// The cells of element `e` (indices into [`CoverageGrid::cells`]).
    pub fn element_cells(&self, e: usize) -> Range<usize> {
        self.element_cells[e].clone()
    }
    /// True when cell `i` has been marked.
    pub fn is_covered(&self, i: usize) -> bool {
        self.covered[i].load(Relaxed)
    }
    /// The covered flag of every cell.
    pub fn covered(&self) -> Vec<bool> {
        self.covered.iter().map(|c| c.load(Relaxed)).collect()
    }
    /// Covered area of element `e`, m².
    pub fn covered_area(&self, e: usize) -> f64 {
        self.element_cells(e)
            .filter(|&i| self.is_covered(i))
            .map(|i| self.cells[i].area_m2)
            .sum()
    }
    /// Sum of the cell areas of element `e` (its design area), m².
    pub fn element_area(&self, e: usize) -> f64 {
        self.element_cells(e).map(|i| self.cells[i].area_m2).sum()
    }

    fn tri(&self, element: u32, triangle: u32) -> Option<&TriGrid> {
        let base = *self.tri_base.get(element as usize)?;
        let end = self
            .tri_base
            .get(element as usize + 1)
            .copied()
            .unwrap_or(self.tris.len());
        let i = base + triangle as usize;
        (i < end).then(|| &self.tris[i])
    }

    /// The cell the surface point `surface` of triangle `triangle` of element `element` lies
    /// in (the nearest existing neighbour when it falls on a sliver of the grid that has no
    /// cell); `None` for a degenerate triangle or indices out of range.
    pub fn home_cell(&self, element: u32, triangle: u32, surface: V3) -> Option<u32> {
        let tg = self.tri(element, triangle)?;
        if tg.nu == 0 {
            return None;
        }
        let w = sub(surface, tg.origin);
        let fu = ((dot(w, tg.u) - tg.umin) / self.cell_m).floor();
        let fv = (dot(w, tg.v) / self.cell_m).floor();
        let i = fu.clamp(0.0, (tg.nu - 1) as f64) as i64;
        let j = fv.clamp(0.0, (tg.nv - 1) as f64) as i64;
        let slot = |i: i64, j: i64| -> u32 {
            if i < 0 || j < 0 || i >= tg.nu as i64 || j >= tg.nv as i64 {
                NONE
            } else {
                self.slots[tg.slots + (j as usize) * tg.nu as usize + i as usize]
            }
        };
        let s = slot(i, j);
        if s != NONE {
            return Some(s);
        }
        let mut best: Option<(f64, u32)> = None;
        for dj in -1..=1 {
            for di in -1..=1 {
                let s = slot(i + di, j + dj);
                if s != NONE {
                    let d = norm(sub(self.cells[s as usize].center, surface));
                    if best.is_none_or(|(bd, _)| d < bd) {
                        best = Some((d, s));
                    }
                }
            }
        }
        best.map(|(_, s)| s)
    }

    /// Marks the cells a point covers: its home cell and the cells of the same element within
    /// the radius of `surface` that face the same way. Thread-safe.
    pub fn mark(&self, element: u32, triangle: u32, surface: V3) {
        let home = self.home_cell(element, triangle, surface);
        self.mark_with_home(element, triangle, surface, home);
    }

    /// [`CoverageGrid::mark`] with the home cell already known.
    pub(crate) fn mark_with_home(
        &self,
        element: u32,
        triangle: u32,
        surface: V3,
        home: Option<u32>,
    ) {
        let Some(tg) = self.tri(element, triangle) else {
            return;
        };
        if let Some(h) = home {
            self.set(h as usize);
        }
        let r = self.radius_m;
        if r <= 0.0 {
            return;
        }
        let n = tg.normal;
        let lo = voxel(sub(surface, [r; 3]), self.voxel_m);
        let hi = voxel(add(surface, [r; 3]), self.voxel_m);
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    let Some(&(s, e)) = self.voxels.get(&[x, y, z]) else {
                        continue;
                    };
                    for &ci in &self.by_voxel[s as usize..e as usize] {
                        let c = &self.cells[ci as usize];
                        if c.element != element {
                            continue;
                        }
                        let d = sub(c.center, surface);
                        if dot(d, d) > r * r {
                            continue;
                        }
                        let cn = self
                            .tri(c.element, c.triangle)
                            .map_or([0.0; 3], |t| t.normal);
                        if dot(cn, n) >= NORMAL_MIN_DOT {
                            self.set(ci as usize);
                        }
                    }
                }
            }
        }
    }

    /// Marks coverage for surface points grouped by home cell: the points of cell `k` are
    /// `surfaces[offsets[k]..offsets[k + 1]]`. The same cells as [`CoverageGrid::mark`] on
    /// every point, but one neighbourhood query per cell instead of per point.
    pub(crate) fn mark_grouped(&self, offsets: &[usize], surfaces: &[V3]) {
        let r = self.radius_m;
        (0..self.cells.len()).into_par_iter().for_each(|k| {
            let pts = &surfaces[offsets[k]..offsets[k + 1]];
            if pts.is_empty() {
                return;
            }
            self.set(k);
            if r <= 0.0 {
                return;
            }
            let home = &self.cells[k];
            let Some(n) = self.tri(home.element, home.triangle).map(|t| t.normal) else {
                return;
            };
            let reach = pts
                .iter()
                .map(|p| norm(sub(*p, home.center)))
                .fold(0.0, f64::max)
                + r;
            let lo = voxel(sub(home.center, [reach; 3]), self.voxel_m);
            let hi = voxel(add(home.center, [reach; 3]), self.voxel_m);
            for x in lo[0]..=hi[0] {
                for y in lo[1]..=hi[1] {
                    for z in lo[2]..=hi[2] {
                        let Some(&(s, e)) = self.voxels.get(&[x, y, z]) else {
                            continue;
                        };
                        for &ci in &self.by_voxel[s as usize..e as usize] {
                            if self.covered[ci as usize].load(Relaxed) {
                                continue;
                            }
                            let c = &self.cells[ci as usize];
                            if c.element != home.element {
                                continue;
                            }
                            let d = sub(c.center, home.center);
                            if dot(d, d) > reach * reach {
                                continue;
                            }
                            let cn = self
                                .tri(c.element, c.triangle)
                                .map_or([0.0; 3], |t| t.normal);
                            if dot(cn, n) < NORMAL_MIN_DOT {
                                continue;
                            }
                            let hit = pts.iter().any(|p| {
                                let d = sub(c.center, *p);
                                dot(d, d) <= r * r
                            });
                            if hit {
                                self.set(ci as usize);
                            }
                        }
                    }
                }
            }
        });
    }

    #[inline]
    fn set(&self, i: usize) {
        let c = &self.covered[i];
        if !c.load(Relaxed) {
            c.store(true, Relaxed);
        }
    }
}
