#!/usr/bin/env python3
"""Trains the built-in defect detector models/detect.onnx from simulated scans.

    python3 models/train.py --seed 1 [--eds PATH] [--jobs 2]

1. Scenes: `eds inspect simulate` on IFC files of /work/shared/data/ifc (or --ifc-dir) with
   random surface defects (depression -> surface_void, panel -> misalignment, rebar ->
   rebar_exposure) on walls and floors, placed on points a clean scan saw (the element of
   each from `eds inspect scan`'s points.json). Training and held-out scenes use disjoint
   seeds; the held-out set also has its own scene seeds on the same building (see the card).
2. Maps (models/maps.py): depth maps from cameras at the stations looking at defects
   (jittered yaw / pitch / distance) and random views; height maps over floor defects.
   Labels: the box of each defect's projected outline, clipped, dropped when mostly occluded
   or under 4 px.
3. Training (JAX on CPU, fixed seed, float32; class-balanced cross-entropy), calibration of the
   exported logits (temperature, background bias) on training maps, export to ONNX
   (models/net.py), evaluation on
   the held-out maps with the contract's post-processing at IoU 0.5; prints the SHA-256 of
   detect.onnx and writes models/metrics.json.

Everything generated goes under models/.data/ (git-ignored); the simulator runs are cached
there by their arguments.
"""

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import maps  # noqa: E402
import net  # noqa: E402

DATA = os.path.join(HERE, ".data")
KIND_CLASS = {"depression": 1, "panel": 2, "rebar": 3}

# ----------------------------------------------------------------------------- simulator


def run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(cmd)}: exit {r.returncode}\n{r.stderr}")
    return r


def cached(path):
    return os.path.exists(path) and os.path.getsize(path) > 0


def clean_scene(eds, ifc, storey, step):
    """Clean scan of the building, its points attributed to elements (points.json)."""
    tag = f"{os.path.splitext(os.path.basename(ifc))[0]}-{storey or 'all'}-clean"
    d = os.path.join(DATA, tag)
    os.makedirs(d, exist_ok=True)
    ply, pj = os.path.join(d, "scan.ply"), os.path.join(d, "out", "points.json")
    if not cached(pj):
        cmd = [eds, "inspect", "simulate", "--ifc", ifc, "--out", ply, "--step-deg", str(step),
               "--seed", "7"]
        if storey:
            cmd += ["--storey", storey]
        run(cmd)
        cfg = os.path.join(d, "scan.toml")
        with open(cfg, "w") as f:
            f.write(f'ifc_path = "{ifc}"\nscan_path = "scan.ply"\n[output]\ndir = "out"\n'
                    'heatmap = false\nplan = false\npoints_json_max = 400000\n')
        run([eds, "inspect", "scan", "--config", cfg])
    with open(pj) as f:
        j = json.load(f)
    pts = np.array(j["points"], float)
    _, stations = maps.read_ply(ply)
    return pts, j["elements"], stations


def element_classes(eds, ifc, d):
    """GlobalId -> IFC class, from a tiny simulate's truth (coverage list)."""
    with open(os.path.join(d, "truth.json")) as f:
        return {c["global_id"]: c["class"] for c in json.load(f)["coverage"]}


def visible_from(pts, s, bin_deg=0.5, slack=0.05):
    """Which points a scanner at `s` sees first (a panoramic nearest-range test)."""
    d = pts[:, :3] - s
    r = np.linalg.norm(d, axis=1)
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(d[:, 2] / np.maximum(r, 1e-9), -1, 1))) + 90.0
    nb = int(360 / bin_deg)
    idx = (np.floor(el / bin_deg).astype(int) * nb + np.floor(az / bin_deg).astype(int))
    near = np.full(nb * (int(180 / bin_deg) + 1), np.inf)
    np.minimum.at(near, idx, r)
    return r <= near[idx] + slack, r


