//! Defects: checking them against the design, the as-built geometry (tilt, missing), the
//! return displacement of surface defects and the exact ground truth (see the module doc of
//! [`crate::sim`]).

use super::{Defect, DefectTruth, SimError, DEFECT_SLAB_M};
use crate::geom::{add, cross, dot, norm, normalize, scale, sub, TriMesh, V3};
use crate::model::Model;

/// Faces whose normal is within this cosine of the defect's face normal carry the defect.
const SAME_FACE_COS: f64 = 0.5;
/// Line-of-sight slack of the coverage test, metres.
pub(crate) const SIGHT_SLACK_M: f64 = 0.01;

/// A depression or bulge as the scanner applies it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SurfaceDefect {
    /// Element index in the design (and the as-built scene).
    pub element: u32,
    /// Centre on the design surface.
    pub c: V3,
    /// Outward face normal at `c`.
    pub n_c: V3,
    /// Disk radius, metres.
    pub r: f64,
    /// Signed displacement along the hit normal: `−depth` or `+height`.
    pub offset: f64,
}

impl SurfaceDefect {
    /// True when a return at `q` on this element with face normal `n` is inside the defect.
    #[inline]
    pub fn contains(&self, q: V3, n: V3) -> bool {
        if dot(n, self.n_c) <= SAME_FACE_COS {
            return false;
        }
        let w = sub(q, self.c);
        let d = dot(w, n);
        d.abs() < DEFECT_SLAB_M && norm(sub(w, scale(n, d))) <= self.r
    }
}

/// A rotation about an axis through a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rotation {
    pub pivot: V3,
    pub axis: V3,
    pub cos: f64,
    pub sin: f64,
}

impl Rotation {
    /// Rodrigues: `v cos θ + (a × v) sin θ + a (a·v)(1 − cos θ)` about the pivot.
    pub fn apply(&self, p: V3) -> V3 {
        let v = sub(p, self.pivot);
        let a = self.axis;
        let r = add(
            add(scale(v, self.cos), scale(cross(a, v), self.sin)),
            scale(a, dot(a, v) * (1.0 - self.cos)),
        );
        add(self.pivot, r)
    }
}

/// What the as-built scene changes per design element.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Change {
    Tilt(Rotation),
    Missing,
}

/// Defects checked against the design.
#[derive(Debug, Clone, Default)]
pub(crate) struct Resolved {
    /// Depressions and bulges, in defect order.
    pub surface: Vec<SurfaceDefect>,
    /// Per design element: its geometry change, if any.
    pub change: Vec<Option<Change>>,
    /// Per design element: how far its as-built surface may lie from the design, metres
    /// (0 unless tilted; widens the line-of-sight test of the coverage).
    pub moved_m: Vec<f64>,
    /// One truth per defect.
    pub truth: Vec<DefectTruth>,
}

