#!/usr/bin/env python3
"""Fault-injection campaigns against the EdgeSentry cloud ingest (`eds-cloud serve`).

Python 3.11, standard library only. The campaigns drive the real binaries (`eds`,
`eds-cloud`, `eds-verify`) against a moto server (S3 + SQS) and a Mosquitto broker that this
script starts itself, on 127.0.0.1, on ports of its own range (`--port-base`, default 18200:
moto on base+50, Mosquitto on base+51, eds-cloud replicas on base+0.., proxies on base+10..),
and stops again by PID. Nothing is installed; `infra/services.sh start` installs moto and
Mosquitto.

    python3 tools/faults/cloud.py all --quick --json
    python3 tools/faults/cloud.py s3-faults --trials 40 --seed 7
    python3 tools/faults/cloud.py race --minutes 10

Campaigns (see tools/faults/README.md, section "cloud"):

  s3-faults       a fault-injecting HTTP proxy in front of moto S3 (500, 503 SlowDown, 500
                  after the write, slow requests and answers, cut connections) under eds-cloud
  replica-kill    eds-cloud replicas over one bucket SIGKILLed at random and restarted while
                  devices sync through a load balancer
  race            two replicas behind a per-request round-robin proxy, devices pipelining
                  batches across both for --minutes, plus twin ledgers pushed at once
  broker-restart  the MQTT sink's broker (our own mosquitto) restarted (SIGTERM and SIGKILL)
                  during flag fan-out; every flag must reach a persistent subscriber
  sqs-throttle    SendMessage answered RequestThrottled / 5xx by a proxy in front of moto SQS
  replay          batches re-sent: duplicated, overlapping, out of order, concurrent, on two
                  replicas; checkpoints and blob chunks re-sent
  rollback        the rollback attack: a ledger restored from an older copy signs different
                  records; the cloud must refuse, keep evidence and its chain

Each campaign prints (with --json: one JSON object per line) a summary with at least
campaign, tried, survived, records_lost, acked_missing, duplicates, seed, seconds, ok.
Exit status: 0 every campaign held its invariants, 1 a campaign found a violation, 2 the
harness could not run.
"""

from __future__ import annotations

import argparse
import base64
import collections
import contextlib
import hashlib
import http.client
import io
import json
import os
import queue
import random
import re
import select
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
import traceback
import urllib.parse
import xml.etree.ElementTree as ET

REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
HOST = "127.0.0.1"
AWS_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_REGION": "us-east-1",
}


class HarnessError(Exception):
    """The harness itself could not run (exit 2)."""


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# BLAKE3 (pure Python; records and evidence objects are small)
# ---------------------------------------------------------------------------------------------

_IV = [0x6A09E667, 0xBB67AE85, 0x3C6EF372, 0xA54FF53A, 0x510E527F, 0x9B05688C, 0x1F83D9AB, 0x5BE0CD19]
_PERM = [2, 6, 3, 10, 7, 0, 4, 13, 1, 11, 12, 5, 9, 14, 15, 8]
_M32 = 0xFFFFFFFF
_CHUNK_START, _CHUNK_END, _PARENT, _ROOT = 1, 2, 4, 8


def _compress(cv, m, counter, block_len, flags):
    s = list(cv) + _IV[:4] + [counter & _M32, (counter >> 32) & _M32, block_len, flags]
    m = list(m)

    def g(a, b, c, d, x, y):
        s[a] = (s[a] + s[b] + x) & _M32
        v = s[d] ^ s[a]
        s[d] = ((v >> 16) | (v << 16)) & _M32
        s[c] = (s[c] + s[d]) & _M32
        v = s[b] ^ s[c]
        s[b] = ((v >> 12) | (v << 20)) & _M32
        s[a] = (s[a] + s[b] + y) & _M32
        v = s[d] ^ s[a]
        s[d] = ((v >> 8) | (v << 24)) & _M32
        s[c] = (s[c] + s[d]) & _M32
        v = s[b] ^ s[c]
        s[b] = ((v >> 7) | (v << 25)) & _M32

    for r in range(7):
        g(0, 4, 8, 12, m[0], m[1])
        g(1, 5, 9, 13, m[2], m[3])
        g(2, 6, 10, 14, m[4], m[5])
        g(3, 7, 11, 15, m[6], m[7])
        g(0, 5, 10, 15, m[8], m[9])
        g(1, 6, 11, 12, m[10], m[11])
        g(2, 7, 8, 13, m[12], m[13])
        g(3, 4, 9, 14, m[14], m[15])
        if r < 6:
            m = [m[i] for i in _PERM]
    for i in range(8):
        s[i] ^= s[i + 8]
        s[i + 8] ^= cv[i]
    return s


def _words(block: bytes):
    block = block + b"\0" * (64 - len(block))
    return list(struct.unpack("<16I", block))


def _chunk_output(chunk: bytes, counter: int):
    """(cv, words, counter, block_len, flags) of the last block of a chunk, not yet compressed."""
    blocks = [chunk[i:i + 64] for i in range(0, len(chunk), 64)] or [b""]
    cv = list(_IV)
    for i, b in enumerate(blocks[:-1]):
        cv = _compress(cv, _words(b), counter, 64, _CHUNK_START if i == 0 else 0)[:8]
    flags = _CHUNK_END | (_CHUNK_START if len(blocks) == 1 else 0)
    return (cv, _words(blocks[-1]), counter, len(blocks[-1]), flags)


def _parent_output(left, right):
    return (list(_IV), list(left) + list(right), 0, 64, _PARENT)


def _cv(out):
    cv, w, c, n, f = out
    return _compress(cv, w, c, n, f)[:8]


def blake3(data: bytes) -> bytes:
    """BLAKE3-256 of `data` (unkeyed)."""
    chunks = [data[i:i + 1024] for i in range(0, len(data), 1024)] or [b""]
    stack = []
    for idx, ch in enumerate(chunks[:-1]):
        cv = _cv(_chunk_output(ch, idx))
        total = idx + 1
        while total & 1 == 0:
            cv = _cv(_parent_output(stack.pop(), cv))
            total >>= 1
        stack.append(cv)
    out = _chunk_output(chunks[-1], len(chunks) - 1)
    while stack:
        out = _parent_output(stack.pop(), _cv(out))
    cv, w, _c, n, f = out
    return struct.pack("<8I", *_compress(cv, w, 0, n, f | _ROOT)[:8])


def blake3_hex(data: bytes) -> str:
    return blake3(data).hex()


# ---------------------------------------------------------------------------------------------
# Records and record streams (docs/formats.md §2, §3)
# ---------------------------------------------------------------------------------------------

KINDS = {1: "report", 2: "sweep", 3: "flag", 4: "mission_start", 5: "mission_end",
         6: "key_rotation", 7: "note"}


def parse_record(b: bytes) -> dict:
    """The fields the harness needs: kind, device, sequence, timestamp, prev hash, blobs."""
    p = 0

    def take(n):
        nonlocal p
        v = b[p:p + n]
        if len(v) != n:
            raise ValueError("truncated record")
        p += n
        return v

    def str8():
        return take(take(1)[0]).decode("utf-8", "replace")

    if take(4) != b"EDSR":
        raise ValueError("bad record magic")
    take(1)
    kind = take(1)[0]
    device = str8()
    take(16)
    seq, ts = struct.unpack(">QQ", take(16))
    prev = take(32).hex()
    str8()
    if take(1)[0]:
        str8()
        take(32)
    str8()
    blobs = []
    for _ in range(take(1)[0]):
        name = str8()
        media = str8()
        (length,) = struct.unpack(">Q", take(8))
        blobs.append({"name": name, "media_type": media, "length": length, "blake3": take(32).hex()})
    (plen,) = struct.unpack(">I", take(4))
    payload = take(plen)
    return {"kind": KINDS.get(kind, str(kind)), "device": device, "sequence": seq,
            "timestamp_ms": ts, "prev_hash": prev, "blobs": blobs, "payload": payload}


def stream_frames(data: bytes) -> list[bytes]:
    """The records of a record stream (`EDSRECS1` || (u32 BE length || record)*)."""
    if data[:8] != b"EDSRECS1":
        raise ValueError(f"not a record stream: {data[:16]!r}")
    out, p = [], 8
    while p < len(data):
        (n,) = struct.unpack(">I", data[p:p + 4])
        out.append(data[p + 4:p + 4 + n])
        p += 4 + n
    return out


def make_stream(records: list[bytes]) -> bytes:
    return b"EDSRECS1" + b"".join(struct.pack(">I", len(r)) + r for r in records)


# ---------------------------------------------------------------------------------------------
# Plain HTTP
# ---------------------------------------------------------------------------------------------

def http_request(method: str, url: str, body: bytes | None = None, headers: dict | None = None,
                 timeout: float = 60.0) -> tuple[int, dict, bytes]:
    """One request on a fresh connection: (status, lower-cased headers, body)."""
    u = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port or 80, timeout=timeout)
    try:
        path = u.path or "/"
        if u.query:
            path += "?" + u.query
        h = dict(headers or {})
        if body is not None and "Content-Length" not in h:
            h["Content-Length"] = str(len(body))
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        data = r.read()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, data
    finally:
        conn.close()


def http_json(method: str, url: str, body: bytes | None = None, headers: dict | None = None,
              timeout: float = 60.0) -> tuple[int, object]:
    status, _h, data = http_request(method, url, body, headers, timeout)
    try:
        return status, json.loads(data) if data else None
    except ValueError:
        return status, {"raw": data[:500].decode("utf-8", "replace")}


def wait_until(pred, timeout: float, interval: float = 0.2, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        try:
            v = pred()
            if v:
                return v
        except (OSError, http.client.HTTPException):
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f}s waiting for {what}")
        time.sleep(interval)


# ---- the cloud's API -------------------------------------------------------------------------

def cloud_head(url: str, device: str) -> dict | None:
    status, v = http_json("GET", f"{url}/v1/devices/{device}/head", timeout=60)
    if status == 200:
        return v
    if status == 404 and isinstance(v, dict) and v.get("error", {}).get("code") == "no_records":
        return None
    raise HarnessError(f"GET {url} head of {device}: {status} {v}")


def cloud_records(url: str, device: str) -> list[bytes]:
    status, _h, data = http_request("GET", f"{url}/v1/devices/{device}/records?from=0", timeout=300)
    if status == 404:
        return []
    if status != 200:
        raise HarnessError(f"GET records of {device}: {status} {data[:300]!r}")
    return stream_frames(data)


def cloud_metrics(url: str) -> dict[str, float]:
    status, _h, data = http_request("GET", f"{url}/metrics", timeout=30)
    if status != 200:
        return {}
    out = {}
    for line in data.decode().splitlines():
        if not line or line.startswith("#"):
            continue
        name, _, value = line.rpartition(" ")
        try:
            out[name] = float(value)
        except ValueError:
            pass
    return out


def metrics_sum(m: dict[str, float], prefix: str) -> float:
    return sum(v for k, v in m.items() if k == prefix or k.startswith(prefix + "{"))


def post_records(url: str, device: str, records: list[bytes], timeout: float = 120):
    return http_json("POST", f"{url}/v1/devices/{device}/records", make_stream(records),
                     {"Content-Type": "application/vnd.edgesentry.records"}, timeout)


# ---- S3 (moto), unsigned path-style requests ---------------------------------------------------

_S3NS = "{http://s3.amazonaws.com/doc/2006-03-01/}"


def _aws_headers(service: str) -> dict:
    # moto does not check signatures; it reads the region and access key from this header.
    day = time.strftime("%Y%m%d", time.gmtime())
    return {
        "Authorization": f"AWS4-HMAC-SHA256 Credential=testing/{day}/us-east-1/{service}/aws4_request, "
                         "SignedHeaders=host;x-amz-date, Signature=0",
        "x-amz-date": time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()),
    }


class S3:
    def __init__(self, endpoint: str):
        self.endpoint = endpoint.rstrip("/")
        u = urllib.parse.urlsplit(self.endpoint)
        self.host, self.port = u.hostname, u.port or 80
        self.local = threading.local()

    def _get(self, path: str, query: dict | None = None, method: str = "GET"):
        target = f"/{path}"
        if query is not None:
            target += "?" + urllib.parse.urlencode(query)
        for attempt in range(2):  # one persistent connection per thread; reconnect once
            conn = getattr(self.local, "conn", None)
            if conn is None:
                conn = self.local.conn = http.client.HTTPConnection(self.host, self.port, timeout=120)
            try:
                conn.request(method, target, headers=_aws_headers("s3"))
                r = conn.getresponse()
                data = r.read()
                if r.will_close:
                    conn.close()
                    self.local.conn = None
                return r.status, {k.lower(): v for k, v in r.getheaders()}, data
            except (OSError, http.client.HTTPException):
                conn.close()
                self.local.conn = None
                if attempt:
                    raise

    def keys(self, bucket: str, prefix: str = "") -> list[str]:
        out, token = [], None
        while True:
            q = {"list-type": "2", "prefix": prefix, "max-keys": "1000"}
            if token:
                q["continuation-token"] = token
            status, _h, data = self._get(bucket, q)
            if status != 200:
                raise HarnessError(f"S3 list {bucket}/{prefix}: {status} {data[:300]!r}")
            root = ET.fromstring(data)
            out += [c.findtext(f"{_S3NS}Key") for c in root.findall(f"{_S3NS}Contents")]
            if root.findtext(f"{_S3NS}IsTruncated") == "true":
                token = root.findtext(f"{_S3NS}NextContinuationToken")
            else:
                return out

    def versions(self, bucket: str, prefix: str = "") -> dict[str, int]:
        """Key -> number of versions (delete markers counted) under prefix."""
        return {k: len(v) for k, v in self.version_ids(bucket, prefix).items()}

    def get_version(self, bucket: str, key: str, version_id: str) -> bytes | None:
        status, _h, data = self._get(f"{bucket}/{urllib.parse.quote(key)}", {"versionId": version_id})
        return data if status == 200 else None

    def version_ids(self, bucket: str, prefix: str = "") -> dict[str, list[str]]:
        """Key -> version ids (delete markers as "delete-marker:<id>") under prefix."""
        counts: dict[str, list[str]] = collections.defaultdict(list)
        km, vm = None, None
        while True:
            q = {"versions": "", "prefix": prefix, "max-keys": "1000"}
            if km is not None:
                q["key-marker"] = km
                if vm:
                    q["version-id-marker"] = vm
            status, _h, data = self._get(bucket, q)
            if status != 200:
                raise HarnessError(f"S3 versions {bucket}/{prefix}: {status} {data[:300]!r}")
            root = ET.fromstring(data)
            for tag in ("Version", "DeleteMarker"):
                for v in root.findall(f"{_S3NS}{tag}"):
                    vid = v.findtext(f"{_S3NS}VersionId") or ""
                    counts[v.findtext(f"{_S3NS}Key")].append(vid if tag == "Version" else f"delete-marker:{vid}")
            if root.findtext(f"{_S3NS}IsTruncated") == "true":
                km = root.findtext(f"{_S3NS}NextKeyMarker")
                vm = root.findtext(f"{_S3NS}NextVersionIdMarker")
            else:
                return dict(counts)

    def get(self, bucket: str, key: str) -> bytes | None:
        status, _h, data = self._get(f"{bucket}/{urllib.parse.quote(key)}")
        if status == 404:
            return None
        if status != 200:
            raise HarnessError(f"S3 get {bucket}/{key}: {status}")
        return data

    def head(self, bucket: str, key: str) -> dict:
        status, h, _ = self._get(f"{bucket}/{urllib.parse.quote(key)}", method="HEAD")
        return {"status": status, **{k: v for k, v in h.items() if k.startswith("x-amz-object-lock")}}