def pick_defects(rng, pts, elements, classes, station, floor_z, n_wall, n_floor):
    """Random defects on points the clean scan saw and a scanner at `station` sees, 1-5.5 m
    away: walls (0.4-2.4 m above the floor) and the floor."""
    el = pts[:, 4].astype(int)
    cls = np.array([classes.get(elements[i], "") if i >= 0 else "" for i in el])
    wall = np.char.startswith(cls, "IfcWall")
    slab = np.char.startswith(cls, "IfcSlab") & (np.abs(pts[:, 2] - floor_z) < 0.05)
    vis, r = visible_from(pts, np.asarray(station))
    ok = vis & (r > 1.0) & (r < 5.5)
    chosen, out = [], []
    for pool, count, floor in ((wall & ok & (pts[:, 2] > floor_z + 0.4)
                                & (pts[:, 2] < floor_z + 2.4), n_wall, False),
                               (slab & ok & (r < 4.0), n_floor, True)):
        idx = np.nonzero(pool)[0]
        tries = 0
        k = 0
        while k < count and tries < 500 and len(idx):
            tries += 1
            p = pts[idx[rng.integers(len(idx))]]
            c = p[:3]
            if any(np.linalg.norm(c - q) < 1.3 for q in chosen):
                continue
            chosen.append(c)
            k += 1
            kind = ["depression", "panel", "rebar"][(len(out) + int(rng.integers(3))) % 3]
            d = {"kind": kind, "element": elements[int(p[4])], "center": c.tolist()}
            if kind == "depression":
                d["area_m2"] = float(rng.uniform(0.012, 0.08))
                d["depth_mm"] = float(rng.uniform(10, 30))
            elif kind == "panel":
                d["size_m"] = [float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.3, 0.9))]
                d["offset_mm"] = float(rng.choice([-1, 1]) * rng.uniform(10, 25))
            else:
                d["bars"] = int(rng.integers(3, 6))
                d["diameter_mm"] = float(rng.uniform(10, 16))
                d["height_mm"] = float(rng.uniform(6, 10))
                d["spacing_mm"] = float(rng.uniform(120, 200))
                d["length_m"] = float(rng.uniform(0.3, 0.9))
                if not floor and rng.random() < 0.5:
                    d["direction"] = [0.0, 0.0, 1.0]
            out.append(d)
    return out


def toml_defects(defects):
    lines = []
    for d in defects:
        lines.append("[[defect]]")
        for k, v in d.items():
            lines.append(f"{k} = {json.dumps(v)}")
        lines.append("")
    return "\n".join(lines)


def simulate(eds, ifc, storey, tag, defects, seed, step, stations):
    d = os.path.join(DATA, tag)
    os.makedirs(d, exist_ok=True)
    ply, truth = os.path.join(d, "scan.ply"), os.path.join(d, "truth.json")
    dfile = os.path.join(d, "defects.toml")
    for _ in range(len(defects) + 1):
        text = toml_defects(defects)
        if cached(truth) and open(dfile).read() == text:
            break
        with open(dfile, "w") as f:
            f.write(text)
        cmd = [eds, "inspect", "simulate", "--ifc", ifc, "--out", ply, "--truth", truth,
               "--defects", dfile, "--step-deg", str(step), "--seed", str(seed)]
        for s in stations:
            cmd += ["--station", ",".join(f"{v:.4f}" for v in s)]
        if storey:
            cmd += ["--storey", storey]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode == 0:
            break
        # A vertical rebar group drawn on a point of a wall's top face: the simulator refuses
        # its direction (normal to that face); the group takes the face's default direction.
        m = re.search(r"defect (\d+) \(.*gives no in-face direction", r.stderr)
        if not m or "direction" not in defects[int(m.group(1))]:
            raise RuntimeError(f"{' '.join(cmd)}: exit {r.returncode}\n{r.stderr}")
        defects = [dict(x) for x in defects]
        del defects[int(m.group(1))]["direction"]
    pts, st = maps.read_ply(ply)
    with open(truth) as f:
        t = json.load(f)
    return pts, st, t["defects"]


# ----------------------------------------------------------------------------- maps and labels


def face_normal(t):
    """Outward face normal n_c of a realised surface defect."""
    d = np.array(t["direction"], float)
    return -d if t["kind"] == "depression" or (t["kind"] == "panel" and t["magnitude_mm"] < 0) \
        else d


def region_samples(t):
    """World points spread over the defect's region (for the occlusion test)."""
    o = np.array(t["outline"], float)
    if t["kind"] == "depression":
        c = np.array(t["centroid"], float)
        return np.concatenate([[c], c + 0.5 * (o - c), c + 0.9 * (o - c)])
    a, b = np.meshgrid(np.linspace(0.05, 0.95, 7), np.linspace(0.05, 0.95, 7))
    a, b = a.ravel()[:, None], b.ravel()[:, None]
    return (1 - a) * (1 - b) * o[0] + a * (1 - b) * o[1] + a * b * o[2] + (1 - a) * b * o[3]