/// Checks the defects against `design` and computes their ground truth.
pub(crate) fn resolve(design: &Model, defects: &[Defect]) -> Result<Resolved, SimError> {
    let n = design.elements.len();
    let mut out = Resolved {
        surface: Vec::new(),
        change: vec![None; n],
        moved_m: vec![0.0; n],
        truth: Vec::with_capacity(defects.len()),
    };
    // Geometry changes first, so a surface defect on a changed element is refused whatever
    // the order of the list.
    let mut changed_by: Vec<Option<usize>> = vec![None; n];
    for (index, d) in defects.iter().enumerate() {
        let fail = |message: String| SimError::Defect {
            index,
            element: d.element().to_string(),
            message,
        };
        let (ei, e) = design.by_global_id(d.element()).ok_or_else(|| {
            fail(format!(
                "no element with this GlobalId in the design ({})",
                design.source
            ))
        })?;
        if matches!(d, Defect::Tilt { .. } | Defect::Missing { .. }) {
            if let Some(j) = changed_by[ei] {
                return Err(fail(format!(
                    "element is already tilted or missing by defect {j}"
                )));
            }
            changed_by[ei] = Some(index);
        }
        if e.mesh.triangles.is_empty() {
            return Err(fail("element has no surface (empty mesh)".into()));
        }
    }
    for (index, d) in defects.iter().enumerate() {
        let fail = |message: String| SimError::Defect {
            index,
            element: d.element().to_string(),
            message,
        };
        let (ei, e) = design
            .by_global_id(d.element())
            .expect("checked in the first pass");
        let truth = match d {
            Defect::Depression {
                center,
                area_m2,
                depth_m,
                ..
            }
            | Defect::Bulge {
                center,
                area_m2,
                height_m: depth_m,
                ..
            } => {
                let bulge = matches!(d, Defect::Bulge { .. });
                let what = if bulge { "height_m" } else { "depth_m" };
                if !(depth_m.is_finite() && *depth_m > 0.0) {
                    return Err(fail(format!("{what} {depth_m} is not > 0")));
                }
                if !(area_m2.is_finite() && *area_m2 > 0.0) {
                    return Err(fail(format!("area_m2 {area_m2} is not > 0")));
                }
                if !center.iter().all(|v| v.is_finite()) {
                    return Err(fail(format!("center {center:?} is not finite")));
                }
                if let Some(j) = changed_by[ei] {
                    return Err(fail(format!(
                        "a surface defect cannot go on an element tilted or missing (defect {j})"
                    )));
                }
                let (c, n_c) = nearest_on_mesh(&e.mesh, *center);
                let sd = SurfaceDefect {
                    element: ei as u32,
                    c,
                    n_c,
                    r: (area_m2 / std::f64::consts::PI).sqrt(),
                    offset: if bulge { *depth_m } else { -depth_m },
                };
                let area = defect_area(&e.mesh, &sd);
                let t = DefectTruth {
                    element: e.global_id.clone(),
                    kind: if bulge { "bulge" } else { "depression" },
                    centroid: c,
                    magnitude_m: sd.offset,
                    area_m2: area,
                    direction: scale(n_c, sd.offset.signum()),
                };
                out.surface.push(sd);
                t
            }
            Defect::Tilt {
                angle_deg, axis, ..
            } => {
                if !angle_deg.is_finite() {
                    return Err(fail(format!("angle_deg {angle_deg} is not finite")));
                }
                let h_axis = [axis[0], axis[1], 0.0];
                if !(norm(h_axis).is_finite() && norm(h_axis) > 1e-9) {
                    return Err(fail(format!(
                        "axis {axis:?} has no horizontal component (a tilt axis must be horizontal)"
                    )));
                }
                let a = normalize(h_axis);
                let b = e.bbox();
                let ctr = b.center();
                let pivot = [ctr[0], ctr[1], b.min[2]];
                let top = [ctr[0], ctr[1], b.max[2]];
                let theta = angle_deg.to_radians();
                let rot = Rotation {
                    pivot,
                    axis: a,
                    cos: theta.cos(),
                    sin: theta.sin(),
                };
                // Farthest vertex from the axis bounds how far any surface point moves.
                let rho = e
                    .mesh
                    .vertices
                    .iter()
                    .map(|&p| {
                        let v = sub(p, pivot);
                        norm(sub(v, scale(a, dot(v, a))))
                    })
                    .fold(0.0, f64::max);
                out.moved_m[ei] = 2.0 * rho * (theta.abs() / 2.0).sin();
                out.change[ei] = Some(Change::Tilt(rot));
                DefectTruth {
                    element: e.global_id.clone(),
                    kind: "tilt",
                    centroid: rot.apply(top),
                    magnitude_m: (b.max[2] - b.min[2]) * theta.sin(),
                    area_m2: e.area(),
                    direction: cross(a, [0.0, 0.0, 1.0]),
                }
            }
            Defect::Missing { .. } => {
                out.change[ei] = Some(Change::Missing);
                DefectTruth {
                    element: e.global_id.clone(),
                    kind: "missing",
                    centroid: e.bbox().center(),
                    magnitude_m: 0.0,
                    area_m2: e.area(),
                    direction: [0.0; 3],
                }
            }
        };
        out.truth.push(truth);
    }
    Ok(out)
}

