#!/usr/bin/env bash
# The server against a minimal Python peer (issue #15), side by side:
#
#   scripts/bench-peer.sh [MODEL...]      (default: tiny small)
#
# The peer is scripts/peer/peer_server.py, a BASELINE written the way a
# competent lab would: grpcio's thread pool in front of onnxruntime, one
# session per graph shared by the threads, ONNX Runtime's spinning off, on the
# same model package and proto. Against it: the release tacsushi-server with its
# default (measured) schedule, and the same with --max-batch 1 ("mb1", batching
# off; the schedule of workers and threads still measured).
#
# For each model, REPEATS times, the three servers in turn (the order rotates
# each repeat, so no server always runs after another): closed-loop Predict at
# 1, 2, 4 and 8 clients (tacsushi-bench concurrency, one level per call) and 8
# virtual robots on Session streams (tacsushi-bench robot). Each server runs
# alone on the loopback; its process CPU time (utime + stime from /proc) is read
# around every call, so CPU-ms per request is reported too: on a noisy host it
# moves much less than throughput does. Ours at 1 client also runs the
# in-process floor (tacsushi-bench --floor, at the intra-op threads a lone
# request runs on: every core when the server keeps its latency path, else
# the schedule's; between the served windows), for the serving overhead: its
# p50 less the floor's, its p50 over the floor's, and the backbone's median
# served and in process (whether the overhead is in the graphs or around them).
# Prints per level the ratios
# ours/peer of throughput and p99 for every repeat and their median, ours/mb1
# p99, CPU-ms per request, and the compute limit (cores / the best CPU-ms per
# item the warm-up measured). JSON in out/peer/. Loopback only; about 35 s per
# server, model and repeat (about 12 minutes with the defaults).
#
# Env: REPEATS (3), LEVELS (1,2,4,8), ROBOTS (8), WINDOW (1s), MAX_WINDOWS (3),
# WARMUP (1s), ROBOT_DURATION (15s: about 150 chunks, so the p99 is not one chunk's time), SERVERS ("ours peer mb1"), BIN (target/release).
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=("$@")
[[ ${#MODELS[@]} -gt 0 ]] || MODELS=(tiny small)
REPEATS=${REPEATS:-3}
LEVELS=${LEVELS:-1,2,4,8}
ROBOTS=${ROBOTS:-8}
WINDOW=${WINDOW:-1s}
MAX_WINDOWS=${MAX_WINDOWS:-3}
WARMUP=${WARMUP:-1s}
ROBOT_DURATION=${ROBOT_DURATION:-15s}
read -r -a SERVERS <<< "${SERVERS:-ours peer mb1}"
OUT=out/peer
mkdir -p "$OUT"
source scripts/lib/bench.sh
need_bins tacsushi-server tacsushi-bench
for m in "${MODELS[@]}"; do need_model "models/generated/$m"; done

# The peer's packages (grpcio-tools, onnxruntime), pinned in
# scripts/peer/requirements.txt, come with the project's venv set-up.
if ! .venv/bin/python -c 'import grpc_tools, onnxruntime' 2>/dev/null; then
  echo "== installing the peer's Python packages (scripts/setup.sh --python-only)" >&2
  scripts/setup.sh --python-only
fi

PID=
cleanup() { if [[ -n $PID ]]; then kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; PID=; fi; }
trap cleanup EXIT

# cpu_s PID: the process's CPU time so far, seconds.
cpu_s() { python3 -c 'import os,sys; f=open(f"/proc/{sys.argv[1]}/stat").read().rsplit(")",1)[1].split(); print((int(f[11])+int(f[12]))/os.sysconf("SC_CLK_TCK"))' "$1"; }

# start NAME MODEL: starts that server on a free port; sets PID, URL, METRICS.
start() {
  local name=$1 dir=models/generated/$2 port mport log=$OUT/server-$2-$1.log
  port=$(free_port)
  URL=http://127.0.0.1:$port
  METRICS=
  case $name in
    ours|mb1)
      mport=$(free_port)
      METRICS=http://127.0.0.1:$mport/metrics
      local extra=()
      [[ $name == mb1 ]] && extra=(--max-batch 1)
      "$BIN/tacsushi-server" --listen "127.0.0.1:$port" --model-dir "$dir" --metrics-listen "127.0.0.1:$mport" \
        --unready-delay 0s --drain 1s "${extra[@]}" 2>"$log" &
      ;;
    peer)
      .venv/bin/python scripts/peer/peer_server.py --model-dir "$dir" --port "$port" 2>"$log" &
      ;;
    *) echo "bench-peer: unknown server '$name' in SERVERS (ours, peer, mb1)" >&2; exit 2 ;;
  esac
  PID=$!
}

