//! Bounding volume hierarchy over triangles: binned SAH build into a flat node array.
//! Boxes are stored as `f32`, rounded outward, so every stored box holds its true `f64` box
//! and pruning stays exact; the triangle tests run in `f64`.

use crate::geom::V3;

/// Leaves hold at most this many triangles, unless the SAH finds a leaf of up to
/// `2 × MAX_LEAF` cheaper than a split.
pub const MAX_LEAF: usize = 4;
const BINS: usize = 16;
/// Beyond this depth the build splits at the object median, which bounds the tree depth.
const SAH_MAX_DEPTH: usize = 64;
/// Traversal stack size: the depth is at most `SAH_MAX_DEPTH + log2(n)`.
pub const STACK: usize = SAH_MAX_DEPTH + 40;

/// One node. Interior: `count == 0`, children at `self + 1` and `first`. Leaf: triangles
/// `first .. first + count` of the ordered triangle array.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Node {
    /// Lower corner (rounded down).
    pub min: [f32; 3],
    /// Upper corner (rounded up).
    pub max: [f32; 3],
    /// Right child (interior) or first triangle (leaf).
    pub first: u32,
    /// Triangle count; 0 for an interior node.
    pub count: u32,
}

impl Node {
    /// Squared distance from `p` to the box (0 inside).
    #[inline(always)]
    pub fn dist_sq(&self, p: V3) -> f64 {
        let e = |i: usize| {
            (self.min[i] as f64 - p[i])
                .max(p[i] - self.max[i] as f64)
                .max(0.0)
        };
        let (x, y, z) = (e(0), e(1), e(2));
        x * x + y * y + z * z
    }
    /// Entry parameter of the ray `o + t·d` (with `inv = 1/d`) into the box, if it enters
    /// before `t_max`.
    #[inline(always)]
    pub fn ray_enter(&self, o: V3, inv: V3, t_max: f64) -> Option<f64> {
        let mut t0 = 0.0f64;
        let mut t1 = t_max;
        for (i, (&oi, &ii)) in o.iter().zip(&inv).enumerate() {
            let a = (self.min[i] as f64 - oi) * ii;
            let b = (self.max[i] as f64 - oi) * ii;
            let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
            // NaN (0 · inf) leaves the bound unchanged: the ray lies in the slab's plane.
            if lo > t0 {
                t0 = lo;
            }
            if hi < t1 {
                t1 = hi;
            }
        }
        (t0 <= t1).then_some(t0)
    }
}

#[derive(Clone, Copy)]
struct Bounds {
    min: V3,
    max: V3,
}

impl Bounds {
    const EMPTY: Bounds = Bounds {
        min: [f64::INFINITY; 3],
        max: [f64::NEG_INFINITY; 3],
    };
    fn grow(&mut self, o: &Bounds) {
        for i in 0..3 {
            self.min[i] = self.min[i].min(o.min[i]);
            self.max[i] = self.max[i].max(o.max[i]);
        }
    }
    fn grow_p(&mut self, p: V3) {
        self.grow(&Bounds { min: p, max: p });
    }
    fn half_area(&self) -> f64 {
        let d = [0, 1, 2].map(|i| (self.max[i] - self.min[i]).max(0.0));
        d[0] * d[1] + d[1] * d[2] + d[2] * d[0]
    }
}

/// Rounds `x` down (`up == false`) or up to an `f32` that bounds it.
fn to_f32(x: f64, up: bool) -> f32 {
    let f = x as f32;
    if up && (f as f64) < x {
        next_up(f)
    } else if !up && (f as f64) > x {
        -next_up(-f)
    } else {
        f
    }
}

/// The next `f32` above a finite `f` (`f32::next_up` needs a newer Rust than our MSRV).
fn next_up(f: f32) -> f32 {
    if f.is_infinite() {
        f
    } else if f == 0.0 {
        f32::from_bits(1)
    } else if f > 0.0 {
        f32::from_bits(f.to_bits() + 1)
    } else {
        f32::from_bits(f.to_bits() - 1)
    }
}

/// Builds the tree over the triangles `tris`; returns the nodes and the triangle order
/// (indices into `tris`) the leaves refer to.
pub fn build(tris: &[[V3; 3]]) -> (Vec<Node>, Vec<u32>) {
    let boxes: Vec<Bounds> = tris
        .iter()
        .map(|t| {
            let mut b = Bounds::EMPTY;
            t.iter().for_each(|&p| b.grow_p(p));
            b
        })
        .collect();
    let cents: Vec<V3> = boxes
        .iter()
        .map(|b| [0, 1, 2].map(|i| 0.5 * (b.min[i] + b.max[i])))
        .collect();
    let mut order: Vec<u32> = (0..tris.len() as u32).collect();
    let mut nodes = Vec::with_capacity(2 * tris.len().max(1));
    if !tris.is_empty() {
        let mut b = Builder {
            boxes: &boxes,
            cents: &cents,
            nodes: &mut nodes,
        };
        b.node(&mut order, 0, 0);
    }
    (nodes, order)
}

