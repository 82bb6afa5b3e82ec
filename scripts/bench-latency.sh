#!/usr/bin/env bash
# Chunk latency the way robots feel it (issue #4), per model:
#
#   scripts/bench-latency.sh [MODEL...]      (default: tiny small)
#
# For each model: a release server on a free loopback port; closed-loop
# Predict at concurrency 1 with the in-process pipeline as the floor
# (--floor, so the report has the serving overhead as a ratio); then robot
# mode (Session streams) with 1, 4 and 8 robots at the spec's timing (16 steps
# of 68.75 ms, 12 executed), async and sync. Prints p50/p99, ratios and miss
# rates; JSON reports in out/latency/. Loopback only; ~2.5 minutes per model.
# Env: ROBOTS (1,4,8), DURATION per robot level (15s).
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=("$@")
[[ ${#MODELS[@]} -gt 0 ]] || MODELS=(tiny small)
ROBOTS=${ROBOTS:-1,4,8}
DURATION=${DURATION:-15s}
OUT=out/latency
mkdir -p "$OUT"
source scripts/lib/bench.sh
need_bins tacsushi-server tacsushi-bench

for m in "${MODELS[@]}"; do
  dir=models/generated/$m
  need_model "$dir"
  start_server "$OUT/server-$m.log" --model-dir "$dir" --metrics-listen off
  echo "== $m: server at $SERVER_URL" >&2
  "$BIN/tacsushi-bench" --server "$SERVER_URL" --wait-ready 120s concurrency --levels 1 --floor "$dir" \
    --quiet --json > "$OUT/predict-$m.json"
  for mode in async sync; do
    echo "== $m: robots $ROBOTS, $mode" >&2
    "$BIN/tacsushi-bench" --server "$SERVER_URL" robot --robots "$ROBOTS" --mode "$mode" --duration "$DURATION" \
      --quiet --json > "$OUT/robot-$m-$mode.json"
  done
  stop_server
done

python3 - "$OUT" "${MODELS[@]}" <<'PY'
import json, sys
out, models = sys.argv[1], sys.argv[2:]
p = lambda d, k: (d or {}).get(k, float("nan"))
print(f"\n{'model':<6} {'path':<22} {'p50 ms':>8} {'p99 ms':>8} {'ratio p50':>9} {'ratio p99':>9}")
for m in models:
    r = json.load(open(f"{out}/predict-{m}.json"))
    fl, lv = r.get("floor") or {}, r["levels"][0]
    fp = fl.get("latency_ms") or {}
    print(f"{m:<6} {'in-process':<22} {p(fp, 'p50'):>8.3f} {p(fp, 'p99'):>8.3f}")
    c = lv["latency_ms"]["corrected"]
    rp50 = (fl.get("overhead_p50") or [float("nan")])[0]
    rp99 = (fl.get("overhead_p99") or [float("nan")])[0]
    print(f"{m:<6} {'Predict (1 in flight)':<22} {p(c, 'p50'):>8.3f} {p(c, 'p99'):>8.3f} {rp50:>9.2f} {rp99:>9.2f}")
    for mode in ("async", "sync"):
        rr = json.load(open(f"{out}/robot-{m}-{mode}.json"))
        for l in rr["levels"]:
            c = l["latency_ms"]["corrected"]
            if int(l["level"]) == 1:
                f50 = p(fp, "p50")
                print(f"{m:<6} {'Session, 1 robot ' + mode:<22} {p(c, 'p50'):>8.3f} {p(c, 'p99'):>8.3f} {p(c, 'p50') / f50:>9.2f} {p(c, 'p99') / p(fp, 'p99'):>9.2f}")
print(f"\n{'model':<6} {'mode':<6} {'robots':>6} {'chunks':>7} {'misses':>6} {'miss rate':>9} {'p50 ms':>8} {'p99 ms':>8} {'stall':>6} {'errors':>6}")
for m in models:
    for mode in ("async", "sync"):
        rr = json.load(open(f"{out}/robot-{m}-{mode}.json"))
        for l in rr["levels"]:
            rb, c = l.get("robot") or {}, l["latency_ms"]["corrected"]
            print(f"{m:<6} {mode:<6} {int(l['level']):>6} {rb.get('chunks', 0):>7} {rb.get('deadline_misses', 0):>6} "
                  f"{rb.get('miss_rate', 0):>9.4f} {p(c, 'p50'):>8.2f} {p(c, 'p99'):>8.2f} {rb.get('stall_fraction', 0):>6.3f} {l['errors']:>6}")
PY
