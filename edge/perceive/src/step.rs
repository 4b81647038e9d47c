//! The perception step of `eds inspect scan`: the registered scan → one depth map per view
//! and one height map of the scanned floor → the detector → detections located in the
//! design frame. Implements [`eds_inspect::pipeline::Perception`]; the pipeline attributes the
//! located detections to design elements and deviation clusters.
//!
//! Views: the ones configured (a pose each, given directly or looked up by capture time in a
//! [`PoseBuffer`]), else six level views (yaw 0°, 60°, …, 300°) from every scanner station.
//! The height map covers the points attributed to floor slabs below the stations (in
//! baseline mode without a model: the whole scan), up to [`FLOOR_BAND_M`] above the lowest.

use crate::camera::{Intrinsics, Pose};
use crate::depth::{project_to_depth_map, DepthMap};
use crate::height::{project_to_height_map, HeightMap};
use crate::infer::{Detection, InferenceBackend, MapInput, MapKind};
use crate::png_io::{depth_png, height_png};
use crate::pose_buffer::{PoseBuffer, PoseLookup};
use crate::unproject::{box_pixels, unproject, Unprojection};
use eds_inspect::geom::V3;
use eds_inspect::pipeline::{Perception, PerceptionInput, PerceptionOutput};
use eds_inspect::report::Detected;
use glam::DVec3;
use serde_json::{json, Value};

/// Blocks of this many pixels define where a depth map "sees the scan" for its fill.
const FILL_CELL_PX: u32 = 4;
/// Below this fill the built-in model is outside what it was trained on (models/MODEL_CARD.md,
/// "Limits": depth maps of about one point per pixel) and the view is reported `sparse_view`.
const MIN_FILL: f64 = 0.5;

/// Where a view's pose comes from.
#[derive(Debug, Clone)]
pub enum ViewSpec {
    /// A pose given in the configuration (camera-to-world, design frame).
    Given(Pose),
    /// The pose at this capture time (seconds), looked up in the step's pose buffer.
    At(f64),
}

/// The perception step's settings.
pub struct Step {
    /// Camera intrinsics (`[camera]`).
    pub intrinsics: Intrinsics,
    /// Views; empty = six level views from every station.
    pub views: Vec<ViewSpec>,
    /// Time-stamped sensor poses for [`ViewSpec::At`].
    pub poses: Option<PoseBuffer>,
    /// Height map cell side, metres.
    pub height_cell_m: f64,
    /// The confidence the backend was built with (it drops what falls below; reported in
    /// the `perception` block).
    pub min_confidence: f64,
    /// Write `depth_map_<view>.png` and `height_map.png` into the output directory.
    pub write_maps: bool,
    /// The detector.
    pub backend: Box<dyn InferenceBackend>,
}

impl std::fmt::Debug for Step {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Step")
            .field("intrinsics", &self.intrinsics)
            .field("views", &self.views)
            .field("backend", &self.backend.name())
            .finish()
    }
}

/// Yaw step of the default views from a station, degrees (six views around; the seed's
/// camera sees about 63° across).
pub const STATION_VIEW_YAW_STEP_DEG: f64 = 60.0;

/// Six level views around `station`, camera looking horizontally (world Z up).
pub fn station_views(station: V3) -> Vec<Pose> {
    let eye = DVec3::from_array(station);
    (0..6)
        .map(|k| {
            let yaw = (k as f64 * STATION_VIEW_YAW_STEP_DEG).to_radians();
            let dir = DVec3::new(yaw.cos(), yaw.sin(), 0.0);
            Pose::look_at(eye, eye + dir, DVec3::Z).expect("a level direction is never vertical")
        })
        .collect()
}

/// A view resolved to a pose, with how the pose was found.
struct View {
    pose: Option<Pose>,
    lookup: Value,
}

impl Step {
    fn resolve_views(&self, stations: &[V3]) -> Vec<View> {
        if self.views.is_empty() {
            return stations
                .iter()
                .flat_map(|s| station_views(*s))
                .map(|pose| View {
                    pose: Some(pose),
                    lookup: json!({"kind": "station"}),
                })
                .collect();
        }
        self.views
            .iter()
            .map(|v| match v {
                ViewSpec::Given(pose) => View {
                    pose: Some(*pose),
                    lookup: json!({"kind": "given"}),
                },
                ViewSpec::At(t) => {
                    let found = match &self.poses {
                        Some(buffer) => buffer.lookup(*t),
                        None => PoseLookup::Empty,
                    };
                    let pose = found.pose().copied();
                    let mut lookup = serde_json::to_value(&found).unwrap_or(Value::Null);
                    if let Value::Object(o) = &mut lookup {
                        o.insert("time_s".into(), json!(t));
                    }
                    View { pose, lookup }
                }
            })
            .collect()
    }
}

