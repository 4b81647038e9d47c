#!/usr/bin/env python3
"""Fault injection for the EdgeSentry edge agent (`eds`), issue #15 item 4 (edge part).

Runs the real binaries (`eds`, `eds-cloud`, `eds-verify`) as processes and injects the faults a
robot meets in the field, then checks what the ledger and the cloud hold afterwards:

    powerloss     the tail of one of the ledger's files (sled's `db`, `conf`, `snap.*`,
                  `blobs/*`, or a blob file `objects/xx/<hash>`) truncated or zero-filled at a
                  random offset, as a power cut leaves it; the damaged copy opened with
                  `eds ledger verify`, `eds ledger show`, `eds ledger export` + `eds-verify`
    diskfull      appends until ENOSPC on a small tmpfs (with and without blobs), then space
                  freed: the ledger opens, verifies, holds every acknowledged record, appends
    clock         the wall clock stepped backwards between appends (libfaketime, per process
                  and inside a running `eds ledger stress`), and explicit earlier timestamps:
                  the chain stays valid and no timestamp goes back
    kill-sync     `eds sync` SIGKILLed at random moments while it uploads a backlog of records
                  and blobs to a real `eds-cloud serve` (local store) and restarted: at the end
                  every record is at the cloud exactly once and the cloud's bundle verifies
    kill-mission  `eds mission run` (directory source, sweeps from `eds mission simulate`)
                  SIGKILLed at random moments and restarted: every sweep recorded exactly once,
                  the mission completes, the ledger verifies, the report exists
    all           every campaign above, in that order

    python3 tools/faults/edge.py all --quick                 # CI size (a few minutes)
    python3 tools/faults/edge.py powerloss --trials 300 --seed 42 --json
    EDS_BIN_DIR=/path/to/debug python3 tools/faults/edge.py kill-sync

Each campaign prints its seed first (a run replays with `--seed`: the same faults at the same
points; timestamps and therefore the exact bytes differ between runs) and one summary line at
the end; `--json` prints one JSON object per campaign instead (`campaign`, `tried`, `survived`,
`detected`, `records_lost`, `acked_missing`, `bad`, `seed`, `seconds`, plus `findings` and
`extra`). Every BAD outcome is printed as a FINDING with what replays it (seed, trial, file,
offset, output). Exit status: 0 nothing bad, 1 a finding (bad > 0, records_lost > 0 or
acked_missing > 0), 2 the harness could not run.

Standard library only (Python 3.11). `diskfull` needs root (it mounts tmpfs); `clock` needs
libfaketime (Debian: `apt-get install faketime`) for its clock jumps, and runs the explicit
timestamp part without it. Ports: `--ports LO-HI` (default 18100-18199, 127.0.0.1 only).
See tools/faults/README.md § edge for the classification of each campaign.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CAMPAIGNS = ("powerloss", "diskfull", "clock", "kill-sync", "kill-mission")
KINDS = {1: "report", 2: "sweep", 3: "flag", 4: "mission_start", 5: "mission_end",
         6: "key_rotation", 7: "note"}
# A Rust panic, an abort or a fatal signal: never a "clear error".
PANIC_RE = re.compile(r"panicked at|stack backtrace|RUST_BACKTRACE|Segmentation fault|"
                      r"core dumped|fatal runtime error|memory allocation .* failed")
SPACE_RE = re.compile(r"no space left|os error 28|ENOSPC|disk (is )?full|storage full", re.I)
FAKETIME_LIBS = ("/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1",
                 "/usr/lib/aarch64-linux-gnu/faketime/libfaketime.so.1",
                 "/usr/lib/faketime/libfaketime.so.1",
                 "/usr/local/lib/faketime/libfaketime.so.1")


class HarnessError(Exception):
    """The harness itself could not run a step (not a finding about `eds`)."""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- processes


@dataclass
class Proc:
    args: list
    rc: int | None
    out: str
    err: str
    seconds: float
    timed_out: bool = False

    @property
    def crashed(self) -> bool:
        """Killed by a signal, a Rust panic (exit 101) or a panic message: not a clear error."""
        if self.timed_out:
            return False
        return (self.rc is not None and (self.rc < 0 or self.rc == 101)) or bool(
            PANIC_RE.search(self.err))

    def text(self, limit: int = 1200) -> str:
        def cut(s: str) -> str:
            s = s.strip()
            return s if len(s) <= limit else s[:limit // 2] + " […] " + s[-limit // 2:]
        cmd = " ".join(str(a) for a in self.args)
        return (f"$ {cmd}\nexit {self.rc}{' (timed out)' if self.timed_out else ''}"
                f"\nstdout: {cut(self.out)}\nstderr: {cut(self.err)}")


class Env:
    def __init__(self, bin_dir: Path, work: Path, ports: range, verbose: bool):
        self.bin_dir = bin_dir
        self.work = work
        self.ports = ports
        self.verbose = verbose
        self.children: list[subprocess.Popen] = []

    def bin(self, name: str) -> str:
        p = self.bin_dir / name
        if not p.is_file():
            raise HarnessError(f"{p}: no such binary (--bin-dir or EDS_BIN_DIR)")
        return str(p)

    def say(self, msg: str) -> None:
        if self.verbose:
            log(msg)

    def run(self, name: str, args: list, timeout: float = 180, env: dict | None = None,
            cwd: Path | None = None) -> Proc:
        cmd = [self.bin(name)] + [str(a) for a in args]
        t0 = time.monotonic()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             stdin=subprocess.DEVNULL, env=self._env(env), cwd=cwd)
        try:
            out, err = p.communicate(timeout=timeout)
            return Proc(cmd, p.returncode, out.decode(errors="replace"),
                        err.decode(errors="replace"), time.monotonic() - t0)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
            return Proc(cmd, p.returncode, out.decode(errors="replace"),
                        err.decode(errors="replace"), time.monotonic() - t0, timed_out=True)

    def spawn(self, name: str, args: list, env: dict | None = None, cwd: Path | None = None,
              stderr=None) -> subprocess.Popen:
        cmd = [self.bin(name)] + [str(a) for a in args]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                             stderr=stderr if stderr is not None else subprocess.PIPE,
                             stdin=subprocess.DEVNULL, env=self._env(env), cwd=cwd)
        self.children.append(p)
        return p

    @staticmethod
    def _env(extra: dict | None) -> dict:
        e = dict(os.environ)
        e.pop("RUST_LOG", None)
        e["RUST_BACKTRACE"] = "0"
        if extra:
            e.update(extra)
        return e

    def kill(self, p: subprocess.Popen) -> None:
        """SIGKILL one child we started (by its pid) and reap it."""
        if p.poll() is None:
            try:
                os.kill(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass

    def stop_all(self) -> None:
        for p in self.children:
            if p.poll() is None:
                self.kill(p)
        self.children.clear()

    def free_port(self) -> int:
        for port in self.ports:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    continue
                return port
        raise HarnessError(f"no free port in {self.ports.start}-{self.ports.stop - 1}")


# ---------------------------------------------------------------------------- statistics


@dataclass
class Stats:
    campaign: str
    seed: int
    tried: int = 0
    survived: int = 0
    detected: int = 0
    records_lost: int = 0
    acked_missing: int = 0
    bad: int = 0
    seconds: float = 0.0
    findings: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    def finding(self, what: str, **detail) -> None:
        """A BAD outcome: counted, kept and printed with everything that replays it."""
        self.bad += 1
        f = {"what": what, "seed": self.seed, **detail}
        self.findings.append(f)
        log(f"FINDING [{self.campaign}] {what}")
        for k, v in detail.items():
            text = v if isinstance(v, str) else json.dumps(v)
            log(f"    {k}: {text}")

    def bump(self, key: str, n: int = 1) -> None:
        self.extra[key] = self.extra.get(key, 0) + n

    def count(self, key: str, sub: str) -> None:
        d = self.extra.setdefault(key, {})
        d[sub] = d.get(sub, 0) + 1

    def summary(self) -> str:
        return (f"{self.campaign}: tried {self.tried}, survived {self.survived}, detected "
                f"{self.detected}, records_lost {self.records_lost}, acked_missing "
                f"{self.acked_missing}, bad {self.bad}, seed {self.seed}, "
                f"{self.seconds:.1f} s")

    def as_json(self) -> dict:
        return {"campaign": self.campaign, "tried": self.tried, "survived": self.survived,
                "detected": self.detected, "records_lost": self.records_lost,
                "acked_missing": self.acked_missing, "bad": self.bad, "seed": self.seed,
                "seconds": round(self.seconds, 1), "findings": self.findings,
                "extra": self.extra}

    @property
    def failed(self) -> bool:
        return self.bad > 0 or self.records_lost > 0 or self.acked_missing > 0


# ---------------------------------------------------------------------------- formats


def read_stream(data: bytes) -> list[bytes]:
    """The records of a record stream (formats §3)."""
    if data[:8] != b"EDSRECS1":
        raise ValueError("not a record stream (no EDSRECS1 magic)")
    out, p = [], 8
    while p < len(data):
        if p + 4 > len(data):
            raise ValueError(f"stream truncated in a length prefix at {p}")
        (n,) = struct.unpack(">I", data[p:p + 4])
        if n == 0 or p + 4 + n > len(data):
            raise ValueError(f"bad frame length {n} at {p}")
        out.append(data[p + 4:p + 4 + n])
        p += 4 + n
    return out


def decode_record(b: bytes) -> dict:
    """The fields of an encoded record (formats §2.1) the harness checks."""
    p = 0

    def take(n: int) -> bytes:
        nonlocal p
        if p + n > len(b):
            raise ValueError("record truncated")
        v = b[p:p + n]
        p += n
        return v

    def u8() -> int:
        return take(1)[0]

    def u64() -> int:
        return struct.unpack(">Q", take(8))[0]

    def str8() -> str:
        return take(u8()).decode("utf-8", "replace")

    if take(4) != b"EDSR":
        raise ValueError("bad record magic")
    u8()
    kind = u8()
    device = str8()
    take(16)
    seq = u64()
    ts = u64()
    prev = take(32).hex()
    str8()
    if u8():
        str8()
        take(32)
    str8()
    blobs = []
    for _ in range(u8()):
        name = str8()
        media = str8()
        length = u64()
        blobs.append({"name": name, "media_type": media, "length": length,
                      "blake3": take(32).hex()})
    (plen,) = struct.unpack(">I", take(4))
    payload = take(plen)
    take(64)
    try:
        pj = json.loads(payload) if payload[:1] in (b"{", b"[") else None
    except ValueError:
        pj = None
    return {"kind": KINDS.get(kind, str(kind)), "device_id": device, "sequence": seq,
            "timestamp_ms": ts, "prev_hash": prev, "blobs": blobs, "payload": pj,
            "raw": b}


def bundle_records(bundle: Path) -> list[dict]:
    return [decode_record(r) for r in read_stream((bundle / "records.bin").read_bytes())]


# ---------------------------------------------------------------------------- ledger helpers


def keygen(env: Env, path: Path) -> str:
    p = env.run("eds", ["keygen", "--out", path])
    m = re.search(r"public_key ([0-9a-f]{64})", p.out)
    if p.rc != 0 or not m:
        raise HarnessError("eds keygen failed:\n" + p.text())
    return m.group(1)


def parse_acks(text: str) -> list[tuple[int, str]]:
    """`acked N HASH` lines (stress) and `sequence N` + `record_hash H` pairs (append)."""
    acks, seq = [], None
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "acked" and len(parts[2]) == 64:
            acks.append((int(parts[1]), parts[2]))
        elif len(parts) == 2 and parts[0] == "sequence" and parts[1].isdigit():
            seq = int(parts[1])
        elif len(parts) == 2 and parts[0] == "record_hash" and seq is not None:
            acks.append((seq, parts[1]))
            seq = None
    return acks


@dataclass
class Verdict:
    status: str  # valid | invalid | error | crash | timeout | unclear
    records: int = 0
    head_seq: int = -1
    head_hash: str = ""
    code: str = ""
    proc: Proc | None = None

    @property
    def clear_error(self) -> bool:
        return self.status in ("invalid", "error")


def ledger_verify(env: Env, db: Path, timeout: float = 300) -> Verdict:
    p = env.run("eds", ["ledger", "verify", "--db", db], timeout=timeout)
    if p.timed_out:
        return Verdict("timeout", proc=p)
    if p.crashed:
        return Verdict("crash", proc=p)
    m = re.match(r"valid: (\d+) records, head (\d+) ([0-9a-f]{64})", p.out)
    if p.rc == 0 and m:
        return Verdict("valid", int(m.group(1)), int(m.group(2)), m.group(3), proc=p)
    m = re.match(r"invalid: ([a-z_]+)", p.out)
    if p.rc == 1 and m:
        return Verdict("invalid", code=m.group(1), proc=p)
    if p.rc == 2 and "error:" in p.err:
        m = re.search(r"\[([a-z_]+)\]|code[ =:]+([a-z_]+)", p.err)
        return Verdict("error", code=(m.group(1) or m.group(2)) if m else "error", proc=p)
    return Verdict("unclear", proc=p)


def show(env: Env, db: Path, seq: int) -> tuple[dict | None, Proc]:
    p = env.run("eds", ["ledger", "show", "--db", db, "--seq", seq])
    if p.rc != 0:
        return None, p
    try:
        return json.loads(p.out), p
    except ValueError:
        return None, p


def ledger_head(env: Env, db: Path) -> tuple[int, str, Proc]:
    p = env.run("eds", ["ledger", "head", "--db", db])
    m = re.search(r"sequence (\d+)\s+record_hash ([0-9a-f]{64})", p.out)
    if p.rc == 0 and m:
        return int(m.group(1)), m.group(2), p
    if p.rc == 0 and p.out.strip() == "empty":
        return -1, "", p
    if p.rc == 2 and "no ledger at" in p.err and not p.crashed:
        return -1, "", p  # not created yet (a process killed before it opened the ledger)
    return -2, "", p


def export_verify(env: Env, db: Path, out: Path, pubkey: str) -> tuple[bool, dict, str]:
    """`eds ledger export` then `eds-verify --json`: (valid, verdict, text of the failure).
    When the export itself fails the verdict is `{"export": Proc}`."""
    if out.exists():
        remove_tree(out)
    p = env.run("eds", ["ledger", "export", "--db", db, "--out", out])
    if p.rc != 0:
        return False, {"export": p}, "export failed:\n" + p.text()
    v = env.run("eds-verify", [out, "--pubkey", pubkey, "--json"])
    try:
        verdict = json.loads(v.out)
    except ValueError:
        verdict = {}
    if v.rc == 0 and verdict.get("valid") is True:
        return True, verdict, ""
    return False, verdict, "eds-verify:\n" + v.text()


def check_acked(env: Env, db: Path, acked: dict[int, str], upto: int | None,
                verdict: Verdict | None = None) -> tuple[bool, int, str]:
    """Whether every acknowledged record up to sequence `upto` is in the (valid) ledger with its
    acknowledged hash: the chain verifies and the record at `upto` has its hash (hash chaining
    then pins every earlier one). Returns (ok, records missing or changed, detail)."""
    v = verdict or ledger_verify(env, db)
    if v.status != "valid":
        return False, 0, f"ledger does not verify: {v.status} {v.code}\n" + (
            v.proc.text() if v.proc else "")
    if upto is None or upto < 0:
        return True, 0, ""
    if v.head_seq < upto:
        missing = sum(1 for s in acked if v.head_seq < s <= upto)
        return False, missing, (f"verifies with head {v.head_seq} but sequence {upto} was "
                                f"acknowledged ({missing} acknowledged records missing)")
    want = acked.get(upto)
    got, p = (None, None)
    if v.head_seq == upto:
        got = v.head_hash
    else:
        rec, p = show(env, db, upto)
        got = rec.get("record_hash") if rec else None
    if want is not None and got != want:
        changed = sum(1 for s in acked if s <= upto)
        return False, changed, (f"record {upto} has hash {got}, acknowledged {want}"
                                + ("\n" + p.text() if p else ""))
    return True, 0, ""


def copy_tree(src: Path, dst: Path) -> None:
    """`cp -a` (several times faster than shutil.copytree on a ledger's 256 shard folders)."""
    r = subprocess.run(["cp", "-a", str(src), str(dst)], capture_output=True, text=True)
    if r.returncode != 0:
        shutil.copytree(src, dst, symlinks=True)


def remove_tree(path: Path) -> None:
    subprocess.run(["rm", "-rf", "--one-file-system", str(path)], capture_output=True)
    if path.exists():
        shutil.rmtree(path, ignore_errors=True)


def tree_files(root: Path) -> dict[str, int]:
    """Regular files under `root` (relative path -> size), without the informational pid file."""
    out = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            full = Path(dirpath) / n
            rel = str(full.relative_to(root))
            if rel == "eds.pid":
                continue
            out[rel] = full.stat().st_size
    return out


def http(method: str, url: str, body: bytes | None = None, timeout: float = 60
         ) -> tuple[int, bytes]:
    req = urllib.request.Request(url, data=body, method=method)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def wait_for_line(p: subprocess.Popen, prefix: str, timeout: float) -> str | None:
    """Reads the child's stdout until a line starting with `prefix` (in a thread: a silent
    child cannot hang the harness)."""
    found: list[str] = []

    def reader():
        assert p.stdout is not None
        for raw in p.stdout:
            line = raw.decode(errors="replace").strip()
            if line.startswith(prefix):
                found.append(line)
                return

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout)
    return found[0] if found else None