def depth_labels(depth, R, t, truth):
    """Boxes and region polygons (box coordinates) of the visible defects in a depth map;
    polygons of the defects seen but dropped (for ignoring their cells)."""
    h, w = depth.shape
    keep, drop = [], []
    for d in truth:
        if d["kind"] not in KIND_CLASS:
            continue
        o = maps.to_camera(np.array(d["outline"], float), R, t)
        if np.any(o[:, 2] < 0.2):
            continue
        u, v = maps.project(o)
        bx, by = u + 0.5, v + 0.5
        hull = maps.convex_hull(bx, by)
        box = maps.box_of(bx, by, w, h)
        if box is None:
            continue
        s = maps.to_camera(region_samples(d), R, t)
        su, sv = maps.project(s)
        col, row = np.floor(su + 0.5).astype(int), np.floor(sv + 0.5).astype(int)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (s[:, 2] > 0)
        seen = 0
        for c, r, z in zip(col[inside], row[inside], s[inside, 2]):
            win = depth[max(r - 2, 0):r + 3, max(c - 2, 0):c + 3]
            if np.any(np.abs(win - z) < 0.05 + 0.01 * z):
                seen += 1
        frac_in = inside.mean()
        frac_seen = seen / max(1, inside.sum())
        item = (KIND_CLASS[d["kind"]], box, hull)
        if frac_in >= 0.5 and frac_seen >= 0.6 and box[2] >= 4 and box[3] >= 4:
            keep.append(item)
        else:
            drop.append(item)
    return keep, drop


def targets(shape, keep, drop):
    """Per-cell class targets and weights at the stride of the model."""
    hs, ws = shape[0] // net.STRIDE, shape[1] // net.STRIDE
    y = np.zeros((hs, ws), np.int32)
    wt = np.ones((hs, ws), np.float32)
    area = np.full((hs, ws), np.inf)
    for cls, box, hull in keep:
        if len(hull) < 3:
            continue
        m = maps.polygon_mask([p[0] for p in hull], [p[1] for p in hull], (hs, ws), net.STRIDE)
        a = box[2] * box[3]
        sel = m & (a < area)  # the smaller region wins where two overlap
        y[sel] = cls
        area[sel] = a
    # Cells next to a region are ambiguous (a box edge falls inside them): not trained.
    fg = y > 0
    ring = np.zeros_like(fg)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            ring |= np.roll(np.roll(fg, dr, 0), dc, 1)
    wt[ring & ~fg] = 0.0
    for _, _, hull in drop:
        if len(hull) < 3:
            continue
        m = maps.polygon_mask([p[0] for p in hull], [p[1] for p in hull], (hs, ws), net.STRIDE)
        wt[m & (y == 0)] = 0.0
    return y, wt


def panel_ring(y, wt, r):
    """`misalignment` targets as the step edge only: the cells of a panel region within `r`
    cells of its outline stay labelled, its interior is not trained (a panel's interior is a
    flat wall like any other; only its edge tells it apart). Components of the ring still
    span the panel, so their boxes are the panel's."""
    if r <= 0:
        return y, wt
    m = y == 2
    inner = m.copy()
    for dr in range(-r, r + 1):
        for dc in range(-r, r + 1):
            inner &= np.roll(np.roll(m, dr, 0), dc, 1)
    wt = wt.copy()
    wt[inner] = 0.0
    return y, wt