/// The points of the floor: attributed to a slab below every station, else (no model, or no
/// slab point) all; of those the lowest [`FLOOR_BAND_M`].
fn floor_points(input: &PerceptionInput<'_>) -> Vec<[f64; 3]> {
    let top = input
        .stations
        .iter()
        .map(|s| s[2])
        .fold(f64::INFINITY, f64::min);
    let slab: Vec<[f64; 3]> = input
        .results
        .iter()
        .filter(|r| {
            r.element.is_some_and(|e| {
                input
                    .model
                    .elements
                    .get(e as usize)
                    .is_some_and(|el| el.class == "IfcSlab")
            }) && r.point[2] < top
        })
        .map(|r| r.point)
        .collect();
    let band = |pts: &[[f64; 3]]| -> Vec<[f64; 3]> {
        let low = pts.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        pts.iter()
            .filter(|p| p[2] <= low + FLOOR_BAND_M)
            .copied()
            .collect()
    };
    if slab.is_empty() {
        band(input.points)
    } else {
        band(&slab)
    }
}

/// The height map keeps the points up to this far above the lowest floor point: the floor and
/// what lies on it, not the walls (the built-in model was trained on such maps).
pub const FLOOR_BAND_M: f64 = 0.3;

/// A height-map box back to the world: the centre of the box in X/Y, the median of the valid
/// cells' Z (max-Z channel for a raised class, min-Z otherwise).
fn unproject_height(det: &Detection, map: &HeightMap) -> (Option<V3>, Value) {
    let raised = det.class.as_deref() == Some("rebar_exposure");
    let channel = if raised { &map.max_z } else { &map.min_z };
    let Some((x0, x1, y0, y1)) = box_pixels(det, map.width, map.height) else {
        return (
            None,
            json!({"kind": "invalid", "reason": "the box is not finite or has no extent"}),
        );
    };
    let w = map.width as usize;
    let zs_in = (y0..y1).flat_map(|j| (x0..x1).map(move |i| j as usize * w + i as usize));
    let mut zs: Vec<f64> = zs_in
        .map(|k| channel[k])
        .filter(|z| z.is_finite())
        .map(f64::from)
        .collect();
    let cells = u64::from(x1 - x0) * u64::from(y1 - y0);
    if zs.is_empty() {
        return (None, json!({"kind": "unlocated", "cells": cells}));
    }
    zs.sort_by(f64::total_cmp);
    let z = zs[zs.len() / 2] + map.base_z;
    let cx = map.origin_x + (det.x + det.w / 2.0) * map.cell_m;
    let cy = map.origin_y - (det.y + det.h / 2.0) * map.cell_m;
    (
        Some([cx, cy, z]),
        json!({"kind": "located", "cells": cells, "valid_cells": zs.len(),
               "channel": if raised { "max_z" } else { "min_z" }}),
    )
}

fn detected(
    det: &Detection,
    view: Option<usize>,
    position: Option<V3>,
    location: Value,
    pose: Value,
) -> Detected {
    Detected {
        class: det.class.clone(),
        confidence: det.confidence,
        map: match det.map {
            MapKind::Depth => "depth".into(),
            MapKind::Height => "height".into(),
        },
        view,
        pixel_box: [det.x, det.y, det.w, det.h],
        position,
        location,
        element: None,
        element_distance_mm: None,
        cluster: None,
        pose,
    }
}

fn pose_json(p: &Pose) -> Value {
    let q = p.rotation;
    json!({"position": p.translation.to_array(), "rotation_xyzw": [q.x, q.y, q.z, q.w]})
}

