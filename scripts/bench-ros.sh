#!/usr/bin/env bash
# The ROS path's timing (issue #10), against the fake Shadow hand:
#
#   scripts/bench-ros.sh [DURATION] [EXECUTOR...]     (default: 20s, $BIN/tacsushi-executor)
#
# For each EXECUTOR binary in turn (give two to compare builds side by side):
# Debian's roscore on a free loopback port, tests/ros/fake_hand.py (joint states
# at 125 Hz, tactile 100 Hz, a 30 Hz PNG camera), the tiny model's server, and
# `tacsushi-executor run --hand shadow-ros --json` for DURATION. Prints, per binary,
# what the driver measured (the summary's `ros` section: /joint_states
# inter-arrival and jitter against the 8 ms period as received, messages bunched
# under 2 ms, state arrival -> its command queued on the publisher) and what the
# fake hand measured (command inter-arrival as received; end to end from a joint
# state's publish to the receipt of the command computed from it, matched by
# header.seq). Loopback only, bounded (each run is killed DURATION + 90 s in).
# Reports in out/ros/. Env: BIN (target/release, built here; BIN=target/debug
# runs prebuilt debug binaries), MODEL (models/generated/tiny).
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION=${1:-20s}
shift || true
OUT=out/ros
MODEL=${MODEL:-models/generated/tiny}
mkdir -p "$OUT"
source scripts/lib/bench.sh
command -v roscore >/dev/null || { echo "$(basename "$0"): roscore is not on PATH (scripts/setup.sh installs Debian's ros-core)" >&2; exit 2; }
/usr/bin/python3 -c 'import rospy, genpy.dynamic' 2>/dev/null ||
  { echo "$(basename "$0"): rospy is not importable from /usr/bin/python3 (scripts/setup.sh installs python3-rospy)" >&2; exit 2; }