# ---- SQS (moto), JSON protocol -----------------------------------------------------------------

class SQS:
    def __init__(self, endpoint: str):
        self.endpoint = endpoint.rstrip("/")

    def call(self, action: str, params: dict) -> dict:
        h = _aws_headers("sqs")
        h.update({"Content-Type": "application/x-amz-json-1.0", "X-Amz-Target": f"AmazonSQS.{action}"})
        status, v = http_json("POST", self.endpoint + "/", json.dumps(params).encode(), h, 60)
        if status != 200:
            raise HarnessError(f"SQS {action}: {status} {v}")
        return v or {}

    def create_fifo(self, name: str) -> str:
        v = self.call("CreateQueue", {"QueueName": name, "Attributes": {
            "FifoQueue": "true", "ContentBasedDeduplication": "false"}})
        return v["QueueUrl"]

    def drain(self, queue_url: str, want: set[str], timeout: float) -> list[str]:
        """Receives and deletes messages until every hash in `want` arrived or `timeout`;
        returns the record_hash attribute of every message (with repeats)."""
        got: list[str] = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not want <= set(got):
            v = self.call("ReceiveMessage", {"QueueUrl": queue_url, "MaxNumberOfMessages": 10,
                                             "WaitTimeSeconds": 1, "MessageAttributeNames": ["All"]})
            msgs = v.get("Messages", [])
            for m in msgs:
                attr = m.get("MessageAttributes", {}).get("record_hash", {}).get("StringValue")
                if attr is None:
                    with contextlib.suppress(ValueError, KeyError):
                        attr = json.loads(m["Body"])["record_hash"]
                got.append(attr)
            if msgs:
                self.call("DeleteMessageBatch", {"QueueUrl": queue_url, "Entries": [
                    {"Id": str(i), "ReceiptHandle": m["ReceiptHandle"]} for i, m in enumerate(msgs)]})
        return got


# ---------------------------------------------------------------------------------------------
# Processes: every child is recorded and stopped by its PID, never by name
# ---------------------------------------------------------------------------------------------