def views(rng, pts, stations, truth, n_random, aims=None, n_aimed=0):
    """Depth-map samples: (input [2,H,W], boxes [(cls, box)], y, wt, meta)."""
    st = np.array(stations)
    out = []
    poses = []
    for d in truth:
        if d["kind"] not in KIND_CLASS:
            continue
        c = np.array(d["centroid"], float)
        n = face_normal(d)
        dist = np.linalg.norm(st - c, axis=1)
        facing = ((st - c) @ n) > 0.25 * dist
        cand = [i for i in np.argsort(dist) if facing[i] and 0.8 < dist[i] < 7.0][:1]
        for i in cand * 2:
            f = rng.uniform(0.0, 0.1) if dist[i] > 2.0 else 0.0
            eye = st[i] + f * (c - st[i])
            view = c - eye
            L = np.linalg.norm(view)
            side = np.cross(view / L, [0, 0, 1.0])
            if np.linalg.norm(side) < 1e-3:
                side = np.array([1.0, 0, 0])
            side /= np.linalg.norm(side)
            up = np.cross(side, view / L)
            tgt = c + L * (np.tan(np.radians(rng.uniform(-18, 18))) * side
                           + np.tan(np.radians(rng.uniform(-12, 12))) * up)
            poses.append(("defect", eye, tgt))
    for _ in range(n_random):
        i = rng.integers(len(st))
        yaw, pitch = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-35, 10))
        dvec = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                         np.sin(pitch)])
        poses.append(("random", st[i], st[i] + dvec))
    # Hard negatives: views aimed at door / window reveals and wall ends (step edges that
    # are not defects; the scene's defects in them are labelled as usual).
    if aims is not None and len(aims) and n_aimed:
        i = 0
        dd = np.linalg.norm(aims - st[i], axis=1)
        cand = np.nonzero((dd > 1.0) & (dd < 6.0))[0]
        for _ in range(n_aimed if len(cand) else 0):
            a = aims[cand[rng.integers(len(cand))]]
            eye = st[i]
            view = a - eye
            side = np.cross(view / np.linalg.norm(view), [0, 0, 1.0])
            if np.linalg.norm(side) < 1e-3:
                side = np.array([1.0, 0, 0])
            side /= np.linalg.norm(side)
            tgt = a + np.linalg.norm(view) * np.tan(np.radians(rng.uniform(-15, 15))) * side \
                + np.array([0, 0, rng.uniform(-0.4, 0.4)])
            poses.append(("aimed", eye, tgt))
    for kind, eye, tgt in poses:
        R, t = maps.look_at(eye, tgt)
        depth = maps.depth_map(pts, R, t)
        if np.isfinite(depth).mean() < 0.05:
            continue
        keep, drop = depth_labels(depth, R, t, truth)
        x = maps.depth_input(depth)
        y, wt = targets(x.shape[1:], keep, drop)
        out.append((x, [(c, b) for c, b, _ in keep], y, wt,
                    {"view": kind, "eye": eye.tolist(), "target": np.asarray(tgt).tolist()}))
    return out


HM_CELLS = 256
HM_CELL = 0.02


def height_views(rng, pts, truth, per_defect=2):
    """Height maps (256 x 256 cells of 2 cm) over floor defects; points up to 0.3 m above the
    floor level."""
    out = []
    for d in truth:
        if d["kind"] not in KIND_CLASS:
            continue
        n = face_normal(d)
        if n[2] < 0.9:
            continue
        c = np.array(d["centroid"], float)
        for _ in range(per_defect):
            ctr = c[:2] + rng.uniform(-1.2, 1.2, 2)
            min_x = ctr[0] - HM_CELLS * HM_CELL / 2
            max_y = ctr[1] + HM_CELLS * HM_CELL / 2
            sel = (np.abs(pts[:, 0] - ctr[0]) < 2.7) & (np.abs(pts[:, 1] - ctr[1]) < 2.7) & \
                (pts[:, 2] < c[2] + 0.3) & (pts[:, 2] > c[2] - 0.3)
            hi, _ = maps.height_map(pts[sel], min_x, max_y, HM_CELLS, HM_CELLS, HM_CELL)
            x = maps.model_input(hi)
            keep = []
            for e in truth:
                if e["kind"] not in KIND_CLASS or face_normal(e)[2] < 0.9:
                    continue
                o = np.array(e["outline"], float)
                bx, by = (o[:, 0] - min_x) / HM_CELL, (max_y - o[:, 1]) / HM_CELL
                box = maps.box_of(bx, by, HM_CELLS, HM_CELLS)
                if box is None or box[2] < 4 or box[3] < 4:
                    continue
                # Mostly inside the map and scanned.
                full = (np.max(bx) - np.min(bx)) * (np.max(by) - np.min(by))
                if box[2] * box[3] < 0.5 * full:
                    continue
                bi = [int(box[1]), int(box[1] + box[3]), int(box[0]), int(box[0] + box[2])]
                if np.isfinite(hi[bi[0]:bi[1], bi[2]:bi[3]]).mean() < 0.5:
                    continue
                keep.append((KIND_CLASS[e["kind"]], box, maps.convex_hull(bx, by)))
            y, wt = targets(x.shape[1:], keep, [])
            out.append((x, [(c_, b) for c_, b, _ in keep], y, wt,
                        {"view": "height", "min_x": float(min_x), "max_y": float(max_y)}))
    return out