class Cloud:
    """A real `eds-cloud serve` on 127.0.0.1 with a local store."""

    def __init__(self, env: Env, base: Path, devices: list[tuple[str, str]]):
        self.env = env
        self.base = base
        base.mkdir(parents=True, exist_ok=True)
        self.store = base / "store"
        self.config = base / "cloud.toml"
        self.port = env.free_port()
        text = (f'listen = "127.0.0.1:{self.port}"\ncloud_key = "{base / "cloud.key"}"\n\n'
                f'[store]\nkind = "local"\ndir = "{self.store}"\n\n')
        for dev, key in devices:
            text += f'[[devices]]\nid = "{dev}"\nkeys = [{{ public_key = "{key}" }}]\n\n'
        self.config.write_text(text)
        self.log_path = base / "cloud.log"
        self.proc: subprocess.Popen | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        logf = open(self.log_path, "ab")
        self.proc = self.env.spawn("eds-cloud", ["serve", "--config", self.config, "--listen",
                                                 f"127.0.0.1:{self.port}"], stderr=logf)
        logf.close()
        line = wait_for_line(self.proc, "listening on", 60)
        if not line:
            self.stop()
            raise HarnessError("eds-cloud did not start; log:\n"
                               + self.log_path.read_text(errors="replace")[-3000:])
        # Keep draining stdout so the service never blocks on a full pipe.
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()

    def stop(self) -> None:
        if self.proc is not None:
            self.env.kill(self.proc)
            self.proc = None

    def head(self, device: str) -> dict | None:
        st, body = http("GET", f"{self.url}/v1/devices/{device}/head")
        if st == 200:
            return json.loads(body)
        return None

    def records(self, device: str) -> list[bytes]:
        st, body = http("GET", f"{self.url}/v1/devices/{device}/records?from=0", timeout=120)
        if st != 200:
            raise HarnessError(f"GET records: {st} {body[:300]!r}")
        return read_stream(body)

    def metrics(self) -> dict[str, float]:
        st, body = http("GET", f"{self.url}/metrics")
        out: dict[str, float] = {}
        for line in body.decode(errors="replace").splitlines():
            if line.startswith("#") or not line.strip():
                continue
            name, _, value = line.rpartition(" ")
            try:
                out[name] = out.get(name, 0.0) + float(value)
            except ValueError:
                pass
        return out

    def bundle(self, device: str, into: Path) -> Path:
        st, body = http("GET", f"{self.url}/v1/devices/{device}/bundle", timeout=300)
        if st != 200:
            raise HarnessError(f"GET bundle: {st} {body[:300]!r}")
        if into.exists():
            shutil.rmtree(into)
        into.mkdir(parents=True)
        tar = into / "bundle.tar"
        tar.write_bytes(body)
        with tarfile.open(tar) as t:
            t.extractall(into, filter="data")
        tar.unlink()
        return into / "bundle"