class Procs:
    """Registry of the processes this harness started (each in its own session)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.live: dict[int, tuple[subprocess.Popen, str]] = {}

    def popen(self, args, name: str, **kw) -> subprocess.Popen:
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen(args, start_new_session=True, **kw)
        with self.lock:
            self.live[p.pid] = (p, name)
        return p

    def forget(self, p: subprocess.Popen):
        with self.lock:
            self.live.pop(p.pid, None)

    def stop(self, p: subprocess.Popen | None, sig=signal.SIGTERM, wait: float = 10.0):
        if p is None:
            return
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, sig)
            try:
                p.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
                p.wait(timeout=30)
        self.forget(p)

    def stop_all(self):
        with self.lock:
            items = list(self.live.values())
        for p, _name in reversed(items):
            self.stop(p, signal.SIGTERM, wait=5)


PROCS = Procs()


def run(args, timeout: float = 600, env: dict | None = None, check: bool = False,
        name: str = "cmd") -> subprocess.CompletedProcess:
    """Runs a command to completion (registered while it runs)."""
    e = dict(os.environ)
    if env:
        e.update(env)
    p = PROCS.popen(args, name, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=e)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        PROCS.stop(p, signal.SIGKILL)
        out, err = p.communicate()
        raise HarnessError(f"{' '.join(map(str, args))[:200]}: timed out after {timeout}s")
    finally:
        PROCS.forget(p)
    cp = subprocess.CompletedProcess(args, p.returncode, out.decode("utf-8", "replace"),
                                     err.decode("utf-8", "replace"))
    if check and cp.returncode != 0:
        raise HarnessError(f"{' '.join(map(str, args))[:300]} exited {cp.returncode}: "
                           f"{cp.stderr.strip()[-800:]}")
    return cp


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
            return True
        except OSError:
            return False


def wait_port_free(port: int, timeout: float = 20):
    wait_until(lambda: port_free(port), timeout, 0.1, f"port {port} to be free")


class Env:
    """Settings shared by every campaign of one run."""

    def __init__(self, args):
        self.seed = args.seed
        self.quick = args.quick
        self.port_base = args.port_base
        self.bin_dir = resolve_bin_dir(args.bin_dir)
        self.work = os.path.abspath(args.work_dir or tempfile.mkdtemp(prefix="eds-faults-cloud-"))
        os.makedirs(self.work, exist_ok=True)
        self.keep = args.keep
        self.moto: Moto | None = None
        self.counter = 0
        self.json = args.json

    def bin(self, name: str) -> str:
        return os.path.join(self.bin_dir, name)

    def port(self, offset: int) -> int:
        p = self.port_base + offset
        if not self.port_base <= p < self.port_base + 100:
            raise HarnessError(f"port offset {offset} outside the range")
        return p

    def unique(self, tag: str) -> str:
        self.counter += 1
        return f"{tag}-{self.seed}-{self.counter}-{int(time.time() * 1000) % 10**8}".lower()

    def dir(self, *parts: str) -> str:
        d = os.path.join(self.work, *parts)
        os.makedirs(d, exist_ok=True)
        return d

    def ensure_moto(self) -> "Moto":
        if self.moto is None:
            self.moto = Moto(self, self.port(50))
        return self.moto


def resolve_bin_dir(arg: str | None) -> str:
    d = arg or os.environ.get("EDS_BIN_DIR") or os.path.join(REPO, "target", "debug")
    d = os.path.abspath(d)
    for name in ("eds", "eds-cloud", "eds-verify"):
        if not os.access(os.path.join(d, name), os.X_OK):
            raise HarnessError(f"{d}/{name} is not an executable (--bin-dir, EDS_BIN_DIR)")
    return d


# ---------------------------------------------------------------------------------------------
# moto, Mosquitto, a subscriber
# ---------------------------------------------------------------------------------------------

class Moto:
    """Our own moto server (S3 + SQS) on 127.0.0.1:PORT."""

    def __init__(self, env: Env, port: int):
        self.port = port
        self.url = f"http://{HOST}:{port}"
        exe = shutil.which("moto_server")
        cmd = [exe] if exe else [sys.executable, "-m", "moto.server"]
        if not port_free(port):
            raise HarnessError(f"port {port} is taken: another moto? (choose --port-base)")
        self.log = os.path.join(env.work, f"moto-{port}.log")
        self.proc = PROCS.popen(cmd + ["-H", HOST, "-p", str(port)], "moto",
                                stdout=open(self.log, "ab"), stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: self.proc.poll() is None and http_request("GET", self.url + "/", timeout=2)[0] == 200,
                       90, 0.3, "moto")
        except TimeoutError:
            raise HarnessError(f"moto did not start (infra/services.sh start installs it); {self.log}")
        self.s3 = S3(self.url)
        self.sqs = SQS(self.url)

    def stop(self):
        PROCS.stop(self.proc)

    def rss_kb(self):
        return rss_kb(self.proc.pid)


def mosquitto_bin() -> str:
    return shutil.which("mosquitto") or "/usr/sbin/mosquitto"


class Broker:
    """Our own Mosquitto with its own config file and persistence folder."""

    def __init__(self, env: Env, port: int, tag: str):
        self.port = port
        self.dir = env.dir(f"mqtt-{tag}")
        os.chmod(self.dir, 0o777)  # as root, mosquitto drops to its own user
        self.conf = os.path.join(self.dir, "mosquitto.conf")
        with open(self.conf, "w") as f:
            f.write(
                "# Written by tools/faults/cloud.py\n"
                "per_listener_settings false\n"
                f"listener {port} {HOST}\n"
                "allow_anonymous true\n"
                "persistence true\n"
                f"persistence_location {self.dir}/\n"
                "autosave_interval 1\n"
                "autosave_on_changes true\n"
                "max_queued_messages 100000\n"
                "log_dest stdout\n"
                "log_type error\nlog_type warning\nlog_type notice\nlog_type information\n")
        self.log = os.path.join(self.dir, "mosquitto.log")
        self.proc = None
        self.start()

    def start(self):
        wait_port_free(self.port)
        self.proc = PROCS.popen([mosquitto_bin(), "-c", self.conf], "mosquitto",
                                stdout=open(self.log, "ab"), stderr=subprocess.STDOUT)
        wait_until(self.answers, 30, 0.1, "mosquitto")

    def answers(self) -> bool:
        if self.proc.poll() is not None:
            raise HarnessError(f"mosquitto exited {self.proc.returncode}; see {self.log}")
        with socket.socket() as s:
            s.settimeout(1)
            return s.connect_ex((HOST, self.port)) == 0

    def stop(self, sig=signal.SIGTERM):
        PROCS.stop(self.proc, sig)
        self.proc = None


class Subscriber:
    """`mosquitto_sub` with a persistent session (QoS 1, -c, fixed client id) on eds/flags/#,
    restarted when it exits; collects (record_hash, arrival) of every message."""

    def __init__(self, port: int, client_id: str, topic: str = "eds/flags/#"):
        self.port, self.client_id, self.topic = port, client_id, topic
        self.lock = threading.Lock()
        self.got: list[tuple[str, float, bool]] = []  # (record_hash, time, provisional)
        self.subacks = 0
        self.restarts = 0
        self.stopping = False
        self.proc = None
        self._spawn()
        wait_until(lambda: self.subacks > 0, 20, 0.05, "mosquitto_sub SUBACK")
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _spawn(self):
        cmd = ["mosquitto_sub", "-h", HOST, "-p", str(self.port), "-t", self.topic, "-v", "-d",
               "-q", "1", "-c", "-i", self.client_id, "-k", "5"]
        if shutil.which("stdbuf"):
            cmd = ["stdbuf", "-oL"] + cmd
        self.proc = PROCS.popen(cmd, "mosquitto_sub", stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        threading.Thread(target=self._read, args=(self.proc,), daemon=True).start()

    def _read(self, proc):
        for raw in proc.stdout:
            line = raw.decode("utf-8", "replace").rstrip("\n")
            if "received SUBACK" in line:
                self.subacks += 1
            elif line.startswith("eds/flags/") and " " in line:
                payload = line.split(" ", 1)[1]
                with contextlib.suppress(ValueError):
                    v = json.loads(payload)
                    with self.lock:
                        self.got.append((v.get("record_hash"), time.time(), bool(v.get("provisional"))))

    def _watch(self):
        while not self.stopping:
            if self.proc.poll() is not None and not self.stopping:
                PROCS.forget(self.proc)
                self.restarts += 1
                time.sleep(0.5)
                with contextlib.suppress(OSError):
                    self._spawn()
            time.sleep(0.2)

    def hashes(self) -> collections.Counter:
        with self.lock:
            return collections.Counter(h for h, _t, _p in self.got)

    def wait_for(self, want: set[str], timeout: float) -> set[str]:
        """Waits until every hash of `want` arrived; returns the missing ones."""
        deadline = time.monotonic() + timeout
        while True:
            missing = want - set(self.hashes())
            if not missing or time.monotonic() > deadline:
                return missing
            time.sleep(0.3)

    def stop(self):
        self.stopping = True
        PROCS.stop(self.proc)


# ---------------------------------------------------------------------------------------------
# eds-cloud
# ---------------------------------------------------------------------------------------------

def toml_str(s: str) -> str:
    return json.dumps(s)


def cloud_config(path: str, *, port: int, cloud_key: str, store: dict, devices: dict[str, str],
                 mqtt: dict | None = None, sqs: dict | None = None, extra: str = "") -> str:
    """Writes an eds-cloud config. store: {"kind": "local", "dir"} or {"kind": "s3", "bucket",
    "endpoint"}; devices: id -> public key hex; mqtt: {"port", "client_id"}; sqs: {"queue_url",
    "endpoint"}."""
    t = [f"listen = {toml_str(f'{HOST}:{port}')}", f"cloud_key = {toml_str(cloud_key)}", "", "[store]"]
    if store["kind"] == "local":
        t += ['kind = "local"', f"dir = {toml_str(store['dir'])}"]
    else:
        t += ['kind = "s3"', f"bucket = {toml_str(store['bucket'])}",
              f"endpoint = {toml_str(store['endpoint'])}", 'region = "us-east-1"',
              "force_path_style = true", "retention_days = 1", "create_bucket = true"]
    t.append("")
    t.append(extra)
    for dev, key in devices.items():
        t += ["[[devices]]", f"id = {toml_str(dev)}", f"keys = [{{ public_key = {toml_str(key)} }}]", ""]
    if mqtt or sqs:
        t += ["[flags]", "retry_interval_secs = 1", ""]
    if mqtt:
        t += ["[flags.mqtt]", f"host = {toml_str(HOST)}", f"port = {mqtt['port']}",
              f"client_id = {toml_str(mqtt['client_id'])}", ""]
    if sqs:
        t += ["[flags.sqs]", f"queue_url = {toml_str(sqs['queue_url'])}",
              f"endpoint = {toml_str(sqs['endpoint'])}", 'region = "us-east-1"', ""]
    with open(path, "w") as f:
        f.write("\n".join(t) + "\n")
    return path


class Replica:
    """One `eds-cloud serve` on a fixed port; SIGKILL and restart keep the port."""

    def __init__(self, env: Env, config: str, port: int, name: str):
        self.env, self.config, self.port, self.name = env, config, port, name
        self.url = f"http://{HOST}:{port}"
        self.log = os.path.join(os.path.dirname(config), f"cloud-{name}.log")
        self.proc: subprocess.Popen | None = None
        self.starts = 0
        self.kills = 0

    def start(self, timeout: float = 60):
        wait_port_free(self.port)
        env = dict(os.environ, **AWS_ENV)
        env.setdefault("RUST_LOG", "info")
        err = open(self.log, "ab")
        self.proc = PROCS.popen([self.env.bin("eds-cloud"), "serve", "--config", self.config,
                                 "--listen", f"{HOST}:{self.port}"], f"eds-cloud {self.name}",
                                stdout=subprocess.PIPE, stderr=err, env=env)
        err.close()
        self.starts += 1
        line_q: "queue.Queue[str]" = queue.Queue()

        def reader(p):
            for raw in p.stdout:
                line_q.put(raw.decode("utf-8", "replace"))
            line_q.put("")

        threading.Thread(target=reader, args=(self.proc,), daemon=True).start()
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = line_q.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                line = None
            if line and line.startswith("listening on "):
                return self
            if line == "" or time.monotonic() > deadline or self.proc.poll() is not None:
                code = self.proc.poll()
                PROCS.stop(self.proc, signal.SIGKILL)
                raise HarnessError(f"eds-cloud {self.name} did not start (exit {code}); log {self.log}:\n"
                                   + tail(self.log, 15))

    def kill(self):
        if self.proc is not None:
            PROCS.stop(self.proc, signal.SIGKILL)
            self.kills += 1
            self.proc = None

    def stop(self):
        if self.proc is not None:
            PROCS.stop(self.proc, signal.SIGTERM, wait=15)
            self.proc = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def rss_kb(self):
        return rss_kb(self.proc.pid) if self.proc else None

    def log_text(self) -> str:
        try:
            with open(self.log, errors="replace") as f:
                return f.read()
        except OSError:
            return ""


def tail(path: str, n: int) -> str:
    try:
        with open(path, errors="replace") as f:
            return "".join(f.readlines()[-n:])
    except OSError:
        return ""


# ---------------------------------------------------------------------------------------------
# An HTTP/1.1 proxy: fault injection, round robin, observation
# ---------------------------------------------------------------------------------------------

class Request:
    __slots__ = ("method", "target", "headers", "body", "backend")

    def __init__(self, method, target, headers, body):
        self.method, self.target, self.headers, self.body = method, target, headers, body
        self.backend = None

    def header(self, name: str) -> str:
        name = name.lower()
        for k, v in self.headers:
            if k.lower() == name:
                return v
        return ""


class Response:
    __slots__ = ("status", "reason", "headers", "body")

    def __init__(self, status, reason, headers, body):
        self.status, self.reason, self.headers, self.body = status, reason, headers, body


class Fault:
    """What the proxy does to one request. kind: error (answer `status` without forwarding),
    post_error (forward, then answer `status` instead of the real answer), delay (wait, then
    forward), slow_answer (forward, wait, answer), reset (close without forwarding),
    post_reset (forward, then close without answering)."""

    def __init__(self, kind: str, status: int = 500, body: bytes = b"", headers=(), delay: float = 0.0,
                 label: str = ""):
        self.kind, self.status, self.body, self.headers, self.delay = kind, status, body, list(headers), delay
        self.label = label or kind


REASONS = {400: "Bad Request", 429: "Too Many Requests", 500: "Internal Server Error",
           502: "Bad Gateway", 503: "Service Unavailable", 200: "OK"}


PROXIES: list["Proxy"] = []


class Proxy:
    """A threaded HTTP/1.1 proxy on 127.0.0.1:port. `backends` is a list of ports; mode
    `first` forwards to the first live one, `rr` round-robins per request (a backend that
    refuses the connection is skipped: a load balancer's passive health check). `policy(req)`
    returns a Fault or None; `observer(req, resp, seconds)` sees every forwarded exchange."""

    def __init__(self, port: int, backends: list[int], mode: str = "first", policy=None, observer=None,
                 name: str = "proxy"):
        self.port, self.backends, self.mode = port, list(backends), mode
        self.policy, self.observer, self.name = policy, observer, name
        self.lock = threading.Lock()
        self.rr = 0
        self.faults = collections.Counter()
        self.requests = 0
        self.upstream_failures = 0
        self.stopping = False
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((HOST, port))
        self.sock.listen(512)
        self.url = f"http://{HOST}:{port}"
        self.conns: set[socket.socket] = set()
        PROXIES.append(self)
        threading.Thread(target=self._accept, daemon=True, name=f"{name}-accept").start()

    def _accept(self):
        while not self.stopping:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self.conns.add(c)
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    def close(self):
        self.stopping = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)  # wakes the thread blocked in accept()
        with contextlib.suppress(OSError):
            self.sock.close()
        with self.lock:
            conns = list(self.conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
                c.close()

    # -- one client connection ---------------------------------------------------------------

    def _serve(self, c: socket.socket):
        rf = c.makefile("rb")
        upstream: dict[int, http.client.HTTPConnection] = {}
        try:
            while not self.stopping:
                req = self._read_request(rf, c)
                if req is None:
                    return
                with self.lock:
                    self.requests += 1
                fault = self.policy(req) if self.policy else None
                if fault is not None:
                    with self.lock:
                        self.faults[fault.label] += 1
                if fault is not None and fault.kind == "reset":
                    return
                if fault is not None and fault.kind == "error":
                    self._write(c, req, Response(fault.status, REASONS.get(fault.status, "Error"),
                                                 fault.headers, fault.body))
                    continue
                if fault is not None and fault.kind == "delay":
                    time.sleep(fault.delay)
                t0 = time.monotonic()
                resp = self._forward(req, upstream)
                dt = time.monotonic() - t0
                if resp is None:
                    return  # the backend died mid-request: the client sees the cut
                if self.observer:
                    try:
                        self.observer(req, resp, dt)
                    except Exception:  # noqa: BLE001 - an observer must not break the proxy
                        traceback.print_exc()
                if fault is not None:
                    if fault.kind == "post_reset":
                        return
                    if fault.kind == "post_error":
                        resp = Response(fault.status, REASONS.get(fault.status, "Error"), fault.headers, fault.body)
                    elif fault.kind == "slow_answer":
                        time.sleep(fault.delay)
                self._write(c, req, resp)
                if req.header("connection").lower() == "close":
                    return
        except (OSError, ValueError, http.client.HTTPException):
            return
        finally:
            for u in upstream.values():
                with contextlib.suppress(Exception):
                    u.close()
            with self.lock:
                self.conns.discard(c)
            with contextlib.suppress(OSError):
                c.close()

    def _read_request(self, rf, c) -> Request | None:
        line = rf.readline(65537)
        if not line:
            return None
        while line in (b"\r\n", b"\n"):
            line = rf.readline(65537)
            if not line:
                return None
        parts = line.decode("latin-1").split()
        if len(parts) != 3:
            return None
        method, target, _version = parts
        headers = []
        while True:
            h = rf.readline(65537)
            if h in (b"\r\n", b"\n", b""):
                break
            k, _, v = h.decode("latin-1").partition(":")
            headers.append((k.strip(), v.strip()))
        req = Request(method, target, headers, b"")
        if req.header("expect").lower() == "100-continue":
            c.sendall(b"HTTP/1.1 100 Continue\r\n\r\n")
        if "chunked" in req.header("transfer-encoding").lower():
            body = bytearray()
            while True:
                size = int(rf.readline(1024).split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while rf.readline(65537) not in (b"\r\n", b"\n", b""):
                        pass
                    break
                body += rf.read(size)
                rf.readline(16)
            req.body = bytes(body)
        elif req.header("content-length"):
            n = int(req.header("content-length"))
            req.body = rf.read(n)
            if len(req.body) != n:
                return None
        drop = {"expect", "transfer-encoding", "content-length", "connection", "keep-alive",
                "proxy-connection"}
        req.headers = [(k, v) for k, v in headers if k.lower() not in drop]
        if req.body or method in ("POST", "PUT", "PATCH"):
            req.headers.append(("Content-Length", str(len(req.body))))
        return req

    def _pick(self, tried: set[int]) -> int | None:
        with self.lock:
            order = list(range(len(self.backends)))
            if self.mode == "rr":
                start = self.rr % len(self.backends)
                self.rr += 1
                order = order[start:] + order[:start]
        for i in order:
            if i not in tried:
                return i
        return None

    def _forward(self, req: Request, upstream) -> Response | None:
        tried: set[int] = set()
        while True:
            i = self._pick(tried)
            if i is None:
                with self.lock:
                    self.upstream_failures += 1
                return None
            tried.add(i)
            conn = upstream.get(i)
            if conn is not None and conn.sock is not None:
                # A pooled connection the backend closed meanwhile reads as readable: drop it
                # (never re-send a request that may have reached the backend).
                r, _, _ = select.select([conn.sock], [], [], 0)
                if r:
                    conn.close()
                    conn = None
            fresh = conn is None or conn.sock is None
            if fresh:
                conn = http.client.HTTPConnection(HOST, self.backends[i], timeout=300)
                try:
                    conn.connect()
                except OSError:
                    upstream.pop(i, None)
                    continue  # refused before a byte was sent: try the next backend
                conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                upstream[i] = conn
            req.backend = i
            try:
                conn.putrequest(req.method, req.target, skip_host=True, skip_accept_encoding=True)
                for k, v in req.headers:
                    conn.putheader(k, v)
                conn.endheaders(req.body if req.body else None)
                r = conn.getresponse()
                body = r.read()
                headers = [(k, v) for k, v in r.getheaders()
                           if k.lower() not in ("transfer-encoding", "connection", "keep-alive")]
                if r.will_close:
                    conn.close()
                    upstream.pop(i, None)
                return Response(r.status, r.reason, headers, body)
            except (OSError, http.client.HTTPException):
                conn.close()
                upstream.pop(i, None)
                with self.lock:
                    self.upstream_failures += 1
                return None

    def _write(self, c: socket.socket, req: Request, resp: Response):
        out = [f"HTTP/1.1 {resp.status} {resp.reason}\r\n"]
        has_len = False
        for k, v in resp.headers:
            if k.lower() == "content-length":
                if req.method == "HEAD" or resp.status in (204, 304):
                    out.append(f"{k}: {v}\r\n")
                    has_len = True
                continue
            out.append(f"{k}: {v}\r\n")
        if not has_len and not (req.method == "HEAD" or resp.status in (204, 304)):
            out.append(f"Content-Length: {len(resp.body)}\r\n")
        out.append("\r\n")
        data = "".join(out).encode("latin-1")
        if req.method != "HEAD":
            data += resp.body
        c.sendall(data)


# ---------------------------------------------------------------------------------------------
# Devices: an edge ledger driven through the `eds` CLI
# ---------------------------------------------------------------------------------------------

def parse_json_out(text: str):
    text = text.strip()
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError:
        # the last line that is a JSON object
        for line in reversed(text.splitlines()):
            with contextlib.suppress(ValueError):
                return json.loads(line)
    return None


class Device:
    """A device: its key, its ledger, what the harness appended (hashes, flags)."""

    def __init__(self, env: Env, device_id: str, root: str):
        self.env, self.id = env, device_id
        self.root = root
        os.makedirs(root, exist_ok=True)
        self.db = os.path.join(root, "ledger")
        self.key = os.path.join(root, "device.key")
        self.files = os.path.join(root, "files")
        os.makedirs(self.files, exist_ok=True)
        self.lock = threading.RLock()
        if not os.path.exists(self.key):
            out = run([env.bin("eds"), "keygen", "--out", self.key], 60, check=True).stdout
            self.pub = re.search(r"public_key ([0-9a-f]{64})", out).group(1)
        else:
            with open(self.key + ".pub") as f:
                self.pub = f.read().strip()
        self.len = 0
        self.hashes: dict[int, str] = {}
        self.flags: dict[str, int] = {}   # record hash -> sequence
        self.appended_at: dict[int, float] = {}
        self.nfile = 0
        self.ledger_busy = 0

    def eds(self, args, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
        return run([self.env.bin("eds")] + [str(a) for a in args], timeout, env=env)

    def _ledger_cmd(self, args, timeout=600):
        """A ledger command, retried while another process holds the ledger (ledger_in_use)."""
        for _ in range(200):
            cp = self.eds(args, timeout)
            if cp.returncode == 0:
                return cp
            if "ledger_in_use" in cp.stderr or "in use" in cp.stderr:
                self.ledger_busy += 1
                time.sleep(0.2)
                continue
            raise HarnessError(f"eds {' '.join(map(str, args[:3]))} on {self.id} exited {cp.returncode}: "
                               f"{cp.stderr.strip()[-600:]}")
        raise HarnessError(f"{self.id}: ledger busy for too long")

    def _note(self, seq: int, h: str, kind: str):
        self.hashes[seq] = h
        self.appended_at[seq] = time.time()
        if kind == "flag":
            self.flags[h] = seq
        self.len = max(self.len, seq + 1)

    def stress(self, n: int, blob_bytes: int = 0):
        """Appends n sweep records in one group commit (each with its own blob when blob_bytes)."""
        with self.lock:
            cp = self._ledger_cmd(["ledger", "stress", "--db", self.db, "--key", self.key,
                                   "--device-id", self.id, "--batch", n, "--blob-bytes", blob_bytes,
                                   "--max-records", self.len + n])
            for m in re.finditer(r"acked (\d+) ([0-9a-f]{64})", cp.stdout):
                self._note(int(m.group(1)), m.group(2), "sweep")

    def append(self, kind: str, payload=None, blobs: list[tuple[str, bytes]] = ()) -> tuple[int, str]:
        with self.lock:
            args = ["ledger", "append", "--db", self.db, "--key", self.key, "--device-id", self.id,
                    "--kind", kind]
            if payload is not None:
                self.nfile += 1
                pf = os.path.join(self.files, f"payload-{self.nfile}.json")
                with open(pf, "wb") as f:
                    f.write(payload if isinstance(payload, bytes) else json.dumps(payload).encode())
                args += ["--payload-file", pf]
            paths = []
            for name, content in blobs:
                self.nfile += 1
                d = os.path.join(self.files, f"b{self.nfile}")
                os.makedirs(d, exist_ok=True)
                bp = os.path.join(d, name)
                with open(bp, "wb") as f:
                    f.write(content)
                args += ["--blob", bp]
                paths.append(bp)
            cp = self._ledger_cmd(args)
            seq = int(re.search(r"sequence (\d+)", cp.stdout).group(1))
            h = re.search(r"record_hash ([0-9a-f]{64})", cp.stdout).group(1)
            self._note(seq, h, kind)
            for bp in paths:  # the ledger keeps its own copy
                with contextlib.suppress(OSError):
                    os.remove(bp)
            return seq, h

    def flag(self, rng: random.Random, blob: bytes | None = None) -> str:
        payload = {"deviation_mm": round(10 + rng.random() * 40, 1),
                   "class": rng.choice(["crack", "dent", "corrosion", "displacement"]),
                   "location": {"x_m": round(rng.random() * 40, 2), "y_m": round(rng.random() * 12, 2),
                                "z_m": round(rng.random() * 3, 2)},
                   "nonce": rng.getrandbits(48)}
        blobs = [("photo.jpg", blob)] if blob else []
        return self.append("flag", payload, blobs)[1]

    def synthetic(self, hours: float, flag_every_s: int, reports: int, scan_bytes: int, heatmap_bytes: int,
                  json_bytes: int, seed: int, sweep_every_s: int = 2) -> dict:
        with self.lock:
            cp = self._ledger_cmd(["mission", "synthetic", "--db", self.db, "--key", self.key,
                                   "--device-id", self.id, "--hours", hours, "--sweep-every-s", sweep_every_s,
                                   "--flag-every-s", flag_every_s, "--reports", reports,
                                   "--scan-bytes", scan_bytes, "--heatmap-bytes", heatmap_bytes,
                                   "--report-json-bytes", json_bytes, "--seed", seed])
            summary = parse_json_out(cp.stdout) or {}
            self.len = summary.get("first_sequence", self.len) + summary.get("records", 0)
            self._synthetic_flags = summary.get("flags", [])
            # flag hashes: from the records themselves
            if summary.get("flags"):
                recs = self.records()
                for s in summary["flags"]:
                    self._note(s, blake3_hex(recs[s]), "flag")
            return summary

    def head(self) -> tuple[int, str] | None:
        with self.lock:
            cp = self._ledger_cmd(["ledger", "head", "--db", self.db], 60)
        if cp.stdout.strip() == "empty":
            return None
        seq = int(re.search(r"sequence (\d+)", cp.stdout).group(1))
        return seq, re.search(r"record_hash ([0-9a-f]{64})", cp.stdout).group(1)

    def records(self) -> list[bytes]:
        """Every record of the ledger, exported (`eds ledger export`)."""
        with self.lock:
            out = os.path.join(self.root, f"export-{time.time_ns()}")
            self._ledger_cmd(["ledger", "export", "--db", self.db, "--out", out], 600)
            with open(os.path.join(out, "bundle" if os.path.isdir(os.path.join(out, "bundle")) else "",
                                   "records.bin"), "rb") as f:
                recs = stream_frames(f.read())
            shutil.rmtree(out, ignore_errors=True)
            self.len = len(recs)
            return recs

    def all_flags(self) -> dict[str, int]:
        """Flag record hash -> sequence over the whole ledger (hashes the exported records)."""
        recs = self.records()
        out = {}
        for i, r in enumerate(recs):
            if r[5] == 3:  # kind byte: flag
                out[self.hashes.get(i) or blake3_hex(r)] = i
        self.flags.update(out)
        return out

    def push(self, url: str, extra=(), timeout: float = 900) -> dict:
        t0 = time.monotonic()
        cp = self.eds(["push", "--db", self.db, "--url", url, "--json"] + list(extra), timeout)
        return {"code": cp.returncode, "json": parse_json_out(cp.stdout) or {}, "stderr": cp.stderr,
                "seconds": time.monotonic() - t0, "tool": "push"}

    def sync(self, url: str, extra=(), timeout: float = 900) -> dict:
        t0 = time.monotonic()
        cp = self.eds(["sync", "--db", self.db, "--url", url, "--once", "--json"] + list(extra), timeout)
        return {"code": cp.returncode, "json": parse_json_out(cp.stdout) or {}, "stderr": cp.stderr,
                "seconds": time.monotonic() - t0, "tool": "sync"}


def acked_by(run_: dict) -> int:
    """How many records (from sequence 0) one push/sync run says the cloud acknowledged."""
    j = run_.get("json") or {}
    n = 0
    if run_["tool"] == "push":
        start = j.get("start_sequence")
        if isinstance(start, int):
            n = start + int(j.get("records_stored") or 0) + int(j.get("records_duplicate") or 0)
        if run_["code"] == 0 and isinstance(j.get("receipt"), dict):
            n = max(n, int(j["receipt"].get("size") or 0))
    else:
        n = int(j.get("cloud_records") or 0)
    return n


def error_code(run_: dict) -> str:
    if run_["code"] == 0:
        return "ok"
    e = (run_.get("json") or {}).get("error") or {}
    code = e.get("code") or "?"
    if e.get("status"):
        code += f"/{e['status']}"
    return f"exit{run_['code']}:{code}"


class Acks:
    """The highest record count acknowledged to each device (from the client's point of view)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.n: dict[str, int] = collections.defaultdict(int)
        self.history: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)

    def saw(self, device: str, n: int):
        with self.lock:
            if n > self.n[device]:
                self.n[device] = n
                self.history[device].append((time.time(), n))

    def latencies(self, devices: list["Device"]) -> list[float]:
        """Seconds from each record's append (by the harness) to its first acknowledgement."""
        out = []
        with self.lock:
            for d in devices:
                hist = self.history.get(d.id, [])
                j = 0
                for seq in sorted(d.appended_at):
                    while j < len(hist) and hist[j][1] <= seq:
                        j += 1
                    if j < len(hist):
                        out.append(max(0.0, hist[j][0] - d.appended_at[seq]))
        return out

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return dict(self.n)

    def observer(self):
        """A proxy observer recording every 200 answer to POST …/records (JSON acks)."""
        pat = re.compile(r"^/v1/devices/([^/]+)/records")

        def obs(req: Request, resp: Response, _dt: float):
            if req.method != "POST" or resp.status != 200:
                return
            m = pat.match(req.target)
            if not m:
                return
            with contextlib.suppress(ValueError, KeyError, TypeError):
                v = json.loads(resp.body)
                self.saw(urllib.parse.unquote(m.group(1)), int(v["head"]["records"]))
        return obs


def grow(dev: Device, rng: random.Random, scale: float = 1.0) -> dict:
    """Appends a random burst: sweeps (some with blobs), a flag (some with a photo), a report."""
    what = collections.Counter()
    r = rng.random()
    if r < 0.55:
        n = rng.randint(1, max(1, int(30 * scale)))
        blob = rng.choice([0, 0, 0, 2_000, 40_000])
        dev.stress(n, blob)
        what["sweeps"] += n
        if blob:
            what["blobs"] += n
    elif r < 0.85:
        for _ in range(rng.randint(1, 2)):
            photo = os.urandom(rng.choice([3_000, 60_000])) if rng.random() < 0.4 else None
            dev.flag(rng, photo)
            what["flags"] += 1
            what["blobs"] += 1 if photo else 0
    else:
        blobs = [("report.json", json.dumps({"r": rng.random(), "pad": "x" * rng.randint(100, 5000)}).encode()),
                 ("heatmap.png", b"\x89PNG\r\n\x1a\n" + os.urandom(rng.randint(1_000, int(300_000 * scale) + 1_000)))]
        dev.append("report", {"report": rng.getrandbits(32)}, blobs)
        what["reports"] += 1
        what["blobs"] += 2
    return dict(what)


# ---------------------------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------------------------

def fetch_bundle(url: str, device: str, into: str) -> str:
    status, _h, data = http_request("GET", f"{url}/v1/devices/{device}/bundle", timeout=600)
    if status != 200:
        raise HarnessError(f"GET bundle of {device}: {status} {data[:300]!r}")
    os.makedirs(into, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data)) as t:
        t.extractall(into, filter="data")
    return os.path.join(into, "bundle")


