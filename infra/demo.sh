#!/usr/bin/env bash
# The main job on embedded defaults, no server to set up: create a device key, simulate a laser
# scan of a real IFC house, inspect it against the design and sign the report (report.json,
# heatmap.png, plan.png, points.json) into a local sled ledger, export an evidence bundle and verify it offline as a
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

model=${EDS_SHARED_DATA:-../shared/data}/ifc/AC20-FZK-Haus.ifc
[ -f "$model" ] || { echo "demo: $model not found (set EDS_SHARED_DATA to the shared data folder)" >&2; exit 2; }

echo "== ledger: mission start"
$eds ledger append --db "$out/ledger" --key "$out/device.key" --device-id demo-01 --kind mission_start

echo "== a simulated laser scan of the FZK-Haus ground floor, one wall left unbuilt"
cat > "$out/defects.toml" <<TOML
[[defect]]
kind = "missing"
element = "2XPyKWY018sA1ygZKgQPtU"
TOML
$eds inspect simulate --ifc "$model" --storey Erdgeschoss --step-deg 0.3 --defects "$out/defects.toml" \
  --truth "$out/truth.json" --out "$out/scan.ply"

echo "== inspect it against the IFC and sign the report into the ledger"
cat > "$out/inspect.toml" <<TOML
ifc_path = "$(cd "$(dirname "$model")" && pwd)/$(basename "$model")"
scan_path = "scan.ply"
sensor_serial = "SIM-TLS 0001"
[filter]
storeys = ["Erdgeschoss"]
[output]
dir = "inspection"
TOML
rc=0
$eds inspect scan --config "$out/inspect.toml" --ledger "$out/ledger" --key "$out/device.key" --device-id demo-01 || rc=$?
[ "$rc" -le 1 ] || exit "$rc"   # 1 = an element failed (the missing wall): the report is still written and signed
echo "report: $out/inspection/report.json, images: $out/inspection/heatmap.png, plan.png"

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
