//! World → pixel views and triangle rasterisation into per-pixel label maps.

use crate::geom::{TriMesh, V3};

/// A pixel rectangle: corner and size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rect {
    /// Left, pixels.
    pub x: i64,
    /// Top, pixels.
    pub y: i64,
    /// Width, pixels.
    pub w: i64,
    /// Height, pixels.
    pub h: i64,
}

impl Rect {
    /// True when the pixel lies inside.
    #[inline]
    pub fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x && y >= self.y && x < self.x + self.w && y < self.y + self.h
    }
}

/// Orthographic map of a world rectangle (`a` right, `b` up) onto a pixel rectangle, one scale
/// for both axes (no distortion), centred.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct View {
    /// Pixels per metre.
    pub px_per_m: f64,
    a0: f64,
    b1: f64,
    x0: f64,
    y0: f64,
}

impl View {
    /// Fits `[a0, a1] × [b0, b1]` (metres) into `r`. Empty or degenerate extents are widened
    /// to at least one metre around their centre.
    pub fn fit(a0: f64, a1: f64, b0: f64, b1: f64, r: Rect) -> View {
        let widen = |lo: f64, hi: f64| {
            if !(lo.is_finite() && hi.is_finite()) || hi < lo {
                (-0.5, 0.5)
            } else if hi - lo < 1e-6 {
                let c = 0.5 * (lo + hi);
                (c - 0.5, c + 0.5)
            } else {
                (lo, hi)
            }
        };
        let (a0, a1) = widen(a0, a1);
        let (b0, b1) = widen(b0, b1);
        let (w, h) = (r.w.max(1) as f64, r.h.max(1) as f64);
        let px_per_m = (w / (a1 - a0)).min(h / (b1 - b0));
        let x0 = r.x as f64 + 0.5 * (w - (a1 - a0) * px_per_m);
        let y0 = r.y as f64 + 0.5 * (h - (b1 - b0) * px_per_m);
        View {
            px_per_m,
            a0,
            b1,
            x0,
            y0,
        }
    }

    /// Continuous pixel coordinates of world (`a`, `b`).
    #[inline]
    pub fn to_px(self, a: f64, b: f64) -> (f64, f64) {
        (
            self.x0 + (a - self.a0) * self.px_per_m,
            self.y0 + (self.b1 - b) * self.px_per_m,
        )
    }

    /// The pixel holding world (`a`, `b`).
    #[inline]
    pub fn pixel(self, a: f64, b: f64) -> (i64, i64) {
        let (x, y) = self.to_px(a, b);
        (x.floor() as i64, y.floor() as i64)
    }
}

/// How a 3-D point maps to the 2-D drawing plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Projection {
    /// Top-down: `a = x`, `b = y`.
    Plan,
    /// Elevation: `a = p · u` (horizontal unit axis), `b = z`.
    Elevation {
        /// Horizontal unit axis.
        u: V3,
    },
}

impl Projection {
    /// The 2-D coordinates of `p`.
    #[inline]
    pub fn project(&self, p: V3) -> (f64, f64) {
        match self {
            Projection::Plan => (p[0], p[1]),
            Projection::Elevation { u } => (p[0] * u[0] + p[1] * u[1] + p[2] * u[2], p[2]),
        }
    }
}

/// Calls `f` for every pixel of `clip` whose centre lies in the triangle `t` (pixel
/// coordinates). Triangles thinner than half a pixel are drawn as their edges instead, so an
/// edge-on face still shows.
pub(crate) fn fill_triangle(t: [(f64, f64); 3], clip: Rect, f: &mut impl FnMut(i64, i64)) {
    let [p0, p1, p2] = t;
    if !t.iter().all(|p| p.0.is_finite() && p.1.is_finite()) {
        return;
    }
    let area2 = (p1.0 - p0.0) * (p2.1 - p0.1) - (p2.0 - p0.0) * (p1.1 - p0.1);
    let longest = [(p0, p1), (p1, p2), (p2, p0)]
        .iter()
        .map(|(a, b)| ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt())
        .fold(0.0, f64::max);
    if area2.abs() < 0.5 * longest.max(1.0) {
        for (a, b) in [(p0, p1), (p1, p2), (p2, p0)] {
            line_pixels(a, b, clip, f);
        }
        return;
    }
    let xmin = (p0.0.min(p1.0).min(p2.0).floor() as i64).max(clip.x);
    let xmax = (p0.0.max(p1.0).max(p2.0).ceil() as i64).min(clip.x + clip.w - 1);
    let ymin = (p0.1.min(p1.1).min(p2.1).floor() as i64).max(clip.y);
    let ymax = (p0.1.max(p1.1).max(p2.1).ceil() as i64).min(clip.y + clip.h - 1);
    let s = area2.signum();
    let edge = |a: (f64, f64), b: (f64, f64), x: f64, y: f64| {
        s * ((b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0))
    };
    for y in ymin..=ymax {
        let yc = y as f64 + 0.5;
        for x in xmin..=xmax {
            let xc = x as f64 + 0.5;
            if edge(p0, p1, xc, yc) >= 0.0
                && edge(p1, p2, xc, yc) >= 0.0
                && edge(p2, p0, xc, yc) >= 0.0
            {
                f(x, y);
            }
        }
    }
}

