//! Scanner stations on a plan grid, keeping only positions in free space inside the building.

use crate::geom::{dot, norm, sub, Aabb, RayCast, V3};
use crate::model::Model;
use rayon::prelude::*;

/// A station must be at least this far from every surface along the six axis rays, metres.
pub const STATION_CLEARANCE_M: f64 = 0.3;

/// Stations on a grid of pitch `spacing_m` over the plan bounding box of the elements of
/// `storey` (all elements when `None`), at `height_above_floor_m` above the floor level.
///
/// The grid has `round(width / spacing)` (at least 1) cells per plan axis, a station at each
/// cell centre. Floor level is the top of the storey's lowest slab (the `IfcSlab*` element
/// whose bounding box starts lowest), or the bottom of the elements' bounding box when there
/// is no slab. A candidate is kept when [`is_free_station`] accepts it. Order: rows of
/// increasing y, each of increasing x. Empty when no element matches or `spacing_m` is not
/// positive.
pub fn stations_on_grid(
    design: &Model,
    scene: &dyn RayCast,
    spacing_m: f64,
    height_above_floor_m: f64,
    storey: Option<&str>,
) -> Vec<V3> {
    let elements: Vec<_> = design
        .elements
        .iter()
        .filter(|e| storey.is_none_or(|s| e.storey.as_deref() == Some(s)))
        .filter(|e| !e.mesh.triangles.is_empty())
        .collect();
    if elements.is_empty() || !(spacing_m.is_finite() && spacing_m > 0.0) {
        return Vec::new();
    }
    let bbox = elements
        .iter()
        .fold(Aabb::empty(), |b, e| b.union(&e.bbox()));
    let floor = elements
        .iter()
        .filter(|e| e.class.to_ascii_lowercase().starts_with("ifcslab"))
        .map(|e| e.bbox())
        .min_by(|a, b| a.min[2].total_cmp(&b.min[2]))
        .map_or(bbox.min[2], |b| b.max[2]);
    let z = floor + height_above_floor_m;
    let cells = |lo: f64, hi: f64| {
        let n = ((hi - lo) / spacing_m).round().max(1.0) as usize;
        let step = (hi - lo) / n as f64;
        (0..n)
            .map(|i| lo + (i as f64 + 0.5) * step)
            .collect::<Vec<_>>()
    };
    let xs = cells(bbox.min[0], bbox.max[0]);
    let ys = cells(bbox.min[1], bbox.max[1]);
    let reach = norm(sub(design.bbox().max, design.bbox().min)) + 1.0;
    let candidates: Vec<V3> = ys
        .iter()
        .flat_map(|&y| xs.iter().map(move |&x| [x, y, z]))
        .collect();
    candidates
        .into_par_iter()
        .filter(|&p| is_free_station(scene, p, reach))
        .collect()
}

/// True when `p` is in free space under a roof: along each of the six axis directions
/// (`±x ±y ±z`, rays up to `reach_m`) the first hit, if any, is at least
/// [`STATION_CLEARANCE_M`] away and is a front face (`dir · normal ≤ 0`; a back face first
/// means `p` is inside a solid), and there are hits straight up and straight down.
pub fn is_free_station(scene: &dyn RayCast, p: V3, reach_m: f64) -> bool {
    const AXES: [V3; 6] = [
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    AXES.iter().all(|&dir| match scene.cast(p, dir, reach_m) {
        Some(h) => h.t >= STATION_CLEARANCE_M && dot(dir, h.normal) <= 0.0,
        None => dir[2] == 0.0,
    })
}
