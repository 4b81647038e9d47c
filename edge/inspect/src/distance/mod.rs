//! Exact point-to-mesh distance over the whole design model through a BVH, signed by the
//! face normal (positive = outside the solid, a protrusion; negative = inside, a
//! depression), and ray casts for visibility.
//!
//! * Build: binned SAH ([`bvh`]), `f32` node boxes rounded outward, triangles copied in leaf
//!   order; degenerate (zero-area) triangles are left out, they hold no surface.
//! * Closest point: Ericson's region test per triangle ([`tri::closest_point`]), nearest-child
//!   first traversal pruned by the best distance so far (`max_dist` is the first bound).
//! * Sign: `dot(p - q, n)` where `n` is the face normal when `q` is inside a face and the
//!   angle-weighted pseudo-normal ([`normals`]) when `q` is on an edge or a vertex, which
//!   makes the sign right at edges and corners of closed meshes (Bærentzen & Aanæs 2005).
//! * Attribution: the element owning the closest triangle; when two elements are within
//!   [`TIE_M`] of the same distance, the one whose face normal points toward the query
//!   point wins (the point is on that element's outside).

pub mod bvh;
pub mod morton;
pub mod normals;
pub mod tri;

#[cfg(test)]
mod tests;

use std::fmt;

use crate::geom::{dot, norm, sub, RayCast, RayHit, SurfaceQuery, V3};
use crate::model::Model;
use bvh::{Node, STACK};
use normals::TriNormals;
use tri::Feature;

/// Distances within this many metres of each other are a tie between elements.
pub const TIE_M: f64 = 1e-9;

/// The closest design surface point to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closest {
    /// Index into [`Model::elements`].
    pub element: u32,
    /// Triangle index within that element's mesh.
    pub triangle: u32,
    /// The closest point on the surface.
    pub point: V3,
    /// Signed distance, metres: `+` outside (protrusion), `-` inside (depression).
    pub signed_m: f64,
    /// Unit outward normal used for the sign (pseudo-normal at edges and vertices).
    pub normal: V3,
}

/// Why a model cannot be indexed.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DistanceError {
    /// A triangle refers to a vertex the mesh does not have.
    VertexIndex {
        /// Index of the element in the model.
        element: usize,
        /// Its GlobalId.
        global_id: String,
        /// Triangle index within the element's mesh.
        triangle: usize,
        /// The offending vertex index.
        vertex: u32,
        /// How many vertices the mesh has.
        vertex_count: usize,
    },
    /// A vertex used by a triangle has a NaN or infinite coordinate.
    NonFinite {
        /// Index of the element in the model.
        element: usize,
        /// Its GlobalId.
        global_id: String,
        /// The vertex index within the element's mesh.
        vertex: u32,
    },
}

impl DistanceError {
    /// Stable code for logs and reports.
    pub fn code(&self) -> &'static str {
        match self {
            DistanceError::VertexIndex { .. } => "distance.vertex_index",
            DistanceError::NonFinite { .. } => "distance.non_finite",
        }
    }
}

impl fmt::Display for DistanceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DistanceError::VertexIndex {
                element,
                global_id,
                triangle,
                vertex,
                vertex_count,
            } => write!(
                f,
                "element {element} ({global_id}): triangle {triangle} uses vertex {vertex}, \
                 but the mesh has {vertex_count} vertices"
            ),
            DistanceError::NonFinite {
                element,
                global_id,
                vertex,
            } => write!(
                f,
                "element {element} ({global_id}): vertex {vertex} has a non-finite coordinate"
            ),
        }
    }
}

impl std::error::Error for DistanceError {}

/// Where a leaf-order triangle came from.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Origin {
    element: u32,
    triangle: u32,
}

/// BVH over every triangle of a model.
#[derive(Debug)]
pub struct DesignIndex {
    nodes: Vec<Node>,
    /// Triangle corners in leaf order.
    tris: Vec<[V3; 3]>,
    /// Normals for signing, leaf order.
    normals: Vec<TriNormals>,
    /// Element and triangle index, leaf order.
    origin: Vec<Origin>,
}

/// Best candidate during a closest-point search.
#[derive(Clone, Copy)]
struct Cand {
    d: f64,
    slot: u32,
    point: V3,
    feature: Feature,
}