/// Calls `f` for the pixels of the segment `a`–`b` inside `clip`.
pub(crate) fn line_pixels(a: (f64, f64), b: (f64, f64), clip: Rect, f: &mut impl FnMut(i64, i64)) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as i64).clamp(1, 1 << 15);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let x = (a.0 + (b.0 - a.0) * t).floor() as i64;
        let y = (a.1 + (b.1 - a.1) * t).floor() as i64;
        if clip.contains(x, y) {
            f(x, y);
        }
    }
}

/// No label.
pub(crate) const NONE: u32 = u32::MAX;

/// Per-pixel labels over a rectangle of the canvas.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LabelMap {
    /// The canvas rectangle covered.
    pub rect: Rect,
    /// `rect.w * rect.h` labels, row-major; [`NONE`] where nothing was drawn.
    pub labels: Vec<u32>,
}

impl LabelMap {
    /// An unlabelled map over `rect`.
    pub fn new(rect: Rect) -> LabelMap {
        let n = (rect.w.max(0) * rect.h.max(0)) as usize;
        LabelMap {
            rect,
            labels: vec![NONE; n],
        }
    }

    /// The label at canvas pixel (`x`, `y`) ([`NONE`] outside).
    #[inline]
    pub fn get(&self, x: i64, y: i64) -> u32 {
        if self.rect.contains(x, y) {
            self.labels[((y - self.rect.y) * self.rect.w + (x - self.rect.x)) as usize]
        } else {
            NONE
        }
    }

    /// Writes `label` on every pixel the mesh covers under `proj` and `view`.
    pub fn paint_mesh(&mut self, mesh: &TriMesh, proj: Projection, view: &View, label: u32) {
        let rect = self.rect;
        let labels = &mut self.labels;
        let mut put = |x: i64, y: i64| {
            labels[((y - rect.y) * rect.w + (x - rect.x)) as usize] = label;
        };
        for t in 0..mesh.triangles.len() {
            let tri = mesh.triangle(t).map(|p| {
                let (a, b) = proj.project(p);
                view.to_px(a, b)
            });
            fill_triangle(tri, rect, &mut put);
        }
    }

    /// True when (`x`, `y`) is labelled and a 4-neighbour has another label (or lies outside).
    pub fn is_border(&self, x: i64, y: i64) -> bool {
        let l = self.get(x, y);
        l != NONE
            && [(1, 0), (-1, 0), (0, 1), (0, -1)]
                .iter()
                .any(|(dx, dy)| self.get(x + dx, y + dy) != l)
    }
}

/// The unit normal direction of the element's largest faces: the principal axis of the
/// area-weighted normal scatter `Σ aᵢ nᵢ nᵢᵀ` (sign-free). `None` for a mesh without area.
pub(crate) fn dominant_normal(mesh: &TriMesh) -> Option<V3> {
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for t in 0..mesh.triangles.len() {
        let n = mesh.normal(t);
        let a = mesh.triangle_area(t);
        if !(a.is_finite() && a > 0.0) {
            continue;
        }
        let v = nalgebra::Vector3::new(n[0], n[1], n[2]);
        m += v * v.transpose() * a;
    }
    if m.trace() <= 0.0 || !m.trace().is_finite() {
        return None;
    }
    let eig = m.symmetric_eigen();
    let (mut best, mut best_val) = (0, f64::NEG_INFINITY);
    for (i, v) in eig.eigenvalues.iter().enumerate() {
        if *v > best_val {
            best = i;
            best_val = *v;
        }
    }
    let c = eig.eigenvectors.column(best);
    Some([c[0], c[1], c[2]])
}

/// The drawing projection for an element's elevation tile: top-down for a mostly horizontal
/// element (slab, roof), else the vertical plane of its largest faces with `u` horizontal
/// along the element (pointing towards +x, or +y when the element runs along y).
pub(crate) fn element_projection(mesh: &TriMesh) -> Projection {
    match dominant_normal(mesh) {
        None => Projection::Plan,
        Some(n) if n[2].abs() > std::f64::consts::FRAC_1_SQRT_2 => Projection::Plan,
        Some(n) => {
            let h = (n[0] * n[0] + n[1] * n[1]).sqrt();
            let mut u = [-n[1] / h, n[0] / h, 0.0];
            if u[0] < -1e-9 || (u[0].abs() <= 1e-9 && u[1] < 0.0) {
                u = [-u[0], -u[1], 0.0];
            }
            Projection::Elevation { u }
        }
    }
}
