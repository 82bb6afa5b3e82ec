#!/usr/bin/env bash
# Fleet benchmark (issue #5): one server, many clients, batching on and off.
#
#   scripts/bench-fleet.sh [MODEL_DIR]        (default models/generated/small)
#
# For --max-batch 1 (batching off) and --max-batch 8 (on), starts a release
# server on a free loopback port, runs a closed-loop Predict sweep at 1, 4, 8
# and 16 clients, then robot mode with 8 and 16 async robots at the paper's
# timing, and prints throughput, p50/p99 and miss rates side by side.
# Reports land in out/fleet/. Loopback only; about 4 minutes per setting.
# Env: LEVELS (1,4,8,16), ROBOTS (8,16), ROBOT_DURATION (20s), BATCHES ("1 8").
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/generated/small}
LEVELS=${LEVELS:-1,4,8,16}
ROBOTS=${ROBOTS:-8,16}
ROBOT_DURATION=${ROBOT_DURATION:-20s}
BATCHES=${BATCHES:-1 8}
OUT=out/fleet
mkdir -p "$OUT"
source scripts/lib/bench.sh
need_model "$MODEL"
need_bins tacsushi-server tacsushi-bench

for mb in $BATCHES; do
  start_server "$OUT/server-batch$mb.log" --model-dir "$MODEL" --max-batch "$mb" --metrics-listen off
  echo "== server --max-batch $mb at $SERVER_URL ($MODEL), log $OUT/server-batch$mb.log" >&2
  echo "== concurrency $LEVELS" >&2
  "$BIN/tacsushi-bench" --server "$SERVER_URL" --wait-ready 120s concurrency --levels "$LEVELS" \
    --timeout 10s --quiet --json --plot "$OUT/concurrency-batch$mb.svg" > "$OUT/concurrency-batch$mb.json" || true
  echo "== robots $ROBOTS (async, $ROBOT_DURATION each)" >&2
  "$BIN/tacsushi-bench" --server "$SERVER_URL" robot --robots "$ROBOTS" --duration "$ROBOT_DURATION" \
    --timeout 10s --quiet --json > "$OUT/robot-batch$mb.json" || true
  stop_server
done

python3 - "$OUT" $BATCHES <<'PY'
import json, sys
out, batches = sys.argv[1], sys.argv[2:]
def load(name):
    try:
        return json.load(open(f"{out}/{name}"))
    except Exception as e:
        print(f"  (missing {name}: {e})"); return None
print("\nclosed loop, Predict (corrected latency):")
print(f"{'max_batch':>9} {'clients':>7} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'errors':>6}")
tput = {}
for mb in batches:
    r = load(f"concurrency-batch{mb}.json")
    for l in (r or {}).get("levels", []):
        c = l["latency_ms"]["corrected"] or {}
        tput[(mb, int(l["level"]))] = (l["throughput_rps"], c.get("p99"))
        print(f"{mb:>9} {int(l['level']):>7} {l['throughput_rps']:>8.1f} {c.get('p50', float('nan')):>8.2f} {c.get('p99', float('nan')):>8.2f} {l['errors'] + l['shed'] + l['misses']:>6}")
if len(batches) == 2:
    off, on = batches
    print("\nbatching gain (throughput on / off, p99 on vs off):")
    for n in sorted({k[1] for k in tput}):
        if (off, n) in tput and (on, n) in tput:
            (t0, p0), (t1, p1) = tput[(off, n)], tput[(on, n)]
            print(f"  {n:>2} clients: {t1 / t0:.2f}x throughput, p99 {p1:.2f} ms vs {p0:.2f} ms")
print("\nrobots (async, Session):")
print(f"{'max_batch':>9} {'robots':>6} {'chunks':>7} {'misses':>6} {'miss rate':>9} {'p50 ms':>8} {'p99 ms':>8}")
for mb in batches:
    r = load(f"robot-batch{mb}.json")
    for l in (r or {}).get("levels", []):
        rb = l.get("robot") or {}
        c = l["latency_ms"]["corrected"] or {}
        print(f"{mb:>9} {int(l['level']):>6} {rb.get('chunks', 0):>7} {rb.get('deadline_misses', 0):>6} {rb.get('miss_rate', 0):>9.4f} {c.get('p50', float('nan')):>8.2f} {c.get('p99', float('nan')):>8.2f}")
PY
