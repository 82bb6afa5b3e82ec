#!/usr/bin/env bash
# Capacity through the balancer (issue #14): `tacsushi-bench robot` against 1,
# 2 and 3 replicas behind HAProxy (deploy/haproxy/haproxy.cfg, only the bind
# and server addresses replaced, as tests/balancer.rs does), and against one
# replica directly in the same run, for the cost of the extra hop.
#
#   scripts/bench-balancer.sh [MODEL_DIR]        (default models/generated/small)
#
# Env: REPLICAS ("1 2 3"), ROBOTS (robot counts, "4,8"), DURATION (15s per
# level), MODE (async), BIN (target/release). Replicas get --intra-threads 1 so
# that several share this box's cores; on N GPU boxes each has its own.
# Reports land in out/balancer/. Loopback only.
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${1:-models/generated/small}
REPLICAS=${REPLICAS:-1 2 3}
ROBOTS=${ROBOTS:-4,8}
DURATION=${DURATION:-15s}
MODE=${MODE:-async}
OUT=out/balancer
mkdir -p "$OUT"
source scripts/lib/bench.sh
need_model "$MODEL"
need_bins tacsushi-server tacsushi-bench
HAPROXY=$(command -v haproxy || echo /usr/sbin/haproxy)
[[ -x $HAPROXY ]] || { echo "$(basename "$0"): haproxy missing (scripts/setup.sh installs it)" >&2; exit 2; }

PIDS=()
cleanup() { for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

# replica NAME: starts one on free ports; appends "grpc_port metrics_port" to $OUT/replicas.
replica() {
  local g m
  g=$(free_port); m=$(free_port)
  "$BIN/tacsushi-server" --model-dir "$MODEL" --listen "127.0.0.1:$g" --metrics-listen "127.0.0.1:$m" \
    --intra-threads 1 --unready-delay 0s 2>"$OUT/$1.log" &
  PIDS+=($!)
  echo "$g $m" >> "$OUT/replicas"
}

bench() { # URL LABEL
  "$BIN/tacsushi-bench" --server "$1" --wait-ready 120s robot --robots "$ROBOTS" --mode "$MODE" \
    --duration "$DURATION" --timeout 10s --quiet --json > "$OUT/$2.json" || true
  echo "   $2 done" >&2
}

for n in $REPLICAS; do
  : > "$OUT/replicas"
  for i in $(seq 1 "$n"); do replica "r$n-$i"; done
  lb=$(free_port)
  python3 - deploy/haproxy/haproxy.cfg "$lb" "$OUT/replicas" > "$OUT/haproxy-$n.cfg" <<'PY'
import sys
shipped, lb, reps = open(sys.argv[1]).read().splitlines(), sys.argv[2], [l.split() for l in open(sys.argv[3])]
template = next(l for l in shipped if l.strip().startswith("server "))
out, done = [], False
for line in shipped:
    t = line.strip()
    if t.startswith("bind "):
        out.append(f"    bind 127.0.0.1:{lb} " + " ".join(t.split()[2:]))
    elif t.startswith("server "):
        if not done:
            for i, (g, m) in enumerate(reps, 1):
                w = template.split()
                w[1], w[2] = f"policy{i}", f"127.0.0.1:{g}"
                w[w.index("port") + 1] = m
                out.append("    " + " ".join(w))
            done = True
    else:
        out.append(line)
print("\n".join(out))
PY
  # Every replica warm (GET /ready 200) before the balancer sends it anything.
  python3 - "$OUT/replicas" <<'PY'
import sys, time, urllib.request
for g, m in (l.split() for l in open(sys.argv[1])):
    for _ in range(600):
        try:
            if urllib.request.urlopen(f"http://127.0.0.1:{m}/ready", timeout=1).status == 200: break
        except Exception: pass
        time.sleep(0.2)
    else: sys.exit(f"replica on {g} not ready after 120 s")
PY
  "$HAPROXY" -db -f "$OUT/haproxy-$n.cfg" 2>"$OUT/haproxy-$n.log" &
  PIDS+=($!)
  first=$(head -1 "$OUT/replicas" | cut -d' ' -f1)
  echo "== $n replica(s) behind HAProxy at 127.0.0.1:$lb ($MODEL, robots $ROBOTS, $DURATION each)" >&2
  if [[ $n == "$(echo $REPLICAS | cut -d' ' -f1)" ]]; then bench "http://127.0.0.1:$first" "direct-$n"; fi
  bench "http://127.0.0.1:$lb" "balancer-$n"
  cleanup; PIDS=()
done
trap - EXIT

python3 - "$OUT" $REPLICAS <<'PY'
import json, sys, os
out, reps = sys.argv[1], sys.argv[2:]
def levels(name):
    p = f"{out}/{name}.json"
    if not os.path.exists(p) or os.path.getsize(p) == 0:
        print(f"  (no {name}.json)"); return {}
    return {int(l["level"]): l for l in json.load(open(p))["levels"]}
rows = [(f"direct, 1 replica", levels(f"direct-{reps[0]}"))] + [(f"HAProxy, {n} replica(s)", levels(f"balancer-{n}")) for n in reps]
print(f"\n{'target':<24} {'robots':>6} {'chunk p50 ms':>12} {'p99 ms':>8} {'miss rate':>9} {'stall':>7} {'errors':>6}")
for label, ls in rows:
    for r, l in sorted(ls.items()):
        c = l["latency_ms"]["corrected"] or {}
        rb = l.get("robot") or {}
        print(f"{label:<24} {r:>6} {c.get('p50', float('nan')):>12.2f} {c.get('p99', float('nan')):>8.2f} {rb.get('miss_rate', float('nan')):>9.4f} {rb.get('stall_fraction', float('nan')):>7.4f} {l['errors'] + l['shed']:>6}")
d, b = rows[0][1], rows[1][1]
print("\nhop cost, same replica count (HAProxy / direct):")
for r in sorted(set(d) & set(b)):
    cd, cb = d[r]["latency_ms"]["corrected"], b[r]["latency_ms"]["corrected"]
    if cd and cb:
        print(f"  {r:>2} robots: p50 {cb['p50']:.2f} / {cd['p50']:.2f} ms = {cb['p50'] / cd['p50']:.2f}x (+{cb['p50'] - cd['p50']:.2f} ms), "
              f"p99 {cb['p99']:.2f} / {cd['p99']:.2f} ms = {cb['p99'] / cd['p99']:.2f}x")
PY
