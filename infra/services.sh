#!/usr/bin/env bash
# The real services the integration tests talk to, on 127.0.0.1 only:
#   - moto server (S3 + SQS)   port ${EDS_MOTO_PORT:-5055}
#   - Mosquitto (MQTT broker)  port ${EDS_MQTT_PORT:-1884}
#
# Usage: bash infra/services.sh start | stop | status | env
#
#   start   installs what is missing (pip 'moto[server]', apt mosquitto + mosquitto-clients),
#           starts each service whose port does not answer yet, waits until it answers.
#   stop    stops the processes this script started (by their recorded PIDs, nothing else).
#   status  one line per service; exit status 0 when both answer, 3 otherwise.
#   env     the addresses, as KEY=VALUE lines (eval-able).
#
# Idempotent, and safe to call repeatedly or from several test processes at once: start and stop
# hold an exclusive flock on target/infra/services.lock. PID files, logs and the Mosquitto config
# are in target/infra/, named by service and port (moto-5055.pid, mosquitto-1884.log, ...).
# Works on a fresh Debian machine as root (uses sudo for apt-get when not root).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

moto_port=${EDS_MOTO_PORT:-5055}
mqtt_port=${EDS_MQTT_PORT:-1884}
host=127.0.0.1
state="$root/target/infra"
lock="$state/services.lock"
moto_wait=${EDS_MOTO_WAIT_SECS:-90}
mqtt_wait=${EDS_MQTT_WAIT_SECS:-30}

log() { printf 'services.sh: %s\n' "$*" >&2; }
die() {
  log "error: $*"
  exit 1
}

as_root() {
  if [ "$(id -u)" = 0 ]; then
    "$@"
  elif command -v sudo >/dev/null 2>&1; then
    sudo "$@"
  else
    die "need root (or sudo) to run: $*"
  fi
}

apt_install() {
  # apt-get update first only when a package is missing from the current lists (a fresh
  # machine), or when the lists are stale and the install fails.
  export DEBIAN_FRONTEND=noninteractive
  local p updated=0
  for p in "$@"; do
    if ! apt-cache show "$p" >/dev/null 2>&1; then
      as_root apt-get update
      updated=1
      break
    fi
  done
  if ! as_root apt-get install -y --no-install-recommends "$@"; then
    [ "$updated" = 0 ] || die "apt-get install $* failed"
    as_root apt-get update
    as_root apt-get install -y --no-install-recommends "$@"
  fi
}

# ---- answering checks -------------------------------------------------------------------

moto_answers() {
  # A ListBuckets request must come back with HTTP 200 (moto accepts any credentials).
  python3 - "$host" "$moto_port" <<'PY' >/dev/null 2>&1
import sys, urllib.request
url = f"http://{sys.argv[1]}:{sys.argv[2]}/"
with urllib.request.urlopen(url, timeout=2) as r:
    sys.exit(0 if r.status == 200 else 1)
PY
}

mqtt_answers() {
  # A QoS 1 publish needs a CONNACK and a PUBACK from a real broker.
  command -v mosquitto_pub >/dev/null 2>&1 || return 1
  timeout 5 mosquitto_pub -h "$host" -p "$mqtt_port" -i "eds-services-probe-$$" \
    -t eds/services/probe -m ping -q 1 >/dev/null 2>&1
}

# ---- installs ---------------------------------------------------------------------------

install_moto() {
  if command -v python3 >/dev/null 2>&1 && python3 -c 'import moto.server' >/dev/null 2>&1; then
    return 0
  fi
  if ! command -v python3 >/dev/null 2>&1 || ! python3 -m pip --version >/dev/null 2>&1; then
    log "installing python3 and pip (apt)"
    apt_install python3 python3-pip
  fi
  log "installing moto[server] (pip)"
  local out
  if ! out=$(python3 -m pip install --quiet 'moto[server]' 2>&1); then
    if grep -q externally-managed <<<"$out"; then
      # Debian 12 marks the system interpreter as externally managed (PEP 668).
      python3 -m pip install --quiet --break-system-packages 'moto[server]'
    else
      printf '%s\n' "$out" >&2
      die "pip install 'moto[server]' failed"
    fi
  fi
  python3 -c 'import moto.server' || die "moto installed but 'import moto.server' fails"
}

install_mosquitto() {
  if command -v mosquitto >/dev/null 2>&1 && command -v mosquitto_sub >/dev/null 2>&1; then
    return 0
  fi
  # Debian installs the broker in /usr/sbin, which may not be on a non-root PATH.
  if [ -x /usr/sbin/mosquitto ] && command -v mosquitto_sub >/dev/null 2>&1; then
    return 0
  fi
  log "installing mosquitto and mosquitto-clients (apt)"
  apt_install mosquitto mosquitto-clients
}

install_faketime() {
  # libfaketime: tools/faults/edge.py steps the clock of `eds` with it.
  if [ -e /usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1 ] || command -v faketime >/dev/null 2>&1; then
    return 0
  fi
  log "installing faketime (apt; the clock campaign of tools/faults/edge.py)"
  apt_install faketime
}

mosquitto_bin() {
  command -v mosquitto 2>/dev/null || echo /usr/sbin/mosquitto
}

# ---- processes --------------------------------------------------------------------------