def eds_verify(env: Env, bundle: str, pubkey: str) -> tuple[int, dict]:
    cp = run([env.bin("eds-verify"), bundle, "--pubkey", pubkey, "--json"], 600)
    return cp.returncode, parse_json_out(cp.stdout) or {"stderr": cp.stderr[-500:]}


def store_records(store: dict, moto: Moto | None, device: str) -> list[bytes]:
    """The device's records as the store holds them, read directly (not through eds-cloud)."""
    if store["kind"] == "s3":
        keys = moto.s3.keys(store["bucket"], f"records/{device}/")
        return [moto.s3.get(store["bucket"], k) or b"" for k in sorted(keys)]
    d = os.path.join(store["dir"], "records", device)
    if not os.path.isdir(d):
        return []
    out = []
    for name in sorted(os.listdir(d)):
        with open(os.path.join(d, name), "rb") as f:
            out.append(f.read())
    return out


def store_keys(store: dict, moto: Moto | None, prefix: str) -> list[str]:
    if store["kind"] == "s3":
        return moto.s3.keys(store["bucket"], prefix)
    base = os.path.join(store["dir"], prefix)
    out = []
    if os.path.isdir(base):
        for dirpath, _dirs, files in os.walk(base):
            for f in files:
                out.append(os.path.relpath(os.path.join(dirpath, f), store["dir"]))
    return sorted(out)


def common_prefix(a: list[bytes], b: list[bytes]) -> int:
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


def acked_missing(acks: dict[str, int], store: dict, moto: Moto | None) -> tuple[int, dict]:
    """Records acknowledged to a device that the store does not hold (byte for byte), read
    straight from the store."""
    total, per = 0, {}
    for dev, n in acks.items():
        held = store_records(store, moto, dev)
        # The store is keyed by sequence: compare what it holds with itself only (the ledger
        # comparison is in verify_devices); acked records must all be present.
        missing = max(0, n - len(held))
        per[dev] = {"acked": n, "stored": len(held), "missing": missing}
        total += missing
    return total, per


def verify_devices(env: Env, url: str, devices: list[Device], store: dict, moto: Moto | None,
                   acks: dict[str, int] | None = None, bundles: bool = True,
                   expect_equivocations: bool = False) -> dict:
    """The end-of-campaign invariants for every device: the cloud holds exactly the ledger
    (byte for byte, through the API and in the store), once (one object and one version per
    sequence), nothing under equivocations/, and its bundle passes eds-verify."""
    res = {"records": 0, "records_lost": 0, "diverged": 0, "duplicates": 0, "extra": 0,
           "acked_missing": 0, "equivocation_objects": 0, "bundles_valid": 0, "bundles": 0,
           "problems": []}
    acks = acks or {}
    for dev in devices:
        t_dev = time.monotonic()
        ledger = dev.records()
        served = cloud_records(url, dev.id)
        held = store_records(store, moto, dev.id)
        res["records"] += len(ledger)
        p_served = common_prefix(ledger, served)
        p_held = common_prefix(ledger, held)
        lost = len(ledger) - min(p_served, p_held)
        res["records_lost"] += lost
        if lost:
            res["problems"].append(f"{dev.id}: ledger {len(ledger)} records, cloud serves {len(served)} "
                                   f"({p_served} identical), store holds {len(held)} ({p_held} identical)")
        if (len(served) > p_served) or (len(held) > p_held):
            res["diverged"] += 1
            res["problems"].append(f"{dev.id}: the cloud holds records that are not the ledger's")
        a = acks.get(dev.id, 0)
        miss = max(0, a - p_held)
        res["acked_missing"] += miss
        if miss:
            res["problems"].append(f"{dev.id}: {a} records acknowledged, {p_held} held")
        if store["kind"] == "s3":
            versions = moto.s3.version_ids(store["bucket"], f"records/{dev.id}/")
            dup = 0
            for k, vids in versions.items():
                if len(vids) < 2:
                    continue
                bodies = {moto.s3.get_version(store["bucket"], k, vid) for vid in vids}
                if len(bodies) == 1 and not any(v.startswith("delete-marker") for v in vids):
                    # Two identical versions: moto's If-None-Match is not atomic (two racing
                    # conditional PUTs can both succeed); AWS S3's is. Reported, not counted.
                    res["moto_double_writes"] = res.get("moto_double_writes", 0) + len(vids) - 1
                    res.setdefault("moto_double_write_keys", []).append(k)
                else:
                    dup += len(vids) - 1
            extra = len(versions) - len(ledger)
        else:
            dup = 0
            extra = len(held) - len(ledger)
        res["duplicates"] += dup
        res["extra"] += max(0, extra)
        if dup or extra > 0:
            res["problems"].append(f"{dev.id}: {dup} extra object versions, {extra} extra record objects")
        eq = store_keys(store, moto, f"equivocations/{dev.id}/")
        res["equivocation_objects"] += len(eq)
        if eq and not expect_equivocations:
            res["problems"].append(f"{dev.id}: unexpected equivocation evidence {eq[:3]}")
        if bundles and ledger:
            res["bundles"] += 1
            b = fetch_bundle(url, dev.id, os.path.join(dev.root, f"bundle-{time.time_ns()}"))
            code, v = eds_verify(env, b, dev.pub)
            if code == 0 and v.get("records_verified") == len(ledger):
                res["bundles_valid"] += 1
            else:
                res["problems"].append(f"{dev.id}: eds-verify exit {code}: "
                                       f"{json.dumps(v)[:300]}")
            shutil.rmtree(os.path.dirname(b), ignore_errors=True)
        log(f"verified {dev.id}: {len(ledger)} records in {time.monotonic() - t_dev:.1f}s")
    return res


def flag_check(sub: Subscriber, want: set[str], timeout: float) -> dict:
    missing = sub.wait_for(want, timeout)
    counts = sub.hashes()
    dup = sum(max(0, counts[h] - 1) for h in want)
    return {"flags": len(want), "flags_missing": len(missing), "flag_duplicate_deliveries": dup,
            "flags_missing_sample": sorted(missing)[:3]}


# ---------------------------------------------------------------------------------------------
# Campaign plumbing
# ---------------------------------------------------------------------------------------------

def new_result(name: str, env: Env) -> dict:
    return {"campaign": name, "tried": 0, "survived": 0, "records_lost": 0, "acked_missing": 0,
            "duplicates": 0, "seed": env.seed, "seconds": 0.0, "ok": False, "quick": env.quick,
            "problems": []}


