//! ifc-lite meshes → [`TriMesh`]: local-frame `f32` positions plus the `f64` mesh origin are
//! added in `f64`, vertices closer than [`WELD_TOL_M`] are welded (the kernel's `f32` output
//! puts one corner at positions a few ulps apart on different faces), degenerate triangles
//! are dropped, and each closed shell is checked to wind outward (positive signed volume) and
//! flipped if it does not, unless it sits inside another shell (a cavity winds inward).

use crate::geom::{cross, dot, norm, sub, Aabb, TriMesh, V3};
use std::collections::HashMap;

/// Vertices closer than this are one vertex, metres (10 µm: far above `f32` noise on
/// building-sized elements, far below any modelled feature or the 0.5 mm accuracy target).
pub const WELD_TOL_M: f64 = 1e-5;

/// Merges vertices within [`WELD_TOL_M`] of one already seen (the first one's position is kept).
#[derive(Default)]
struct Welder {
    vertices: Vec<V3>,
    cells: HashMap<[i64; 3], Vec<u32>>,
}

impl Welder {
    fn cell(v: V3) -> [i64; 3] {
        v.map(|c| (c / WELD_TOL_M).floor() as i64)
    }

    fn add(&mut self, v: V3) -> u32 {
        let c = Self::cell(v);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                        continue;
                    };
                    for &id in ids {
                        if norm(sub(self.vertices[id as usize], v)) <= WELD_TOL_M {
                            return id;
                        }
                    }
                }
            }
        }
        let id = self.vertices.len() as u32;
        self.vertices.push(v);
        self.cells.entry(c).or_default().push(id);
        id
    }
}

/// What converting one element's mesh found.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Converted {
    /// The welded world-frame mesh, metres.
    pub mesh: TriMesh,
    /// Triangles dropped because they had zero area.
    pub degenerate_dropped: usize,
    /// Every edge is shared by a triangle running it the other way (watertight, consistently wound).
    pub closed: bool,
    /// Closed shells whose winding was reversed to point outward.
    pub shells_flipped: usize,
}

/// Folds, welds, cleans and orients `parts` (the element's frame parts) into one mesh.
pub(crate) fn convert(parts: &[ifc_lite_geometry::Mesh]) -> Result<Converted, String> {
    let mut weld = Welder::default();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    for (k, part) in parts.iter().enumerate() {
        if part.positions.len() % 3 != 0 {
            return Err(format!(
                "mesh part {k}: {} position values is not a multiple of 3",
                part.positions.len()
            ));
        }
        let o = part.origin;
        let mut remap = Vec::with_capacity(part.positions.len() / 3);
        for p in part.positions.chunks_exact(3) {
            let v = [p[0] as f64 + o[0], p[1] as f64 + o[1], p[2] as f64 + o[2]];
            if !v.iter().all(|c| c.is_finite()) {
                return Err(format!("mesh part {k}: non-finite vertex {v:?}"));
            }
            remap.push(weld.add(v));
        }
        if part.indices.len() % 3 != 0 {
            return Err(format!(
                "mesh part {k}: {} indices is not a multiple of 3",
                part.indices.len()
            ));
        }
        for t in part.indices.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (slot, &i) in tri.iter_mut().zip(t) {
                *slot = *remap.get(i as usize).ok_or_else(|| {
                    format!("mesh part {k}: index {i} past {} vertices", remap.len())
                })?;
            }
            if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] {
                triangles.push(tri);
            }
        }
    }
    let mut mesh = TriMesh {
        vertices: weld.vertices,
        triangles,
    };
    let shells = shells(&mesh);
    let closed = !mesh.triangles.is_empty() && shells.iter().all(|s| s.closed);
    let shells_flipped = orient(&mut mesh, &shells);
    let before = mesh.triangles.len();
    let verts = &mesh.vertices;
    mesh.triangles.retain(|&[a, b, c]| {
        let (a, b, c) = (verts[a as usize], verts[b as usize], verts[c as usize]);
        norm(cross(sub(b, a), sub(c, a))) > 0.0
    });
    let degenerate_dropped = before - mesh.triangles.len();
    compact(&mut mesh);
    Ok(Converted {
        mesh,
        degenerate_dropped,
        closed,
        shells_flipped,
    })
}