# measure TAG ARGS...: one tacsushi-bench call, with the server's CPU around it.
measure() {
  local tag=$1 c0 c1
  shift
  c0=$(cpu_s "$PID")
  "$BIN/tacsushi-bench" --server "$URL" --wait-ready 120s "$@" --warmup "$WARMUP" --quiet --json > "$OUT/$tag.json" || true
  c1=$(cpu_s "$PID")
  echo "{\"cpu_s\": $(python3 -c "print($c1 - $c0)")}" > "$OUT/$tag.cpu.json"
}

started=$(date +%s)
for rep in $(seq 1 "$REPEATS"); do
  for m in "${MODELS[@]}"; do
    n=${#SERVERS[@]}
    for i in $(seq 0 $((n - 1))); do
      s=${SERVERS[$(( (i + rep - 1) % n ))]}
      echo "== repeat $rep/$REPEATS, $m, $s" >&2
      start "$s" "$m"
      # Ready (model loaded, schedule measured) before the first CPU reading,
      # so that start-up is not charged to the 1-client level.
      "$BIN/tacsushi-bench" --server "$URL" --wait-ready 120s probe > /dev/null ||
        { echo "bench-peer: $s on $m did not become ready; its log: $OUT/server-$m-$s.log" >&2; exit 1; }
      # Ours at 1 client also runs the in-process floor, with the intra-op
      # threads a lone request runs on (every core on the latency path, else
      # the schedule's), for one window before each served window and after
      # the last (the client held meanwhile), so that the host's speed
      # drifting moves both alike: the serving overhead is the served p50
      # less the floor's (issue #15's definition).
      floor=()
      if [[ $s == ours ]]; then
        threads=$(python3 -c 'import re,sys,urllib.request; t=urllib.request.urlopen(sys.argv[1]).read().decode(); m=re.search(r"tacsushi_schedule_info\{[^}]*intra_threads=\"(\d+)\"", t); print(sys.argv[2] if "tacsushi_path_single_seconds{path=\"latency\"}" in t else (m.group(1) if m else 0))' "$METRICS" "$(nproc)")
        floor=(--floor "models/generated/$m" --floor-threads "$threads")
      fi
      IFS=, read -r -a levels <<< "$LEVELS"
      for c in "${levels[@]}"; do
        extra=()
        [[ $c == 1 ]] && extra=("${floor[@]}")
        measure "$m-$s-r$rep-c$c" concurrency --levels "$c" --window "$WINDOW" --max-windows "$MAX_WINDOWS" "${extra[@]}"
      done
      measure "$m-$s-r$rep-robots" robot --robots "$ROBOTS" --duration "$ROBOT_DURATION"
      if [[ -n $METRICS ]]; then
        python3 -c 'import sys,urllib.request; print(urllib.request.urlopen(sys.argv[1]).read().decode())' "$METRICS" > "$OUT/$m-$s-r$rep.metrics" || true
      fi
      cleanup
    done
  done
done
echo "== measured in $(( $(date +%s) - started )) s" >&2

python3 - "$OUT" "$REPEATS" "$LEVELS" "$ROBOTS" "$(nproc)" "${SERVERS[*]}" "${MODELS[@]}" <<'PY'
import json, os, re, statistics, sys
out, repeats, levels, robots, cores, servers, models = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(","), sys.argv[4], int(sys.argv[5]), sys.argv[6].split(), sys.argv[7:]
nan = float("nan")

def load(m, s, r, lvl):
    tag = f"{m}-{s}-r{r}-{'robots' if lvl == 'robots' else 'c' + lvl}"
    try:
        rep = json.load(open(f"{out}/{tag}.json"))
        cpu = json.load(open(f"{out}/{tag}.cpu.json"))["cpu_s"]
    except (OSError, ValueError, KeyError):
        return None
    l = (rep.get("levels") or [None])[0]
    if not l:
        return None
    lat = (l.get("latency_ms") or {}).get("corrected") or {}
    reqs = sum(x.get("requests", 0) for x in rep["levels"]) + (rep.get("warmup") or {}).get("requests", 0)
    return {"thr": l.get("throughput_rps", nan), "p50": lat.get("p50", nan), "p99": lat.get("p99", nan),
            "cpu_ms": 1e3 * cpu / reqs if reqs else nan, "errors": l.get("errors", 0) + l.get("misses", 0), "n": l.get("ok", 0),
            "shed": l.get("shed", 0), "sent": l.get("requests", 0)}

def med(v):
    v = [x for x in v if x == x]
    return statistics.median(v) if v else nan

def f(v, d=2):
    return "-" if v != v else f"{v:.{d}f}"

for m in models:
    print(f"\n== {m}: ours (measured schedule) vs the Python peer; mb1 = ours with --max-batch 1")
    for s in ("ours", "mb1"):
        text = open(f"{out}/{m}-{s}-r1.metrics").read() if os.path.exists(f"{out}/{m}-{s}-r1.metrics") else ""
        info = re.search(r"tacsushi_schedule_info\{([^}]*)\}", text)
        lane = re.search(r'tacsushi_path_single_seconds\{path="latency"\} (\S+)', text)
        cpus = [float(v) for v in re.findall(r"tacsushi_schedule_cpu_per_item_seconds\{[^}]*\} (\S+)", text)]
        if info:
            limit = cores / min(cpus) if cpus else nan
            print(f"   {s} schedule: {info.group(1)}; best CPU per item at warm-up {f(1e3 * min(cpus), 3) if cpus else '-'} ms "
                  f"-> compute limit {cores} cores / that = {f(limit, 0)}/s; latency path "
                  + (f"kept (1x{cores}, one request {f(1e3 * float(lane.group(1)), 2)} ms)" if lane else "off"))
        shares = []
        for r in range(1, repeats + 1):
            t = open(f"{out}/{m}-{s}-r{r}.metrics").read() if os.path.exists(f"{out}/{m}-{s}-r{r}.metrics") else ""
            lat = re.search(r'tacsushi_path_requests_total\{path="latency"\} (\S+)', t)
            thr = re.search(r'tacsushi_path_requests_total\{path="throughput"\} (\S+)', t)
            if lat and thr and float(lat.group(1)) + float(thr.group(1)) > 0:
                shares.append(float(lat.group(1)) / (float(lat.group(1)) + float(thr.group(1))))
        if shares:
            print(f"   {s} share of requests on the latency path, whole run per repeat: {' '.join(f(x) for x in shares)}")
    print(f"   {'level':<10} {'thr ours/peer (per repeat)':<30} {'median':>7} | {'p99 ours/peer (per repeat)':<30} {'median':>7} | "
          f"{'p99 ours/mb1':>12} | {'ours ok/s':>9} {'peer ok/s':>9} | {'CPU-ms/req ours':>15} {'peer':>6} {'mb1':>6} | err | ours shed")
    for lvl in levels + ["robots"]:
        rows = {s: [load(m, s, r, lvl) for r in range(1, repeats + 1)] for s in servers}
        get = lambda s, k: [x[k] if x else nan for x in rows.get(s, [])]
        thr_r = [a / b if b else nan for a, b in zip(get("ours", "thr"), get("peer", "thr"))]
        p99_r = [a / b if b else nan for a, b in zip(get("ours", "p99"), get("peer", "p99"))]
        mb1_r = [a / b if b else nan for a, b in zip(get("ours", "p99"), get("mb1", "p99"))]
        name = f"{robots} robots" if lvl == "robots" else f"{lvl} clients"
        errs = sum(x["errors"] for s in servers for x in rows[s] if x)
        # Requests our admission refused (RESOURCE_EXHAUSTED), as a share of those sent: a
        # closed-loop client resends at once, so a high share means the throughput ratio
        # measures the retry storm, not compute (the peer has no admission).
        sheds = [x["shed"] / x["sent"] if x and x["sent"] else nan for x in rows.get("ours", [])]
        print(f"   {name:<10} {' '.join(f(x) for x in thr_r):<30} {f(med(thr_r)):>7} | {' '.join(f(x) for x in p99_r):<30} {f(med(p99_r)):>7} | "
              f"{f(med(mb1_r)):>12} | {f(med(get('ours', 'thr')), 0):>9} {f(med(get('peer', 'thr')), 0):>9} | "
              f"{f(med(get('ours', 'cpu_ms')), 3):>15} {f(med(get('peer', 'cpu_ms')), 3):>6} {f(med(get('mb1', 'cpu_ms')), 3):>6} | {errs:>3} | {f(med(sheds))}")
        if lvl == "robots":
            print(f"   {'':<10} (each robots p99 is over the chunks of one run: ours {' '.join(f(x, 0) for x in get('ours', 'n'))}, "
                  f"peer {' '.join(f(x, 0) for x in get('peer', 'n'))})")
    over, outside, receive, queue, ratio, backbone = [], [], [], [], [], []
    for r in range(1, repeats + 1):
        try:
            rep = json.load(open(f"{out}/{m}-ours-r{r}-c1.json"))
        except (OSError, ValueError):
            continue
        fl = rep.get("floor") or {}
        over += [1e3 * v for v in (fl.get("overhead_p50_ms") or [])[:1] if v is not None]
        ratio += [v for v in (fl.get("overhead_p50") or [])[:1] if v is not None]
        su = ((rep.get("levels") or [{}])[0]).get("server_us") or {}
        queue += [su["queue"]] if "queue" in su else []
        outside += [su["outside"]] if "outside" in su else []
        receive += [su["receive"]] if "receive" in su else []
        fs = fl.get("stages_us") or {}
        if "backbone" in su and fs.get("backbone"):
            backbone.append((su["backbone"], fs["backbone"]))
    if over:
        print(f"   serving overhead at 1 client, ours p50 - in-process floor p50 (floor at the threads a lone request runs on), us: "
              f"{' '.join(f(x, 0) for x in over)}; median {f(med(over), 0)}" + (" (target <= 350)" if m == "tiny" else ""))
        print(f"   ours at 1 client, server medians: outside_us {' '.join(f(x, 0) for x in outside)}" + (" (target < 50)" if m == "tiny" else "") + "; "
              f"receive_us (the body on the wire) {' '.join(f(x, 0) for x in receive)}; queue_us {' '.join(f(x, 0) for x in queue)}")
    if backbone:
        print(f"   backbone median at 1 client, served / in process, us: {' '.join(f'{a}/{b}' for a, b in backbone)}")
    if ratio:
        print(f"   ours p50 / in-process floor p50 at 1 client: {' '.join(f(x) for x in ratio)}; median {f(med(ratio))}"
              + (" (target <= 1.15)" if m == "small" else ""))
print("\nratios < 1 for p99 and > 1 for throughput favour ours; CPU-ms/req is the server process's CPU over every request of the call")
print("(warm-up included); 'robots' throughput is set by the robots' clock, so there only p99 and CPU compare.")
PY