def shared_broker(env: Env) -> tuple["Broker", "Subscriber"]:
    """The run's MQTT broker (base+51) and a persistent-session subscriber on eds/flags/#."""
    if getattr(env, "_broker", None) is None:
        env._broker = Broker(env, env.port(51), "shared")
        env._sub = Subscriber(env._broker.port, f"eds-faults-sub-{env.seed}-{os.getpid()}")
    return env._broker, env._sub


def make_devices(env: Env, root: str, prefix: str, n: int) -> list[Device]:
    return [Device(env, f"{prefix}-{i}", os.path.join(root, f"dev-{i}")) for i in range(n)]


def seed_ledgers(devices: list[Device], quick: bool, seed: int):
    """An initial backlog per device: a synthetic mission with flags and reports (blobs)."""
    for i, d in enumerate(devices):
        d.synthetic(hours=0.05 if quick else 0.15, flag_every_s=60, reports=1 if quick else 2,
                    scan_bytes=120_000, heatmap_bytes=30_000, json_bytes=4_000, seed=seed * 100 + i + 1)


def with_retries(fn, attempts: int = 10, pause: float = 0.5):
    last = None
    for _ in range(attempts):
        try:
            return fn()
        except (HarnessError, OSError, http.client.HTTPException) as e:
            last = e
            time.sleep(pause)
    raise HarnessError(f"gave up after {attempts} attempts: {last}")


def sync_until_ok(dev: Device, url: str, acks: Acks | None, codes: collections.Counter, tool: str,
                  extra=(), attempts: int = 8) -> dict:
    """Runs `eds push` or `eds sync --once` until it exits 0 (an operator's retry), at most
    `attempts` times; a refusal (exit 1) stops at once."""
    res = None
    n = 0
    for _ in range(attempts):
        n += 1
        if tool == "push":
            res = dev.push(url, extra)
        else:
            res = dev.sync(url, ["--give-up-after-s", "60"] + list(extra))
        if acks is not None:
            acks.saw(dev.id, acked_by(res))
        codes[error_code(res)] += 1
        if res["code"] in (0, 1):
            break
        time.sleep(0.3)
    res["attempts"] = n
    return res


def cloud_matches_ledger(url: str, dev: Device) -> bool:
    h = with_retries(lambda: cloud_head(url, dev.id), 20, 0.5)
    mine = dev.head()
    return (h is None and mine is None) or (h is not None and mine is not None and
                                            h["records"] == mine[0] + 1 and h["record_hash"] == mine[1])


def percentiles(xs: list[float], ps=(50, 99)) -> dict[str, float | None]:
    xs = sorted(xs)
    out = {}
    for p in ps:
        out[f"p{p}"] = round(xs[min(len(xs) - 1, int(len(xs) * p / 100))], 3) if xs else None
    return out


def status_counts(metrics: dict[str, float]) -> dict[str, int]:
    """eds_http_requests_total summed by status."""
    out: dict[str, int] = collections.Counter()
    for k, v in metrics.items():
        if k.startswith("eds_http_requests_total{"):
            m = re.search(r'status="(\d+)"', k)
            if m:
                out[m.group(1)] += int(v)
    return dict(sorted(out.items()))


def labelled(metrics: dict[str, float], name: str) -> dict[str, int]:
    out = {}
    for k, v in metrics.items():
        if k.startswith(name + "{"):
            out[k[len(name):]] = int(v)
        elif k == name:
            out[""] = int(v)
    return out


def merge_metrics(ms: list[dict[str, float]]) -> dict[str, float]:
    out: dict[str, float] = collections.Counter()
    for m in ms:
        for k, v in m.items():
            out[k] += v
    return dict(out)


def panics(replicas: list[Replica]) -> list[str]:
    out = []
    for r in replicas:
        for line in r.log_text().splitlines():
            if "panicked" in line or "stored_chain_invalid" in line:
                out.append(f"{r.name}: {line.strip()[:300]}")
    return out


def finish(res: dict, t0: float, extra_ok: bool = True) -> dict:
    res["seconds"] = round(time.monotonic() - t0, 1)
    res["ok"] = bool(extra_ok and res["tried"] > 0 and res["survived"] == res["tried"]
                     and res["records_lost"] == 0 and res["acked_missing"] == 0
                     and res["duplicates"] == 0 and not res["problems"])
    return res


# ---------------------------------------------------------------------------------------------
# 1. s3-faults
# ---------------------------------------------------------------------------------------------

def s3_error_body(code: str) -> bytes:
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<Error><Code>{code}</Code>'
            f"<Message>injected by tools/faults/cloud.py</Message><RequestId>faults</RequestId></Error>").encode()


def s3_fault_policy(rng: random.Random, quick: bool):
    lock = threading.Lock()
    xml = [("Content-Type", "application/xml")]
    d_lo, d_hi = (0.2, 1.0) if quick else (1.0, 5.0)
    table = [
        (0.05, lambda d: Fault("error", 500, s3_error_body("InternalError"), xml, label="500")),
        (0.05, lambda d: Fault("error", 503, s3_error_body("SlowDown"), xml, label="503 SlowDown")),
        (0.03, lambda d: Fault("post_error", 500, s3_error_body("InternalError"), xml, label="500 after the write")),
        (0.03, lambda d: Fault("delay", delay=d, label="slow request")),
        (0.02, lambda d: Fault("slow_answer", delay=d, label="slow answer")),
        (0.02, lambda d: Fault("reset", label="cut before")),
        (0.02, lambda d: Fault("post_reset", label="cut after the write")),
    ]
    if not quick:
        table.append((0.002, lambda d: Fault("delay", delay=32 + 4 * random.random(), label="stall > attempt timeout")))

    scale = 0.5 if quick else 1.0  # CI: half the rates

    def policy(req: Request):
        with lock:
            r, d = rng.random(), rng.uniform(d_lo, d_hi)
        acc = 0.0
        for p, mk in table:
            acc += p * scale
            if r < acc:
                return mk(d)
        return None
    return policy


