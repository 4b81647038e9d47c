//! Small vector maths on `[f64; 3]`, boxes and triangle meshes, and the two query traits the
//! modules share: [`RayCast`] (the simulator, visibility) and [`SurfaceQuery`] (ICP).

pub use crate::scan::Aabb;

/// A point or vector, metres.
pub type V3 = [f64; 3];

/// `a + b`.
#[inline]
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// `a - b`.
#[inline]
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// `a * s`.
#[inline]
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// Dot product.
#[inline]
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// Cross product.
#[inline]
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
/// Euclidean length.
#[inline]
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
/// `a / |a|`, or `a` itself when it has zero length.
#[inline]
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

impl Aabb {
    /// The empty box (min = +inf, max = -inf); [`Aabb::grow`] makes it real.
    pub fn empty() -> Self {
        Aabb {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
        }
    }
    /// Grows the box to hold `p`.
    pub fn grow(&mut self, p: V3) {
        for (i, v) in p.into_iter().enumerate() {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
        }
    }
    /// The smallest box holding both.
    pub fn union(&self, o: &Aabb) -> Aabb {
        let mut b = *self;
        b.grow(o.min);
        b.grow(o.max);
        b
    }
    /// True when the box holds nothing.
    pub fn is_empty(&self) -> bool {
        self.min[0] > self.max[0]
    }
    /// Centre of the box.
    pub fn center(&self) -> V3 {
        scale(add(self.min, self.max), 0.5)
    }
}

/// An indexed triangle mesh in the world frame, metres. Triangles are wound
/// counter-clockwise seen from outside the solid, so `(b - a) × (c - a)` points outward.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<V3>,
    /// Vertex indices, three per triangle.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// The corners of triangle `t`.
    #[inline]
    pub fn triangle(&self, t: usize) -> [V3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }
    /// Unit outward normal of triangle `t` (zero for a degenerate triangle).
    pub fn normal(&self, t: usize) -> V3 {
        let [a, b, c] = self.triangle(t);
        normalize(cross(sub(b, a), sub(c, a)))
    }
    /// Area of triangle `t`, m².
    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] = self.triangle(t);
        0.5 * norm(cross(sub(b, a), sub(c, a)))
    }
    /// Total surface area, m².
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| self.triangle_area(t))
            .sum()
    }
    /// Bounding box of the vertices that triangles use.
    pub fn bbox(&self) -> Aabb {
        let mut b = Aabb::empty();
        for tri in &self.triangles {
            for &i in tri {
                b.grow(self.vertices[i as usize]);
            }
        }
        b
    }
    /// Applies `f` to every vertex.
    pub fn transform(&mut self, f: impl Fn(V3) -> V3) {
        for v in &mut self.vertices {
            *v = f(*v);
        }
    }
}

/// The first surface a ray meets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance along the (unit) direction, metres.
    pub t: f64,
    /// Index of the element in [`crate::model::Model::elements`].
    pub element: u32,
    /// Index of the triangle within that element's mesh.
    pub triangle: u32,
    /// Unit outward normal of the triangle hit.
    pub normal: V3,
}

/// Casts rays against a surface. `dir` is a unit vector; hits with `t` in `(0, t_max]` count.
pub trait RayCast: Sync {
    /// The nearest hit, if any.
    fn cast(&self, origin: V3, dir: V3, t_max: f64) -> Option<RayHit>;
}

/// Nearest point on a surface (ICP correspondences).
pub trait SurfaceQuery: Sync {
    /// The closest surface point within `max_dist` of `p` and the unit normal there.
    fn closest(&self, p: V3, max_dist: f64) -> Option<(V3, V3)>;
}
