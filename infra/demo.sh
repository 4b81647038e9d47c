#!/usr/bin/env bash
# The main job on embedded defaults, no server needed: create a device key, append signed
# records with blobs to a local sled ledger, export an evidence bundle and verify it offline as a
# regulator would. Usage: bash infra/demo.sh [OUT_DIR]   (default target/demo)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/demo}

cargo build --quiet --locked --bins
eds=target/debug/eds
verify=target/debug/eds-verify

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
