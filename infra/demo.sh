#!/usr/bin/env bash
# The main job on embedded defaults, no server to set up (everything on 127.0.0.1, stopped at
# the end, everything left in one folder):
#
#  1. construction: a simulated laser scan of a real IFC house (AC20-FZK-Haus) with one wall
#     left unbuilt, inspected against the design, the report signed into a local ledger,
#     exported as an evidence bundle and verified offline as a regulator would;
#  2. maritime mission, time-compressed: a robot's sweeps along a route through the same
#     model's ground floor with three defects on it, inspected one by one as they arrive
#     (`eds mission run`), offline at first (flags raised on board); the link comes up on VDES
#     and the flags reach the control room (an MQTT subscriber when Mosquitto is installed,
#     else the ingest's log) while the backlog waits; docking switches to Ethernet and the
#     backlog syncs; the regulator's `eds-verify` checks the cloud's bundle.
#
# Usage: bash infra/demo.sh [OUT_DIR]   (default target/demo; EDS_DEMO_NO_MQTT=1 shows the
# control room from the ingest's log as on a machine without Mosquitto)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/demo}
t_start=$(date +%s)
say() { printf '\n== %s\n' "$*"; }
ms() { date +%s%3N; }

say "building eds, eds-verify and eds-cloud (debug profile; the first build takes a while, later ones seconds)"
cargo build --locked --bins   # cargo shows its progress from the first second
bin=${CARGO_TARGET_DIR:-target}/debug
eds=$bin/eds
verify=$bin/eds-verify
cloud=$bin/eds-cloud

model=${EDS_SHARED_DATA:-../shared/data}/ifc/AC20-FZK-Haus.ifc
[ -f "$model" ] || { echo "demo: $model not found (set EDS_SHARED_DATA to the shared data folder)" >&2; exit 2; }
model=$(cd "$(dirname "$model")" && pwd)/$(basename "$model")

rm -rf "$out"
mkdir -p "$out"
out=$(cd "$out" && pwd)
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT

# ------------------------------------------------------------------------------ construction
say "1. construction: key, simulated scan of the FZK-Haus ground floor (one wall left unbuilt)"
site=$out/construction
mkdir -p "$site"
$eds keygen --out "$site/device.key" >/dev/null
site_pub=$(cat "$site/device.key.pub")
cat > "$site/defects.toml" <<TOML
[[defect]]
kind = "missing"
element = "2XPyKWY018sA1ygZKgQPtU"
TOML
$eds inspect simulate --ifc "$model" --storey Erdgeschoss --step-deg 0.3 --defects "$site/defects.toml" \
  --truth "$site/truth.json" --out "$site/scan.ply"
cat > "$site/inspect.toml" <<TOML
ifc_path = "$model"
scan_path = "scan.ply"
sensor_serial = "SIM-TLS 0001"
[filter]
storeys = ["Erdgeschoss"]
[output]
dir = "inspection"
TOML
say "inspect it against the IFC and sign the report into the ledger"
rc=0
$eds inspect scan --config "$site/inspect.toml" --ledger "$site/ledger" --key "$site/device.key" --device-id site-pc-01 | tee "$site/inspect.txt" || rc=$?
[ "$rc" -le 1 ] || exit "$rc"   # 1 = an element failed (the missing wall): the report is still written and signed
$eds ledger export --db "$site/ledger" --out "$site/bundle" >/dev/null
site_verdict=$($verify "$site/bundle" --pubkey "$site_pub" 2>&1 | tail -1)
echo "regulator, offline: $site_verdict"

