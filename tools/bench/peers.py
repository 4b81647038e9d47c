#!/usr/bin/env python3
"""Peers for `cargo bench -p eds-tests --bench inspect`, run on the very files the Rust side used.

    peers.py distance DIR   Open3D RaycastingScene.compute_distance (Embree) on DIR/vertices.f64,
                            DIR/triangles.u32, DIR/queries.f64
    peers.py baseline DIR   scipy cKDTree.query(workers=-1) of DIR/queries.f64 against
                            DIR/baseline.f64

Files are raw little-endian arrays, three values per row. Prints one JSON object: rates, build
times and the distances' agreement with DIR/ours.f64 when present (unsigned distance per query,
written by the Rust side), so a fast but wrong peer or a fast but wrong us shows up.
"""
import json
import os
import sys
import time

import numpy as np


def load(path, dtype):
    return np.fromfile(path, dtype=dtype).reshape(-1, 3)


def agreement(d, directory):
    path = os.path.join(directory, "ours.f64")
    if not os.path.exists(path):
        return {}
    ours = np.fromfile(path, dtype="<f8")
    diff = np.abs(ours - d.astype(np.float64))
    return {"max_abs_diff_m": float(diff.max()), "p99_abs_diff_m": float(np.quantile(diff, 0.99))}


def distance(directory):
    os.environ.pop("OPENBLAS_CORETYPE", None)
    import open3d as o3d

    v = load(os.path.join(directory, "vertices.f64"), "<f8")
    t = load(os.path.join(directory, "triangles.u32"), "<u4")
    q = load(os.path.join(directory, "queries.f64"), "<f8")
    # Open3D works in float32; centre the coordinates so float32 keeps sub-micrometre precision.
    origin = v.mean(axis=0)
    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor((v - origin).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(t.astype(np.uint32))
    scene.add_triangles(mesh)
    scene.compute_distance(o3d.core.Tensor(np.zeros((1, 3), np.float32)))  # builds the BVH
    build_s = time.perf_counter() - t0
    qt = o3d.core.Tensor((q - origin).astype(np.float32))
    best = None
    for _ in range(3):
        t0 = time.perf_counter()
        d = scene.compute_distance(qt, nthreads=0).numpy()
        s = time.perf_counter() - t0
        best = s if best is None else min(best, s)
    out = {
        "peer": "open3d RaycastingScene.compute_distance",
        "version": o3d.__version__,
        "triangles": int(len(t)),
        "queries": int(len(q)),
        "build_s": build_s,
        "query_s": best,
        "points_per_s": len(q) / best,
    }
    out.update(agreement(d, directory))
    print(json.dumps(out))


def baseline(directory):
    os.environ.pop("OPENBLAS_CORETYPE", None)
    import scipy
    from scipy.spatial import cKDTree

    b = load(os.path.join(directory, "baseline.f64"), "<f8")
    q = load(os.path.join(directory, "queries.f64"), "<f8")
    t0 = time.perf_counter()
    tree = cKDTree(b)
    build_s = time.perf_counter() - t0
    best = None
    for _ in range(3):
        t0 = time.perf_counter()
        d, _ = tree.query(q, k=1, workers=-1)
        s = time.perf_counter() - t0
        best = s if best is None else min(best, s)
    out = {
        "peer": "scipy cKDTree.query(workers=-1)",
        "version": scipy.__version__,
        "baseline_points": int(len(b)),
        "queries": int(len(q)),
        "build_s": build_s,
        "query_s": best,
        "points_per_s": len(q) / best,
    }
    out.update(agreement(d, directory))
    print(json.dumps(out))


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("distance", "baseline"):
        sys.exit(__doc__)
    {"distance": distance, "baseline": baseline}[sys.argv[1]](sys.argv[2])