impl Perception for Step {
    fn perceive(&self, input: &PerceptionInput<'_>) -> Result<PerceptionOutput, String> {
        let mut out = PerceptionOutput::default();
        let views = self.resolve_views(input.stations);
        if views.is_empty() {
            out.warnings.push((
                "no_views",
                "perception: no camera view (no [camera] view configured and no scanner \
                 station in the scan or the configuration): no depth map was projected; \
                 only the height map was searched"
                    .into(),
            ));
        }
        let floor = floor_points(input);
        let cell = self.height_cell_m;
        let height = match project_to_height_map(&floor, cell, None, None) {
            Ok((map, _)) => map,
            Err(e) => {
                out.warnings
                    .push(("height_map_skipped", format!("perception: height map: {e}")));
                empty_height(cell)
            }
        };
        let mut view_summaries = Vec::new();
        let mut height_done = false;
        for (n, view) in views.iter().enumerate() {
            let Some(pose) = view.pose else {
                out.warnings.push((
                    "view_without_pose",
                    format!(
                        "perception: view {n} has no pose ({}): not projected",
                        view.lookup
                    ),
                ));
                view_summaries
                    .push(json!({"view": n, "pose_lookup": view.lookup, "projected": false}));
                continue;
            };
            let (depth, stats) = project_to_depth_map(input.points, &self.intrinsics, &pose);
            let fill = depth.fill_in_footprint(FILL_CELL_PX);
            if self.backend.name() == "builtin" && depth.valid_count() > 0 && fill < MIN_FILL {
                out.warnings.push((
                    "sparse_view",
                    format!(
                        "perception: view {n}: only {:.0} % of the pixels where the scan is seen \
                         hold a point (the built-in model was trained on maps of about one \
                         point per pixel, ≥ {:.0} %): its detections on this view are \
                         unreliable and defects are likely missed; scan denser or move the \
                         view closer",
                        100.0 * fill,
                        100.0 * MIN_FILL
                    ),
                ));
            }
            // The height map's defects are the scan's, not a view's: looked for once.
            let found = self
                .backend
                .detect(&MapInput {
                    depth: &depth,
                    height: &height,
                    detect_height: !height_done,
                })
                .map_err(|e| format!("{} backend, view {n}: {e}", self.backend.name()))?;
            height_done = true;
            let name = format!("depth_map_{n}.png");
            if self.write_maps {
                let (png, _) = depth_png(&depth).map_err(|e| format!("view {n}: {e}"))?;
                out.files.push((name.clone(), png));
            }
            view_summaries.push(json!({
                "view": n,
                "pose": pose_json(&pose),
                "pose_lookup": view.lookup,
                "projection": serde_json::to_value(stats).unwrap_or(Value::Null),
                "valid_pixels": depth.valid_count(),
                "fill": (fill * 1000.0).round() / 1000.0,
                "depth_map": if self.write_maps { Value::from(name) } else { Value::Null },
            }));
            for det in found {
                let d = match det.map {
                    MapKind::Depth => {
                        let u = unproject(&det, &depth, &self.intrinsics, &pose);
                        let position = match &u {
                            Unprojection::Located { world, .. } => Some(*world),
                            Unprojection::Unlocated { .. } | Unprojection::Invalid { .. } => None,
                        };
                        let location = serde_json::to_value(&u).unwrap_or(Value::Null);
                        detected(&det, Some(n), position, location, view.lookup.clone())
                    }
                    MapKind::Height => {
                        let (position, location) = unproject_height(&det, &height);
                        detected(&det, None, position, location, json!({"kind": "top_down"}))
                    }
                };
                out.detections.push(d);
            }
        }
        // No view had a pose: the floor's height map is still searched (with an empty depth
        // map, which the contract needs), so floor defects are not lost with the views.
        if !height_done && !floor.is_empty() {
            let blank = DepthMap::empty(self.intrinsics.width, self.intrinsics.height);
            let found = self
                .backend
                .detect(&MapInput {
                    depth: &blank,
                    height: &height,
                    detect_height: true,
                })
                .map_err(|e| format!("{} backend, height map: {e}", self.backend.name()))?;
            for det in found.iter().filter(|d| d.map == MapKind::Height) {
                let (position, location) = unproject_height(det, &height);
                out.detections.push(detected(
                    det,
                    None,
                    position,
                    location,
                    json!({"kind": "top_down"}),
                ));
            }
        }
        if self.write_maps && !floor.is_empty() {
            let (png, _) = height_png(&height).map_err(|e| format!("height map: {e}"))?;
            out.files.push(("height_map.png".into(), png));
        }
        let located = out
            .detections
            .iter()
            .filter(|d| d.position.is_some())
            .count();
        out.summary = json!({
            "backend": self.backend.name(),
            "intrinsics": self.intrinsics,
            "views": view_summaries,
            "height_map": {
                "cell_mm": cell * 1000.0,
                "width": height.width,
                "height": height.height,
                "origin": [height.origin_x, height.origin_y],
                "base_z": height.base_z,
                "floor_points": floor.len(),
                "file": if self.write_maps && !floor.is_empty() { Value::from("height_map.png") } else { Value::Null },
            },
            "detections": out.detections.len(),
            "located": located,
            "min_confidence": self.min_confidence,
        });
        Ok(out)
    }
}

/// A one-cell height map with no data (no floor point): the HTTP contract still needs an
/// image.
fn empty_height(cell: f64) -> HeightMap {
    HeightMap {
        origin_x: 0.0,
        origin_y: 0.0,
        cell_m: cell,
        width: 1,
        height: 1,
        base_z: 0.0,
        max_z: vec![f32::NAN],
        min_z: vec![f32::NAN],
    }
}