# ------------------------------------------------------------------------------ the control room
say "2. maritime mission: a local ingest (WORM directory) and the control room"
m=$out/mission
mkdir -p "$m/cloud" "$m/sweeps"
$eds keygen --out "$m/device.key" >/dev/null
pub=$(cat "$m/device.key.pub")
mqtt=
if [ -z "${EDS_DEMO_NO_MQTT:-}" ] && { command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ]; }; then
  mosq=$(command -v mosquitto || echo /usr/sbin/mosquitto)
  port=$((20000 + RANDOM % 20000))
  printf 'listener %s 127.0.0.1\nallow_anonymous true\npersistence false\n' "$port" > "$m/mosquitto.conf"
  "$mosq" -c "$m/mosquitto.conf" > "$m/mosquitto.log" 2>&1 &
  pids+=($!)
  for _ in $(seq 1 50); do (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null && break; sleep 0.1; done
  mqtt="[flags.mqtt]
host = \"127.0.0.1\"
port = $port
client_id = \"eds-demo-ingest\""
fi
cat > "$m/cloud.toml" <<TOML
listen = "127.0.0.1:0"
cloud_key = "$m/cloud/cloud.key"
[store]
kind = "local"
dir = "$m/cloud/store"
[[devices]]
id = "robot-7"
keys = [{ public_key = "$pub" }]
[flags]
retry_interval_secs = 1
$mqtt
TOML
$cloud serve --config "$m/cloud.toml" > "$m/cloud/stdout" 2> "$m/cloud/log" &
pids+=($!)
cloud_pid=$!
url=
for _ in $(seq 1 100); do
  url=$(sed -n 's/^listening on //p' "$m/cloud/stdout")
  [ -n "$url" ] && break
  kill -0 "$cloud_pid" 2>/dev/null || { cat "$m/cloud/log"; exit 2; }
  sleep 0.1
done
[ -n "$url" ] || { echo "eds-cloud did not start"; cat "$m/cloud/log"; exit 2; }
echo "ingest at $url"
if [ -n "$mqtt" ] && command -v mosquitto_sub >/dev/null 2>&1; then
  # The control room: every flag as it arrives, stamped with the arrival time (ms).
  (stdbuf -oL mosquitto_sub -h 127.0.0.1 -p "$port" -t 'eds/flags/#' -v -q 1 | while IFS= read -r line; do
     echo "$(ms) $line"; done > "$m/control-room.txt") &
  pids+=($!)
  echo "control room: mosquitto_sub -t 'eds/flags/#' on 127.0.0.1:$port → $m/control-room.txt"
else
  echo "control room: Mosquitto is not installed; flags are shown from the ingest's log (\"flag received\")"
fi

# ------------------------------------------------------------------------------ the robot
say "the robot's route: 150 sweeps through the ground floor, three defects on two walls"
cp infra/scenarios/fzk-mission-defects.toml "$m/defects.toml"
$eds mission simulate --ifc "$model" --storey Erdgeschoss --out "$m/all" --sweeps 150 \
  --defects "$m/defects.toml" --truth "$m/truth.json" --malformed truncated@70 \
  --waypoint 1.0,8.0,1.2 --waypoint 3.3,8.0,1.2 --waypoint 4.7,8.0,1.2 --waypoint 7.3,8.0,1.2 \
  --waypoint 9.0,5.0,1.2 --waypoint 11.0,8.5,1.2 --waypoint 1.0,2.0,1.2 --waypoint 11.0,2.0,1.2
cat > "$m/inspect.toml" <<TOML
ifc_path = "$model"
sensor_serial = "SIM-LIDAR 0007"
[filter]
storeys = ["Erdgeschoss"]
[clusters]
min_points = 10
TOML
echo down > "$m/link"
cat > "$m/mission.toml" <<TOML
[mission]
id = "fzk-survey-1"
route = "AC20-FZK-Haus ground floor"
inspection = "inspect.toml"
[source]
dir = "sweeps"
[ledger]
db = "ledger"
key = "device.key"
device_id = "robot-7"
[output]
dir = "report"
# Every 5th sweep's raw cloud goes into the ledger as bulk evidence: VDES does not carry bulk,
# so it waits for the dock.
sweep_clouds_every = 5
[sync]
url = "$url"
link_file = "link"
# VDES-TER, time-compressed 8x.
[sync.profiles.vdes-ter]
rate_bps = 2457600
TOML
feed() { # feed FROM TO: the sensor driver renames sweeps into place (sidecar first)
  for i in $(seq "$1" "$2"); do
    n=$(printf 'sweep-%06d' "$i")
    mv "$m/all/$n.pose.json" "$m/sweeps/"; mv "$m/all/$n.ply" "$m/sweeps/"
    sleep 0.05
  done
}
wait_for() { # wait_for SECONDS CMD...: until CMD succeeds
  local t=$1; shift
  for _ in $(seq 1 $((t * 10))); do "$@" && return 0; sleep 0.1; done
  return 1
}
recorded() { grep -q "\"sweep\":\"$1.ply\"" "$m/events.jsonl"; }

say "offline (link down): the mission inspects each sweep as it arrives; flags are raised on board"
(cd "$m" && exec "$eds" mission run --config mission.toml --sync --json > events.jsonl 2> mission.stderr) &
mission_pid=$!
pids+=($mission_pid)
feed 1 40
wait_for 60 recorded sweep-000040 || { echo "the mission stopped:"; cat "$m/mission.stderr"; exit 2; }
grep '"event":"flag"' "$m/events.jsonl" | sed 's/.*"anomaly":\([0-9]*\).*"class":"\([a-z_]*\)".*"element":"\([^"]*\)".*"peak_mm":\([-0-9.]*\).*"sweep":"\([^"]*\)".*/  FLAG \1 \2 on \3, peak \4 mm (\5) — on board, nothing sent/' || true

say "the link comes up on VDES (time-compressed): the held flags leave first, new ones at once; the backlog waits"
t_vdes=$(ms)
echo vdes-ter > "$m/link"
feed 41 110
wait_for 90 recorded sweep-000110 || { cat "$m/mission.stderr"; exit 2; }
sleep 2
$eds sync status --db "$m/ledger" | sed 's/^/  /'

say "docked: Ethernet; the rest of the route, the mission report, and the backlog"
echo ethernet > "$m/link"
feed 111 150
touch "$m/sweeps/END"
wait "$mission_pid" || { echo "the mission failed:"; cat "$m/mission.stderr"; exit 2; }

say "the regulator: the cloud's bundle, verified offline with the robot's public key"
mkdir -p "$m/from-cloud"
curl -sf "$url/v1/devices/robot-7/bundle" | tar -x -C "$m/from-cloud"
verdict=$($verify "$m/from-cloud/bundle" --pubkey "$pub" 2>&1 | tail -1)
echo "  $verdict"
kill "$cloud_pid" 2>/dev/null || true

# ------------------------------------------------------------------------------ summary
say "summary ($(( $(date +%s) - t_start )) s, everything in $out)"
echo "construction: $(grep -m1 '^verdicts:' "$site/inspect.txt")"
echo "  report $site/inspection/report.json, plan.png, heatmap.png; bundle verified: $site_verdict"
ended=$(grep '"event":"ended"' "$m/events.jsonl")
synced=$(grep '"event":"synced"' "$m/events.jsonl" || true)
field() { echo "$1" | sed -n "s/.*\"$2\":\([^,}]*\).*/\1/p"; }
echo "mission fzk-survey-1: $(field "$ended" sweeps) sweeps ($(field "$ended" refused) refused), route coverage $(field "$ended" coverage_pct | cut -c1-5) %, verdicts $(echo "$ended" | sed -n 's/.*"verdicts":{\([^}]*\)}.*/\1/p')"
echo "flags (raised on board → at the control room):"
grep '"event":"flag"' "$m/events.jsonl" | while IFS= read -r f; do
  seq=$(field "$f" sequence); rec=$(field "$f" recorded_ms)
  if [ -s "$m/control-room.txt" ]; then
    at=$(grep -m1 "\"sequence\":$seq[,}]" "$m/control-room.txt" | cut -d' ' -f1 || true)
  else
    line=$(grep -m1 "flag received.*sequence=$seq " "$m/cloud/log" || true)
    at=$( [ -n "$line" ] && date -d "$(echo "$line" | cut -d' ' -f1)" +%s%3N || true)
  fi
  if [ -n "$at" ]; then
    if [ "$rec" -lt "$t_vdes" ]; then when="$(( at - t_vdes )) ms after the link came up"; else when="$(( at - rec )) ms after its record"; fi
  else when="not seen"; fi
  echo "  $(field "$f" class | tr -d '"') on $(field "$f" element | tr -d '"') peak $(field "$f" peak_mm) mm: $when"
done
echo "records: the ledger holds $(field "$synced" ledger_records), the cloud's receipt covers $(field "$synced" receipt_size)"
echo "regulator: $verdict"
echo "mission report: $m/report/ (mission.json, report.json, plan.png, heatmap.png); logs: $m/report/mission.log"
