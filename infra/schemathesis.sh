#!/usr/bin/env bash
# Contract test of docs/openapi.yaml against a real eds-cloud, with Schemathesis.
#
# Usage: bash infra/schemathesis.sh
#
# 1. Builds eds-cloud and eds (`cargo build --bins -p eds-cloud -p eds-edge`).
# 2. Installs Schemathesis (pinned, see ST_VERSION) only when `import schemathesis` fails.
# 3. In a temp dir: makes a device key with `eds keygen`, writes a config with a local WORM
#    store and that one device (`demo-01`), starts `eds-cloud serve --listen 127.0.0.1:PORT`
#    on a free port and waits for /healthz.
# 4. Seeds the device through the API, so the success responses are exercised too: a 3-record
#    chain made with `eds ledger append` (two blobs, a flag), its countersigned checkpoint,
#    and one of the two blobs uploaded. The blob hashes are the `examples` of the `hash`
#    parameter in docs/openapi.yaml (checked below), `demo-01` the example of `device`.
# 5. Runs `schemathesis run docs/openapi.yaml --url http://127.0.0.1:PORT` (phases examples,
#    coverage, fuzzing; stateful has no links to follow) with the checks not_a_server_error,
#    status_code_conformance, content_type_conformance, response_headers_conformance and
#    response_schema_conformance, at most EDS_ST_MAX_EXAMPLES (30) cases per operation and
#    phase, under a hard limit of EDS_ST_TIME_LIMIT (600) seconds. A generated config gives
#    the `device` and `hash` path parameters the seeded values 60 % of the time, and a hooks
#    module generates the record-stream and checkpoint bodies Schemathesis cannot make itself.
#    Afterwards it prints the server's request counts by route and status (what was reached),
#    and fails when the server died or logged a panic.
# 6. Stops Schemathesis and the server by their PIDs (trap, on every exit, signals included)
#    and removes the temp dir.
#
# Exit status: 0 when every check passed; non-zero otherwise (Schemathesis' own status, 124
# when the time limit was hit, 1 when the set-up failed or the server crashed). On failure the
# end of the server log is printed, and with EDS_ST_KEEP set the log and the JUnit report are
# copied there.
#
# Environment: EDS_ST_MAX_EXAMPLES, EDS_ST_TIME_LIMIT, EDS_ST_SEED (reproduce a run),
# EDS_ST_KEEP (a folder to copy the server log and the report to), EDS_ST_NO_BUILD=1 with
# EDS_ST_BIN_DIR (use already built eds-cloud and eds from that folder; default target/debug).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

# The version whose CLI this script was written against (flags differ across 3.x and 4.x).
ST_VERSION=4.32.5
max_examples=${EDS_ST_MAX_EXAMPLES:-30}
time_limit=${EDS_ST_TIME_LIMIT:-600}
device=demo-01

log() { printf 'schemathesis.sh: %s\n' "$*" >&2; }
die() {
  log "error: $*"
  exit 1
}

bin_dir=${EDS_ST_BIN_DIR:-$root/target/debug}
if [ -z "${EDS_ST_NO_BUILD:-}" ]; then
  log "building eds-cloud and eds"
  cargo build --bins -p eds-cloud -p eds-edge
fi
cloud_bin="$bin_dir/eds-cloud"
eds_bin="$bin_dir/eds"
[ -x "$cloud_bin" ] && [ -x "$eds_bin" ] || die "missing $cloud_bin or $eds_bin"

if ! python3 -c 'import schemathesis' 2>/dev/null; then
  log "installing schemathesis==$ST_VERSION"
  python3 -m pip install --quiet "schemathesis==$ST_VERSION"
fi
command -v schemathesis >/dev/null 2>&1 || die "the schemathesis command is not on PATH"
installed=$(python3 -c 'import importlib.metadata as m; print(m.version("schemathesis"))')
case "$installed" in
  4.*) ;;
  *) die "schemathesis $installed is installed; this script needs 4.x (its CLI flags): python3 -m pip install schemathesis==$ST_VERSION" ;;