# pid_alive NAME: the recorded PID of NAME is running and still is NAME's process.
pid_alive() {
  local pidfile="$state/$1.pid" pid
  [ -f "$pidfile" ] || return 1
  pid=$(cat "$pidfile")
  [[ "$pid" =~ ^[0-9]+$ ]] || return 1
  kill -0 "$pid" 2>/dev/null || return 1
  # Guard against PID reuse: the command line must be the one we started.
  tr '\0' ' ' <"/proc/$pid/cmdline" 2>/dev/null | grep -q "$2"
}

# launch NAME LOG CMD...: start CMD detached from the caller (own session, no inherited
# descriptors: a test harness reading our stdout must not wait for the daemon to exit).
launch() {
  local name=$1 logfile=$2
  shift 2
  printf '\n==== %s starting %s\n' "$(date -u +%FT%TZ)" "$name" >>"$logfile"
  setsid "$@" </dev/null >>"$logfile" 2>&1 9>&- &
  echo $! >"$state/$name.pid"
}

# wait_answering NAME CHECK SECS LOG
wait_answering() {
  local name=$1 check=$2 secs=$3 logfile=$4 pid
  pid=$(cat "$state/$name.pid")
  local deadline=$((SECONDS + secs))
  while ! "$check"; do
    if ! kill -0 "$pid" 2>/dev/null; then
      log "$name (pid $pid) exited during start-up; last lines of $logfile:"
      tail -n 30 "$logfile" >&2 || true
      rm -f "$state/$name.pid"
      die "$name did not start"
    fi
    if [ "$SECONDS" -ge "$deadline" ]; then
      log "$name (pid $pid) does not answer after ${secs}s; last lines of $logfile:"
      tail -n 30 "$logfile" >&2 || true
      die "$name did not start in time"
    fi
    sleep 0.3
  done
  log "$name answering on $host (pid $pid)"
}

start_moto() {
  if moto_answers; then
    log "moto already answering on $host:$moto_port"
    return 0
  fi
  install_moto
  local logfile="$state/moto-$moto_port.log"
  launch "moto-$moto_port" "$logfile" python3 -m moto.server -H "$host" -p "$moto_port"
  wait_answering "moto-$moto_port" moto_answers "$moto_wait" "$logfile"
}

start_mosquitto() {
  install_mosquitto
  if mqtt_answers; then
    log "mosquitto already answering on $host:$mqtt_port"
    return 0
  fi
  local conf="$state/mosquitto-$mqtt_port.conf" logfile="$state/mosquitto-$mqtt_port.log"
  cat >"$conf" <<CONF
# Written by infra/services.sh: a test broker on $host only.
per_listener_settings false
listener $mqtt_port $host
allow_anonymous true
persistence false
log_dest stdout
log_type error
log_type warning
log_type notice
log_type information
CONF
  # As root, mosquitto drops to the 'mosquitto' user after reading the config; the log goes
  # to stdout (a file opened by this shell), so it needs no write access to target/.
  launch "mosquitto-$mqtt_port" "$logfile" "$(mosquitto_bin)" -c "$conf"
  wait_answering "mosquitto-$mqtt_port" mqtt_answers "$mqtt_wait" "$logfile"
}

stop_one() {
  local name=$1 pattern=$2 pidfile="$state/$1.pid" pid
  if ! [ -f "$pidfile" ]; then
    log "$name: not started by this script (no $pidfile)"
    return 0
  fi
  pid=$(cat "$pidfile")
  if ! pid_alive "$name" "$pattern"; then
    log "$name: recorded pid $pid is not running"
    rm -f "$pidfile"
    return 0
  fi
  kill "$pid"
  local i
  for i in $(seq 1 50); do
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.1
  done
  if kill -0 "$pid" 2>/dev/null; then
    log "$name (pid $pid) ignored SIGTERM for 5s; sending SIGKILL"
    kill -9 "$pid" 2>/dev/null || true
  fi
  rm -f "$pidfile"
  log "$name (pid $pid) stopped"
}

status_one() {
  local name=$1 pattern=$2 check=$3 port=$4 how="not started by this script"
  if pid_alive "$name" "$pattern"; then how="pid $(cat "$state/$name.pid")"; fi
  if "$check"; then
    echo "$name: answering on $host:$port ($how)"
    return 0
  fi
  echo "$name: not answering on $host:$port ($how)"
  return 1
}

print_env() {
  echo "EDS_MOTO_URL=http://$host:$moto_port"
  echo "EDS_MOTO_PORT=$moto_port"
  echo "EDS_MQTT_HOST=$host"
  echo "EDS_MQTT_PORT=$mqtt_port"
}

with_lock() {
  mkdir -p "$state"
  exec 9>>"$lock"
  flock -w 600 9 || die "timed out waiting for $lock"
  "$@"
  flock -u 9
  exec 9>&-
}

cmd_start() {
  start_moto
  start_mosquitto
  install_faketime
}

cmd_stop() {
  stop_one "moto-$moto_port" moto.server
  stop_one "mosquitto-$mqtt_port" mosquitto
}

case "${1:-}" in
  start) with_lock cmd_start ;;
  stop) with_lock cmd_stop ;;
  status)
    rc=0
    status_one "moto-$moto_port" moto.server moto_answers "$moto_port" || rc=3
    status_one "mosquitto-$mqtt_port" mosquitto mqtt_answers "$mqtt_port" || rc=3
    exit "$rc"
    ;;
  env) print_env ;;
  *)
    echo "usage: $0 start|stop|status|env" >&2
    exit 2
    ;;
esac
