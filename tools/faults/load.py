#!/usr/bin/env python3
"""Load harness for the EdgeSentry cloud ingest: many simulated devices appending and syncing.

Python 3.11, standard library only; uses tools/faults/cloud.py for the processes, the proxy and
the checks. Each simulated device is a real ledger driven by the `eds` CLI: it appends bursts
(sweeps via `eds ledger stress`, some with blobs; flags and reports with blobs via
`eds ledger append`; a synthetic mission backlog at the start for some) and ships them with
`eds push` or `eds sync --once`, in a closed loop (append, sync, pause). One `eds-cloud serve`
on the local WORM store or on our own moto S3 (`--store local|s3`), flags to our own Mosquitto.
Every request goes through a timing proxy (tools/faults/cloud.py Proxy), which times each
record batch POST at the proxy (its round trip to eds-cloud: the ingest latency of a batch).

    python3 tools/faults/load.py --devices 50 --minutes 10 --store local --json
    python3 tools/faults/load.py --quick --store s3
    python3 tools/faults/load.py --quick --under-load replica-kill

Reported: devices, minutes, records appended / stored, records/s (stored during the load
window), batch ingest latency p50/p90/p99/max, per-minute figures, RSS of eds-cloud from
/proc (start, max, final, growth over the second half), 0 lost (every ledger byte for byte in
the cloud), acknowledged-but-missing, duplicates, every flag delivered.

`--under-load replica-kill`: eds-cloud is SIGKILLed and restarted on the same port every
`--kill-every` seconds during the load; what was acknowledged before each kill must be in the
store after it. `--under-load s3-faults` (with --store s3): the fault-injecting proxy of
cloud.py s3-faults sits between eds-cloud and moto.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import shutil
import signal
import sys
import threading
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import cloud as c  # noqa: E402


def percentile_summary(xs: list[float], scale: float = 1000.0) -> dict:
    xs = sorted(xs)
    if not xs:
        return {"n": 0}

    def p(q):
        return round(xs[min(len(xs) - 1, int(len(xs) * q / 100))] * scale, 1)
    return {"n": len(xs), "p50": p(50), "p90": p(90), "p99": p(99), "max": round(xs[-1] * scale, 1),
            "mean": round(sum(xs) / len(xs) * scale, 1)}


class Timing:
    """Proxy observer: every record batch POST (status, seconds, records in the answer)."""

    def __init__(self, acks: c.Acks):
        self.lock = threading.Lock()
        self.batches: list[tuple[float, float, int, int]] = []  # (time, seconds, status, records)
        self.other = collections.Counter()
        self.acks_obs = acks.observer()

    def __call__(self, req, resp, dt):
        self.acks_obs(req, resp, dt)
        if req.method == "POST" and "/records" in req.target:
            n = stored = 0
            if resp.status == 200:
                try:
                    v = json.loads(resp.body)
                    n, stored = len(v["results"]), int(v["stored"])
                except (ValueError, KeyError, TypeError):
                    n = 0
            with self.lock:
                self.batches.append((time.time(), dt, resp.status, n, stored))
        else:
            route = req.target.split("?")[0]
            parts = route.split("/")
            key = "/".join(parts[:3] + ["…"] + parts[4:]) if len(parts) > 4 else route
            with self.lock:
                self.other[f"{req.method} {key} {resp.status}"] += 1


def run_load(args, env: c.Env) -> dict:
    t0 = time.monotonic()
    quick = args.quick
    n_dev = args.devices or (10 if quick else 50)
    minutes = args.minutes or (1.0 if quick else 10.0)
    res = c.new_result("load", env)
    res.update({"store": args.store, "devices": n_dev, "minutes": minutes, "under_load": args.under_load})
    rng = random.Random(f"{args.seed}/load")
    root = env.dir("load")
    moto = env.ensure_moto() if args.store == "s3" else None
    broker = c.Broker(env, env.port(51), "load")
    sub = c.Subscriber(broker.port, f"eds-load-sub-{args.seed}-{os.getpid()}")
    c.log(f"load: creating {n_dev} devices")
    devices = [c.Device(env, f"load-{args.seed}-{i}", os.path.join(root, f"dev-{i}")) for i in range(n_dev)]
    # Device roles: every 5th a blob device (a synthetic mission with reports first), every 5th+1
    # a flagging device; half push, half sync.
    for i, d in enumerate(devices):
        d.role = ["blob", "flag", "plain", "plain", "plain"][i % 5]
        d.tool = "push" if i % 2 == 0 else "sync"
        if d.role == "blob":
            d.synthetic(hours=0.05, flag_every_s=120, reports=1, scan_bytes=300_000, heatmap_bytes=60_000,
                        json_bytes=8_000, seed=args.seed * 1000 + i)
        else:
            d.append("mission_start", {"mission": "load", "device": i})
    if args.store == "s3":
        bucket = env.unique("load")
        store = {"kind": "s3", "bucket": bucket, "endpoint": moto.url}
        store_for_cloud = dict(store)
    else:
        store = {"kind": "local", "dir": os.path.join(root, "store")}
        store_for_cloud = store
    s3proxy = None
    if args.under_load == "s3-faults":
        if args.store != "s3":
            raise c.HarnessError("--under-load s3-faults needs --store s3")
        s3proxy = c.Proxy(env.port(22), [moto.port], name="s3-fault-proxy")
        store_for_cloud = {"kind": "s3", "bucket": store["bucket"], "endpoint": s3proxy.url}
    cfg = c.cloud_config(os.path.join(root, "cloud.toml"), port=env.port(20), cloud_key=os.path.join(root, "cloud.key"),
                         store=store_for_cloud, devices={d.id: d.pub for d in devices},
                         mqtt={"port": broker.port, "client_id": env.unique("load-cloud")})
    cloud = c.Replica(env, cfg, env.port(20), "load").start()
    if s3proxy:
        s3proxy.policy = c.s3_fault_policy(random.Random(f"{args.seed}/load/s3"), quick)
    acks = c.Acks()
    timing = Timing(acks)
    proxy = c.Proxy(env.port(21), [cloud.port], observer=timing, name="timing")
    url = proxy.url

    # ---- samplers -------------------------------------------------------------------------
    stop_sampling = threading.Event()
    rss: list[tuple[float, int | None, int | None]] = []
    stored_series: list[tuple[float, float]] = []

    def sampler():
        while not stop_sampling.is_set():
            rss.append((time.time(), cloud.rss_kb(), moto.rss_kb() if moto else None))
            try:
                m = c.cloud_metrics(cloud.url)
                stored_series.append((time.time(), m.get("eds_records_stored_total", 0.0)))
            except (OSError, c.http.client.HTTPException):
                pass
            stop_sampling.wait(2.0)

    threading.Thread(target=sampler, daemon=True).start()

    # ---- the devices ------------------------------------------------------------------------
    t_start = time.time()
    deadline = time.monotonic() + minutes * 60
    cycles = []          # (device, ledger length after the burst, ok)
    codes = collections.Counter()
    run_seconds = []
    lock = threading.Lock()
    interval = args.interval

    def worker(k: int):
        d = devices[k]
        drng = random.Random(f"{args.seed}/load/{k}")
        time.sleep(drng.uniform(0, interval))
        while time.monotonic() < deadline:
            try:
                if d.role == "flag" and drng.random() < 0.5:
                    d.flag(drng, os.urandom(8_000) if drng.random() < 0.3 else None)
                elif d.role == "blob" and drng.random() < 0.3:
                    c.grow(d, drng, 1.0)
                else:
                    d.stress(drng.randint(1, args.burst * 2 - 1),
                             drng.choice([0, 0, 0, 16_000]) if d.role == "blob" else 0)
                extra = ["--batch-records", "100"]
                if d.tool == "sync":
                    extra += ["--acks", "json"]
                r = c.sync_until_ok(d, url, acks, codes, d.tool, extra, attempts=10)
                with lock:
                    run_seconds.append(r["seconds"])
                    cycles.append((d.id, d.len, r["code"] == 0))
            except c.HarnessError as e:
                with lock:
                    res["problems"].append(f"{d.id}: {e}"[:300])
                    cycles.append((d.id, d.len, False))
            time.sleep(min(drng.expovariate(1.0 / interval), max(0.0, deadline - time.monotonic())))

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(n_dev)]
    c.log(f"load: {n_dev} devices for {minutes} min against {args.store} (interval {interval}s, "
          f"burst ~{args.burst} records)")
    for t in threads:
        t.start()
    kills = []
    kills_planned = args.under_load == "replica-kill"
    if args.under_load == "replica-kill":
        krng = random.Random(f"{args.seed}/load/kill")
        while time.monotonic() < deadline - 5:
            time.sleep(krng.uniform(0.5, 1.5) * args.kill_every)
            if time.monotonic() >= deadline - 5:
                break
            before = acks.snapshot()
            cloud.kill()
            time.sleep(krng.uniform(0, 0.5))
            cloud.start()
            missing = 0
            for d in devices:
                n = before.get(d.id, 0)
                if n:
                    keys = set(c.store_keys(store, moto, f"records/{d.id}/"))
                    missing += sum(1 for s in range(n) if f"records/{d.id}/{s:020}" not in keys)
            kills.append(missing)
            res["acked_missing"] += missing
    next_log = time.monotonic() + 60
    while any(t.is_alive() for t in threads):
        time.sleep(1)
        if time.monotonic() > next_log:
            next_log += 60
            with timing.lock:
                n_b = len(timing.batches)
            c.log(f"load: {len(cycles)} cycles, {n_b} batches, cloud RSS {rss[-1][1] if rss else '?'} kB")
    t_end = time.time()
    t_window_end = t_start + minutes * 60
    c.log("load: window over; final syncs")
    window_batches = list(timing.batches)
    stop_sampling.set()
    if s3proxy:
        s3proxy.policy = None
    # ---- drain and verify -------------------------------------------------------------------
    for d in devices:
        r = c.sync_until_ok(d, url, acks, codes, "push", attempts=5)
        if r["code"] != 0:
            res["problems"].append(f"{d.id}: final push exited {r['code']}: {c.error_code(r)}")
    final_rss = cloud.rss_kb()
    c.log("load: verifying")
    sample = set(range(0, n_dev, max(1, n_dev // (5 if quick else 10))))
    v_all = {"records": 0, "records_lost": 0, "duplicates": 0, "extra": 0, "acked_missing": 0,
             "bundles": 0, "bundles_valid": 0, "problems": []}
    for i, d in enumerate(devices):
        v = c.verify_devices(env, cloud.url, [d], store, moto, acks.snapshot(), bundles=i in sample)
        for k in ("records", "records_lost", "duplicates", "extra", "acked_missing", "bundles", "bundles_valid"):
            v_all[k] += v[k]
        v_all["problems"] += v["problems"]
        if v.get("moto_double_writes"):
            res["moto_double_writes"] = res.get("moto_double_writes", 0) + v["moto_double_writes"]
    flags = set()
    for d in devices:
        flags |= set(d.all_flags())
    fc = c.flag_check(sub, flags, 120)
    m = c.cloud_metrics(cloud.url)

    # ---- figures ------------------------------------------------------------------------------
    window = t_window_end - t_start
    # Records stored during the window: the `stored` of every batch answer (the /metrics
    # counter restarts with the process; it is kept as a cross-check when nothing restarts).
    stored_in_window = sum(b[4] for b in window_batches if t_start <= b[0] <= t_window_end)
    span = window
    in_window = [s for s in stored_series if t_start <= s[0] <= t_window_end]
    metrics_stored = (in_window[-1][1] - in_window[0][1]) if len(in_window) >= 2 else None
    lat_ok = [b[1] for b in window_batches if b[2] == 200]
    per_minute = []
    for mi in range(int(window // 60) + 1):
        a, b = t_start + 60 * mi, min(t_window_end, t_start + 60 * (mi + 1))
        if b - a < 10:
            continue
        lats = [x[1] for x in window_batches if a <= x[0] < b and x[2] == 200]
        recs = sum(x[3] for x in window_batches if a <= x[0] < b and x[2] == 200)
        r_kb = [x[1] for x in rss if a <= x[0] < b and x[1]]
        rate = sum(x[4] for x in window_batches if a <= x[0] < b) / (b - a)
        ps = percentile_summary(lats)
        per_minute.append({"minute": mi + 1, "records_per_s": round(rate, 1) if rate is not None else None,
                           "batches": len(lats), "records_in_batches": recs,
                           "p50_ms": ps.get("p50"), "p99_ms": ps.get("p99"),
                           "rss_mb": round(max(r_kb) / 1024, 1) if r_kb else None})
    r_kb = [(t, r) for t, r, _ in rss if r and t <= t_window_end]
    half = t_start + window / 2
    second = [(t, r) for t, r in r_kb if t >= half]
    slope = None
    if len(second) >= 2:
        # least squares, MB per minute
        n = len(second)
        mt = sum(t for t, _ in second) / n
        mr = sum(r for _, r in second) / n
        num = sum((t - mt) * (r - mr) for t, r in second)
        den = sum((t - mt) ** 2 for t, _ in second) or 1.0
        slope = round(num / den * 60 / 1024, 2)
    moto_kb = [m_ for _, _, m_ in rss if m_]
    appended = sum(d.len for d in devices)
    res.update({
        "tried": len(cycles),
        "survived": sum(1 for dev_id, n, ok in cycles if ok and acks.snapshot().get(dev_id, 0) >= n),
        "records_lost": v_all["records_lost"],
        "acked_missing": res["acked_missing"] + v_all["acked_missing"],
        "duplicates": v_all["duplicates"] + v_all["extra"],
        "records": v_all["records"],
        "records_stored_in_window": int(stored_in_window),
        "records_stored_in_window_by_metrics": int(metrics_stored) if metrics_stored is not None and not kills_planned else None,
        "records_per_s": round(stored_in_window / max(1e-9, span), 1),
        "window_s": round(window, 1),
        "batch_latency_ms": percentile_summary(lat_ok),
        "batches_refused": sum(1 for b in window_batches if b[2] != 200),
        "records_per_batch_mean": round(sum(b[3] for b in window_batches) / max(1, len(lat_ok)), 1),
        "sync_run_seconds": percentile_summary(run_seconds, 1.0),
        "rss_mb": {"start": round(r_kb[0][1] / 1024, 1) if r_kb else None,
                   "max": round(max(r for _, r in r_kb) / 1024, 1) if r_kb else None,
                   "end_of_window": round(r_kb[-1][1] / 1024, 1) if r_kb else None,
                   "final": round((final_rss or 0) / 1024, 1),
                   "second_half_slope_mb_per_min": slope},
        "moto_rss_mb_max": round(max(moto_kb) / 1024, 1) if moto_kb else None,
        "per_minute": per_minute,
        "bundles_valid": f"{v_all['bundles_valid']}/{v_all['bundles']}",
        "edge_run_results": dict(codes),
        "statuses": c.status_counts(m),
        "rejected": c.labelled(m, "eds_records_rejected_total"),
        "blob_bytes": int(c.metrics_sum(m, "eds_blob_chunk_bytes_total")),
        "blobs_stored": int(c.metrics_sum(m, "eds_blobs_stored_total")),
        **fc,
    })
    res["records_in_ledgers"] = appended
    res["window_overrun_s"] = round(t_end - t_window_end, 1)  # the last cycles after the window
    if kills:
        res["kills"] = len(kills)
        res["kills_with_acked_missing"] = sum(1 for k in kills if k)
    if s3proxy:
        res["faults_injected"] = dict(s3proxy.faults)
    res["problems"] += v_all["problems"] + c.panics([cloud])
    if fc["flags_missing"]:
        res["problems"].append(f"{fc['flags_missing']} flags never reached MQTT")
    proxy.close()
    if s3proxy:
        s3proxy.close()
    cloud.stop()
    sub.stop()
    broker.stop()
    res["seconds"] = round(time.monotonic() - t0, 1)
    res["ok"] = (res["tried"] > 0 and res["survived"] == res["tried"] and res["records_lost"] == 0
                 and res["acked_missing"] == 0 and res["duplicates"] == 0 and not res["problems"])
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    c.common_args(ap)
    ap.add_argument("--devices", type=int, default=None, help="simulated devices (default 50; quick 10)")
    ap.add_argument("--minutes", type=float, default=None, help="load window (default 10; quick 1)")
    ap.add_argument("--trials", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--store", choices=["local", "s3"], default="local", help="eds-cloud's store (default local)")
    ap.add_argument("--interval", type=float, default=4.0, help="mean pause of a device between cycles, s (4)")
    ap.add_argument("--burst", type=int, default=15, help="mean records appended per cycle (15)")
    ap.add_argument("--under-load", choices=["none", "replica-kill", "s3-faults"], default="none",
                    help="repeat a fault campaign under the load")
    ap.add_argument("--kill-every", type=float, default=20.0, help="--under-load replica-kill: mean seconds between kills")
    args = ap.parse_args(argv)
    if args.seed is None:
        args.seed = int(time.time()) % 1_000_000
    env = None
    rc = 0

    def on_signal(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_signal)
    c.log(f"tools/faults/load.py seed={args.seed} quick={args.quick} store={args.store}")
    try:
        env = c.Env(args)
        res = run_load(args, env)
        rc = 0 if res["ok"] else 1
        print(json.dumps(res) if args.json else c.human(res), flush=True)
    except (c.HarnessError, TimeoutError, OSError) as e:
        traceback.print_exc()
        print(json.dumps({"campaign": "load", "ok": False, "error": f"{type(e).__name__}: {e}", "seed": args.seed}),
              flush=True)
        rc = 2
    except KeyboardInterrupt:
        rc = 2
    finally:
        for px in list(c.PROXIES):
            px.close()
        c.PROCS.stop_all()
        work = env.work if env else args.work_dir
        if work and not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