/// One edge-connected set of triangles.
#[derive(Debug)]
struct Shell {
    triangles: Vec<usize>,
    closed: bool,
}

/// Splits the mesh into edge-connected shells and says which are closed: every directed edge
/// is matched by as many triangles running it the other way.
fn shells(mesh: &TriMesh) -> Vec<Shell> {
    let n = mesh.triangles.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    // Undirected edge → (first triangle, forward count − backward count).
    let mut edges: HashMap<(u32, u32), (usize, i64)> = HashMap::new();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            let (key, dir) = if a < b { ((a, b), 1) } else { ((b, a), -1) };
            let e = edges.entry(key).or_insert((t, 0));
            e.1 += dir;
            let (ra, rb) = (root(&mut parent, e.0), root(&mut parent, t));
            parent[ra] = rb;
        }
    }
    let mut open_roots = std::collections::HashSet::new();
    for (first, balance) in edges.values() {
        if *balance != 0 {
            open_roots.insert(root(&mut parent, *first));
        }
    }
    let mut by_root: HashMap<usize, Vec<usize>> = HashMap::new();
    for t in 0..n {
        by_root.entry(root(&mut parent, t)).or_default().push(t);
    }
    let mut out: Vec<Shell> = by_root
        .into_iter()
        .map(|(r, triangles)| Shell {
            closed: !open_roots.contains(&r),
            triangles,
        })
        .collect();
    out.sort_by_key(|s| s.triangles[0]);
    out
}

/// Flips closed shells with negative signed volume, except those inside another shell's box
/// (cavities). Returns how many were flipped.
fn orient(mesh: &mut TriMesh, shells: &[Shell]) -> usize {
    let boxes: Vec<Aabb> = shells
        .iter()
        .map(|s| {
            let mut b = Aabb::empty();
            for &t in &s.triangles {
                for v in mesh.triangle(t) {
                    b.grow(v);
                }
            }
            b
        })
        .collect();
    let mut flipped = 0;
    for (i, s) in shells.iter().enumerate() {
        if !s.closed {
            continue;
        }
        let c = boxes[i].center();
        let volume: f64 = s
            .triangles
            .iter()
            .map(|&t| {
                let [a, b, d] = mesh.triangle(t);
                dot(sub(a, c), cross(sub(b, c), sub(d, c))) / 6.0
            })
            .sum();
        let inside_other = boxes.iter().enumerate().any(|(j, o)| {
            j != i && (0..3).all(|k| o.min[k] < boxes[i].min[k] && boxes[i].max[k] < o.max[k])
        });
        if volume < 0.0 && !inside_other {
            for &t in &s.triangles {
                mesh.triangles[t].swap(1, 2);
            }
            flipped += 1;
        }
    }
    flipped
}

/// Drops vertices no triangle uses.
fn compact(mesh: &mut TriMesh) {
    let mut map = vec![u32::MAX; mesh.vertices.len()];
    let mut vertices = Vec::new();
    for tri in &mut mesh.triangles {
        for i in tri.iter_mut() {
            let m = &mut map[*i as usize];
            if *m == u32::MAX {
                *m = vertices.len() as u32;
                vertices.push(mesh.vertices[*i as usize]);
            }
            *i = *m;
        }
    }
    mesh.vertices = vertices;
}

/// Signed volume of a mesh, m³ (positive for a closed, outward-wound solid).
pub fn signed_volume(mesh: &TriMesh) -> f64 {
    let c = mesh.bbox().center();
    (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, d] = mesh.triangle(t);
            dot(sub(a, c), cross(sub(b, c), sub(d, c))) / 6.0
        })
        .sum()
}

/// True when every directed edge of `mesh` is matched by as many triangles running it the
/// other way (a watertight, consistently wound surface; vertices compared by index).
pub fn is_closed(mesh: &TriMesh) -> bool {
    !mesh.triangles.is_empty() && shells(mesh).iter().all(|s| s.closed)
}
