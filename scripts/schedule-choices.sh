#!/usr/bin/env bash
# How stable the measured schedule is (issue #26): starts the release server
# N times on one package, reads the choice each start logs (the workers x
# threads marked `*`, and the latency path kept or not), stops it, and prints
# the N choices and how many agree with the most common one.
#
#   scripts/schedule-choices.sh [MODEL] [N]      (default: small 10)
#
# Give it a quiet host: the choice is measured, so a busy one moves it.
# Env: BIN (target/release), EXTRA (more server flags, e.g. "--latency-path off").
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-small}
N=${2:-10}
BIN=${BIN:-target/release}
DIR=models/generated/$MODEL
[[ -x $BIN/tacsushi-server ]] || { echo "schedule-choices: $BIN/tacsushi-server missing: run make demo (or cargo build --release -p tacsushi-server)" >&2; exit 1; }
[[ -d $DIR ]] || { echo "schedule-choices: $DIR missing: scripts/setup.sh${MODEL:+ --$MODEL} writes the reference packages" >&2; exit 1; }
log=$(mktemp)
PID=
cleanup() { if [[ -n $PID ]]; then kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; PID=; fi; rm -f "$log"; }
trap cleanup EXIT
uptime
choices=()
for i in $(seq 1 "$N"); do
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
  # shellcheck disable=SC2086
  "$BIN/tacsushi-server" --model-dir "$DIR" --listen "127.0.0.1:$port" --metrics-listen off --unready-delay 0s ${EXTRA:-} 2>"$log" &
  PID=$!
  for _ in $(seq 1 600); do
    grep -q "model warm; serving" "$log" && break
    kill -0 "$PID" 2>/dev/null || { cat "$log" >&2; echo "schedule-choices: the server exited during start $i" >&2; exit 1; }
    sleep 0.1
  done
  chosen=$(grep -oE '^\* [0-9]+x[0-9]+' "$log" | cut -c3- || true)
  lane=$(grep -oE '^L [0-9]+x[0-9]+' "$log" | cut -c3- || true)
  lane_mem=$(grep -E '^L [0-9]+x[0-9]+' "$log" | grep -oE 'memory \+[0-9?]+ MiB' || true)
  rss=$(grep -oE 'rss_mib=[0-9]+' "$log" | cut -d= -f2 || true)
  c="${chosen:-?}${lane:+ + latency $lane}"
  choices+=("$c")
  echo "start $i: $c (rss ${rss:-?} MiB${lane_mem:+; latency set $lane_mem})"
  kill "$PID"; wait "$PID" 2>/dev/null || true; PID=
done
printf '%s\n' "${choices[@]}" | sort | uniq -c | sort -rn | awk -v n="$N" 'NR==1 {print "most common: " $0 " (" $1 " of " n ")"} NR>1 {print "also:        " $0}'
uptime
