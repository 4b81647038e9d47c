//! Exact point-to-mesh distance over the whole design model through a BVH, signed by the
//! face normal (positive = outside the solid, a protrusion; negative = inside, a
//! depression), and ray casts for visibility.

use crate::geom::{RayCast, RayHit, SurfaceQuery, V3};
use crate::model::Model;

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

/// BVH over every triangle of a model.
#[derive(Debug)]
pub struct DesignIndex {}

impl DesignIndex {
    /// Builds the index (copies the triangles; the model is not borrowed afterwards).
    pub fn build(model: &Model) -> Self {
        let _ = model;
        todo!("bvh build")
    }
    /// Number of triangles indexed.
    pub fn triangle_count(&self) -> usize {
        todo!()
    }
    /// The closest surface point within `max_dist` metres of `p`.
    pub fn closest(&self, p: V3, max_dist: f64) -> Option<Closest> {
        let _ = (p, max_dist);
        todo!()
    }
    /// [`DesignIndex::closest`] for many points, in parallel (rayon), same order.
    pub fn closest_many(&self, points: &[V3], max_dist: f64) -> Vec<Option<Closest>> {
        let _ = (points, max_dist);
        todo!()
    }
}

impl RayCast for DesignIndex {
    fn cast(&self, origin: V3, dir: V3, t_max: f64) -> Option<RayHit> {
        let _ = (origin, dir, t_max);
        todo!()
    }
}

impl SurfaceQuery for DesignIndex {
    fn closest(&self, p: V3, max_dist: f64) -> Option<(V3, V3)> {
        DesignIndex::closest(self, p, max_dist).map(|c| (c.point, c.normal))
    }
}
