#!/usr/bin/env bash
# Soak test (issue #5): 8 async robots on one server for 10 minutes.
#
#   scripts/soak.sh [MODEL_DIR] [DURATION] [ROBOTS]
#       defaults: models/generated/small 600s 8
#
# Starts a release server on a free loopback port, records its resident
# memory (VmRSS) after warm-up, every 30 s during the run, and at the end,
# runs `tacsushi-bench robot`, then prints RSS start/end, chunk, miss and
# error counts and the server's own request counters from /metrics.
# Output in out/soak/ (rss.csv, robot.json, metrics-end.txt, server.log).
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/generated/small}
DURATION=${2:-600s}
ROBOTS=${3:-8}
OUT=out/soak
mkdir -p "$OUT"
source scripts/lib/bench.sh
need_model "$MODEL"
need_bins tacsushi-server tacsushi-bench
mport=$(free_port)
start_server "$OUT/server.log" --model-dir "$MODEL" --metrics-listen "127.0.0.1:$mport"
pid=$SERVER_PID
rss() { awk '/VmRSS/ {print $2}' "/proc/$pid/status"; }
scrape() { python3 -c 'import sys,urllib.request; print(urllib.request.urlopen(sys.argv[1]).read().decode())' "http://127.0.0.1:$mport/metrics"; }
"$BIN/tacsushi-bench" --server "$SERVER_URL" --wait-ready 120s probe > /dev/null
start_rss=$(rss)
echo "seconds,rss_kib" > "$OUT/rss.csv"
echo "0,$start_rss" >> "$OUT/rss.csv"
echo "== soak: $ROBOTS robots for $DURATION on $MODEL (server pid $pid, RSS after warm-up $start_rss KiB)" >&2
( t=0; while kill -0 "$pid" 2>/dev/null; do sleep 30; t=$((t + 30)); r=$(rss 2>/dev/null) || break; echo "$t,$r" >> "$OUT/rss.csv"; done ) &
sampler=$!
set +e
"$BIN/tacsushi-bench" --server "$SERVER_URL" robot --robots "$ROBOTS" --duration "$DURATION" \
  --timeout 10s --json --plot "$OUT/robot.svg" > "$OUT/robot.json"
bench_rc=$?
set -e
end_rss=$(rss)
scrape > "$OUT/metrics-end.txt"
kill "$sampler" 2>/dev/null || true
stop_server
python3 - "$OUT" "$start_rss" "$end_rss" "$bench_rc" <<'PY'
import json, sys
out, start, end, rc = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
r = json.load(open(f"{out}/robot.json"))
print(f"bench exit {rc}, verdict {r['verdict']}")
for l in r["levels"]:
    rb = l.get("robot") or {}
    c = l["latency_ms"]["corrected"] or {}
    print(f"robots {int(l['level'])}: {l['seconds']:.0f} s, {l['requests']} chunk requests, ok {l['ok']}, "
          f"misses {rb.get('deadline_misses')}, miss rate {rb.get('miss_rate', 0):.4f}, shed {l['shed']}, errors {l['errors']} {l['error_messages'] or ''}")
    print(f"  chunk latency p50 {c.get('p50', 0):.2f} ms, p99 {c.get('p99', 0):.2f} ms, max {c.get('max', 0):.2f} ms")
print(f"server RSS after warm-up {start / 1024:.1f} MiB, at the end {end / 1024:.1f} MiB ({(end - start) / 1024:+.1f} MiB)")
for line in open(f"{out}/metrics-end.txt"):
    if line.startswith(("tacsushi_requests_total", "tacsushi_dropped_total", "tacsushi_open_sessions")):
        print("  " + line.strip())
PY