# ----------------------------------------------------------------------------- dataset


def build_scenes(args, which):
    """All maps of the training or held-out scenes."""
    eds = args.eds
    ifc = os.path.join(args.ifc_dir, "AC20-FZK-Haus.ifc")
    storey = "Erdgeschoss"
    pts_c, elements, stations = clean_scene(eds, ifc, storey, 0.25)
    classes_path = os.path.join(DATA, "classes.json")
    if not cached(classes_path):
        d = os.path.join(DATA, "classes")
        os.makedirs(d, exist_ok=True)
        run([eds, "inspect", "simulate", "--ifc", ifc, "--out", os.path.join(d, "s.ply"),
             "--truth", os.path.join(d, "truth.json"), "--step-deg", "5",
             "--storey", storey])
        with open(classes_path, "w") as f:
            json.dump(element_classes(eds, ifc, d), f)
    with open(classes_path) as f:
        classes = json.load(f)
    el = pts_c[:, 4].astype(int)
    cls = np.array([classes.get(elements[i], "") if i >= 0 else "" for i in el])
    aims = pts_c[np.char.startswith(cls, "IfcDoor") | np.char.startswith(cls, "IfcWindow"), :3]
    wall = pts_c[np.char.startswith(cls, "IfcWall"), :3]
    # Wall ends: wall points near the end of their element's extent.
    ends = []
    for e in np.unique(el[np.char.startswith(cls, "IfcWall")]):
        q = pts_c[el == e, :3]
        for ax in (0, 1):
            lo, hi = q[:, ax].min(), q[:, ax].max()
            if hi - lo > 1.0:
                ends.append(q[(q[:, ax] < lo + 0.15) | (q[:, ax] > hi - 0.15)])
    aims = np.concatenate([aims] + ends) if ends else aims
    aims = aims[::max(1, len(aims) // 20000)]
    del wall
    scenes = range(args.train_scenes) if which == "train" else \
        range(1000, 1000 + args.test_scenes)
    if args.scenes:  # a part of the scenes (to build the per-scene caches in parallel)
        lo, hi = (int(v) for v in args.scenes.split(":"))
        scenes = [k for k in scenes if lo <= k < hi]
    samples = []
    import pickle
    for k in scenes:
        cpath = os.path.join(DATA, f"maps-scene-{args.seed}-{k}-r{args.random_views}"
                             f"-a{args.aimed_views}-st{args.step}.pkl")
        if which == "test":
            cpath = cpath.replace("-r", "-test-r")
        if cached(cpath):
            with open(cpath, "rb") as f:
                samples += pickle.load(f)
            continue
        rng = np.random.default_rng([args.seed, k])
        st0 = np.array(stations[int(rng.integers(len(stations)))], float)
        station = st0 + np.concatenate([rng.uniform(-0.25, 0.25, 2), rng.uniform(-0.2, 0.2, 1)])
        floor_z = float(st0[2]) - 1.5
        defects = pick_defects(rng, pts_c, elements, classes, station, floor_z, 7, 2)
        t0 = time.time()
        pts, st, truth = simulate(eds, ifc, storey, f"scene-{args.seed}-{k}", defects,
                                  seed=args.seed * 100000 + k, step=args.step,
                                  stations=[station])
        if which == "train":
            sv = views(rng, pts, st, truth, n_random=args.random_views, aims=aims,
                       n_aimed=args.aimed_views)
        else:  # the held-out maps as in the first model (5 random views per scene)
            sv = views(rng, pts, st, truth, n_random=5)
        hv = height_views(rng, pts, truth)
        samples += sv + hv
        with open(cpath, "wb") as f:
            pickle.dump(sv + hv, f)
        print(f"  {which} scene {k}: {len(truth)} defects, {len(pts)} points, "
              f"{len(sv)} depth + {len(hv)} height maps ({time.time() - t0:.0f} s)",
              flush=True)
    return samples


def cached_maps(args, which):
    """The maps of build_scenes, cached under models/.data/ by the arguments they depend on
    (delete the file after changing how maps are made)."""
    import pickle

    key = (f"maps-{which}-s{args.seed}-n{args.train_scenes if which == 'train' else args.test_scenes}"
           f"-r{args.random_views}-a{args.aimed_views}-st{args.step}.pkl")
    path = os.path.join(DATA, key)
    if cached(path) and not args.scenes:
        with open(path, "rb") as f:
            return pickle.load(f)
    print(f"building the {which} scenes", flush=True)
    samples = build_scenes(args, which)
    if not args.scenes:
        with open(path, "wb") as f:
            pickle.dump(samples, f)
    return samples


def preprocess(samples, pp, ring=0):
    f1s, ms, s4s, ys, wts = [], [], [], [], []
    for x, _, y, wt, _ in samples:
        y, wt = panel_ring(y, wt, ring)
        f1, s4 = pp.run(None, {"maps": x[None]})
        f1s.append(f1[0].astype(np.float16))
        ms.append(x[1:2].astype(np.float16))
        s4s.append(s4[0])
        ys.append(y)
        wts.append(wt)
    return f1s, ms, s4s, ys, wts


# ----------------------------------------------------------------------------- training


def train(args, data):
    import jax
    import jax.numpy as jnp

    f1s, ms, s4s, ys, wts = data
    rng = np.random.default_rng(args.seed)
    params = {k: jnp.asarray(v) for k, v in net.init_params(rng).items()}
    # Class weights: inverse square root of frequency, background 1.
    counts = np.bincount(np.concatenate([y[w > 0].ravel() for y, w in zip(ys, wts)]),
                         minlength=4).astype(float)
    cw = np.sqrt(counts[0] / np.maximum(counts, 1.0))
    cw[0] = 1.0
    cw = jnp.asarray(np.minimum(cw, args.max_class_weight), jnp.float32)
    print(f"  cell counts {counts.astype(int).tolist()}" + (
        f", class weights {np.round(np.asarray(cw), 2).tolist()}" if args.loss == "weighted"
        else f", class-balanced loss, background weight {args.bg_weight}"))

    def loss_fn(p, f1, m, s4, y, wt):
        logits = net.jax_forward(p, f1, m, s4)
        lp = jax.nn.log_softmax(logits, axis=1)
        nll = -jnp.take_along_axis(lp, y[:, None], axis=1)[:, 0]
        if args.loss == "balanced":
            # Class-balanced: the mean loss of each class present in the batch, averaged over
            # the classes (a defect's few cells weigh as much as the background's many).
            per, present = [], []
            for c in range(4):
                wc = wt * (y == c)
                n = jnp.sum(wc)
                per.append(jnp.sum(nll * wc) / jnp.maximum(n, 1.0))
                present.append((n > 0).astype(jnp.float32))
            per = jnp.stack(per)
            present = jnp.stack(present) * jnp.asarray([args.bg_weight, 1.0, 1.0, 1.0])
            return jnp.sum(per * present) / jnp.maximum(jnp.sum(present), 1.0)
        w = wt * cw[y]
        return jnp.sum(nll * w) / jnp.maximum(jnp.sum(w), 1.0)

    lr = args.lr
    b1, b2 = 0.9, 0.999
    mom = {k: jnp.zeros_like(v) for k, v in params.items()}
    vel = {k: jnp.zeros_like(v) for k, v in params.items()}

    @jax.jit
    def step(p, mo, ve, i, f1, m, s4, y, wt, lr_t):
        loss, g = jax.value_and_grad(loss_fn)(p, f1, m, s4, y, wt)
        mo = {k: b1 * mo[k] + (1 - b1) * g[k] for k in p}
        ve = {k: b2 * ve[k] + (1 - b2) * g[k] ** 2 for k in p}
        c1 = 1 - b1 ** i
        c2 = 1 - b2 ** i
        p = {k: p[k] - lr_t * (mo[k] / c1) / (jnp.sqrt(ve[k] / c2) + 1e-8) for k in p}
        return p, mo, ve, loss

    # Balanced sampling instead of heavy class weights: crops of CROP x CROP cells; most crops
    # are centred on a cell of a defect class drawn uniformly among the classes in the map.
    crop = args.crop
    fg_cells = [[np.argwhere((y == c) & (w > 0)) for c in range(1, 4)] for y, w in zip(ys, wts)]

    def sample(i):
        y = ys[i]
        hs, ws = y.shape
        present = [c for c in range(3) if len(fg_cells[i][c])]
        if present and rng.random() < args.fg_crops:
            cells = fg_cells[i][present[int(rng.integers(len(present)))]]
            r, c = cells[int(rng.integers(len(cells)))] + rng.integers(-crop // 3, crop // 3 + 1, 2)
        else:
            r, c = rng.integers(0, hs), rng.integers(0, ws)
        r0 = int(np.clip(r - crop // 2, 0, max(0, hs - crop)))
        c0 = int(np.clip(c - crop // 2, 0, max(0, ws - crop)))
        S = net.STRIDE

        def cut(a, s_):
            out = np.zeros(a.shape[:-2] + (crop * s_, crop * s_), np.float32)
            part = a[..., r0 * s_:(r0 + crop) * s_, c0 * s_:(c0 + crop) * s_]
            out[..., :part.shape[-2], :part.shape[-1]] = part
            return out

        yy = np.zeros((crop, crop), np.int32)
        part = y[r0:r0 + crop, c0:c0 + crop]
        yy[:part.shape[0], :part.shape[1]] = part
        return cut(f1s[i], S), cut(ms[i], S), cut(s4s[i], 1), yy, cut(wts[i], 1)

    t0 = time.time()
    losses = []
    for it in range(1, args.steps + 1):
        warm = min(1.0, it / 50)
        lr_t = lr * warm * 0.5 * (1 + np.cos(np.pi * it / args.steps))
        b = [sample(int(i)) for i in rng.integers(0, len(ys), args.batch)]
        f1, m, s4, y, wt = (jnp.asarray(np.stack([x[j] for x in b])) for j in range(5))
        params, mom, vel, loss = step(params, mom, vel, it, f1, m, s4, y, wt,
                                      np.float32(lr_t))
        losses.append(float(loss))
        if it % 100 == 0 or it == args.steps:
            print(f"  step {it}/{args.steps}: loss {np.mean(losses):.4f} "
                  f"({time.time() - t0:.0f} s)", flush=True)
            losses = []
    return {k: np.asarray(v, np.float32) for k, v in params.items()}


# ----------------------------------------------------------------------------- evaluation


def evaluate(sess, samples):
    """Per class precision / recall / F1 at IoU 0.5 (greedy by confidence)."""
    tp = np.zeros(4, int)
    fp = np.zeros(4, int)
    fn = np.zeros(4, int)
    per = []
    for x, gt, _, _, meta in samples:
        scores = sess.run(None, {"maps": x[None]})[0][0]
        h, w = x.shape[1:]
        dets = net.detections(scores, w, h)
        for c in range(1, 4):
            g = [b for k, b in gt if k == c]
            ds = sorted([d for d in dets if d[0] == c], key=lambda d: -d[1])
            used = [False] * len(g)
            for _, conf, b in ds:
                best, bj = 0.0, -1
                for j, gb in enumerate(g):
                    if not used[j]:
                        v = net.iou(b, gb)
                        if v > best:
                            best, bj = v, j
                if best >= 0.5:
                    used[bj] = True
                    tp[c] += 1
                else:
                    fp[c] += 1
            fn[c] += used.count(False)
        per.append({"meta": meta, "gt": gt, "det": dets})
    res = {}
    for c in range(1, 4):
        p = tp[c] / max(1, tp[c] + fp[c])
        r = tp[c] / max(1, tp[c] + fn[c])
        f = 2 * p * r / max(1e-9, p + r)
        res[net.CLASSES[c]] = {"tp": int(tp[c]), "fp": int(fp[c]), "fn": int(fn[c]),
                               "precision": round(float(p), 3), "recall": round(float(r), 3),
                               "f1": round(float(f), 3)}
    return res, per


def latency(sess, reps=20):
    x = np.zeros((1, 2, 480, 640), np.float32)
    x[0, 0] = -3.0 + 0.01 * np.random.default_rng(0).standard_normal((480, 640))
    x[0, 1] = 1.0
    for _ in range(3):
        sess.run(None, {"maps": x})
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        sess.run(None, {"maps": x})
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1000), float(np.max(ts) * 1000)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--eds", default=shutil.which("eds") or "eds")
    ap.add_argument("--ifc-dir", default="/work/shared/data/ifc")
    ap.add_argument("--train-scenes", type=int, default=32)
    ap.add_argument("--test-scenes", type=int, default=4)
    ap.add_argument("--step", type=float, default=0.1, help="simulator angular step, degrees")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--crop", type=int, default=64, help="training crop, cells of 4 px")
    ap.add_argument("--fg-crops", type=float, default=0.6,
                    help="share of crops centred on a defect cell")
    ap.add_argument("--random-views", type=int, default=10, help="per training scene")
    ap.add_argument("--aimed-views", type=int, default=4,
                    help="per training scene, aimed at reveals and wall ends")
    ap.add_argument("--maps-only", action="store_true", help="build the map caches and stop")
    ap.add_argument("--scenes", default="", help="LO:HI, with --maps-only: only these scenes")
    ap.add_argument("--temperatures", default="1,1.5")
    ap.add_argument("--bg-biases", default="0,1,2,3,4,5,6")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--max-class-weight", type=float, default=2.0)
    ap.add_argument("--loss", choices=["balanced", "weighted"], default="balanced",
                    help="per-class mean cross-entropy averaged over classes, or cell weights")
    ap.add_argument("--panel-ring", type=int, default=0,
                    help="misalignment trained on the cells within this many of the outline")
    ap.add_argument("--bg-weight", type=float, default=8.0,
                    help="with --loss balanced: the background class's weight in the average")
    ap.add_argument("--out", default=os.path.join(HERE, "detect.onnx"))
    args = ap.parse_args()
    os.makedirs(DATA, exist_ok=True)
    t0 = time.time()
    tr = cached_maps(args, "train")
    te = cached_maps(args, "test")
    if args.maps_only:
        return
    pp = net.session(net.build_onnx(preprocess_only=True).SerializeToString(), threads=2)
    print(f"training on {len(tr)} maps ({sum(len(s[1]) for s in tr)} boxes)", flush=True)
    params = train(args, preprocess(tr, pp, args.panel_ring))
    # Calibration of the exported logits, chosen on training maps (mean F1 over the classes),
    # never on the held-out maps: a temperature T (same argmax, larger margin over the fixed
    # 0.5 threshold) and a background bias b added to the background logit (logit
    # adjustment: the class-balanced loss trains as if defects were as common as background;
    # b restores a prior closer to the real one).
    best = None
    for T in [float(v) for v in args.temperatures.split(",")]:
        for b in [float(v) for v in args.bg_biases.split(",")]:
            r_, _ = evaluate(net.session(net.build_onnx(params, temperature=T, bg_bias=b)
                                         .SerializeToString(), threads=2), tr[1::3])
            f = float(np.mean([v["f1"] for v in r_.values()]))
            print(f"  temperature {T}, background bias {b}: training-map mean F1 {f:.3f} "
                  f"{ {k: v['f1'] for k, v in r_.items()} }", flush=True)
            if best is None or f > best[0] + 1e-9:
                best = (f, T, b)
    _, temperature, bg_bias = best
    model = net.build_onnx(params, temperature=temperature, bg_bias=bg_bias)
    blob = model.SerializeToString()
    with open(args.out, "wb") as f:
        f.write(blob)
    sha = hashlib.sha256(blob).hexdigest()
    sess = net.session(blob, threads=1)
    res, per = evaluate(sess, te)
    res_tr, _ = evaluate(sess, tr[::4])
    med, worst = latency(sess)
    counts = {
        "train_maps": len(tr), "test_maps": len(te),
        "train_boxes": {net.CLASSES[c]: sum(1 for s in tr for k, _ in s[1] if k == c)
                        for c in range(1, 4)},
        "test_boxes": {net.CLASSES[c]: sum(1 for s in te for k, _ in s[1] if k == c)
                       for c in range(1, 4)},
        "train_height_maps": sum(1 for s in tr if s[4]["view"] == "height"),
        "test_height_maps": sum(1 for s in te if s[4]["view"] == "height"),
    }
    out = {"sha256": sha, "bytes": len(blob), "held_out": res, "train_subset": res_tr,
           "latency_ms_640x480_1thread": {"median": round(med, 1), "max": round(worst, 1)},
           "counts": counts, "seed": args.seed, "temperature": temperature, "background_bias": bg_bias, "minutes": round((time.time() - t0) / 60, 1)}
    with open(os.path.join(HERE, "metrics.json"), "w") as f:
        json.dump(out, f, indent=1)
    with open(os.path.join(DATA, "heldout_detections.json"), "w") as f:
        json.dump(per, f)
    print(json.dumps(out, indent=1))
    print(f"sha256 {sha}  {args.out}")


if __name__ == "__main__":
    main()