impl DesignIndex {
    /// Builds the index (copies the triangles; the model is not borrowed afterwards).
    ///
    /// # Panics
    /// When a mesh is malformed (see [`DesignIndex::try_build`] for the checked form).
    pub fn build(model: &Model) -> Self {
        Self::try_build(model).unwrap_or_else(|e| panic!("DesignIndex::build: {e}"))
    }

    /// Builds the index, or says which element, triangle and vertex are malformed.
    pub fn try_build(model: &Model) -> Result<Self, DistanceError> {
        let mut tris = Vec::with_capacity(model.triangle_count());
        let mut normals = Vec::with_capacity(tris.capacity());
        let mut origin = Vec::with_capacity(tris.capacity());
        for (ei, e) in model.elements.iter().enumerate() {
            let m = &e.mesh;
            for (t, tri) in m.triangles.iter().enumerate() {
                for &v in tri {
                    let Some(p) = m.vertices.get(v as usize) else {
                        return Err(DistanceError::VertexIndex {
                            element: ei,
                            global_id: e.global_id.clone(),
                            triangle: t,
                            vertex: v,
                            vertex_count: m.vertices.len(),
                        });
                    };
                    if !p.iter().all(|x| x.is_finite()) {
                        return Err(DistanceError::NonFinite {
                            element: ei,
                            global_id: e.global_id.clone(),
                            vertex: v,
                        });
                    }
                }
            }
            for (t, n) in normals::tri_normals(m).into_iter().enumerate() {
                if norm(n.face) == 0.0 {
                    continue; // zero area: no surface of its own
                }
                tris.push(m.triangle(t));
                normals.push(n);
                origin.push(Origin {
                    element: ei as u32,
                    triangle: t as u32,
                });
            }
        }
        let (nodes, order) = bvh::build(&tris);
        let tris = order.iter().map(|&i| tris[i as usize]).collect();
        let normals = order.iter().map(|&i| normals[i as usize]).collect();
        let origin = order.iter().map(|&i| origin[i as usize]).collect();
        Ok(DesignIndex {
            nodes,
            tris,
            normals,
            origin,
        })
    }

    /// Number of triangles indexed (zero-area triangles are not).
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// The closest surface point within `max_dist` metres of `p`.
    pub fn closest(&self, p: V3, max_dist: f64) -> Option<Closest> {
        if self.nodes.is_empty()
            || !p.iter().all(|x| x.is_finite())
            || max_dist.is_nan()
            || max_dist < 0.0
        {
            return None;
        }
        let mut best: Option<Cand> = None;
        // Boxes farther than `bound` cannot hold a better (or tied) triangle.
        let mut bound = max_dist;
        let mut bound_sq = bound * bound;
        let mut stack = [0u32; STACK];
        let mut sp = 0usize;
        let mut cur = 0usize;
        if self.nodes[0].dist_sq(p) > bound_sq {
            return None;
        }
        loop {
            let n = &self.nodes[cur];
            if n.count > 0 {
                let first = n.first as usize;
                for s in first..first + n.count as usize {
                    let [a, b, c] = self.tris[s];
                    let (q, feature) = tri::closest_point(p, a, b, c);
                    let dv = sub(p, q);
                    let d_sq = dot(dv, dv);
                    if d_sq > bound_sq {
                        continue;
                    }
                    let cand = Cand {
                        d: d_sq.sqrt(),
                        slot: s as u32,
                        point: q,
                        feature,
                    };
                    if cand.d > max_dist {
                        continue;
                    }
                    if self.better(p, &cand, best.as_ref()) {
                        best = Some(cand);
                        bound = (cand.d + TIE_M).min(max_dist);
                        bound_sq = bound * bound;
                    }
                }
            } else {
                let l = cur + 1;
                let r = n.first as usize;
                let dl = self.nodes[l].dist_sq(p);
                let dr = self.nodes[r].dist_sq(p);
                let (near, dn, far, df) = if dl <= dr {
                    (l, dl, r, dr)
                } else {
                    (r, dr, l, dl)
                };
                if dn <= bound_sq {
                    if df <= bound_sq {
                        stack[sp] = far as u32;
                        sp += 1;
                    }
                    cur = near;
                    continue;
                }
            }
            // pop the next node still within the bound
            loop {
                if sp == 0 {
                    return best.map(|c| self.finish(p, c));
                }
                sp -= 1;
                let c = stack[sp] as usize;
                if self.nodes[c].dist_sq(p) <= bound_sq {
                    cur = c;
                    break;
                }
            }
        }
    }

