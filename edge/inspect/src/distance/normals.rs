//! Angle-weighted pseudo-normals (Bærentzen & Aanæs 2005) for the vertices and edges of one
//! element's mesh. IFC meshes often repeat a vertex once per face, so vertices are first
//! welded by position (within [`WELD_TOL_M`]); the normals are then shared across faces.

use std::collections::HashMap;

use crate::geom::{add, cross, dot, norm, normalize, scale, sub, TriMesh, V3};

/// Vertices closer than this (metres, per axis) are one vertex for adjacency.
pub const WELD_TOL_M: f64 = 1e-6;

/// The normals one triangle needs for signing: its face normal, the pseudo-normals of its
/// three vertices and of its three edges (edge `i` runs from vertex `i` to `i + 1`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriNormals {
    /// Unit face normal.
    pub face: V3,
    /// Unit angle-weighted pseudo-normals at vertices 0, 1, 2.
    pub vertex: [V3; 3],
    /// Unit pseudo-normals (sum of adjacent face normals) at edges 01, 12, 20.
    pub edge: [V3; 3],
}

/// Welded vertex id per vertex of `mesh`: vertices within `tol` on every axis share an id.
pub fn weld(mesh: &TriMesh, tol: f64) -> Vec<u32> {
    let key = |v: V3| -> [i64; 3] { v.map(|x| (x / tol).floor() as i64) };
    let mut cells: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    let mut ids = Vec::with_capacity(mesh.vertices.len());
    // representative position of each welded id
    let mut reps: Vec<V3> = Vec::new();
    for &v in &mesh.vertices {
        let k = key(v);
        let mut found = None;
        'search: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &id in list {
                            let r = reps[id as usize];
                            if (0..3).all(|i| (r[i] - v[i]).abs() <= tol) {
                                found = Some(id);
                                break 'search;
                            }
                        }
                    }
                }
            }
        }
        let id = found.unwrap_or_else(|| {
            let id = reps.len() as u32;
            reps.push(v);
            cells.entry(k).or_default().push(id);
            id
        });
        ids.push(id);
    }
    ids
}

/// Interior angle at `a` of the triangle `a, b, c`, radians.
fn angle(a: V3, b: V3, c: V3) -> f64 {
    let u = sub(b, a);
    let v = sub(c, a);
    norm(cross(u, v)).atan2(dot(u, v))
}

/// The [`TriNormals`] of every triangle of `mesh` (indices must be valid).
pub fn tri_normals(mesh: &TriMesh) -> Vec<TriNormals> {
    let ids = weld(mesh, WELD_TOL_M);
    let n_ids = ids.iter().map(|&i| i as usize + 1).max().unwrap_or(0);
    let mut vsum = vec![[0.0; 3]; n_ids];
    let mut esum: HashMap<(u32, u32), V3> = HashMap::new();
    let faces: Vec<V3> = (0..mesh.triangles.len()).map(|t| mesh.normal(t)).collect();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let p = mesh.triangle(t);
        let w = tri.map(|i| ids[i as usize]);
        for i in 0..3 {
            let ang = angle(p[i], p[(i + 1) % 3], p[(i + 2) % 3]);
            let s = &mut vsum[w[i] as usize];
            *s = add(*s, scale(faces[t], ang));
            let (x, y) = (w[i], w[(i + 1) % 3]);
            let e = esum.entry((x.min(y), x.max(y))).or_insert([0.0; 3]);
            *e = add(*e, faces[t]);
        }
    }
    mesh.triangles
        .iter()
        .enumerate()
        .map(|(t, tri)| {
            let w = tri.map(|i| ids[i as usize]);
            let f = faces[t];
            let or_face = |n: V3| if norm(n) > 0.0 { normalize(n) } else { f };
            TriNormals {
                face: f,
                vertex: [0, 1, 2].map(|i| or_face(vsum[w[i] as usize])),
                edge: [0, 1, 2].map(|i| {
                    let (x, y) = (w[i], w[(i + 1) % 3]);
                    or_face(esum[&(x.min(y), x.max(y))])
                }),
            }
        })
        .collect()
}