# ---------------------------------------------------------------------------- 1. powerloss


def data_end(b: bytes) -> int:
    """Length of `b` without its trailing zero bytes: sled extends `db` to the segment end in
    advance (524287 bytes), so the written data ends before the file does."""
    return len(b.rstrip(b"\0"))


@dataclass
class PlState:
    snap: Path
    acks: list
    files: dict  # rel -> size
    maxseq: int  # the last acknowledged sequence at this state


class Snapshots:
    """The ledger directory after each acknowledged step, with cached file contents."""

    def __init__(self, states: list[PlState]):
        self.states = states
        self.cache: dict[tuple[int, str], bytes] = {}

    def content(self, k: int, rel: str) -> bytes:
        if k < 0:
            return b""
        key = (k, rel)
        if key not in self.cache:
            p = self.states[k].snap / rel
            self.cache[key] = p.read_bytes() if p.is_file() else b""
            if len(self.cache) > 400:
                self.cache.pop(next(iter(self.cache)))
        return self.cache[key]

    def protected(self, k: int, j: int, rel: str, off: int) -> bool:
        """Whether what state k's acknowledged records needed of file `rel` survives damage at
        `off` of state j's copy: k's data of the file ends at or before `off` and state j
        still holds it unchanged (the file is append-only from k to j)."""
        ck = self.content(k, rel)
        end = data_end(ck)
        return end <= off and self.content(j, rel)[:end] == ck[:end]

    def torn_region(self, j: int, rel: str) -> tuple[int, int] | None:
        """The bytes of `rel` that step j wrote after step j-1's data, if the file only grew:
        where a power cut during step j tears it."""
        prev, cur = self.content(j - 1, rel), self.content(j, rel)
        lo, hi = data_end(prev), data_end(cur)
        if hi > lo and cur[:lo] == prev[:lo]:
            return lo, hi
        return None


def pl_build(env: Env, rng: random.Random, base: Path, steps: int, device: str
             ) -> tuple[list[PlState], str, dict[int, str]]:
    key = base / "device.key"
    pub = keygen(env, key)
    db = base / "ledger"
    src = base / "src"
    src.mkdir()
    (base / "snaps").mkdir()
    states: list[PlState] = []
    acked: dict[int, str] = {}
    n = 0
    for k in range(steps):
        op = rng.choices(["append", "stress", "bigpayload"], [4, 5, 1])[0]
        if op == "stress":
            # Exactly one acknowledged append per step (one record, or one group commit of a
            # batch), so that the snapshot after it is that append's durable point.
            batch = 1 if rng.random() < 0.4 else rng.randint(2, 40)
            blob = rng.choice([0, 0, 100, 4096, 70_000])
            p = env.run("eds", ["ledger", "stress", "--db", db, "--key", key, "--device-id",
                                device, "--max-records", n + batch, "--batch", batch,
                                "--blob-bytes", blob])
        else:
            args = ["ledger", "append", "--db", db, "--key", key, "--device-id", device,
                    "--kind", rng.choice(["sweep", "flag", "note", "report"])]
            nblobs = 0 if op == "bigpayload" else rng.choice([0, 1, 1, 2, 3])
            for i in range(nblobs):
                f = src / f"s{k}-{i}.{rng.choice(['bin', 'json', 'png'])}"
                f.write_bytes(rng.randbytes(rng.choice([1, 200, 4096, 70_000, 300_000])))
                args += ["--blob", f]
            plen = 60_000 if op == "bigpayload" else rng.choice([0, 40, 2000, 20_000])
            if plen:
                f = src / f"p{k}.bin"
                f.write_bytes(rng.randbytes(plen))
                args += ["--payload-file", f]
            p = env.run("eds", args)
        acks = parse_acks(p.out)
        if p.rc != 0 or not acks:
            raise HarnessError(f"building the powerloss ledger, step {k}:\n" + p.text())
        for s, h in acks:
            acked[s] = h
        n = max(acked) + 1
        snap = base / "snaps" / f"{k:03d}"
        copy_tree(db, snap)
        states.append(PlState(snap, acks, tree_files(snap), max(acked)))
        env.say(f"  build step {k}: {op}, {len(acks)} acks, {n} records")
    return states, pub, acked


def pl_damage(path: Path, mode: str, off: int) -> None:
    if mode == "remove":
        path.unlink()
    elif mode == "truncate":
        os.truncate(path, off)
    else:
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.seek(off)
            f.write(b"\0" * (size - off))


def campaign_powerloss(env: Env, st: Stats, rng: random.Random, trials: int, quick: bool
                       ) -> None:
    base = env.work / "powerloss"
    base.mkdir(parents=True)
    device = "powerloss-rig-1"
    steps = 16 if quick else 60
    log(f"  building a ledger in {steps} acknowledged appends")
    states, pub, acked = pl_build(env, rng, base, steps, device)
    snaps = Snapshots(states)
    st.extra["ledger_records"] = states[-1].maxseq + 1
    st.extra["build_steps"] = steps
    for t in range(trials):
        j = rng.randrange(len(states))
        files = states[j].files
        region = rng.choices(["torn", "torn-append", "any"], [5, 2, 3])[0]
        damages: list[tuple[str, str, int]] = []  # (rel, mode, offset)
        prev_files = states[j - 1].files if j > 0 else {}
        if region in ("torn", "torn-append"):
            r = snaps.torn_region(j, "db")
            if r is not None:
                mode = rng.choice(["truncate", "zero"])
                lo, hi = r
                # A cut during step j, after step j-1 was acknowledged. With the step's blob
                # files torn as well ("torn-append") it is harsher than a power cut can be:
                # blobs are fsynced before their record is written.
                damages.append(("db", mode, rng.randrange(lo, hi)))
                if region == "torn-append":
                    new = [f for f in files if f.startswith("objects/")
                           and f not in prev_files and files[f] > 0]
                    for f in rng.sample(new, min(len(new), 3)):
                        mode = rng.choice(["truncate", "zero"])
                        end = data_end(snaps.content(j, f))
                        if end > 0:
                            damages.append((f, mode, rng.randrange(end)))
        if not damages:
            region = "any"
            groups = {
                "db": ["db"],
                "objects": [f for f in files if f.startswith("objects/") and files[f] > 0],
                "spill": [f for f in files if f.startswith("blobs/") and files[f] > 0],
                "conf/snap": [f for f in files if (f == "conf" or f.startswith("snap."))
                              and files[f] > 0],
            }
            names = [g for g in groups if groups[g]]
            g = rng.choices(names, [{"db": 45, "objects": 30, "spill": 10,
                                     "conf/snap": 15}[x] for x in names])[0]
            rel = rng.choice(groups[g])
            if rel != "db" and rng.random() < 0.15:
                # The whole file gone (its directory entry lost).
                damages.append((rel, "remove", 0))
            else:
                mode = rng.choice(["truncate", "zero"])
                content = snaps.content(j, rel)
                limit = files[rel] if mode == "truncate" else data_end(content)
                if limit == 0:
                    mode, limit = "truncate", files[rel]
                damages.append((rel, mode, rng.randrange(limit)))
        # A single cut of `db` inside the bytes step j wrote is a state a power cut during
        # step j leaves, whichever way the offset was drawn.
        tr = snaps.torn_region(j, "db")
        legit = (len(damages) == 1 and damages[0][0] == "db" and tr is not None
                 and damages[0][2] >= tr[0])
        # The records that must survive: those acknowledged at states whose data of every
        # damaged file lies before its damage point (and all states before them).
        K = -1
        for k in range(j + 1):
            if all(snaps.protected(k, j, rel, off) for rel, _, off in damages):
                K = k
            else:
                break
        upto = states[K].maxseq if K >= 0 else None
        copy = base / f"trial-{t}"
        copy_tree(states[j].snap, copy)
        for rel, mode, off in damages:
            pl_damage(copy / rel, mode, off)
        desc = ", ".join(f"{rel} {mode} at {off} of {files[rel]}" for rel, mode, off in damages)
        replay = {"trial": t, "state": j, "region": region, "damage": desc,
                  "protected_upto_seq": upto, "state_records": states[j].maxseq + 1}
        st.tried += 1
        st.count("regions", region)
        v = ledger_verify(env, copy)
        if v.status in ("crash", "timeout", "unclear"):
            st.finding({"crash": "eds ledger verify crashed on a damaged copy instead of a "
                                 "clear error",
                        "timeout": "eds ledger verify hung on a damaged copy",
                        "unclear": "eds ledger verify gave no clear verdict on a damaged "
                                   "copy"}[v.status],
                       **replay, output=v.proc.text() if v.proc else "")
        elif v.status == "valid":
            ok, lost, detail = check_acked(env, copy, acked, upto, v)
            if not ok:
                st.records_lost += lost
                st.acked_missing += lost
                st.finding("a damaged copy verifies but an acknowledged record is missing "
                           "or changed", **replay, detail=detail,
                           output=v.proc.text() if v.proc else "")
            else:
                good, verdict, why = export_verify(env, copy, base / f"bundle-{t}", pub)
                exp = verdict.get("export")
                if not good and exp is not None and exp.rc == 2 and not exp.crashed \
                        and "error:" in exp.err:
                    # The export refuses with a clear error what it cannot sign for (e.g. the
                    # first batch torn: records, no checkpoint yet; the next append writes
                    # one). Nothing acknowledged is lost: survived, noted.
                    st.survived += 1
                    st.bump("opened_but_export_refused")
                    ex = st.extra.setdefault("export_refused_examples", [])
                    if len(ex) < 3:
                        ex.append({**replay, "message": exp.err.strip()[:300]})
                elif not good:
                    st.finding("eds ledger verify says valid but the exported bundle does not "
                               "verify", **replay, detail=why)
                else:
                    st.survived += 1
                    dropped = states[j].maxseq - v.head_seq
                    # Records acknowledged before the cut (at state j-1 for a tear during
                    # step j, at state j for damage to data already durable) that the copy
                    # no longer holds although it verifies: the store rolled back to an
                    # earlier consistent prefix, which nothing on the device can notice.
                    if legit or region == "torn-append":
                        durable = states[j - 1].maxseq if j > 0 else -1
                    else:
                        durable = states[j].maxseq
                    if v.head_seq < durable:
                        st.bump("opened_rolled_back_durable_records", durable - v.head_seq)
                        st.bump("opened_rolled_back_trials")
                        ex = st.extra.setdefault("rolled_back_examples", [])
                        if len(ex) < 3:
                            ex.append({**replay, "head_after": v.head_seq,
                                       "durable_head_before": durable})
                    if legit:
                        # After a power cut the robot goes on recording.
                        pa = env.run("eds", ["ledger", "stress", "--db", copy, "--key",
                                             base / "device.key", "--device-id", device,
                                             "--max-records", v.head_seq + 4,
                                             "--blob-bytes", 100])
                        va = ledger_verify(env, copy)
                        if pa.rc != 0 or va.status != "valid" or va.head_seq != v.head_seq + 3:
                            st.finding("after a power-cut tear the ledger opens but cannot "
                                       "append", **replay, output=pa.text(),
                                       verify=va.status)
                        else:
                            st.bump("legit_tear_appended_after")
                    st.bump("opened_records_dropped_after_damage_point", max(dropped, 0))
                    if dropped > 0:
                        st.bump("opened_with_tail_dropped")
                    if legit:
                        st.bump("legit_tear_opened")
                    remove_tree(base / f"bundle-{t}")
        elif v.code == "empty_chain" and upto is None:
            # Nothing acknowledged before the damage point, and the store is empty: a first
            # append torn (or its data destroyed). Nothing to lose; the next append starts it.
            st.survived += 1
            st.bump("opened_empty")
        else:
            st.detected += 1
            st.count("detected_codes", v.code or v.status)
            ex = st.extra.setdefault("detected_examples", {})
            lst = ex.setdefault(v.code or v.status, [])
            if len(lst) < 2:
                lst.append({"trial": t, "damage": desc,
                            "message": (v.proc.out + v.proc.err).strip()[:300]})
            if legit:
                # A power cut during a step can leave this state: the ledger then refuses to
                # open until someone looks (by design: a torn tail is never repaired). Noted,
                # not bad.
                st.bump("legit_tear_refused")
                notes = st.extra.setdefault("legit_tear_refused_examples", [])
                if len(notes) < 5:
                    notes.append({**replay, "verdict": f"{v.status} {v.code}",
                                  "message": (v.proc.out + v.proc.err).strip()[:400]})
        env.say(f"  trial {t}: state {j}, {desc}: {v.status} {v.code} (protected to {upto})")
        remove_tree(copy)
        if (t + 1) % 25 == 0:
            log(f"  {t + 1}/{trials} trials: survived {st.survived}, detected {st.detected}, "
                f"bad {st.bad}")