struct Builder<'a> {
    boxes: &'a [Bounds],
    cents: &'a [V3],
    nodes: &'a mut Vec<Node>,
}

impl Builder<'_> {
    /// Builds the subtree over `ids` (which start at `offset` in the final order).
    fn node(&mut self, ids: &mut [u32], offset: usize, depth: usize) {
        let mut bb = Bounds::EMPTY;
        let mut cb = Bounds::EMPTY;
        for &i in ids.iter() {
            bb.grow(&self.boxes[i as usize]);
            cb.grow_p(self.cents[i as usize]);
        }
        let me = self.nodes.len();
        self.nodes.push(Node {
            min: bb.min.map(|x| to_f32(x, false)),
            max: bb.max.map(|x| to_f32(x, true)),
            first: offset as u32,
            count: ids.len() as u32,
        });
        if ids.len() <= MAX_LEAF {
            return;
        }
        let split = if depth < SAH_MAX_DEPTH {
            self.sah_split(ids, &bb, &cb)
        } else {
            None
        };
        let mid = match split {
            Some(SahChoice::Leaf) => return,
            Some(SahChoice::Split(axis, pos)) => {
                partition(ids, |i| self.cents[i as usize][axis] < pos)
            }
            None => 0,
        };
        let mid = if mid == 0 || mid == ids.len() {
            // Object median along the widest centroid axis.
            let axis = widest(&cb);
            let m = ids.len() / 2;
            ids.select_nth_unstable_by(m, |&a, &b| {
                self.cents[a as usize][axis].total_cmp(&self.cents[b as usize][axis])
            });
            m
        } else {
            mid
        };
        let (l, r) = ids.split_at_mut(mid);
        self.node(l, offset, depth + 1);
        let right = self.nodes.len();
        self.node(r, offset + mid, depth + 1);
        self.nodes[me].count = 0;
        self.nodes[me].first = right as u32;
    }

    fn sah_split(&self, ids: &[u32], bb: &Bounds, cb: &Bounds) -> Option<SahChoice> {
        let mut best: Option<(f64, usize, f64)> = None;
        for axis in 0..3 {
            let lo = cb.min[axis];
            let ext = cb.max[axis] - lo;
            if ext <= 0.0 {
                continue;
            }
            let k = BINS as f64 / ext;
            let mut cnt = [0usize; BINS];
            let mut bnd = [Bounds::EMPTY; BINS];
            for &i in ids {
                let b = (((self.cents[i as usize][axis] - lo) * k) as usize).min(BINS - 1);
                cnt[b] += 1;
                bnd[b].grow(&self.boxes[i as usize]);
            }
            let mut right_cost = [0.0; BINS];
            let mut acc = Bounds::EMPTY;
            let mut n = 0;
            for b in (1..BINS).rev() {
                acc.grow(&bnd[b]);
                n += cnt[b];
                right_cost[b] = acc.half_area() * n as f64;
            }
            let mut acc = Bounds::EMPTY;
            let mut n = 0;
            for b in 0..BINS - 1 {
                acc.grow(&bnd[b]);
                n += cnt[b];
                if n == 0 || n == ids.len() {
                    continue;
                }
                let cost = acc.half_area() * n as f64 + right_cost[b + 1];
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, lo + (b + 1) as f64 / k));
                }
            }
        }
        let (cost, axis, pos) = best?;
        // Traversal costs about one triangle test per node visit.
        let split_cost = 1.0 + cost / bb.half_area().max(f64::MIN_POSITIVE);
        if ids.len() <= 2 * MAX_LEAF && split_cost >= ids.len() as f64 {
            return Some(SahChoice::Leaf);
        }
        Some(SahChoice::Split(axis, pos))
    }
}

enum SahChoice {
    Leaf,
    Split(usize, f64),
}

fn widest(b: &Bounds) -> usize {
    let d = [0, 1, 2].map(|i| b.max[i] - b.min[i]);
    if d[0] >= d[1] && d[0] >= d[2] {
        0
    } else if d[1] >= d[2] {
        1
    } else {
        2
    }
}

/// Moves the ids satisfying `left` to the front; returns how many there are.
fn partition(ids: &mut [u32], left: impl Fn(u32) -> bool) -> usize {
    let mut m = 0;
    for j in 0..ids.len() {
        if left(ids[j]) {
            ids.swap(m, j);
            m += 1;
        }
    }
    m
}