    /// True when `cand` should replace `best`.
    #[inline]
    fn better(&self, p: V3, cand: &Cand, best: Option<&Cand>) -> bool {
        let Some(b) = best else { return true };
        if cand.d < b.d - TIE_M {
            return true;
        }
        if cand.d > b.d + TIE_M {
            return false;
        }
        let (ec, eb) = (
            self.origin[cand.slot as usize].element,
            self.origin[b.slot as usize].element,
        );
        if ec == eb {
            return cand.d < b.d;
        }
        // A tie between two elements: prefer the face that faces the point.
        let fc = dot(sub(p, cand.point), self.normals[cand.slot as usize].face);
        let fb = dot(sub(p, b.point), self.normals[b.slot as usize].face);
        fc > fb || (fc == fb && (cand.d < b.d || (cand.d == b.d && ec < eb)))
    }

    fn finish(&self, p: V3, c: Cand) -> Closest {
        let s = c.slot as usize;
        let nn = &self.normals[s];
        let normal = match c.feature {
            Feature::Face => nn.face,
            Feature::Vertex(i) => nn.vertex[i as usize],
            Feature::Edge(i) => nn.edge[i as usize],
        };
        let side = dot(sub(p, c.point), normal);
        let signed_m = if side < 0.0 { -c.d } else { c.d };
        let o = self.origin[s];
        Closest {
            element: o.element,
            triangle: o.triangle,
            point: c.point,
            signed_m,
            normal,
        }
    }

    /// [`DesignIndex::closest`] for many points, in parallel (rayon), same order.
    pub fn closest_many(&self, points: &[V3], max_dist: f64) -> Vec<Option<Closest>> {
        morton::map_in_morton_order(points, |p| self.closest(p, max_dist))
    }
}

impl RayCast for DesignIndex {
    fn cast(&self, origin: V3, dir: V3, t_max: f64) -> Option<RayHit> {
        if self.nodes.is_empty() || t_max.is_nan() || t_max <= 0.0 {
            return None;
        }
        let inv = dir.map(|d| 1.0 / d);
        let mut best_t = t_max;
        let mut best: Option<usize> = None;
        let mut stack = [0u32; STACK];
        let mut sp = 0usize;
        let mut cur = 0usize;
        self.nodes[0].ray_enter(origin, inv, best_t)?;
        loop {
            let n = &self.nodes[cur];
            if n.count > 0 {
                let first = n.first as usize;
                for s in first..first + n.count as usize {
                    let [a, b, c] = self.tris[s];
                    if let Some(t) = tri::ray_triangle(origin, dir, a, b, c) {
                        if t > 0.0 && t <= best_t {
                            best_t = t;
                            best = Some(s);
                        }
                    }
                }
            } else {
                let l = cur + 1;
                let r = n.first as usize;
                let tl = self.nodes[l].ray_enter(origin, inv, best_t);
                let tr = self.nodes[r].ray_enter(origin, inv, best_t);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (l, r) } else { (r, l) };
                        stack[sp] = far as u32;
                        sp += 1;
                        cur = near;
                        continue;
                    }
                    (Some(_), None) => {
                        cur = l;
                        continue;
                    }
                    (None, Some(_)) => {
                        cur = r;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            loop {
                if sp == 0 {
                    return best.map(|s| RayHit {
                        t: best_t,
                        element: self.origin[s].element,
                        triangle: self.origin[s].triangle,
                        normal: self.normals[s].face,
                    });
                }
                sp -= 1;
                let c = stack[sp] as usize;
                if self.nodes[c].ray_enter(origin, inv, best_t).is_some() {
                    cur = c;
                    break;
                }
            }
        }
    }
}

impl SurfaceQuery for DesignIndex {
    fn closest(&self, p: V3, max_dist: f64) -> Option<(V3, V3)> {
        DesignIndex::closest(self, p, max_dist).map(|c| (c.point, c.normal))
    }
}