/// The design with tilts applied and missing elements emptied.
pub(crate) fn apply_geometry(design: &Model, r: &Resolved) -> Model {
    let mut m = design.clone();
    for (e, ch) in m.elements.iter_mut().zip(&r.change) {
        match ch {
            Some(Change::Tilt(rot)) => e.mesh.transform(|p| rot.apply(p)),
            Some(Change::Missing) => e.mesh = TriMesh::default(),
            None => {}
        }
    }
    m
}

/// The point of `mesh` nearest `p` and the outward normal of its triangle.
pub(crate) fn nearest_on_mesh(mesh: &TriMesh, p: V3) -> (V3, V3) {
    let mut best = (f64::INFINITY, p, [0.0; 3]);
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        let q = closest_on_triangle(p, a, b, c);
        let d = norm(sub(q, p));
        if d < best.0 {
            best = (d, q, mesh.normal(t));
        }
    }
    (best.1, best.2)
}

/// Closest point of triangle `abc` to `p` (the distance module's Ericson region test).
pub(crate) fn closest_on_triangle(p: V3, a: V3, b: V3, c: V3) -> V3 {
    crate::distance::tri::closest_point(p, a, b, c).0
}

/// Exact area of the part of `mesh` that [`SurfaceDefect::contains`] accepts.
pub(crate) fn defect_area(mesh: &TriMesh, d: &SurfaceDefect) -> f64 {
    let mut total = 0.0;
    for t in 0..mesh.triangles.len() {
        let n = mesh.normal(t);
        if dot(n, d.n_c) <= SAME_FACE_COS {
            continue;
        }
        let [a, b, c] = mesh.triangle(t);
        let off = dot(sub(a, d.c), n);
        if off.abs() >= DEFECT_SLAB_M {
            continue;
        }
        // In-plane frame centred on the projection of the defect centre.
        let o = add(d.c, scale(n, off));
        let u = normalize(sub(b, a));
        let v = cross(n, u);
        let to2 = |p: V3| {
            let w = sub(p, o);
            [dot(w, u), dot(w, v)]
        };
        total += disk_polygon_area(&[to2(a), to2(b), to2(c)], d.r).abs();
    }
    total
}

/// Signed area of the intersection of a simple polygon with the disk of radius `r` at the
/// origin (sum over edges of disk ∩ triangle(origin, p, q)).
pub(crate) fn disk_polygon_area(poly: &[[f64; 2]], r: f64) -> f64 {
    (0..poly.len())
        .map(|i| disk_wedge_area(poly[i], poly[(i + 1) % poly.len()], r))
        .sum()
}

/// Signed area of disk(0, r) ∩ triangle(0, p, q).
fn disk_wedge_area(p: [f64; 2], q: [f64; 2], r: f64) -> f64 {
    let d = [q[0] - p[0], q[1] - p[1]];
    let aa = d[0] * d[0] + d[1] * d[1];
    let mut cuts = vec![0.0];
    if aa > 0.0 {
        let bb = p[0] * d[0] + p[1] * d[1];
        let cc = p[0] * p[0] + p[1] * p[1] - r * r;
        let disc = bb * bb - aa * cc;
        if disc > 0.0 {
            let s = disc.sqrt();
            for t in [(-bb - s) / aa, (-bb + s) / aa] {
                if t > 0.0 && t < 1.0 {
                    cuts.push(t);
                }
            }
        }
    }
    cuts.push(1.0);
    let at = |t: f64| [p[0] + d[0] * t, p[1] + d[1] * t];
    let mut area = 0.0;
    for w in cuts.windows(2) {
        let (s0, s1) = (at(w[0]), at(w[1]));
        let m = at(0.5 * (w[0] + w[1]));
        let cr = s0[0] * s1[1] - s0[1] * s1[0];
        if m[0] * m[0] + m[1] * m[1] <= r * r {
            area += 0.5 * cr;
        } else {
            let dt = s0[0] * s1[0] + s0[1] * s1[1];
            area += 0.5 * r * r * cr.atan2(dt);
        }
    }
    area
}
