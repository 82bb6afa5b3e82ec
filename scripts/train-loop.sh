#!/usr/bin/env bash
# The trained-policy loop on the sim task, end to end, in one command:
#   1. demonstrations: the scripted demonstrator, judged (tacsushi-executor collect);
#   2. the dataset (tacsushi-dataset, LeRobot v3 layout, meta/stats.json);
#   3. training: M3-like (concat), M5-like (gate), M6-like (gate + consequence supervision)
#      (train/, PyTorch on the CPU);
#   4. export of each into a model package (train/export.py: ORT vs torch per graph, check.py);
#   5. train/serve parity of the M6-like package (server vs torch on recorded frames);
#   6. closed-loop evaluation: seeded rollouts per condition through the server and the
#      executor (async, K = 12), judged, scored by tacsushi-eval with Wilson intervals.
#
# Usage: scripts/train-loop.sh [--smoke] [--out DIR]
#   --smoke   the version make test runs (tests/train_loop.rs): 8 demonstrations, 200
#             training steps of M6 only, parity on 200 frames, 3 rollouts
#   --out     where everything goes (default out/train-loop, or out/train-loop-smoke)
# Environment: DEMOS (240), STEPS (5000: at 1500 the trained policies held the ball in about
#   half the rollouts, at 5000 in 80-98 %, at 10000 no better), ROLLOUTS (50), JOBS (episodes
#   and rollouts at once: 6, 2 with --smoke; the sim is light, each job mostly waits on its
#   servo clock), SEED (0),
#   TACSUSHI_TRAIN_THREADS (torch threads; 0: all cores), TACSUSHI_LOOP_BIN (target/loop).
# Set-up (ONNX Runtime, models, the trainer's venv) happens first, as in make demo; then the
# binaries, in cargo's `loop` profile (release without debug info, the executor without
# its ROS driver) into target/loop/.
# Loopback only. Exit 0 when every stage succeeded.
set -euo pipefail
cd "$(dirname "$0")/.."

SMOKE=0
OUT=
while [[ $# -gt 0 ]]; do
  case $1 in
    --smoke) SMOKE=1; shift ;;
    --out) OUT=$2; shift 2 ;;
    -h|--help) awk 'NR > 1 && !/^#/ { exit } NR > 1 { sub(/^# ?/, ""); print }' "$0"; exit 0 ;;
    *) echo "train-loop: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [[ $SMOKE == 1 ]]; then
  OUT=${OUT:-out/train-loop-smoke}
  # Two jobs: make test runs the smoke on debug binaries beside the rest of the suite.
  DEMOS=${DEMOS:-8}; STEPS=${STEPS:-200}; ROLLOUTS=${ROLLOUTS:-3}; VARIANTS=(m6); SPLITS=ID; JOBS=${JOBS:-2}
else
  OUT=${OUT:-out/train-loop}
  DEMOS=${DEMOS:-240}; STEPS=${STEPS:-5000}; ROLLOUTS=${ROLLOUTS:-50}; VARIANTS=(m3 m5 m6); SPLITS=ID,OOD; JOBS=${JOBS:-6}
fi
SEED=${SEED:-0}
BIN=${TACSUSHI_LOOP_BIN:-target/loop}
PY=.venv-train/bin/python
export PYTHONPATH=train
# Training decodes camera frames with the server's decoder (train/tacsushi_train/spec.py).
export TACSUSHI_IMAGE_DECODE=${TACSUSHI_IMAGE_DECODE:-$BIN/tacsushi-image-decode}

stage() { printf '\n== [%s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }
START=$(date +%s)

if [[ -z ${TACSUSHI_LOOP_NO_SETUP:-} ]]; then
  stage "set-up (scripts/setup.sh --train) and the loop's binaries (target/loop/)"
  scripts/setup.sh --train
  cargo build --profile loop --locked --quiet -p tacsushi-server -p tacsushi-executor -p tacsushi-dataset -p tacsushi-eval \
    --no-default-features --features tacsushi-executor/sim
fi
mkdir -p "$OUT"

stage "1. $DEMOS scripted demonstrations (resumable: re-running skips finished episodes)"
"$BIN/tacsushi-executor" collect --out "$OUT/demos" --episodes "$DEMOS" --seed "$SEED" --jobs "$JOBS" --json > "$OUT/demos.json"
"$PY" -c 'import json,sys; s=json.load(open(sys.argv[1])); print("demonstrations: %d successful, %d failed (judged), %.0f s" % (s["successes"], s["failures"], s["wall_s"]))' "$OUT/demos.json" >&2

stage "2. dataset"
# The recorder may drop a frame on a loaded host; --resample holds the previous one.
"$BIN/tacsushi-dataset" "$OUT/demos" -o "$OUT/dataset" --force --resample > /dev/null

for v in "${VARIANTS[@]}"; do
  stage "3. train $v ($STEPS steps)"
  "$PY" -m tacsushi_train.train --dataset "$OUT/dataset" --config "train/configs/$v.toml" --steps "$STEPS" \
    --threads "${TACSUSHI_TRAIN_THREADS:-0}" \
    --out "$OUT/runs/$v" > "$OUT/runs-$v.json"
  stage "4. export $v"
  "$PY" train/export.py "$OUT/runs/$v/checkpoint.pt" -o "$OUT/packages/$v" --force > "$OUT/export-$v.json"
done

stage "5. train/serve parity (m6, 200 frames, Predict and Session, six perturbations)"
# A parity failure is reported at the end; the evaluation still runs.
PARITY=0
"$PY" -m tacsushi_train.parity --checkpoint "$OUT/runs/m6/checkpoint.pt" --package "$OUT/packages/m6" \
  --dataset "$OUT/dataset" --frames 200 --server-bin "$BIN/tacsushi-server" --json > "$OUT/parity.json" || PARITY=$?

stage "6. closed-loop evaluation ($ROLLOUTS rollouts per condition and split)"
POLICIES=(--policy "random=models/generated/tiny")
for v in "${VARIANTS[@]}"; do POLICIES+=(--policy "${v^^}=$OUT/packages/$v"); done
"$PY" -m tacsushi_train.closed_loop --out "$OUT/eval" --rollouts "$ROLLOUTS" --jobs "$JOBS" --splits "$SPLITS" \
  --bin "$BIN" --scripted "${POLICIES[@]}" | tee "$OUT/eval.txt"

stage "done in $(( $(date +%s) - START )) s: $OUT/eval.txt, $OUT/eval/eval.png, $OUT/runs/*/loss.png"
if [[ $PARITY != 0 ]]; then
  echo "train-loop: train/serve parity FAILED (exit $PARITY): see $OUT/parity.json and the [parity] lines above" >&2
  exit 1
fi