# ---------------------------------------------------------------------------- 2. diskfull


def mount_tmpfs(path: Path, size_kib: int) -> None:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k,mode=0755", "tmpfs",
                        str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        raise HarnessError(f"mount tmpfs on {path} failed (diskfull needs root): "
                           f"{r.stderr.strip()}")


def remount(path: Path, size_kib: int) -> None:
    r = subprocess.run(["mount", "-o", f"remount,size={size_kib}k", str(path)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise HarnessError(f"remount {path}: {r.stderr.strip()}")


def umount(path: Path) -> None:
    for args in (["umount", str(path)], ["umount", "-l", str(path)]):
        if subprocess.run(args, capture_output=True).returncode == 0:
            break
    try:
        path.rmdir()
    except OSError:
        pass


def campaign_diskfull(env: Env, st: Stats, rng: random.Random, trials: int, quick: bool
                      ) -> None:
    base = env.work / "diskfull"
    base.mkdir(parents=True)
    key = base / "device.key"
    pub = keygen(env, key)
    device = "diskfull-rig-1"
    big = base / "big.bin"
    big.write_bytes(rng.randbytes(900_000))
    for t in range(trials):
        blob = [0, 1000, 70_000, 300_000, 1_500_000][t % 5] if t < 5 else rng.choice(
            [0, 0, 1000, 70_000, 300_000, 1_500_000])
        batch = 1 if rng.random() < 0.5 else rng.randint(2, 30)
        size_kib = rng.randrange(1200, 6000, 4)
        prefill = rng.random() < 0.4
        mnt = base / f"mnt-{t}"
        replay = {"trial": t, "tmpfs_kib": size_kib, "blob_bytes": blob,
                  "batch": batch, "prefilled": prefill}
        st.tried += 1
        mount_tmpfs(mnt, size_kib)
        try:
            db = mnt / "ledger"
            acked: dict[int, str] = {}
            bad_before = st.bad
            if prefill:
                # A filler file leaves a random amount of free space.
                free = shutil.disk_usage(mnt).free
                filler = mnt / "filler"
                with open(filler, "wb") as f:
                    f.write(b"\xa5" * max(0, free - rng.randrange(600_000, 1_500_000)))
            p = env.run("eds", ["ledger", "stress", "--db", db, "--key", key, "--device-id",
                                device, "--batch", batch, "--blob-bytes", blob,
                                "--max-records", 1_000_000], timeout=300)
            for s, h in parse_acks(p.out):
                acked[s] = h
            replay["acked"] = len(acked)
            if p.timed_out or p.crashed:
                st.finding("eds ledger stress did not stop with a clear error at ENOSPC",
                           **replay, output=p.text())
            elif p.rc == 0:
                st.bump("no_enospc")
            elif SPACE_RE.search(p.err):
                st.detected += 1
                where = ("blob file" if "/objects/" in p.err else
                         "sled store" if "ledger store" in p.err else "other")
                st.count("enospc_at", where)
                ex = st.extra.setdefault("enospc_examples", {})
                ex.setdefault(where, re.sub(r"/\S+/", ".../", p.err.strip())[:240])
            else:
                st.finding("the error at ENOSPC does not name the problem", **replay,
                           output=p.text())
            # Still full: one more append (with a blob) and a verify must fail clearly or work.
            p2 = env.run("eds", ["ledger", "append", "--db", db, "--key", key, "--device-id",
                                 device, "--kind", "note", "--blob", big])
            if p2.crashed or p2.timed_out:
                st.finding("eds ledger append on a full disk crashed", **replay,
                           output=p2.text())
            elif p2.rc == 0:
                for s, h in parse_acks(p2.out):
                    acked[s] = h
            elif not SPACE_RE.search(p2.err):
                st.count("append_when_full_other_errors", p2.err.strip()[:160])
            v_full = ledger_verify(env, db)
            st.count("verify_while_full", v_full.status)
            if v_full.status != "valid" and v_full.proc is not None:
                ex = st.extra.setdefault("verify_while_full_examples", [])
                msg = re.sub(r"/\S+/", ".../", (v_full.proc.out + v_full.proc.err).strip())
                if msg[:200] not in ex and len(ex) < 3:
                    ex.append(msg[:200])
            if v_full.status in ("crash", "timeout", "unclear"):
                st.finding(f"eds ledger verify on a full disk: {v_full.status}", **replay,
                           output=v_full.proc.text() if v_full.proc else "")
            # Read-only commands while the disk is full (the uplink and an export would need
            # them to get the evidence off the device): noted.
            ph = env.run("eds", ["ledger", "head", "--db", db])
            pe = env.run("eds", ["ledger", "export", "--db", db, "--out", base / f"full-{t}"])
            remove_tree(base / f"full-{t}")
            # (nothing listens there: the question is only whether it gets to the network)
            ps = env.run("eds", ["sync", "--db", db, "--url",
                                 f"http://127.0.0.1:{env.free_port()}", "--once",
                                 "--give-up-after-s", 1], timeout=120)
            for name, pr in (("head", ph), ("export", pe), ("sync", ps)):
                if pr.crashed or pr.timed_out:
                    st.finding(f"eds ledger {name} on a full disk crashed", **replay,
                               output=pr.text())
                st.count(f"{name}_while_full", "ok" if pr.rc == 0 else
                         "no space" if SPACE_RE.search(pr.err) else f"exit {pr.rc}")
            last = max(acked) if acked else None
            # Copied elsewhere as it is: opens, verifies, every acknowledged record there.
            copy = base / f"copy-{t}"
            copy_tree(db, copy)
            okc, lostc, whyc = check_acked(env, copy, acked, last) if acked else (True, 0, "")
            if not okc:
                st.records_lost += lostc
                st.acked_missing += lostc
                st.finding("a copy of the ledger after ENOSPC does not verify or lacks an "
                           "acknowledged record", **replay, detail=whyc)
            remove_tree(copy)
            # Space freed in place: opens, verifies, holds every acknowledged record, appends.
            remount(mnt, 262_144)
            if acked:
                ok, lost, why = check_acked(env, db, acked, last)
                if not ok:
                    st.records_lost += lost
                    st.acked_missing += lost
                    st.finding("after freeing space the ledger does not verify or lacks an "
                               "acknowledged record", **replay, detail=why)
            n = (last + 1) if last is not None else 0
            p3 = env.run("eds", ["ledger", "stress", "--db", db, "--key", key, "--device-id",
                                 device, "--blob-bytes", blob, "--max-records", n + 5])
            if p3.rc != 0:
                st.finding("appending after freeing space failed", **replay, output=p3.text())
            else:
                for s, h in parse_acks(p3.out):
                    acked[s] = h
                ok, lost, why = check_acked(env, db, acked, max(acked))
                good, _, whyb = export_verify(env, db, base / f"bundle-{t}", pub)
                if not ok:
                    st.records_lost += lost
                    st.acked_missing += lost
                    st.finding("after freeing space and appending, the ledger lacks an "
                               "acknowledged record", **replay, detail=why)
                elif not good:
                    st.finding("the bundle exported after ENOSPC does not verify", **replay,
                               detail=whyb)
                remove_tree(base / f"bundle-{t}")
            if st.bad == bad_before:
                st.survived += 1
            env.say(f"  trial {t}: {replay} -> exit {p.rc}: {p.err.strip()[-160:]}")
        finally:
            umount(mnt)


# ---------------------------------------------------------------------------- 3. clock


def faketime_lib() -> str | None:
    for p in FAKETIME_LIBS:
        if os.path.isfile(p):
            return p
    return None


def campaign_clock(env: Env, st: Stats, rng: random.Random, trials: int, quick: bool) -> None:
    base = env.work / "clock"
    base.mkdir(parents=True)
    key = base / "device.key"
    pub = keygen(env, key)
    lib = faketime_lib()
    st.extra["faketime"] = lib or "not installed: explicit timestamps only"
    if lib is None:
        log("  libfaketime not found (apt-get install faketime): only explicit timestamps")
    appends = 8 if quick else 14
    devices = [f"clock-rig-{t}" for t in range(trials)]
    ledgers: list[tuple[str, Path, dict]] = []

    def fake_env(offset_s: float | None = None, file: Path | None = None) -> dict | None:
        if lib is None:
            return None
        # Only the wall clock steps (as NTP or a dead RTC battery does); CLOCK_MONOTONIC
        # never goes back.
        e = {"LD_PRELOAD": lib, "TZ": "UTC", "FAKETIME_DONT_FAKE_MONOTONIC": "1"}
        if file is not None:
            e.update({"FAKETIME_TIMESTAMP_FILE": str(file), "FAKETIME_NO_CACHE": "1"})
        else:
            e["FAKETIME"] = f"{offset_s:+.3f}"
        return e

    def step_back(offset: float) -> float:
        """The offset after a backwards step of the wall clock: a millisecond to 20 years, or
        back to 1970 (a dead RTC battery); never before the epoch."""
        floor = -(time.time() - 1.0)
        if rng.random() < 0.05:
            return floor + rng.uniform(0, 86_400)
        d = rng.choice([0.001, 0.05, 0.9, 30, 3600, 86_400 * 3, 86_400 * 400,
                        86_400 * 365 * 20]) * rng.uniform(0.5, 1.5)
        return max(offset - d, floor + rng.uniform(0, 86_400))

    if lib is not None:
        # libfaketime must move the agent's clock, or the jumps test nothing.
        probe = base / "probe"
        p = env.run("eds", ["ledger", "append", "--db", probe, "--key", key, "--device-id",
                            "clock-probe", "--kind", "note"], env=fake_env(-86_400.0))
        rec, _ = show(env, probe, 0) if p.rc == 0 else (None, None)
        day_ago = (time.time() - 86_400) * 1000
        effective = bool(rec) and abs(rec["timestamp_ms"] - day_ago) < 120_000
        st.extra["faketime_effective"] = effective
        if not effective:
            log("  warning: libfaketime does not move eds's clock; clock steps not tested")
            lib = None

    for t in range(trials):
        device = devices[t]
        db = base / f"ledger-{t}"
        acked: dict[int, str] = {}
        expect: dict[int, tuple[int, int, str]] = {}  # seq -> (lo, hi, how)
        offset = 0.0
        prev_ts = 0
        in_process = lib is not None and t % 2 == 1
        replay = {"trial": t, "device": device, "in_process": in_process}
        bad_before = st.bad
        steps_back = 0
        for i in range(appends):
            explicit = None
            stepped = False
            if i > 0 and rng.random() < 0.25:
                if rng.random() < 0.6:
                    explicit = prev_ts - rng.choice([1, 1000, 86_400_000 * 30])
                else:
                    explicit = prev_ts + rng.randint(0, 5000)
            elif i > 0 and lib is not None:
                if rng.random() < 0.85:
                    offset = step_back(offset)
                    stepped = True
                elif rng.random() < 0.15:
                    # A step years forward (a bad GPS or NTP answer): every later record
                    # keeps that future timestamp until the clock gets there. Counted below.
                    offset += 86_400 * 365 * rng.uniform(1, 20)
                else:
                    offset += rng.uniform(0, 5)
            args = ["ledger", "append", "--db", db, "--key", key, "--device-id", device,
                    "--kind", "note"]
            if explicit is not None:
                args += ["--timestamp-ms", explicit]
            t0 = time.time()
            p = env.run("eds", args, env=fake_env(offset) if explicit is None else None)
            t1 = time.time()
            acks = parse_acks(p.out)
            if explicit is not None and explicit < prev_ts:
                st.tried += 1
                if p.rc == 2 and "timestamp" in p.err.lower() and not acks:
                    st.detected += 1
                else:
                    st.finding("an explicit timestamp earlier than the head's was not "
                               "refused clearly", **replay, append=i, given=explicit,
                               previous=prev_ts, output=p.text())
                continue
            if stepped:
                st.tried += 1
                steps_back += 1
            if p.rc != 0 or not acks:
                st.finding("an append failed after a clock step", **replay, append=i,
                           offset_s=offset, output=p.text())
                continue
            seq, h = acks[-1]
            acked[seq] = h
            if explicit is not None:
                expect[seq] = (explicit, explicit, "explicit")
            else:
                lo = int((t0 + offset) * 1000) - 50
                hi = int((t1 + offset) * 1000) + 50
                if prev_ts > hi:
                    st.bump("timestamps_raised_to_previous")
                expect[seq] = (max(lo, prev_ts), max(hi, prev_ts), f"clock {offset:+.3f} s")
            rec, _ = show(env, db, seq)
            prev_ts = rec["timestamp_ms"] if rec else prev_ts
        if in_process:
            # A running `eds ledger stress` whose wall clock steps every few milliseconds,
            # mostly backwards: between appends, inside group commits.
            ft = base / f"faketime-{t}"
            ft.write_text(f"{offset:+.3f}\n")
            child = env.spawn("eds", ["ledger", "stress", "--db", db, "--key", key,
                                      "--device-id", device, "--batch",
                                      rng.choice([1, 1, 4, 20])], env=fake_env(file=ft))
            lines: list[str] = []
            stop = threading.Event()

            def read_acks(child=child, lines=lines, stop=stop) -> None:
                assert child.stdout is not None
                for raw in child.stdout:
                    lines.append(raw.decode(errors="replace"))
                    if stop.is_set():
                        break
                # Closing its standard output makes `eds ledger stress` stop appending.
                child.stdout.close()

            reader = threading.Thread(target=read_acks, daemon=True)
            reader.start()
            steps = 0
            target = 60 if quick else 200
            while child.poll() is None and steps < target and len(lines) < 8000:
                time.sleep(rng.uniform(0.001, 0.012))
                if rng.random() < 0.8:
                    offset = step_back(offset) if rng.random() < 0.3 else offset - rng.uniform(
                        0.001, 5)
                    steps += 1
                else:
                    offset += rng.uniform(0, 2)
                tmp = ft.with_suffix(".tmp")
                tmp.write_text(f"{offset:+.3f}\n")
                os.replace(tmp, ft)
            stop.set()
            reader.join(60)
            try:
                child.wait(timeout=60)
            except subprocess.TimeoutExpired:
                env.kill(child)
            err = child.stderr.read() if child.stderr else b""
            env.children.remove(child)
            p = Proc(child.args, child.returncode, "".join(lines), err.decode(), 0)
            steps_back += steps
            st.tried += steps
            st.bump("in_process_clock_steps_back", steps)
            for s_, h in parse_acks(p.out):
                acked[s_] = h
            if p.rc != 0:
                st.finding("eds ledger stress failed while its clock stepped back", **replay,
                           output=p.text())
        # The chain: valid, every acknowledged record there, no timestamp below the previous.
        last = max(acked) if acked else None
        ok, lost, why = check_acked(env, db, acked, last)
        if not ok:
            st.records_lost += lost
            st.acked_missing += lost
            st.finding("after clock steps the ledger does not verify or lacks an acknowledged "
                       "record", **replay, detail=why)
        bundle = base / f"bundle-{t}"
        good, verdict, whyb = export_verify(env, db, bundle, pub)
        if not good:
            st.finding("the bundle of a ledger with clock steps does not verify", **replay,
                       detail=whyb)
        else:
            recs = bundle_records(bundle)
            for a, b in zip(recs, recs[1:]):
                if b["timestamp_ms"] < a["timestamp_ms"]:
                    st.finding("a timestamp went back", **replay, sequence=b["sequence"],
                               timestamp_ms=b["timestamp_ms"], previous=a["timestamp_ms"])
            for r in recs:
                e = expect.get(r["sequence"])
                if e is None:
                    continue
                lo, hi, how = e
                if not lo <= r["timestamp_ms"] <= hi:
                    st.finding("a record's timestamp is neither the clock's nor the previous "
                               "record's", **replay, sequence=r["sequence"],
                               timestamp_ms=r["timestamp_ms"], expected=[lo, hi], how=how)
            st.bump("records", len(recs))
            future = int(time.time() * 1000) + 86_400_000
            st.bump("records_with_a_future_timestamp", sum(
                1 for r in recs if r["timestamp_ms"] > future))
            equal = sum(1 for a, b in zip(recs, recs[1:])
                        if b["timestamp_ms"] == a["timestamp_ms"])
            st.bump("records_with_the_previous_timestamp", equal)
        remove_tree(bundle)
        ledgers.append((device, db, acked))
        if st.bad == bad_before:
            st.survived += steps_back
        env.say(f"  trial {t}: {len(acked)} records, {steps_back} clock steps back, "
                f"offset now {offset:+.1f} s")
    # The cloud's verification gate reads the same chains: each ledger pushes cleanly.
    try:
        env.bin("eds-cloud")
    except HarnessError:
        st.extra["cloud_push"] = "skipped: no eds-cloud binary"
        return
    cloud = Cloud(env, base / "cloud", [(d, pub) for d in devices])
    cloud.start()
    try:
        pushed = 0
        for device, db, acked in ledgers:
            p = env.run("eds", ["push", "--db", db, "--url", cloud.url, "--json"], timeout=300)
            head = cloud.head(device)
            lseq, lhash, _ = ledger_head(env, db)
            if p.rc != 0 or not head or head.get("sequence") != lseq or \
                    head.get("record_hash") != lhash:
                st.finding("the cloud refused a ledger whose clock stepped back", device=device,
                           output=p.text(), cloud_head=head)
            else:
                pushed += 1
        st.extra["cloud_push_ok"] = pushed
    finally:
        cloud.stop()


# ---------------------------------------------------------------------------- 4. kill-sync


def campaign_kill_sync(env: Env, st: Stats, rng: random.Random, kills: int, quick: bool
                       ) -> None:
    base = env.work / "kill-sync"
    base.mkdir(parents=True)
    key = base / "device.key"
    pub = keygen(env, key)
    device = "kill-sync-rig-1"
    db = base / "ledger"
    p = env.run("eds", ["mission", "synthetic", "--db", db, "--key", key, "--device-id", device,
                        "--hours", 0.25 if quick else 1, "--reports", 1 if quick else 3,
                        "--scan-bytes", 1_000_000 if quick else 3_000_000,
                        "--heatmap-bytes", 200_000,
                        "--flag-every-s", 300, "--seed", rng.randrange(1 << 30)], timeout=600)
    if p.rc != 0:
        raise HarnessError("eds mission synthetic:\n" + p.text())
    profiles = base / "profiles.toml"
    # Shaped to ~2 MB/s with 256 KiB chunks: a backlog takes seconds, so kills land in every
    # phase (head request, record batches, blob chunks, checkpoint, receipt).
    profiles.write_text("[profiles.ethernet]\nrate_bps = 16000000\nchunk_bytes = 262144\n")
    cloud = Cloud(env, base / "cloud", [(device, pub)])
    cloud.start()
    big = base / "scan.ply"

    def extend(n: int) -> None:
        """More backlog beside the ledger's records: a stress run (records, small or large
        blobs) and now and then a report with a multi-MB blob."""
        count, blob = rng.choice([(rng.randint(50, 400), 0), (rng.randint(1000, 4000), 0),
                                  (rng.randint(20, 100), 2000), (rng.randint(2, 10), 100_000),
                                  (rng.randint(1, 4), 600_000)])
        pa = env.run("eds", ["ledger", "stress", "--db", db, "--key", key, "--device-id",
                             device, "--max-records", n + count, "--batch",
                             rng.choice([1, 50]), "--blob-bytes", blob])
        if pa.rc != 0:
            raise HarnessError("extending the backlog:\n" + pa.text())
        if rng.random() < 0.6:
            big.write_bytes(rng.randbytes(rng.choice([500_000, 1_500_000] if quick else
                                                     [1_000_000, 3_000_000, 6_000_000])))
            pa = env.run("eds", ["ledger", "append", "--db", db, "--key", key, "--device-id",
                                 device, "--kind", "report", "--blob", big])
            if pa.rc != 0:
                raise HarnessError("extending the backlog:\n" + pa.text())

    try:
        done = 0
        runs = 0
        complete_runs = 0
        cloud_max = -1  # the highest sequence the cloud ever said it held
        ledger_max = -1
        cap = 1.5
        while done < kills:
            runs += 1
            before = cloud_max
            child = env.spawn("eds", ["sync", "--db", db, "--url", cloud.url, "--key", key,
                                      "--link", "ethernet", "--profiles", profiles, "--once",
                                      "--json", "--give-up-after-s", 60])
            t0 = time.monotonic()
            delay = rng.uniform(0, cap)
            while time.monotonic() < t0 + delay and child.poll() is None:
                time.sleep(0.005)
            killed = child.poll() is None
            if killed:
                env.kill(child)
                done += 1
                st.tried += 1
            out, err = child.communicate()
            took = time.monotonic() - t0
            proc = Proc(child.args, child.returncode, out.decode(errors="replace"),
                        err.decode(errors="replace"), took)
            env.children.remove(child)
            state_ok = True
            if not killed:
                try:
                    rep = json.loads(proc.out.strip().splitlines()[-1])
                except (ValueError, IndexError):
                    rep = {}
                if proc.rc != 0 or not rep.get("complete"):
                    st.finding("a restarted eds sync did not finish cleanly", run=runs,
                               output=proc.text())
                    state_ok = False
                else:
                    complete_runs += 1
            # Never less at the cloud than it acknowledged; the ledger opens and never shrinks.
            head = cloud.head(device)
            hseq = head["sequence"] if head else -1
            if hseq < cloud_max:
                st.finding("the cloud's head went back after a killed sync", run=runs,
                           before=cloud_max, after=hseq)
                st.acked_missing += cloud_max - hseq
                state_ok = False
            cloud_max = max(cloud_max, hseq)
            lseq, _, lp = ledger_head(env, db)
            if lseq < ledger_max or lseq == -2:
                st.finding("the ledger does not open, or lost records, after a killed sync",
                           run=runs, output=lp.text())
                state_ok = False
            ledger_max = max(ledger_max, lseq)
            if killed:
                # Where the kill landed, as far as the cloud's head tells.
                st.count("kills_at", "records" if before < hseq < lseq else
                         "before any new record was stored" if hseq == before < lseq else
                         "after every record was stored (blobs, checkpoint, receipt)")
                if state_ok:
                    st.survived += 1
                if done % 10 == 0:
                    v = ledger_verify(env, db)
                    if v.status != "valid":
                        st.finding("the ledger does not verify after killed syncs", run=runs,
                                   output=v.proc.text() if v.proc else "")
                    log(f"  {done}/{kills} kills ({runs} runs, {complete_runs} finished by "
                        f"themselves), cloud at {hseq + 1} of {lseq + 1} records")
            else:
                # Caught up: the next run must be killed while sending, so more backlog, and
                # the kill window follows how long a run takes.
                cap = min(max(0.3, 0.8 * took), 6.0) if cap > took else cap
                extend(lseq + 1)
            if killed and rng.random() < 0.25:
                extend(lseq + 1)  # appending beside an interrupted upload
        # The last run, uninterrupted.
        final = env.run("eds", ["sync", "--db", db, "--url", cloud.url, "--key", key,
                                "--link", "ethernet", "--profiles", profiles, "--once",
                                "--json", "--give-up-after-s", 120], timeout=900)
        try:
            rep = json.loads(final.out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            rep = {}
        if final.rc != 0 or not rep.get("complete"):
            st.finding("the final eds sync did not complete", output=final.text())
        lseq, lhash, _ = ledger_head(env, db)
        n = lseq + 1
        st.extra.update({"runs": runs, "runs_finished": complete_runs, "ledger_records": n})
        ok, _, why = check_acked(env, db, {}, None)
        if not ok:
            st.finding("the ledger does not verify at the end", detail=why)
        # Every record at the cloud exactly once, byte for byte the ledger's.
        bundle = base / "ledger-bundle"
        good, _, whyb = export_verify(env, db, bundle, pub)
        if not good:
            st.finding("the ledger's own bundle does not verify at the end", detail=whyb)
        mine = read_stream((bundle / "records.bin").read_bytes()) if good else []
        theirs = cloud.records(device)
        seqs = [decode_record(r)["sequence"] for r in theirs]
        missing = n - len(set(seqs) & set(range(n)))
        head = cloud.head(device) or {}
        if seqs != list(range(n)) or (mine and theirs != mine):
            st.records_lost += max(missing, 0)
            st.acked_missing += sum(1 for s in range(cloud_max + 1) if s not in set(seqs))
            st.finding("the cloud's records are not the ledger's, each once",
                       ledger_records=n, cloud_records=len(theirs),
                       duplicates=len(seqs) - len(set(seqs)), missing=missing)
        if head.get("sequence") != lseq or head.get("record_hash") != lhash:
            st.finding("cloud head != ledger head", cloud=head, ledger=[lseq, lhash])
        m = cloud.metrics()
        stored = int(m.get("eds_records_stored_total", -1))
        st.extra.update({
            "cloud_records": len(theirs),
            "cloud_records_stored_total": stored,
            "cloud_records_duplicate_total": int(m.get("eds_records_duplicate_total", 0)),
            "cloud_equivocations_total": int(m.get("eds_equivocations_total", 0)),
            "cloud_blobs_stored_total": int(m.get("eds_blobs_stored_total", 0)),
            "cloud_blob_chunk_bytes_total": int(m.get("eds_blob_chunk_bytes_total", 0)),
        })
        if stored != n:
            st.finding("the cloud stored a different number of records than the ledger holds "
                       "(a record stored twice, or one lost)", stored_total=stored,
                       ledger_records=n)
        if m.get("eds_equivocations_total", 0):
            st.finding("the cloud saw equivocations", metrics=int(m["eds_equivocations_total"]))
        on_disk = list((cloud.store / "records" / device).glob("*"))
        if len(on_disk) != n or (cloud.store / "equivocations").exists():
            st.finding("the cloud's store does not hold one record object per sequence",
                       objects=len(on_disk), ledger_records=n)
        # Every blob: stored once, referenced; blob bytes the cloud received vs. their size.
        blobs = {}
        if good:
            for r in bundle_records(bundle):
                for b in r["blobs"]:
                    blobs[b["blake3"]] = b["length"]
        stored_blobs = {p.name for p in (cloud.store / "blobs").glob("*")}
        absent = [h for h in blobs if h not in stored_blobs]
        if absent:
            st.finding("blobs missing at the cloud", missing=absent[:10], count=len(absent))
        total = sum(blobs.values())
        st.extra["blob_bytes"] = total
        st.extra["blobs"] = len(blobs)
        if total:
            st.extra["blob_bytes_received_ratio"] = round(
                st.extra["cloud_blob_chunk_bytes_total"] / total, 6)
            st.extra["blob_bytes_received_beyond_blob_bytes"] = \
                st.extra["cloud_blob_chunk_bytes_total"] - total
        extra_blobs = sorted(stored_blobs - set(blobs))
        if extra_blobs:
            st.finding("the cloud stores blobs no ledger record names", blobs=extra_blobs[:10])
        # eds_blobs_stored_total also counts a whole-blob upload of a blob already stored (the
        # killed sync's request landed, the restarted one sent it again): informational.
        st.extra["cloud_blobs_stored_total_minus_distinct"] = int(
            m.get("eds_blobs_stored_total", 0)) - len(blobs)
        cb = cloud.bundle(device, base / "cloud-bundle")
        v = env.run("eds-verify", [cb, "--pubkey", pub, "--json"])
        try:
            verdict = json.loads(v.out)
        except ValueError:
            verdict = {}
        if v.rc != 0 or verdict.get("records_verified") != n or \
                verdict.get("head_hash") != lhash:
            st.finding("the cloud's bundle does not verify with every record", output=v.text())
        receipt = rep.get("receipt") or {}
        st.extra["receipt_size"] = receipt.get("size")
        if receipt.get("size") != n:
            st.finding("the stored receipt does not cover the ledger", receipt=receipt,
                       ledger_records=n)
    finally:
        cloud.stop()


# ---------------------------------------------------------------------------- 5. kill-mission


def shared_data() -> Path:
    env = os.environ.get("EDS_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


ROUTE = ["1.0,8.0,1.2", "3.3,8.0,1.2", "4.7,8.0,1.2", "7.3,8.0,1.2", "9.0,5.0,1.2",
         "11.0,8.5,1.2", "1.0,2.0,1.2", "11.0,2.0,1.2"]


class EventReader:
    """The JSON events of a running `eds mission run --json`, line by line."""

    def __init__(self, p: subprocess.Popen):
        self.events: list[dict] = []
        self.lock = threading.Lock()
        self.t = threading.Thread(target=self._read, args=(p,), daemon=True)
        self.t.start()

    def _read(self, p: subprocess.Popen) -> None:
        assert p.stdout is not None
        for raw in p.stdout:
            if not raw.endswith(b"\n"):
                break  # a line cut by the kill: never acknowledged
            try:
                v = json.loads(raw)
            except ValueError:
                continue
            v["_arrived"] = time.monotonic()
            with self.lock:
                self.events.append(v)

    def snapshot(self) -> list[dict]:
        with self.lock:
            return list(self.events)


def campaign_kill_mission(env: Env, st: Stats, rng: random.Random, kills: int, quick: bool
                          ) -> None:
    base = env.work / "kill-mission"
    base.mkdir(parents=True)
    key = base / "device.key"
    pub = keygen(env, key)
    ifc = shared_data() / "ifc" / "AC20-FZK-Haus.ifc"
    if not ifc.is_file():
        raise HarnessError(f"{ifc}: missing (EDS_SHARED_DATA)")
    defects = REPO / "infra" / "scenarios" / "fzk-mission-defects.toml"
    sweeps_per_mission = 8 if quick else 20
    cache = base / "sweeps-cache"
    args = ["mission", "simulate", "--ifc", ifc, "--storey", "Erdgeschoss", "--out", cache,
            "--sweeps", sweeps_per_mission, "--step-deg", 2, "--seed", rng.randrange(1000),
            "--malformed", "truncated@3"]
    if defects.is_file():
        args += ["--defects", defects]
    for w in ROUTE:
        args += ["--waypoint", w]
    p = env.run("eds", args, timeout=900)
    if p.rc != 0:
        raise HarnessError("eds mission simulate:\n" + p.text())
    names = sorted(f.name[:-4] for f in cache.glob("sweep-*.ply"))
    (base / "inspect.toml").write_text(
        f'ifc_path = "{ifc}"\n[filter]\nstoreys = ["Erdgeschoss"]\n[clusters]\n'
        f'min_points = 10\n')
    db = base / "ledger"
    done = 0
    mission_no = 0
    startup = 3.0  # refined from the runs: seconds until the first sweep event (the start-up
    # phase is drawn in [0, startup]: the ledger open, the resume, the model preparation)
    per_sweep = 1.0  # seconds per sweep
    report_s = 6.0  # seconds from the last sweep to the `ended` event (the report)
    post_kill_heads: list[tuple[int, str]] = []
    device = "kill-mission-rig-1"
    while done < kills:
        mission_no += 1
        mid = f"kill-mission-{mission_no}"
        mdir = base / mid
        (mdir / "sweeps").mkdir(parents=True)
        (mdir / "mission.toml").write_text(
            f'[mission]\nid = "{mid}"\nroute = "AC20-FZK-Haus ground floor"\n'
            f'inspection = "{base / "inspect.toml"}"\n\n[source]\nkind = "directory"\n'
            f'dir = "sweeps"\n\n[ledger]\ndb = "{db}"\nkey = "{key}"\n'
            f'device_id = "{device}"\n\n[output]\ndir = "out"\n')
        fed = 0
        acked: dict[str, int] = {}  # sweep -> sequence, from the events printed before a kill
        runs = 0
        complete = False
        replay = {"mission": mid}
        while not complete:
            # The driver: a few more sweeps renamed into place, END after the last.
            more = rng.randint(0, 6) if fed < len(names) else 0
            if runs == 0:
                more = max(more, 1)
            if done >= kills:
                more = len(names)  # enough kills: the rest of the route, to the end
            for name in names[fed:fed + more]:
                for ext in ("pose.json", "ply"):
                    tmp = mdir / "sweeps" / f".{name}.{ext}"
                    shutil.copyfile(cache / f"{name}.{ext}", tmp)
                    os.replace(tmp, mdir / "sweeps" / f"{name}.{ext}")
            fed = min(fed + more, len(names))
            if fed == len(names) and not (mdir / "sweeps" / "END").exists():
                (mdir / "sweeps" / "END").write_text("")
            runs += 1
            t0 = time.monotonic()
            errf = open(mdir / "run.err", "wb")
            child = env.spawn("eds", ["mission", "run", "--json", "-c", mdir / "mission.toml"],
                              stderr=errf)
            errf.close()
            reader = EventReader(child)
            # Where this run is killed: during start-up (ledger open, resume, model
            # preparation), a little after its m-th sweep record (inside the inspection or the
            # group commit of the next one), or after its last pending sweep (the report).
            pending = max(0, fed - len(acked))
            phases = ["start-up"] + (["sweeps"] if pending else []) + (
                ["report"] if fed == len(names) else ["idle"])
            weight = {"start-up": 3, "sweeps": 5, "report": 3, "idle": 1}
            phase = rng.choices(phases, [weight[x] for x in phases])[0]
            # (m = 0: the `started` event; the model is prepared before it.)
            m = rng.randint(0, pending - 1) if phase == "sweeps" else pending
            after = rng.uniform(0, per_sweep) if phase == "sweeps" else rng.uniform(
                0, report_s * 1.2) if phase == "report" else rng.uniform(0, 1.0)
            at = t0 + rng.uniform(0, startup) if phase == "start-up" else None
            if done >= kills:
                at, phase = t0 + 900.0, "none"  # the last run of the last mission: uninterrupted
            give_up = t0 + 120.0
            while child.poll() is None:
                now = time.monotonic()
                if at is None:
                    sw = [e for e in reader.snapshot() if e.get("event") == "sweep"]
                    st_ev = [e for e in reader.snapshot() if e.get("event") == "started"]
                    if m == 0 and st_ev:
                        at = st_ev[0]["_arrived"] + after
                    elif m > 0 and len(sw) >= m:
                        at = sw[m - 1]["_arrived"] + after
                    elif now > give_up:
                        at = now
                if at is not None and now >= at:
                    break
                time.sleep(0.005)
            killed = child.poll() is None
            if killed:
                env.kill(child)
            else:
                child.wait()
            reader.t.join(10)
            env.children.remove(child)
            events = reader.snapshot()
            for e in events:
                if e.get("event") == "sweep":
                    if e["sweep"] in acked and acked[e["sweep"]] != e["sequence"]:
                        st.finding("a sweep was recorded twice", **replay, run=runs,
                                   sweep=e["sweep"], sequences=[acked[e["sweep"]],
                                                                e["sequence"]])
                    acked[e["sweep"]] = e["sequence"]
            sweeps_t = [e for e in events if e.get("event") == "sweep"]
            if sweeps_t:
                # Start-up: from the spawn to the first recorded sweep (ledger open, resume,
                # model preparation, the first inspection).
                startup = 0.6 * startup + 0.4 * (sweeps_t[0]["_arrived"] - t0)
            if len(sweeps_t) >= 2:
                span = sweeps_t[-1]["_arrived"] - sweeps_t[0]["_arrived"]
                per_sweep = max(0.05, 0.6 * per_sweep + 0.4 * span / (len(sweeps_t) - 1))
            if killed:
                done += 1
                st.tried += 1
                started = any(e.get("event") == "started" for e in events)
                all_in = len(acked) >= fed
                end = (mdir / "sweeps" / "END").exists()
                st.count("kills_at", "start-up (before the started event)" if not started
                         else "route done, report being written" if all_in and end
                         else "waiting for the driver's next sweep" if all_in
                         else "inspecting and recording sweeps")
                seq, h, hp = ledger_head(env, db)
                if seq == -2:
                    st.finding("the ledger does not open after a killed mission", **replay,
                               run=runs, output=hp.text())
                else:
                    st.survived += 1
                    if seq >= 0:
                        post_kill_heads.append((seq, h))
                if done % 10 == 0:
                    log(f"  {done}/{kills} kills ({mid}: {len(acked)} of {fed} fed sweeps "
                        f"recorded)")
                continue
            ended = next((e for e in reversed(events) if e.get("event") == "ended"), None)
            if child.returncode != 0 or not ended or ended.get("status") != "complete":
                if ended is None and child.returncode == 0 and fed < len(names):
                    continue
                st.finding("eds mission run exited by itself without completing", **replay,
                           run=runs, exit=child.returncode, last_events=events[-3:],
                           stderr=(mdir / "run.err").read_text(errors="replace")[-1500:])
                break
            complete = True
            marks = [e["_arrived"] for e in events if e.get("event") in ("started", "sweep")]
            if marks:
                report_s = max(0.5, 0.5 * report_s + 0.5 * (ended["_arrived"] - marks[-1]))
        st.bump("missions")
        st.bump("mission_runs", runs)
        # The mission as the ledger holds it.
        bundle = base / f"bundle-{mission_no}"
        good, verdict, why = export_verify(env, db, bundle, pub)
        v = ledger_verify(env, db)
        if v.status != "valid" or not good:
            st.finding("the ledger does not verify after a killed mission", **replay,
                       verify=v.status, detail=why)
            continue
        recs = bundle_records(bundle)
        mine = [r for r in recs if isinstance(r["payload"], dict)
                and r["payload"].get("mission") == mid]
        sweeps = [r for r in mine if r["kind"] == "sweep"]
        counts: dict[str, int] = {}
        for r in sweeps:
            counts[r["payload"].get("sweep")] = counts.get(r["payload"].get("sweep"), 0) + 1
        twice = {n: c for n, c in counts.items() if c > 1}
        missing = [f"{n}.ply" for n in names if f"{n}.ply" not in counts]
        if twice:
            st.finding("sweeps recorded more than once", **replay, sweeps=twice)
        if missing:
            st.records_lost += len(missing)
            st.finding("sweeps never recorded", **replay, sweeps=missing)
        by_seq = {r["sequence"]: r for r in recs}
        for name, seq in acked.items():
            r = by_seq.get(seq)
            if r is None or r["kind"] != "sweep" or r["payload"].get("sweep") != name:
                st.acked_missing += 1
                st.finding("a sweep acknowledged by an event is not at its sequence", **replay,
                           sweep=name, sequence=seq)
        anomalies = [r["payload"].get("anomaly") for r in mine if r["kind"] == "flag"]
        if len(anomalies) != len(set(anomalies)):
            st.finding("an anomaly was flagged twice", **replay, anomalies=anomalies)
        reports = [r for r in mine if r["kind"] == "report"]
        ends = [r for r in mine if r["kind"] == "mission_end"
                and r["payload"].get("status") == "complete"]
        if len(reports) != 1 or len(ends) != 1:
            st.finding("not exactly one report and one complete mission_end", **replay,
                       reports=len(reports), complete_ends=len(ends))
        out = mdir / "out"
        lacking = [f for f in ("report.json", "points.json", "heatmap.png", "plan.png",
                               "mission.json") if not (out / f).is_file()]
        if lacking:
            st.finding("the mission report is incomplete on disk", **replay, lacking=lacking)
        st.bump("sweeps_recorded", len(sweeps))
        st.bump("refused_sweeps", sum(1 for r in sweeps
                                      if r["payload"].get("status") == "refused"))
        st.bump("mission_starts", sum(1 for r in mine if r["kind"] == "mission_start"))
        st.bump("flags", len(anomalies))
        remove_tree(bundle)
    # Every head seen right after a kill is still in the final chain, with its hash.
    lost_heads = 0
    for seq, h in sorted(set(post_kill_heads))[-60:]:
        rec, _ = show(env, db, seq)
        if not rec or rec.get("record_hash") != h:
            lost_heads += 1
            st.finding("a record durable before a kill later changed or vanished",
                       sequence=seq, hash=h, now=rec.get("record_hash") if rec else None)
    st.records_lost += lost_heads
    st.extra["startup_s_estimate"] = round(startup, 2)
    st.extra["per_sweep_s_estimate"] = round(per_sweep, 2)
    st.extra["report_s_estimate"] = round(report_s, 2)


# ---------------------------------------------------------------------------- main

DEFAULTS = {  # (full, quick): trials, or kills for kill-*
    "powerloss": (240, 40),
    "diskfull": (25, 4),
    "clock": (12, 2),
    "kill-sync": (60, 8),
    "kill-mission": (60, 6),
}
RUNNERS = {
    "powerloss": campaign_powerloss,
    "diskfull": campaign_diskfull,
    "clock": campaign_clock,
    "kill-sync": campaign_kill_sync,
    "kill-mission": campaign_kill_mission,
}


def parse_ports(text: str) -> range:
    lo, _, hi = text.partition("-")
    return range(int(lo), int(hi or lo) + 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("campaign", choices=CAMPAIGNS + ("all",))
    ap.add_argument("--trials", type=int, help="trials (kills for kill-*) per campaign")
    ap.add_argument("--seed", type=int, help="seed (default: from the clock; printed)")
    ap.add_argument("--quick", action="store_true", help="CI size")
    ap.add_argument("--json", action="store_true", help="one JSON object per campaign")
    ap.add_argument("--bin-dir", type=Path,
                    default=Path(os.environ.get("EDS_BIN_DIR") or REPO / "target" / "debug"))
    ap.add_argument("--work-dir", type=Path, help="scratch folder (default: a new temp dir)")
    ap.add_argument("--ports", type=parse_ports, default=parse_ports("18100-18199"))
    ap.add_argument("--keep", action="store_true", help="leave the scratch folder behind")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    seed = a.seed if a.seed is not None else int(time.time() * 1000) % 1_000_000_007
    if a.work_dir:
        a.work_dir.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix="edge-", dir=a.work_dir))
    else:
        work = Path(tempfile.mkdtemp(prefix="eds-faults-edge-"))
    env = Env(a.bin_dir.resolve(), work, a.ports, a.verbose)
    names = CAMPAIGNS if a.campaign == "all" else (a.campaign,)
    log(f"edge faults: seed {seed} (replay: tools/faults/edge.py {a.campaign} --seed {seed}"
        f"{' --quick' if a.quick else ''}{f' --trials {a.trials}' if a.trials else ''}); "
        f"binaries {env.bin_dir}; scratch {work}")
    results: list[Stats] = []
    status = 0
    t_all = time.monotonic()
    try:
        for name in names:
            n = a.trials if a.trials is not None else DEFAULTS[name][1 if a.quick else 0]
            st = Stats(name, seed)
            rng = random.Random(f"{seed}:{name}")
            log(f"[{name}] {n} {'kills' if name.startswith('kill') else 'trials'}, seed {seed}")
            t0 = time.monotonic()
            try:
                RUNNERS[name](env, st, rng, n, a.quick)
            except HarnessError as e:
                st.extra["harness_error"] = str(e)[:2000]
                log(f"[{name}] harness error: {e}")
                status = max(status, 2)
            finally:
                env.stop_all()
            st.seconds = time.monotonic() - t0
            results.append(st)
            if a.json:
                print(json.dumps(st.as_json()), flush=True)
                log(st.summary())
            else:
                print(st.summary(), flush=True)
            if st.failed:
                status = max(status, 1) if status != 2 else 2
            if not a.keep:
                remove_tree(work / name)
    except KeyboardInterrupt:
        log("interrupted")
        status = 2
    finally:
        env.stop_all()
        for m in work.glob("diskfull/mnt-*"):
            umount(m)
        if not a.keep:
            remove_tree(work)
    log(f"edge faults: {len(results)} campaigns in {time.monotonic() - t_all:.1f} s, "
        f"{sum(s.bad for s in results)} bad, seed {seed}")
    if status == 1:
        log("FINDINGS: see the FINDING lines above")
    return status


if __name__ == "__main__":
    sys.exit(main())
