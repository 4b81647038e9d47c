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
# 5. Runs `schemathesis run docs/openapi.yaml --url http://127.0.0.1:PORT` with the checks
#    not_a_server_error, status_code_conformance, content_type_conformance,
#    response_headers_conformance and response_schema_conformance, at most
#    EDS_ST_MAX_EXAMPLES (30) cases per operation and phase, under a hard limit of
#    EDS_ST_TIME_LIMIT (600) seconds.
# 6. Stops the server by its PID (trap, on every exit) and removes the temp dir.
#
# Exit status: 0 when every check passed; non-zero otherwise (Schemathesis' own status, 124
# for the time limit, or 1 when the set-up failed). Server log and a JUnit report are printed
# / kept in $EDS_ST_KEEP (when set) for a failed run.
#
# Environment: EDS_ST_MAX_EXAMPLES, EDS_ST_TIME_LIMIT, EDS_ST_SEED (reproduce a run),
# EDS_ST_KEEP (a folder to copy the server log and the report to).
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

log "building eds-cloud and eds"
cargo build --bins -p eds-cloud -p eds-edge
cloud_bin="$root/target/debug/eds-cloud"
eds_bin="$root/target/debug/eds"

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
cleanup() {
  local rc=$?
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
st_args=(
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
set +e
(cd "$tmp" && timeout --signal=INT --kill-after=30 "$time_limit" schemathesis "${st_args[@]}")
st_rc=$?
set -e
if [ "$st_rc" = 124 ]; then
  log "schemathesis did not finish within ${time_limit}s"
fi
kill -0 "$server_pid" 2>/dev/null || {
  log "eds-cloud is no longer running (crashed during the run?)"
  [ "$st_rc" != 0 ] || st_rc=1
}
if [ "$st_rc" = 0 ]; then
  log "passed"
else
  log "FAILED (schemathesis exit status $st_rc)"
fi
exit "$st_rc"