def campaign_s3_faults(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("s3-faults", env)
    rng = random.Random(f"{env.seed}/s3-faults")
    moto = env.ensure_moto()
    _broker, sub = shared_broker(env)
    root = env.dir("s3-faults")
    n_dev = o.devices or (3 if env.quick else 6)
    rounds = o.trials or (2 * n_dev if env.quick else 6 * n_dev)
    devices = make_devices(env, root, env.unique("s3f"), n_dev)
    seed_ledgers(devices, env.quick, env.seed)
    bucket = env.unique("s3f")
    store = {"kind": "s3", "bucket": bucket, "endpoint": moto.url}
    proxy = Proxy(env.port(10), [moto.port], name="s3-fault-proxy")
    cfg = cloud_config(os.path.join(root, "cloud.toml"), port=env.port(0),
                       cloud_key=os.path.join(root, "cloud.key"),
                       store={"kind": "s3", "bucket": bucket, "endpoint": proxy.url},
                       devices={d.id: d.pub for d in devices},
                       mqtt={"port": env.port(51), "client_id": env.unique("s3f-cloud")})
    cloud = Replica(env, cfg, env.port(0), "s3f").start()
    proxy.policy = s3_fault_policy(random.Random(f"{env.seed}/s3-faults/policy"), env.quick)
    acks = Acks()
    codes: collections.Counter = collections.Counter()
    per_round = []
    lock = threading.Lock()
    jobs = [(i % n_dev, i) for i in range(rounds)]

    def device_worker(k: int):
        dev = devices[k]
        drng = random.Random(f"{env.seed}/s3-faults/{k}")
        for _dk, i in [j for j in jobs if j[0] == k]:
            grow(dev, drng)
            tool = "push" if (i // n_dev + k) % 2 == 0 else "sync"
            extra = ["--batch-records", str(drng.choice([5, 20, 100]))]
            r = sync_until_ok(dev, cloud.url, acks, codes, tool, extra)
            ok = r["code"] == 0 and cloud_matches_ledger(cloud.url, dev)
            with lock:
                per_round.append({"device": dev.id, "tool": tool, "ok": ok, "code": r["code"],
                                  "error": error_code(r)})

    threads = [threading.Thread(target=device_worker, args=(k,)) for k in range(n_dev)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    faulty_metrics = with_retries(lambda: cloud_metrics(cloud.url))
    # Cold loads under the same faults: a fresh replica rebuilds each device's state from the
    # bucket (a LIST and a GET per record) before it answers; how often does that fail?
    cold = Replica(env, cloud_config(os.path.join(root, "cloud-cold.toml"), port=env.port(1),
                                     cloud_key=os.path.join(root, "cloud.key"),
                                     store={"kind": "s3", "bucket": bucket, "endpoint": proxy.url},
                                     devices={d.id: d.pub for d in devices}), env.port(1), "s3f-cold")
    cold_loads = []
    try:
        proxy_policy, proxy.policy = proxy.policy, None
        cold.start()
        proxy.policy = proxy_policy
        for dev in devices:
            t1, tries, answers = time.monotonic(), 0, collections.Counter()
            while time.monotonic() - t1 < 120:
                tries += 1
                st, _b = http_json("GET", f"{cold.url}/v1/devices/{dev.id}/head", timeout=120)
                answers[st] += 1
                if st == 200:
                    break
            cold_loads.append({"records": dev.len, "requests": tries, "seconds": round(time.monotonic() - t1, 1),
                               "answers": dict(answers)})
    finally:
        cold.stop()
    res["cold_state_loads_under_faults"] = cold_loads
    proxy.policy = None  # faults off: what was acknowledged must be in the bucket already
    res["acked_missing"], per_dev = acked_missing(acks.snapshot(), store, moto)
    res["acked_records"] = sum(p["acked"] for p in per_dev.values())
    res["tried"] = len(per_round)
    res["survived"] = sum(1 for r in per_round if r["ok"])
    for dev in devices:  # a last, clean round for the receipts
        r = dev.push(cloud.url)
        if r["code"] != 0:
            res["problems"].append(f"{dev.id}: clean push after the faults exited {r['code']}: {error_code(r)}")
    v = verify_devices(env, cloud.url, devices, store, moto, acks.snapshot())
    flags = set().union(*[set(d.all_flags()) for d in devices])
    fc = flag_check(sub, flags, 60)
    m = cloud_metrics(cloud.url)
    res.update({
        "devices": n_dev, "records": v["records"], "records_lost": v["records_lost"],
        "duplicates": v["duplicates"] + v["extra"], "bundles_valid": f"{v['bundles_valid']}/{v['bundles']}",
        "faults_injected": dict(proxy.faults), "s3_requests": proxy.requests,
        "edge_run_results": dict(codes),
        "cloud_statuses_during_faults": status_counts(faulty_metrics),
        "rejected": labelled(m, "eds_records_rejected_total"),
        **fc,
    })
    if v.get("moto_double_writes"):
        res["moto_double_writes"] = v["moto_double_writes"]
        res["moto_double_write_keys"] = v["moto_double_write_keys"][:3]
    res["problems"] += v["problems"] + panics([cloud])
    non_503 = {s: n for s, n in res["cloud_statuses_during_faults"].items() if s.startswith("5") and s != "503"}
    if non_503:
        res["problems"].append(f"5xx other than 503 storage_unavailable: {non_503}")
    if fc["flags_missing"]:
        res["problems"].append(f"{fc['flags_missing']} flags never reached MQTT")
    failed_rounds = [r for r in per_round if not r["ok"]]
    if failed_rounds:
        res["failed_rounds"] = failed_rounds[:5]
    proxy.close()
    cloud.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# 2. replica-kill
# ---------------------------------------------------------------------------------------------

def replicas_over(env: Env, root: str, store: dict, devices: list[Device], n: int, tag: str,
                  mqtt: bool = True, first_port: int = 0) -> list[Replica]:
    out = []
    key = os.path.join(root, "cloud.key")  # one cloud key shared by the replicas
    for i in range(n):
        cfg = cloud_config(os.path.join(root, f"cloud-{i}.toml"), port=env.port(first_port + i), cloud_key=key,
                           store=store, devices={d.id: d.pub for d in devices},
                           mqtt={"port": env.port(51), "client_id": env.unique(f"{tag}-r{i}")} if mqtt else None)
        out.append(Replica(env, cfg, env.port(first_port + i), f"{tag}-{i}").start())
    return out


def campaign_replica_kill(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("replica-kill", env)
    rng = random.Random(f"{env.seed}/replica-kill")
    moto = env.ensure_moto()
    _broker, sub = shared_broker(env)
    root = env.dir("replica-kill")
    n_dev = o.devices or (3 if env.quick else 5)
    kills = o.trials or (8 if env.quick else 60)
    devices = make_devices(env, root, env.unique("rk"), n_dev)
    seed_ledgers(devices, env.quick, env.seed + 1)
    store = {"kind": "s3", "bucket": env.unique("rk"), "endpoint": moto.url}
    reps = replicas_over(env, root, store, devices, 2, "rk")
    acks = Acks()
    lb = Proxy(env.port(12), [r.port for r in reps], mode="rr", observer=acks.observer(), name="lb")
    stop = threading.Event()
    codes: collections.Counter = collections.Counter()
    rounds = collections.Counter()

    def device_worker(k: int):
        dev = devices[k]
        drng = random.Random(f"{env.seed}/replica-kill/{k}")
        i = 0
        while not stop.is_set():
            grow(dev, drng)
            tool = "sync" if (i + k) % 3 else "push"
            extra = ["--batch-records", str(drng.choice([5, 10, 50]))]
            if tool == "sync":
                extra += ["--acks", "json", "--workers", "3"]
            r = sync_until_ok(dev, lb.url, acks, codes, tool, extra, attempts=20)
            rounds["ok" if r["code"] == 0 else f"failed {error_code(r)}"] += 1
            i += 1

    threads = [threading.Thread(target=device_worker, args=(k,), daemon=True) for k in range(n_dev)]
    for t in threads:
        t.start()
    per_kill = []
    for k in range(kills):
        time.sleep(rng.uniform(0.2, 1.5) if env.quick else rng.uniform(0.3, 3.0))
        victims = reps if rng.random() < 0.15 else [rng.choice(reps)]
        before = acks.snapshot()
        cut_before = lb.upstream_failures
        for v in victims:
            v.kill()
        time.sleep(rng.uniform(0.0, 0.6))
        for v in victims:
            v.start()
        # Whatever was acknowledged before the kill must be in the bucket (sequences 0..n-1;
        # listed directly: reading it through a fresh replica replays the whole chain), and
        # the restarted replica must answer.
        missing = 0
        for dev in devices:
            n = before.get(dev.id, 0)
            if n:
                keys = set(moto.s3.keys(store["bucket"], f"records/{dev.id}/"))
                missing += sum(1 for s in range(n) if f"records/{dev.id}/{s:020}" not in keys)
        with_retries(lambda: http_json("GET", f"{victims[0].url}/healthz")[0] == 200 or None, 20, 0.2)
        per_kill.append({"victims": [v.name for v in victims], "missing": missing,
                         "cut_requests": lb.upstream_failures - cut_before})
        res["acked_missing"] += missing
    stop.set()
    for t in threads:
        t.join(timeout=900)
    res["tried"] = kills
    res["survived"] = sum(1 for p in per_kill if p["missing"] == 0)
    for dev in devices:
        r = sync_until_ok(dev, lb.url, acks, codes, "push", attempts=5)
        if r["code"] != 0:
            res["problems"].append(f"{dev.id}: final push exited {r['code']}: {error_code(r)}")
    v = verify_devices(env, lb.url, devices, store, moto, acks.snapshot())
    flags = set().union(*[set(d.all_flags()) for d in devices])
    fc = flag_check(sub, flags, 90)
    outbox_left = wait_outbox_empty(store, moto, 60)
    ms = merge_metrics([cloud_metrics(r.url) for r in reps])
    res.update({
        "devices": n_dev, "records": v["records"], "records_lost": v["records_lost"],
        "duplicates": v["duplicates"] + v["extra"],
        "acked_missing": res["acked_missing"] + v["acked_missing"],
        "bundles_valid": f"{v['bundles_valid']}/{v['bundles']}",
        "kills_during_a_request": sum(1 for p in per_kill if p["cut_requests"]),
        "requests_cut": sum(p["cut_requests"] for p in per_kill),
        "both_replicas_killed": sum(1 for p in per_kill if len(p["victims"]) == 2),
        "sync_rounds": dict(rounds), "edge_run_results": dict(codes),
        "side_effects_rechecked": int(metrics_sum(ms, "eds_side_effects_rechecked_records_total")),
        "tampered_versions_reported": int(metrics_sum(ms, "eds_tampered_object_versions_total")),
        "outbox_left": outbox_left, **fc,
    })
    if v.get("moto_double_writes"):
        res["moto_double_writes"] = v["moto_double_writes"]
        res["moto_double_write_keys"] = v["moto_double_write_keys"][:3]
    res["problems"] += v["problems"] + [p for p in panics(reps) if "panicked" in p]
    if fc["flags_missing"]:
        res["problems"].append(f"{fc['flags_missing']} flags never reached MQTT")
    if outbox_left:
        res["problems"].append(f"{outbox_left} outbox entries left")
    lb.close()
    for r in reps:
        r.stop()
    return finish(res, t0)


def wait_outbox_empty(store: dict, moto: Moto | None, timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while True:
        n = len(store_keys(store, moto, "outbox/"))
        if n == 0 or time.monotonic() > deadline:
            return n
        time.sleep(1)


# ---------------------------------------------------------------------------------------------
# 3. race
# ---------------------------------------------------------------------------------------------

class Watch:
    """A background `eds sync --watch`."""

    def __init__(self, env: Env, dev: Device, url: str, extra=()):
        self.dev = dev
        self.out = os.path.join(dev.root, f"watch-{time.time_ns()}.json")
        self.err = os.path.join(dev.root, f"watch-{time.time_ns()}.log")
        self.proc = PROCS.popen([env.bin("eds"), "sync", "--db", dev.db, "--url", url, "--watch", "--json",
                                 "--key", dev.key] + list(extra), f"eds sync --watch {dev.id}",
                                stdout=open(self.out, "wb"), stderr=open(self.err, "wb"))

    def stop(self) -> dict:
        PROCS.stop(self.proc, signal.SIGTERM, wait=60)
        with open(self.out, errors="replace") as f:
            j = parse_json_out(f.read()) or {}
        return {"code": self.proc.returncode, "json": j}


def campaign_race(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("race", env)
    moto = env.ensure_moto()
    _broker, sub = shared_broker(env)
    root = env.dir("race")
    minutes = o.minutes or (1.0 if env.quick else 10.0)
    n_dev = o.devices or (3 if env.quick else 6)
    lb_mode = getattr(o, "lb", None) or "rr"
    batch = "10" if env.quick else "5"
    pause = (1.0, 2.5) if env.quick else (0.3, 2.0)
    scale = 0.3 if env.quick else 0.5
    devices = make_devices(env, root, env.unique("race"), n_dev)
    twin = devices[0]           # pushed from two copies at once, one per replica
    twin_b = Device(env, twin.id, os.path.join(root, "twin-b"))
    twin_b.pub = twin.pub
    watchers = devices[1:]      # eds sync --watch through the round-robin proxy
    seed_ledgers(devices, True, env.seed + 2)
    store = {"kind": "s3", "bucket": env.unique("race"), "endpoint": moto.url}
    log(f"race: {n_dev} devices seeded")
    reps = replicas_over(env, root, store, devices, 2, "race")
    acks = Acks()
    lb = Proxy(env.port(12), [r.port for r in reps], mode="rr" if lb_mode == "rr" else "first",
               observer=acks.observer(), name="rr")
    watches = {d.id: Watch(env, d, lb.url, ["--acks", "json", "--workers", "4", "--batch-records", batch])
               for d in watchers}
    deadline = time.monotonic() + minutes * 60
    cycles: list[tuple[str, int]] = []
    lock = threading.Lock()
    twin_rounds = collections.Counter()

    def appender(dev: Device, k: int):
        drng = random.Random(f"{env.seed}/race/{k}")
        while time.monotonic() < deadline:
            time.sleep(drng.uniform(*pause))
            grow(dev, drng, scale)
            with lock:
                cycles.append((dev.id, dev.len))

    def twin_worker():
        drng = random.Random(f"{env.seed}/race/twin")
        while time.monotonic() < deadline:
            grow(twin, drng, scale)
            shutil.rmtree(twin_b.db, ignore_errors=True)
            shutil.copytree(twin.db, twin_b.db)
            out = {}

            def go(d, url, tag):
                out[tag] = d.push(url, ["--batch-records", str(drng.choice([3, 10, 30]))])

            ts = [threading.Thread(target=go, args=(twin, reps[0].url, "a")),
                  threading.Thread(target=go, args=(twin_b, reps[1].url, "b"))]
            for t in ts:
                t.start()
            for t in ts:
                t.join()
            for tag in ("a", "b"):
                acks.saw(twin.id, acked_by(out[tag]))
            ok = out["a"]["code"] == 0 and out["b"]["code"] == 0
            twin_rounds["ok" if ok else f"failed {error_code(out['a'])} {error_code(out['b'])}"] += 1
            with lock:
                cycles.append((twin.id, twin.len) if ok else (twin.id, -1))

    threads = [threading.Thread(target=appender, args=(d, k)) for k, d in enumerate(watchers)]
    threads.append(threading.Thread(target=twin_worker))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log("race: appends done, draining")
    # Drain: every watcher's ledger acknowledged.
    drain_t0 = time.monotonic()
    for d in watchers:
        try:
            wait_until(lambda: acks.snapshot().get(d.id, 0) >= d.len, 600, 0.5, f"{d.id} acknowledged")
        except TimeoutError as e:
            res["problems"].append(str(e))
    drain_s = time.monotonic() - drain_t0
    log(f"race: drained in {drain_s:.0f}s")
    watch_results = {d.id: watches[d.id].stop() for d in watchers}
    log("race: watches stopped")
    final_acks = acks.snapshot()
    res["tried"] = len(cycles)
    res["survived"] = sum(1 for dev_id, n in cycles if n >= 0 and final_acks.get(dev_id, 0) >= n)
    for d in devices:
        r = d.push(lb.url)
        if r["code"] != 0:
            res["problems"].append(f"{d.id}: final push exited {r['code']}: {error_code(r)}")
    log("race: final pushes done, verifying")
    v = verify_devices(env, lb.url, devices, store, moto, final_acks)
    log("race: verified")
    flags = set().union(*[set(d.all_flags()) for d in devices])
    fc = flag_check(sub, flags, 90)
    ms = merge_metrics([cloud_metrics(r.url) for r in reps])
    res.update({
        "minutes": minutes, "lb": lb_mode, "devices": n_dev, "records": v["records"],
        "records_lost": v["records_lost"],
        "ack_latency_s": percentiles(acks.latencies(watchers), (50, 90, 99)),
        "duplicates": v["duplicates"] + v["extra"], "acked_missing": v["acked_missing"],
        "bundles_valid": f"{v['bundles_valid']}/{v['bundles']}",
        "batch_posts": int(sum(n for k, n in ms.items() if k.startswith("eds_http_requests_total{")
                               and "records" in k and 'method="POST"' in k)),
        "twin_rounds": dict(twin_rounds),
        "watch_exits": {k: w["code"] for k, w in watch_results.items()},
        "watch_failures": sum(len(w["json"].get("failures") or []) if isinstance(w["json"].get("failures"), list)
                              else int(w["json"].get("failures") or 0) for w in watch_results.values()),
        "drain_seconds": round(drain_s, 1),
        "held_batches": int(metrics_sum(ms, "eds_batches_held_total")),
        "held_timeouts": int(metrics_sum(ms, "eds_batches_held_timeout_total")),
        "catch_up_records": int(metrics_sum(ms, "eds_device_state_catch_up_records_total")),
        "state_loads": int(metrics_sum(ms, "eds_device_state_loads_total")),
        "equivocations": int(metrics_sum(ms, "eds_equivocations_total")),
        "tampered_versions_reported": int(metrics_sum(ms, "eds_tampered_object_versions_total")),
        "rejected": labelled(ms, "eds_records_rejected_total"),
        "statuses": status_counts(ms), **fc,
    })
    if v.get("moto_double_writes"):
        res["moto_double_writes"] = v["moto_double_writes"]
        res["moto_double_write_keys"] = v["moto_double_write_keys"][:3]
    res["problems"] += v["problems"] + panics(reps)
    if res["equivocations"]:
        res["problems"].append(f"{res['equivocations']} equivocations counted while racing one history")
    if fc["flags_missing"]:
        res["problems"].append(f"{fc['flags_missing']} flags never reached MQTT")
    bad_exits = {k: c for k, c in res["watch_exits"].items() if c not in (0, -15)}
    if bad_exits:
        res["problems"].append(f"eds sync --watch exits {bad_exits}")
    lb.close()
    for r in reps:
        r.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# 4. broker-restart
# ---------------------------------------------------------------------------------------------

def campaign_broker_restart(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("broker-restart", env)
    rng = random.Random(f"{env.seed}/broker-restart")
    root = env.dir("broker-restart")
    restarts = o.trials or (4 if env.quick else 30)
    n_dev = o.devices or (2 if env.quick else 3)
    broker = Broker(env, env.port(52), "restart")
    sub = Subscriber(broker.port, f"eds-faults-restart-{env.seed}-{os.getpid()}")
    devices = make_devices(env, root, env.unique("br"), n_dev)
    for d in devices:
        d.append("mission_start", {"mission": "broker-restart"})
    store = {"kind": "local", "dir": os.path.join(root, "store")}
    cfg = cloud_config(os.path.join(root, "cloud.toml"), port=env.port(0), cloud_key=os.path.join(root, "cloud.key"),
                       store=store, devices={d.id: d.pub for d in devices},
                       mqtt={"port": broker.port, "client_id": env.unique("br-cloud")})
    cloud = Replica(env, cfg, env.port(0), "br").start()
    stop = threading.Event()
    created: list[tuple[str, float]] = []  # (flag hash, time pushed)
    lock = threading.Lock()
    codes: collections.Counter = collections.Counter()

    def pusher(k: int):
        dev = devices[k]
        drng = random.Random(f"{env.seed}/broker-restart/{k}")
        while not stop.is_set():
            hs = [dev.flag(drng) for _ in range(drng.randint(1, 3))]
            r = sync_until_ok(dev, cloud.url, None, codes, "push" if k % 2 == 0 else "sync",
                              ["--batch-records", "2"])
            with lock:
                created.extend((h, time.time()) for h in hs)
            if r["code"] != 0:
                with lock:
                    res["problems"].append(f"{dev.id}: push exited {r['code']}: {error_code(r)}")
            time.sleep(drng.uniform(0.05, 0.4))

    threads = [threading.Thread(target=pusher, args=(k,), daemon=True) for k in range(n_dev)]
    for t in threads:
        t.start()
    windows = []
    for i in range(restarts):
        time.sleep(rng.uniform(1.0, 3.0) if env.quick else rng.uniform(1.0, 6.0))
        sig = signal.SIGKILL if i % 2 else signal.SIGTERM
        t_down = time.time()
        broker.stop(sig)
        down = rng.uniform(0.3, 2.0) if env.quick else rng.uniform(0.3, 8.0)
        time.sleep(down)
        broker.start()
        windows.append({"at": t_down, "signal": "SIGKILL" if sig == signal.SIGKILL else "SIGTERM",
                        "down_s": round(down, 2)})
    time.sleep(2)
    stop.set()
    for t in threads:
        t.join(timeout=600)
    want = {h for h, _ in created}
    missing = sub.wait_for(want, 90)
    counts = sub.hashes()
    # A restart "survived" when every flag pushed between it and the next one arrived.
    bounds = [w["at"] for w in windows] + [float("inf")]
    for i, w in enumerate(windows):
        hs = {h for h, t in created if bounds[i] <= t < bounds[i + 1]}
        w["flags"] = len(hs)
        w["missing"] = len(hs & missing)
    before = {h for h, t in created if t < bounds[0]}
    res["tried"] = restarts
    res["survived"] = sum(1 for w in windows if w["missing"] == 0)
    m = cloud_metrics(cloud.url)
    lost_by_signal = collections.Counter()
    for w in windows:
        lost_by_signal[w["signal"]] += w["missing"]
    res.update({
        "devices": n_dev, "flags": len(want), "flags_missing": len(missing),
        "records_lost": len(missing), "flags_before_first_restart_missing": len(before & missing),
        "flags_missing_by_restart_signal": dict(lost_by_signal),
        "flag_duplicate_deliveries": sum(max(0, counts[h] - 1) for h in want),
        "mqtt_published": labelled(m, "eds_flags_published_total"),
        "mqtt_failed": labelled(m, "eds_flags_failed_total"),
        "outbox_left": len(store_keys(store, None, "outbox/")),
        "subscriber_restarts": sub.restarts, "subscriber_subacks": sub.subacks,
        "restarts": windows if not env.json else [f"{w['signal']} down {w['down_s']}s: {w['flags']} flags, "
                                                   f"{w['missing']} missing" for w in windows],
        "edge_run_results": dict(codes),
    })
    if missing:
        res["problems"].append(f"{len(missing)} of {len(want)} flags never reached the subscriber "
                               f"(e.g. {sorted(missing)[:2]})")
    res["problems"] += panics([cloud])
    cloud.stop()
    sub.stop()
    broker.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# 5. sqs-throttle
# ---------------------------------------------------------------------------------------------

def sqs_operation(req: Request) -> str:
    t = req.header("x-amz-target")
    if t:
        return t.rsplit(".", 1)[-1]
    if req.body:
        q = urllib.parse.parse_qs(req.body.decode("latin-1", "replace"))
        return (q.get("Action") or [""])[0]
    return ""


def sqs_fault_policy(rng: random.Random, state: dict):
    lock = threading.Lock()
    jsonh = [("Content-Type", "application/x-amz-json-1.0")]

    def err(code, status, sender=True):
        body = json.dumps({"__type": f"com.amazonaws.sqs#{code}", "message": "injected by tools/faults/cloud.py"}).encode()
        return Fault("error", status, body, jsonh + [("x-amzn-query-error", f"{code};{'Sender' if sender else 'Receiver'}")],
                     label=f"{code}/{status}")

    def policy(req: Request):
        op = sqs_operation(req)
        if op == "GetQueueAttributes" and state.get("throttle_checks"):
            return err("RequestThrottled", 400)
        if op != "SendMessage" or not state.get("on"):
            return None
        with lock:
            r = rng.random()
        if r < state.get("throttle", 0.5):
            return err("RequestThrottled", 400)
        if r < state.get("throttle", 0.5) + 0.1:
            return err("ServiceUnavailable", 503, False)
        if r < state.get("throttle", 0.5) + 0.15:
            return err("InternalError", 500, False)
        return None
    return policy


def campaign_sqs_throttle(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("sqs-throttle", env)
    moto = env.ensure_moto()
    root = env.dir("sqs-throttle")
    n_dev = o.devices or 2
    n_flags = o.trials or (20 if env.quick else 200)
    devices = make_devices(env, root, env.unique("sqs"), n_dev)
    queue_url = moto.sqs.create_fifo(env.unique("eds-faults") + ".fifo")
    state = {"on": True, "throttle": 0.5, "throttle_checks": True}
    proxy = Proxy(env.port(13), [moto.port], policy=sqs_fault_policy(random.Random(f"{env.seed}/sqs"), state),
                  name="sqs-proxy")
    store = {"kind": "local", "dir": os.path.join(root, "store")}
    cfg = cloud_config(os.path.join(root, "cloud.toml"), port=env.port(0), cloud_key=os.path.join(root, "cloud.key"),
                       store=store, devices={d.id: d.pub for d in devices},
                       sqs={"queue_url": queue_url, "endpoint": proxy.url})
    # Start-up while GetQueueAttributes is throttled: an outage, not a misconfiguration.
    cloud = Replica(env, cfg, env.port(0), "sqs")
    startup = {}
    try:
        cloud.start(timeout=60)
        st, body = http_json("GET", f"{cloud.url}/readyz")
        startup = {"started": True, "readyz_while_throttled": st,
                   "readyz_code": (body or {}).get("error", {}).get("code") if isinstance(body, dict) else None}
    except HarnessError as e:
        startup = {"started": False, "error": str(e)[:300]}
        res["problems"].append("eds-cloud refused to start while SQS throttled GetQueueAttributes")
        state["throttle_checks"] = False
        cloud.start()
    state["throttle_checks"] = False
    try:
        wait_until(lambda: http_json("GET", f"{cloud.url}/readyz")[0] == 200, 30, 0.5, "readyz")
        startup["ready_after_throttle"] = True
    except TimeoutError:
        startup["ready_after_throttle"] = False
    codes: collections.Counter = collections.Counter()
    drng = random.Random(f"{env.seed}/sqs/devices")
    made = 0
    while made < n_flags:
        for d in devices:
            for _ in range(min(drng.randint(1, 5), n_flags - made)):
                d.flag(drng)
                made += 1
            sync_until_ok(d, cloud.url, None, codes, "push")
    want = set().union(*[set(d.flags) for d in devices])
    # Flags wait in the outbox while throttled; keep throttling a while, then drain.
    time.sleep(2 if env.quick else 10)
    pending_while_throttled = len(store_keys(store, None, "outbox/"))
    outbox_left = wait_outbox_empty(store, None, 120 if env.quick else 300)
    got = moto.sqs.drain(queue_url, want, 60)
    state["on"] = False
    if outbox_left or not want <= set(got):
        outbox_left = wait_outbox_empty(store, None, 60)
        got += moto.sqs.drain(queue_url, want - set(got), 60)
    counts = collections.Counter(got)
    missing = want - set(got)
    m = cloud_metrics(cloud.url)
    res.update({
        "devices": n_dev, "flags": len(want), "flags_missing": len(missing), "records_lost": len(missing),
        "sqs_messages": len(got), "flag_duplicate_deliveries": sum(max(0, counts[h] - 1) for h in want),
        "faults_injected": dict(proxy.faults), "sqs_requests": proxy.requests,
        "outbox_pending_while_throttled": pending_while_throttled, "outbox_left": outbox_left,
        "published": labelled(m, "eds_flags_published_total"), "failed": labelled(m, "eds_flags_failed_total"),
        "startup": startup, "edge_run_results": dict(codes),
    })
    res["tried"] = len(want)
    res["survived"] = len(want) - len(missing)
    if missing:
        res["problems"].append(f"{len(missing)} flags never reached SQS")
    if outbox_left:
        res["problems"].append(f"{outbox_left} outbox entries left")
    res["problems"] += panics([cloud])
    proxy.close()
    cloud.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# 6. replay
# ---------------------------------------------------------------------------------------------

def export_bundle(dev: Device, dest: str) -> str:
    with dev.lock:
        dev._ledger_cmd(["ledger", "export", "--db", dev.db, "--out", dest])
    return dest


def campaign_replay(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("replay", env)
    rng = random.Random(f"{env.seed}/replay")
    moto = env.ensure_moto()
    _broker, sub = shared_broker(env)
    root = env.dir("replay")
    trials = o.trials or (20 if env.quick else 300)
    dev = make_devices(env, root, env.unique("rp"), 1)[0]
    dev.synthetic(hours=0.04 if env.quick else 0.5, flag_every_s=30, reports=2, scan_bytes=200_000,
                  heatmap_bytes=40_000, json_bytes=4_000, seed=env.seed + 3)
    kind = getattr(o, "store", None) or "s3"
    store = ({"kind": "s3", "bucket": env.unique("rp"), "endpoint": moto.url} if kind == "s3"
             else {"kind": "local", "dir": os.path.join(root, "store")})
    reps = replicas_over(env, root, store, [dev], 2, "rp")
    urls = [r.url for r in reps]
    problems = res["problems"]
    answers = collections.Counter()

    def send(url, recs):
        st, v = post_records(url, dev.id, recs)
        answers[f"{st} {v.get('error', {}).get('code', '') if isinstance(v, dict) else ''}".strip()] += 1
        return st, v

    def deliver(batches: list[tuple[int, list[bytes]]], copies: int) -> int:
        """Sends every batch `copies` times, in windows of consecutive batches shuffled and
        posted concurrently to random replicas; re-sends a batch answered sequence_gap (the
        client's rule). Returns the sum of `stored` over all answers."""
        stored = 0
        lk = threading.Lock()
        todo = [b for b in batches for _ in range(copies)]
        i = 0
        while i < len(todo):
            window = todo[i:i + rng.randint(2, 8)]
            i += len(window)
            rng.shuffle(window)
            retry = []

            def one(b):
                nonlocal stored
                time.sleep(rng.random() * 0.05)
                st, v = send(rng.choice(urls), b[1])
                with lk:
                    if st == 200:
                        stored += v["stored"]
                    elif st == 422 and v.get("error", {}).get("code") == "sequence_gap":
                        retry.append(b)
                    else:
                        problems.append(f"batch at {b[0]}: {st} {v}")

            ts = [threading.Thread(target=one, args=(b,)) for b in window]
            for t in ts:
                t.start()
            for t in ts:
                t.join()
            for b in sorted(retry, key=lambda b: b[0]):
                st, v = send(urls[0], b[1])
                if st == 200:
                    stored += v["stored"]
                else:
                    problems.append(f"re-sent batch at {b[0]}: {st} {v}")
        return stored

    def cut(recs: list[bytes], base: int) -> list[tuple[int, list[bytes]]]:
        out, p = [], 0
        while p < len(recs):
            n = rng.randint(1, 40)
            out.append((base + p, recs[p:p + n]))
            p += n
        return out

    recs = dev.records()
    n = len(recs)
    first = cut(recs, 0)
    stored_a = deliver(first, 1)
    if stored_a != n:
        problems.append(f"first delivery stored {stored_a} of {n} records")
    p = dev.push(urls[0])  # blobs and the receipt
    if p["code"] != 0:
        problems.append(f"push after the first delivery: {error_code(p)}")
    bundle = export_bundle(dev, os.path.join(root, "export"))
    with open(os.path.join(bundle, "checkpoint.txt"), "rb") as f:
        checkpoint = f.read()
    blob_files = sorted(os.listdir(os.path.join(bundle, "blobs")))
    head0 = cloud_head(urls[0], dev.id)
    receipt0 = None
    kinds = collections.Counter()
    failed = collections.Counter()
    dup_before = metrics_sum(merge_metrics([cloud_metrics(u) for u in urls]), "eds_records_duplicate_total")
    for t in range(trials):
        k = rng.choice(["resend", "overlap", "twice-concurrent", "dup-inside", "reversed-pair",
                        "other-replica", "checkpoint", "chunk", "whole-chain"] if t else ["whole-chain"])
        kinds[k] += 1
        ok = True
        if k in ("resend", "other-replica"):
            s, b = rng.choice(first)
            st, v = send(urls[1] if k == "other-replica" else rng.choice(urls), b)
            ok = st == 200 and v["stored"] == 0 and v["duplicates"] == len(b)
        elif k == "overlap":
            a = rng.randrange(n)
            b = recs[a:min(n, a + rng.randint(1, 60))]
            st, v = send(rng.choice(urls), b)
            ok = st == 200 and v["stored"] == 0 and v["duplicates"] == len(b)
        elif k == "whole-chain":
            outs = []
            for s, b in reversed(first):
                outs.append(send(rng.choice(urls), b))
            ok = all(st == 200 and v["stored"] == 0 for st, v in outs)
        elif k == "twice-concurrent":
            s, b = rng.choice(first)
            outs = []
            ts = [threading.Thread(target=lambda u=u: outs.append(send(u, b))) for u in urls]
            for th in ts:
                th.start()
            for th in ts:
                th.join()
            ok = all(st == 200 and v["stored"] == 0 for st, v in outs)
        elif k == "dup-inside":
            a = rng.randrange(n - 1)
            b = [recs[a], recs[a], recs[a + 1], recs[a + 1]]
            st, v = send(rng.choice(urls), b)
            ok = st == 200 and v["stored"] == 0 and v["duplicates"] == 4
        elif k == "reversed-pair":
            a = rng.randrange(n - 1)
            st, v = send(rng.choice(urls), [recs[a + 1], recs[a]])
            # out of order inside one batch: every record is already stored, both duplicates
            ok = st == 200 and v["stored"] == 0
            if not ok:
                res.setdefault("answers_to_reversed_pair", []).append(f"{st} {json.dumps(v)[:200]}")
                ok = st in (200, 422)  # a refusal that stores nothing is acceptable
        elif k == "checkpoint":
            st, v = http_json("POST", f"{rng.choice(urls)}/v1/devices/{dev.id}/checkpoints", checkpoint,
                              {"Content-Type": "text/plain"})
            ok = st == 200 and (receipt0 is None or v.get("checkpoint") == receipt0)
            receipt0 = receipt0 or (v.get("checkpoint") if isinstance(v, dict) else None)
        elif k == "chunk":
            name = rng.choice(blob_files)
            with open(os.path.join(bundle, "blobs", name), "rb") as f:
                data = f.read()
            st, v = http_json("PUT", f"{rng.choice(urls)}/v1/blobs/{name}/chunks/0", data,
                              {"Content-Type": "application/octet-stream"})
            ok = st == 200 and v.get("complete") is True
        h = cloud_head(rng.choice(urls), dev.id)
        ok = ok and h == head0
        res["tried"] += 1
        if ok:
            res["survived"] += 1
        else:
            failed[k] += 1
    # New records delivered twice each, out of order, on both replicas.
    for _ in range(3):
        grow(dev, rng)
    recs2 = dev.records()
    second = cut(recs2[n:], n)
    stored_c = deliver(second, 2)
    res["tried"] += 1
    if stored_c == len(recs2) - n and cloud_head(urls[1], dev.id)["records"] == len(recs2):
        res["survived"] += 1
    else:
        failed["new-twice"] += 1
        problems.append(f"new records delivered twice: stored {stored_c} of {len(recs2) - n}")
    p = dev.push(urls[1])
    if p["code"] != 0 or p["json"].get("records_sent") != 0:
        problems.append(f"final push: {error_code(p)} sent {p['json'].get('records_sent')}")
    v = verify_devices(env, urls[0], [dev], store, moto)
    flags = set(dev.all_flags())
    fc = flag_check(sub, flags, 60)
    time.sleep(3)  # a second copy of a flag would arrive within a pass or two
    counts = sub.hashes()
    ms = merge_metrics([cloud_metrics(u) for u in urls])
    res.update({
        "store": kind, "records": v["records"], "records_lost": v["records_lost"],
        "duplicates": v["duplicates"] + v["extra"], "bundles_valid": f"{v['bundles_valid']}/{v['bundles']}",
        "replays": dict(kinds), "failed": dict(failed), "answers": dict(answers),
        "duplicates_acknowledged": int(metrics_sum(ms, "eds_records_duplicate_total") - dup_before),
        "equivocations": int(metrics_sum(ms, "eds_equivocations_total")),
        "flags": len(flags), "flags_missing": fc["flags_missing"],
        "flag_duplicate_deliveries": sum(max(0, counts[h] - 1) for h in flags),
    })
    if v.get("moto_double_writes"):
        res["moto_double_writes"] = v["moto_double_writes"]
        res["moto_double_write_keys"] = v["moto_double_write_keys"][:3]
    res["problems"] += v["problems"] + panics(reps)
    if res["equivocations"]:
        problems.append(f"{res['equivocations']} equivocations counted for replays of one history")
    if fc["flags_missing"]:
        problems.append(f"{fc['flags_missing']} flags never reached MQTT")
    shutil.rmtree(bundle, ignore_errors=True)
    for r in reps:
        r.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# 7. rollback
# ---------------------------------------------------------------------------------------------

ROLLBACK_VARIANTS = ["push-longer", "push-equal", "push-shorter", "raw-fork", "sync-longer", "sync-shorter"]


def read_store_object(store: dict, moto: Moto | None, key: str) -> tuple[bytes | None, dict]:
    if store["kind"] == "s3":
        return moto.s3.get(store["bucket"], key), moto.s3.head(store["bucket"], key)
    path = os.path.join(store["dir"], key)
    try:
        with open(path, "rb") as f:
            data = f.read()
        return data, {"path": path, "mode": oct(os.stat(path).st_mode & 0o777)}
    except OSError:
        return None, {}


def campaign_rollback(env: Env, o) -> dict:
    t0 = time.monotonic()
    res = new_result("rollback", env)
    rng = random.Random(f"{env.seed}/rollback")
    moto = env.ensure_moto()
    root = env.dir("rollback")
    trials = o.trials or (len(ROLLBACK_VARIANTS) if env.quick else 4 * len(ROLLBACK_VARIANTS))
    devices = make_devices(env, root, env.unique("rb"), trials)
    stores = [{"kind": "s3", "bucket": env.unique("rb"), "endpoint": moto.url},
              {"kind": "local", "dir": os.path.join(root, "store")}]
    clouds = []
    for i, st in enumerate(stores):
        cfg = cloud_config(os.path.join(root, f"cloud-{st['kind']}.toml"), port=env.port(i),
                           cloud_key=os.path.join(root, "cloud.key"), store=st,
                           devices={d.id: d.pub for d in devices})
        clouds.append(Replica(env, cfg, env.port(i), f"rb-{st['kind']}").start())
    cases = []
    for t, dev in enumerate(devices):
        variant = ROLLBACK_VARIANTS[t % len(ROLLBACK_VARIANTS)]
        si = (t // len(ROLLBACK_VARIANTS)) % 2 if trials > len(ROLLBACK_VARIANTS) else t % 2
        store, cloud = stores[si], clouds[si]
        lo, hi = (8, 40) if env.quick else (10, 300)
        n = rng.randint(lo, hi)
        m = rng.randint(2, n - 3)
        eq_before = metrics_sum(cloud_metrics(cloud.url), "eds_equivocations_total")
        # History A: M records, snapshot, N - M more (a flag with a photo among them), pushed.
        dev.append("mission_start", {"mission": "rollback", "trial": t})
        dev.stress(m - 1)
        snap = os.path.join(dev.root, "snapshot")
        shutil.copytree(dev.db, snap)
        dev.flag(rng, os.urandom(5_000))
        dev.stress(n - m - 1)
        p = dev.push(cloud.url)
        original = dev.records()
        if p["code"] != 0 or len(original) != n:
            res["problems"].append(f"trial {t}: the original push exited {p['code']} ({len(original)} records)")
            continue
        # Roll back: the ledger folder restored from the copy taken at M.
        shutil.move(dev.db, dev.db + ".before-rollback")
        shutil.copytree(snap, dev.db)
        dev.len = m
        if variant.endswith("longer"):
            fork_len = n + rng.randint(1, 10)
        elif variant.endswith("equal"):
            fork_len = n
        elif variant.endswith("shorter"):
            fork_len = rng.randint(m + 1, n - 1)
        else:
            fork_len = n + rng.randint(0, 3)
        dev.flag(rng)                      # history B: a different flag at sequence M ...
        if fork_len - m - 1 > 0:
            dev.stress(fork_len - m - 1)   # ... and different sweeps after it
        fork = dev.records()
        answer = {}
        if variant.startswith("push"):
            r = dev.push(cloud.url)
            answer = {"tool": "eds push", "exit": r["code"], "error": (r["json"] or {}).get("error"),
                      "stderr": r["stderr"].strip().splitlines()[-1:] if r["stderr"].strip() else []}
        elif variant.startswith("sync"):
            r = dev.sync(cloud.url, ["--give-up-after-s", "20"])
            answer = {"tool": "eds sync --once", "exit": r["code"], "error": (r["json"] or {}).get("error"),
                      "stderr": r["stderr"].strip().splitlines()[-1:] if r["stderr"].strip() else []}
        else:
            st, v = post_records(cloud.url, dev.id, fork[m:])
            singles = collections.Counter()
            for s in range(m, min(n, m + 12)):
                st1, v1 = post_records(cloud.url, dev.id, [fork[s]])
                singles[f"{st1} {v1.get('error', {}).get('code') if isinstance(v1, dict) else v1}"] += 1
            answer = {"tool": "POST records (fork from M)", "status": st,
                      "error": v.get("error") if isinstance(v, dict) else v,
                      "single_record_posts": dict(singles)}
        # The cloud's chain must be history A, untouched.
        served = cloud_records(cloud.url, dev.id)
        intact = served == original and store_records(store, moto if store["kind"] == "s3" else None, dev.id) == original
        eq_keys = store_keys(store, moto if store["kind"] == "s3" else None, f"equivocations/{dev.id}/")
        evidence = []
        for k in eq_keys:
            data, meta = read_store_object(store, moto if store["kind"] == "s3" else None, k)
            parts = k.split("/")
            if parts[2] == "checkpoints":
                # A fork shorter than the stored chain: its signed checkpoint is the evidence
                # (equivocations/{device}/checkpoints/{size:020}-{blake3 of the note}).
                size_s, _, h = parts[3].partition("-")
                size = int(size_s)
                evidence.append({"key": k, "checkpoint_size": size,
                                 "is_fork_record": data is not None and blake3_hex(data) == h
                                 and size <= len(fork),
                                 "original_kept": served == original, **meta})
                continue
            seq, h = int(parts[2]), parts[3]
            evidence.append({"key": k, "sequence": seq,
                             "is_fork_record": data is not None and seq < len(fork) and data == fork[seq]
                             and blake3_hex(data) == h,
                             "original_kept": seq < len(original) and served[seq:seq + 1] == original[seq:seq + 1],
                             **meta})
        eq_after = metrics_sum(cloud_metrics(cloud.url), "eds_equivocations_total")
        sent_fork = not variant.endswith("shorter")
        refused = (answer.get("exit", 0) != 0) if "exit" in answer else answer.get("status") == 409
        detected = answer.get("error") and (answer["error"] or {}).get("code") == "equivocation"
        kept = any(e["is_fork_record"] for e in evidence) and all(e["is_fork_record"] for e in evidence)
        fork_flag = blake3_hex(fork[m])
        published = any(fork_flag in k for k in store_keys(store, moto if store["kind"] == "s3" else None, "outbox/")
                        + store_keys(store, moto if store["kind"] == "s3" else None, "delivered/"))
        alerts = sum(1 for line in cloud.log_text().splitlines()
                     if ("ALERT: device signed two different records" in line
                         or "ALERT: device signed a checkpoint of another history" in line)
                     and dev.id in line)
        survived = bool(refused and intact and detected and kept and not published)
        case = {"trial": t, "variant": variant, "store": store["kind"], "N": n, "M": m, "fork_len": fork_len,
                "answer": answer, "chain_intact": intact, "equivocation_detected": bool(detected),
                "evidence": evidence, "equivocations_counted": int(eq_after - eq_before), "alert_log_lines": alerts,
                "fork_flag_published": published, "survived": survived}
        cases.append(case)
        res["tried"] += 1
        res["survived"] += survived
        if not intact:
            res["records_lost"] += n
            res["problems"].append(f"trial {t} ({variant}): the original chain changed")
        if not survived:
            res.setdefault("not_detected", []).append(
                f"{variant} on {store['kind']} (N={n}, M={m}, fork {fork_len}): "
                f"{json.dumps(answer)[:400]}; evidence {len(evidence)}")
    by_variant = collections.defaultdict(lambda: [0, 0])
    for c in cases:
        by_variant[c["variant"]][0] += 1
        by_variant[c["variant"]][1] += c["survived"]
    res["by_variant"] = {k: f"{s}/{n}" for k, (n, s) in by_variant.items()}
    # one example answer per variant, as the cloud gave it
    seen = set()
    res["examples"] = []
    for c in cases:
        if c["variant"] in seen:
            continue
        seen.add(c["variant"])
        res["examples"].append({k: c[k] for k in ("variant", "store", "N", "M", "fork_len", "answer",
                                                   "evidence", "equivocations_counted", "alert_log_lines",
                                                   "chain_intact", "survived")})
    res["devices"] = len(devices)
    res["problems"] += panics(clouds)
    for c in clouds:
        c.stop()
    return finish(res, t0)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------

CAMPAIGNS = {
    "s3-faults": campaign_s3_faults,
    "replica-kill": campaign_replica_kill,
    "race": campaign_race,
    "broker-restart": campaign_broker_restart,
    "sqs-throttle": campaign_sqs_throttle,
    "replay": campaign_replay,
    "rollback": campaign_rollback,
}


def common_args(p: argparse.ArgumentParser):
    p.add_argument("--seed", type=int, default=None, help="random seed (default: from the clock; printed)")
    p.add_argument("--json", action="store_true", help="one JSON object per campaign on stdout")
    p.add_argument("--quick", action="store_true", help="the CI size (all --quick: about 4 minutes on 2 cores)")
    p.add_argument("--bin-dir", default=None,
                   help="folder with eds, eds-cloud, eds-verify (default $EDS_BIN_DIR, else target/debug)")
    p.add_argument("--work-dir", default=None, help="scratch folder (default: a new temporary folder); "
                   "removed at the end unless --keep")
    p.add_argument("--keep", action="store_true", help="keep the scratch folder (logs, ledgers, stores)")
    p.add_argument("--port-base", type=int, default=int(os.environ.get("EDS_FAULTS_PORT_BASE", "18200")),
                   help="first of the 100 ports used (moto on +50, Mosquitto on +51/+52, "
                        "eds-cloud on +0.., proxies on +10..); default 18200")


def human(res: dict) -> str:
    keys = ["tried", "survived", "records_lost", "acked_missing", "duplicates", "seconds"]
    head = f"{res['campaign']:15s} {'OK  ' if res.get('ok') else 'FAIL'} " + \
        " ".join(f"{k}={res.get(k)}" for k in keys)
    rest = {k: v for k, v in res.items() if k not in keys + ["campaign", "ok", "problems", "seed", "quick"]}
    lines = [head] + [f"    {k}: {json.dumps(v) if not isinstance(v, str) else v}" for k, v in rest.items()]
    lines += [f"    PROBLEM: {p}" for p in res.get("problems", [])]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sp = ap.add_subparsers(dest="campaign", required=True)
    for name in ["all"] + list(CAMPAIGNS):
        p = sp.add_parser(name, help="every campaign, in order" if name == "all" else f"the {name} campaign")
        common_args(p)
        p.add_argument("--trials", type=int, default=None,
                       help="trials (rounds, kills, restarts, flags, replays, rollbacks: see the README)")
        p.add_argument("--minutes", type=float, default=None, help="race: minutes of racing (10, quick 1)")
        p.add_argument("--devices", type=int, default=None, help="devices per campaign (default per campaign)")
        p.add_argument("--store", choices=["s3", "local"], default=None, help="replay: the store (default s3)")
        p.add_argument("--lb", choices=["rr", "sticky"], default=None,
                       help="race: the proxy round-robins every request (rr, default) or sends all to "
                            "the first replica (sticky: a control run)")
    args = ap.parse_args(argv)
    if args.seed is None:
        args.seed = int(time.time()) % 1_000_000
    created = args.work_dir is None
    try:
        env = Env(args)
    except HarnessError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"tools/faults/cloud.py {args.campaign} seed={args.seed} quick={args.quick} work={env.work} "
        f"bins={env.bin_dir} ports={args.port_base}..{args.port_base + 99}")

    def on_signal(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, on_signal)
    names = list(CAMPAIGNS) if args.campaign == "all" else [args.campaign]
    results, rc = [], 0
    t_all = time.monotonic()
    try:
        for name in names:
            log(f"campaign {name} ...")
            procs_before = set(PROCS.live)
            proxies_before = len(PROXIES)
            try:
                r = CAMPAIGNS[name](env, args)
            except (HarnessError, TimeoutError, OSError, KeyError, ValueError) as e:
                traceback.print_exc()
                r = new_result(name, env)
                r["error"] = f"{type(e).__name__}: {e}"
                r["problems"].append("the harness could not complete the campaign")
                r["harness_error"] = True
            finally:
                # Whatever the campaign left running (after a failure): its proxies, then its
                # processes, by PID.
                for px in PROXIES[proxies_before:]:
                    px.close()
                del PROXIES[proxies_before:]
                shared = {x.proc.pid for x in (env.moto, getattr(env, "_broker", None), getattr(env, "_sub", None))
                          if x is not None and x.proc is not None}
                with PROCS.lock:
                    left = [(p, n) for pid, (p, n) in PROCS.live.items()
                            if pid not in procs_before and pid not in shared]
                for p, _n in reversed(left):
                    PROCS.stop(p, signal.SIGTERM, wait=10)
            results.append(r)
            print(json.dumps(r, sort_keys=False) if args.json else human(r), flush=True)
            if r.get("harness_error"):
                rc = max(rc, 2)
            elif not r.get("ok"):
                rc = max(rc, 1)
    except KeyboardInterrupt:
        log("interrupted")
        rc = 2
    finally:
        if getattr(env, "_sub", None):
            env._sub.stop()
        if getattr(env, "_broker", None):
            env._broker.stop()
        if env.moto:
            env.moto.stop()
        PROCS.stop_all()
        if not args.keep:
            shutil.rmtree(env.work, ignore_errors=True)
        elif created:
            log(f"kept {env.work}")
    log(f"done in {time.monotonic() - t_all:.0f}s: " +
        ", ".join(f"{r['campaign']} {'ok' if r.get('ok') else 'FAIL'}" for r in results))
    return rc


if __name__ == "__main__":
    sys.exit(main())
