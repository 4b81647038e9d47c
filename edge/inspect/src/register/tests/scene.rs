//! An analytic design surface for the ICP tests: a union of rectangles, with the exact closest
//! point.

use super::Rng;
use crate::geom::{add, cross, dot, norm, normalize, scale, sub, SurfaceQuery, V3};

/// The rectangle `origin + a·u + b·v`, `a ∈ [0, |u|]`, `b ∈ [0, |v|]`, `u ⟂ v`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Rect {
    pub origin: V3,
    pub u: V3,
    pub v: V3,
}

impl Rect {
    fn normal(&self) -> V3 {
        normalize(cross(self.u, self.v))
    }
    fn closest(&self, p: V3) -> V3 {
        let d = sub(p, self.origin);
        let (lu, lv) = (norm(self.u), norm(self.v));
        let a = (dot(d, self.u) / lu).clamp(0.0, lu);
        let b = (dot(d, self.v) / lv).clamp(0.0, lv);
        add(
            self.origin,
            add(scale(self.u, a / lu), scale(self.v, b / lv)),
        )
    }
    fn area(&self) -> f64 {
        norm(self.u) * norm(self.v)
    }
    /// A uniform random point on the rectangle.
    fn sample(&self, rng: &mut Rng) -> V3 {
        add(
            self.origin,
            add(scale(self.u, rng.unit()), scale(self.v, rng.unit())),
        )
    }
}

/// A union of rectangles.
#[derive(Debug, Clone)]
pub(super) struct Scene(pub Vec<Rect>);

impl SurfaceQuery for Scene {
    fn closest(&self, p: V3, max_dist: f64) -> Option<(V3, V3)> {
        let mut best: Option<(f64, V3, V3)> = None;
        for r in &self.0 {
            let c = r.closest(p);
            let d = norm(sub(p, c));
            if d <= max_dist && best.is_none_or(|(bd, ..)| d < bd) {
                best = Some((d, c, r.normal()));
            }
        }
        best.map(|(_, c, n)| (c, n))
    }
}

impl Scene {
    /// Inside of a box room `[x0, x1] × [y0, y1] × [z0, z1]`: floor, ceiling, four walls.
    pub(super) fn box_room(min: V3, max: V3) -> Scene {
        let [dx, dy, dz] = sub(max, min);
        let (ex, ey, ez) = ([dx, 0.0, 0.0], [0.0, dy, 0.0], [0.0, 0.0, dz]);
        let o = min;
        Scene(vec![
            Rect {
                origin: o,
                u: ex,
                v: ey,
            },
            Rect {
                origin: add(o, ez),
                u: ex,
                v: ey,
            },
            Rect {
                origin: o,
                u: ex,
                v: ez,
            },
            Rect {
                origin: add(o, ey),
                u: ex,
                v: ez,
            },
            Rect {
                origin: o,
                u: ey,
                v: ez,
            },
            Rect {
                origin: add(o, ex),
                u: ey,
                v: ez,
            },
        ])
    }
    /// A room corner: two walls `x = 0`, `y = 0` (`side` long, `height` high) on a floor.
    pub(super) fn corner(side: f64, height: f64) -> Scene {
        Scene(vec![
            Rect {
                origin: [0.0; 3],
                u: [side, 0.0, 0.0],
                v: [0.0, side, 0.0],
            },
            Rect {
                origin: [0.0; 3],
                u: [0.0, side, 0.0],
                v: [0.0, 0.0, height],
            },
            Rect {
                origin: [0.0; 3],
                u: [side, 0.0, 0.0],
                v: [0.0, 0.0, height],
            },
        ])
    }
    /// `n` points spread over the surfaces in proportion to their area.
    pub(super) fn sample(&self, n: usize, rng: &mut Rng) -> Vec<V3> {
        let total: f64 = self.0.iter().map(Rect::area).sum();
        let mut out = Vec::with_capacity(n);
        for r in &self.0 {
            let k = (n as f64 * r.area() / total).round() as usize;
            out.extend((0..k).map(|_| r.sample(rng)));
        }
        out
    }
}
