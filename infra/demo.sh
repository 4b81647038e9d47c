#!/usr/bin/env bash
# The main job on embedded defaults, no server to set up: create a device key, append signed
# records with blobs to a local sled ledger, export an evidence bundle and verify it offline as a
# regulator would; then push the ledger to a local ingest (eds-cloud on a local WORM directory,
# 127.0.0.1, stopped at the end), fetch the stored chain back as a bundle and verify that too. Usage: bash infra/demo.sh [OUT_DIR]   (default target/demo)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/demo}

cargo build --quiet --locked --bins
eds=target/debug/eds
verify=target/debug/eds-verify
cloud=target/debug/eds-cloud

rm -rf "$out"
mkdir -p "$out"
echo "== key"
$eds keygen --out "$out/device.key"
pubkey=$(cat "$out/device.key.pub")

echo "== inspection outputs to sign"
cat > "$out/report.json" <<JSON
{"compliant_pct": 97.4, "max_deviation_mm": 8.9, "mean_deviation_mm": 1.7, "point_count": 120000, "threshold_mm": 10.0}
JSON
printf '{"points":[[0.0,0.0,0.0,1.2]]}\n' > "$out/points.json"
model=../shared/data/ifc/AC20-FZK-Haus.ifc
model_args=()
[ -f "$model" ] && model_args=(--reference-model "$model")

echo "== ledger appends (each returns once durable)"
$eds ledger append --db "$out/ledger" --key "$out/device.key" --device-id demo-01 --kind mission_start
$eds ledger append --db "$out/ledger" --key "$out/device.key" --device-id demo-01 --kind report \
  --sensor-serial "LIVOX-MID360 4711" "${model_args[@]}" --blob "$out/report.json" --blob "$out/points.json"
$eds ledger append --db "$out/ledger" --key "$out/device.key" --device-id demo-01 --kind mission_end
$eds ledger verify --db "$out/ledger"

echo "== export and verify offline"
$eds ledger export --db "$out/ledger" --out "$out/bundle"
$verify "$out/bundle" --pubkey "$pubkey"
echo "bundle: $out/bundle (see its README.txt)"

echo "== push to a local ingest and verify what it stored"
cat > "$out/cloud.toml" <<TOML
listen = "127.0.0.1:0"
cloud_key = "$out/cloud/cloud.key"
[store]
kind = "local"
dir = "$out/cloud/store"
[[devices]]
id = "demo-01"
keys = [{ public_key = "$pubkey" }]
TOML
mkdir -p "$out/cloud"
$cloud serve --config "$out/cloud.toml" > "$out/cloud/stdout" 2> "$out/cloud/log" &
cloud_pid=$!
trap 'kill "$cloud_pid" 2>/dev/null || true' EXIT
url=
for _ in $(seq 1 100); do
  url=$(sed -n 's/^listening on //p' "$out/cloud/stdout")
  [ -n "$url" ] && break
  kill -0 "$cloud_pid" 2>/dev/null || { cat "$out/cloud/log"; exit 2; }
  sleep 0.1
done
[ -n "$url" ] || { echo "eds-cloud did not start"; cat "$out/cloud/log"; exit 2; }
$eds push --db "$out/ledger" --url "$url"
mkdir -p "$out/from-cloud"
curl -sf "$url/v1/devices/demo-01/bundle" | tar -x -C "$out/from-cloud"
$verify "$out/from-cloud/bundle" --pubkey "$pubkey"
kill "$cloud_pid"
wait "$cloud_pid" 2>/dev/null || true
trap - EXIT
echo "stored by the ingest: $out/cloud/store; its bundle: $out/from-cloud/bundle"