if [[ $# -eq 0 ]]; then
  need_bins tacsushi-server tacsushi-executor
  set -- "$BIN/tacsushi-executor"
else
  need_bins tacsushi-server
fi
need_model "$MODEL"
secs=$(python3 -c 'import sys, re; m = re.fullmatch(r"(\d+)(ms|s|m)?", sys.argv[1]); n = int(m[1]); print({"ms": n // 1000, "m": n * 60}.get(m[2], n))' "$DURATION")

# roscore and the fake hand run in sessions of their own (setsid): roscore
# signals its whole process group when it stops, and that must not be us.
ROS_PIDS=()
cleanup() {
  local p i
  for p in "${ROS_PIDS[@]}"; do kill -INT -- "-$p" 2>/dev/null || true; done
  for p in "${ROS_PIDS[@]}"; do
    # rospy may not exit on SIGINT (its threads): 5 s, then SIGKILL, as tests/ros_hand.rs does.
    for i in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
    kill -KILL -- "-$p" 2>/dev/null || true
    wait "$p" 2>/dev/null || true
  done
  ROS_PIDS=()
}
# wait_port PORT SECONDS: until something accepts on 127.0.0.1:PORT.
wait_port() {
  python3 - "$1" "$2" <<'PY' || { echo "$(basename "$0"): nothing listens on 127.0.0.1:$1 after $2 s" >&2; exit 2; }
import socket, sys, time
end = time.time() + float(sys.argv[2])
while time.time() < end:
    try:
        socket.create_connection(("127.0.0.1", int(sys.argv[1])), 0.5).close()
        sys.exit(0)
    except OSError:
        time.sleep(0.05)
sys.exit(1)
PY
}

start_server "$OUT/server.log" --model-dir "$MODEL" --metrics-listen off
trap 'cleanup; stop_server' EXIT
wait_port "${SERVER_URL##*:}" 60

n=0
for exe in "$@"; do
  n=$((n + 1))
  [[ -x $exe ]] || { echo "$(basename "$0"): $exe is not an executable" >&2; exit 2; }
  run=$OUT/run$n
  rm -rf "$run" && mkdir -p "$run"
  port=$(free_port)
  export ROS_MASTER_URI=http://127.0.0.1:$port ROS_IP=127.0.0.1 ROS_HOME=$PWD/$run/ros_home
  unset ROS_HOSTNAME
  setsid roscore -p "$port" >"$run/roscore.log" 2>&1 &
  ROS_PIDS+=($!)
  wait_port "$port" 30
  setsid /usr/bin/python3 tests/ros/fake_hand.py --log "$run/commands.jsonl" --msgs executor/msgs >"$run/fake_hand.log" 2>&1 &
  ROS_PIDS+=($!)
  end=$((SECONDS + 30))
  until grep -q "fake hand ready" "$run/fake_hand.log"; do
    ((SECONDS < end)) || { echo "$(basename "$0"): the fake hand did not start (see $run/fake_hand.log)" >&2; exit 2; }
    sleep 0.2
  done
  echo "== $exe: $DURATION against the fake hand on $ROS_MASTER_URI" >&2
  rc=0
  timeout -s KILL $((secs + 90)) "$exe" run --hand shadow-ros --ros-master-uri "$ROS_MASTER_URI" --server "$SERVER_URL" \
    --camera workspace=/camera/workspace/compressed --duration "$DURATION" --json >"$run/summary.json" 2>"$run/executor.log" || rc=$?
  echo "$exe" >"$run/executor"
  [[ $rc -eq 0 ]] || echo "$(basename "$0"): $exe exited $rc (see $run/executor.log)" >&2
  cleanup
done

python3 - "$OUT" "$n" <<'PY'
import json, math, sys
out, n = sys.argv[1], int(sys.argv[2])

def pct(v, p):
    if not v:
        return float("nan")
    v = sorted(v)
    return v[max(1, math.ceil(p * len(v))) - 1]

print(f"\n{'run':<4} {'js':>6} {'ia p50':>7} {'ia p99':>7} {'ia max':>7} {'jit p50':>7} {'jit p99':>7} {'bunch':>6} "
      f"{'s->c p50':>8} {'s->c p99':>8} {'r->c p99':>8} | {'cmds':>5} {'cia p50':>7} {'cia p99':>7} {'cia max':>7} {'bunch':>5} "
      f"{'e2e p50':>7} {'e2e p99':>7} {'e2e max':>7}")
for i in range(1, n + 1):
    d = f"{out}/run{i}"
    try:
        r = (json.load(open(f"{d}/summary.json")).get("ros") or {})
    except (OSError, ValueError):
        r = {}
    g = lambda k, q: (r.get(k) or {}).get(q, float("nan"))
    cmds = [json.loads(l) for l in open(f"{d}/commands.jsonl") if l.strip()]
    cmds = [c for c in cmds if c.get("kind") == "trajectory"]
    t = [c["t"] * 1e3 for c in cmds]
    cia = [b - a for a, b in zip(t, t[1:])]
    e2e = [c["e2e_ms"] for c in cmds if c.get("e2e_ms") is not None]
    print(f"{i:<4} {r.get('joint_states', 0):>6} {g('interarrival_ms', 'p50'):>7.2f} {g('interarrival_ms', 'p99'):>7.2f} "
          f"{g('interarrival_ms', 'max'):>7.2f} {g('jitter_ms', 'p50'):>7.2f} {g('jitter_ms', 'p99'):>7.2f} {r.get('bunched', 0):>6} "
          f"{g('state_to_command_ms', 'p50'):>8.2f} {g('state_to_command_ms', 'p99'):>8.2f} {g('read_to_command_ms', 'p99'):>8.2f} | "
          f"{len(cmds):>5} {pct(cia, .5):>7.2f} {pct(cia, .99):>7.2f} {max(cia, default=float('nan')):>7.2f} "
          f"{sum(1 for x in cia if x < 2.5):>5} {pct(e2e, .5):>7.2f} {pct(e2e, .99):>7.2f} {max(e2e, default=float('nan')):>7.2f}")
    with open(f"{d}/figures.json", "w") as f:
        json.dump({"executor": open(f"{d}/executor").read().strip(), "driver": r,
                   "hand": {"commands": len(cmds), "interarrival_ms": {"p50": pct(cia, .5), "p99": pct(cia, .99)},
                            "bunched": sum(1 for x in cia if x < 2.5), "e2e_ms": {"count": len(e2e), "p50": pct(e2e, .5), "p99": pct(e2e, .99)}}}, f)
print("\njs: /joint_states received by the executor; ia: their inter-arrival (ms, nominal 8); jit: |ia - 8|; bunch: ia under 2 ms;\n"
      "s->c: state arrival to its command queued (includes the wait for the 10 ms servo tick); r->c: loop read to queued;\n"
      "cia: commands' inter-arrival at the fake hand (nominal 10 ms; bunch: under 2.5 ms); e2e: joint state published to its command received.\n"
      f"Runs: " + ", ".join(f"{i} = {open(f'{out}/run{i}/executor').read().strip()}" for i in range(1, n + 1)))
PY