esac
log "schemathesis $installed"

tmp=$(mktemp -d "${TMPDIR:-/tmp}/eds-schemathesis.XXXXXX")
server_pid=""
st_pid=""
cleanup() {
  local rc=$?
  if [ -n "$st_pid" ] && kill -0 "$st_pid" 2>/dev/null; then
    kill -TERM "$st_pid" 2>/dev/null || true
    wait "$st_pid" 2>/dev/null || true
  fi
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
    kill "$server_pid" 2>/dev/null || true
    for _ in $(seq 50); do
      kill -0 "$server_pid" 2>/dev/null || break
      sleep 0.1
    done
    kill -0 "$server_pid" 2>/dev/null && kill -KILL "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  if [ "$rc" != 0 ]; then
    if [ -f "$tmp/server.log" ]; then
      log "server log (last 40 lines):"
      tail -n 40 "$tmp/server.log" >&2 || true
    fi
    if [ -n "${EDS_ST_KEEP:-}" ]; then
      mkdir -p "$EDS_ST_KEEP"
      cp -r "$tmp/server.log" "$tmp/report" "$EDS_ST_KEEP/" 2>/dev/null || true
      log "server log and report copied to $EDS_ST_KEEP"
    fi
  fi
  rm -rf "$tmp"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- device key, fixtures, config ------------------------------------------------------
"$eds_bin" keygen --out "$tmp/device.key" >/dev/null
pubkey=$(tr -d '[:space:]' <"$tmp/device.key.pub")
[[ "$pubkey" =~ ^[0-9a-f]{64}$ ]] || die "unexpected public key file: $pubkey"

mkdir -p "$tmp/fixtures"
# Exact bytes: their BLAKE3 are the `hash` examples of docs/openapi.yaml.
printf '{"mission":"schemathesis","site":"test"}\n' >"$tmp/fixtures/mission.json"
printf 'pending blob of infra/schemathesis.sh\n' >"$tmp/fixtures/pending.txt"
printf '{"class":"crack","deviation_mm":12.5,"location":{"x_m":1.0,"y_m":2.0,"z_m":3.0}}' >"$tmp/fixtures/flag.json"
stored_blob=957ee475d2ae90948c4aacca8caf9853e06177102df4c7839a0f797cd2646fc2
pending_blob=dad759e96515df0c5b33fd8e498347fd2df730d8899a692ed48bba4c7ccb717b
for h in "$stored_blob" "$pending_blob"; do
  grep -q "value: $h" docs/openapi.yaml || die "docs/openapi.yaml no longer has the example hash $h"
done

cat >"$tmp/cloud.toml" <<EOF
listen = "127.0.0.1:0"
cloud_key = "$tmp/data/cloud.key"
cloud_name = "edgesentry/cloud"

[store]
kind = "local"
dir = "$tmp/data/store"

[limits]
max_batch_bytes = 1048576
max_chunk_bytes = 262144
max_blob_bytes = 1048576

[[devices]]
id = "$device"
keys = [{ public_key = "$pubkey" }]
EOF

# --- server ------------------------------------------------------------------------------
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')
base="http://127.0.0.1:$port"
RUST_LOG=${RUST_LOG:-warn} "$cloud_bin" serve --config "$tmp/cloud.toml" --listen "127.0.0.1:$port" \
  >"$tmp/server.log" 2>&1 &
server_pid=$!
log "eds-cloud pid $server_pid on $base"
for _ in $(seq 100); do
  if curl -fsS -o /dev/null "$base/healthz" 2>/dev/null; then
    break
  fi
  kill -0 "$server_pid" 2>/dev/null || die "eds-cloud exited during start-up"
  sleep 0.1
done
curl -fsS -o /dev/null "$base/healthz" || die "eds-cloud does not answer /healthz on $base"

# --- seed the device ---------------------------------------------------------------------
expect() { # expect STATUS METHOD PATH [curl args...]
  local want=$1 method=$2 path=$3 got
  shift 3
  got=$(curl -sS -o "$tmp/last-response" -w '%{http_code}' -X "$method" "$@" "$base$path")
  if [ "$got" != "$want" ]; then
    log "seeding: $method $path answered $got, expected $want:"
    cat "$tmp/last-response" >&2 || true
    exit 1
  fi
}
ledger="$tmp/ledger"
"$eds_bin" ledger append --db "$ledger" --key "$tmp/device.key" --device-id "$device" \
  --kind mission_start --blob "$tmp/fixtures/mission.json" --blob "$tmp/fixtures/pending.txt" >/dev/null
"$eds_bin" ledger append --db "$ledger" --key "$tmp/device.key" --device-id "$device" \
  --kind flag --payload-file "$tmp/fixtures/flag.json" >/dev/null
"$eds_bin" ledger append --db "$ledger" --key "$tmp/device.key" --device-id "$device" \
  --kind mission_end >/dev/null
"$eds_bin" ledger export --db "$ledger" --out "$tmp/bundle" >/dev/null
[ -f "$tmp/bundle/blobs/$stored_blob" ] && [ -f "$tmp/bundle/blobs/$pending_blob" ] ||
  die "the fixtures no longer hash to the example hashes of docs/openapi.yaml"

expect 200 POST "/v1/devices/$device/records" \
  -H 'Content-Type: application/vnd.edgesentry.records' --data-binary "@$tmp/bundle/records.bin"
expect 200 POST "/v1/devices/$device/checkpoints" \
  -H 'Content-Type: text/plain' --data-binary "@$tmp/bundle/checkpoint.txt"
expect 200 PUT "/v1/blobs/$stored_blob/chunks/0" \
  -H 'Content-Type: application/octet-stream' --data-binary "@$tmp/fixtures/mission.json"
expect 200 GET "/v1/blobs/$stored_blob/content"
cmp -s "$tmp/last-response" "$tmp/fixtures/mission.json" || die "blob content read back differs"
log "seeded $device: 3 records, a countersigned checkpoint, blob $stored_blob stored, blob $pending_blob pending"

# --- schemathesis --------------------------------------------------------------------------
# Generated path values are, with probability 0.6, the seeded device and blobs (so requests
# reach the verification logic), otherwise whatever the schema allows.
cat >"$tmp/schemathesis.toml" <<EOF
[dictionaries.devices]
values = ["$device"]

[dictionaries.blobs]
values = ["$stored_blob", "$pending_blob"]

[parameters]
"path.device" = { dictionary = "devices", probability = 0.6 }
"path.hash" = { dictionary = "blobs", probability = 0.6 }
EOF
# Request bodies of the two media types Schemathesis cannot generate by itself: record streams
# (random bytes, framed random records, the seeded chain re-sent, seeded records with one bit
# flipped) and checkpoints (random text, the seeded checkpoint, edited copies of it).
cp "$tmp/bundle/records.bin" "$tmp/seed-records.bin"
cp "$tmp/bundle/checkpoint.txt" "$tmp/seed-checkpoint.txt"
cat >"$tmp/eds_hooks.py" <<'PYEOF'
import os
import struct

import schemathesis
from hypothesis import strategies as st

_dir = os.path.dirname(os.path.abspath(__file__))
with open(os.path.join(_dir, "seed-records.bin"), "rb") as f:
    SEED = f.read()
with open(os.path.join(_dir, "seed-checkpoint.txt"), encoding="utf-8") as f:
    CHECKPOINT = f.read()
MAGIC = b"EDSRECS1"


def _frames(stream):
    out, i = [], len(MAGIC)
    while i + 4 <= len(stream):
        (n,) = struct.unpack(">I", stream[i : i + 4])
        out.append(stream[i + 4 : i + 4 + n])
        i += 4 + n
    return out


FRAMES = _frames(SEED)


def _stream(records):
    return MAGIC + b"".join(struct.pack(">I", len(r)) + r for r in records)


def _flip(record, position, bit):
    b = bytearray(record)
    b[position % len(b)] ^= 1 << bit
    return bytes(b)


records = st.one_of(
    st.binary(max_size=256),
    st.binary(max_size=256).map(lambda b: MAGIC + b),
    st.lists(st.binary(max_size=300), max_size=4).map(_stream),
    st.sampled_from([SEED, _stream(FRAMES[1:]), _stream(FRAMES[:1]), _stream(FRAMES[2:] + FRAMES[:1])]),
    st.builds(
        lambda i, pos, bit: _stream([_flip(FRAMES[i], pos, bit)]),
        st.integers(0, len(FRAMES) - 1),
        st.integers(0, 1 << 16),
        st.integers(0, 7),
    ),
)

_LINES = CHECKPOINT.split("\n")
checkpoints = st.one_of(
    st.text(max_size=300),
    st.just(CHECKPOINT),
    st.sampled_from(
        [
            CHECKPOINT.replace("\n3\n", "\n2\n", 1),
            CHECKPOINT.replace("\n3\n", "\n4\n", 1),
            CHECKPOINT.replace("\n3\n", "\n0\n", 1),
            CHECKPOINT.replace("edgesentry/device/", "edgesentry/devices/"),
            "\n".join(_LINES[:4]) + "\n",
        ]
    ),
    st.builds(
        lambda i, c: CHECKPOINT[:i] + c + CHECKPOINT[i + 1 :],
        st.integers(0, len(CHECKPOINT) - 1),
        st.characters(),
    ),
)

schemathesis.openapi.media_type("application/vnd.edgesentry.records", records)
schemathesis.openapi.media_type("text/plain", checkpoints)
PYEOF
st_args=(
  --config-file "$tmp/schemathesis.toml"
  run "$root/docs/openapi.yaml"
  --url "$base"
  --checks not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance,response_schema_conformance
  --max-examples "$max_examples"
  --phases examples,coverage,fuzzing,stateful
  --request-timeout 10
  --generation-database none
  --workers 1
  --no-color
  --report junit
  --report-dir "$tmp/report"
)
if [ -n "${EDS_ST_SEED:-}" ]; then
  st_args+=(--seed "$EDS_ST_SEED")
fi
log "schemathesis ${st_args[*]}"
# In the background and waited for, so that a signal to this script is handled at once (the
# trap then stops Schemathesis and the server).
(cd "$tmp" && exec env PYTHONPATH="$tmp${PYTHONPATH:+:$PYTHONPATH}" SCHEMATHESIS_HOOKS=eds_hooks \
  timeout --signal=TERM --kill-after=30 "$time_limit" schemathesis "${st_args[@]}") &
st_pid=$!
set +e
wait "$st_pid"
st_rc=$?
set -e
st_pid=""
# What the run exercised, from the server's own request counter (route, method, status).
if curl -fsS -o "$tmp/metrics.txt" "$base/metrics" 2>/dev/null; then
  log "responses by route and status (eds_http_requests_total, seeding included; 405s of the method probes left out):"
  sed -n '/status="405"/d; s/^eds_http_requests_total{method="\([A-Z]*\)",route="\([^"]*\)",status="\([0-9]*\)"} \([0-9]*\)$/  \1 \2 \3: \4/p' \
    "$tmp/metrics.txt" >&2
fi
if [ "$st_rc" = 124 ]; then
  log "schemathesis did not finish within ${time_limit}s"
fi
kill -0 "$server_pid" 2>/dev/null || {
  log "eds-cloud is no longer running (crashed during the run?)"
  [ "$st_rc" != 0 ] || st_rc=1
}
if grep -q 'panicked' "$tmp/server.log"; then
  log "eds-cloud panicked during the run:"
  grep -A3 'panicked' "$tmp/server.log" >&2 || true
  [ "$st_rc" != 0 ] || st_rc=1
fi
if [ "$st_rc" = 0 ]; then
  log "passed"
else
  log "FAILED (schemathesis exit status $st_rc)"
fi
exit "$st_rc"
