# The two commands a new user needs: `make demo` and `make test`.
# Both install everything first (ONNX Runtime, Python venv, reference models).

CARGO ?= cargo
export CARGO_TERM_COLOR ?= never

.PHONY: demo test bench setup setup-small setup-train build train-loop check-lerobot clean-generated

## Run the server on the reference model and drive it end to end.
demo: build
	scripts/demo.sh

## Every binary the README's next steps use, in release (target/release/).
build: setup
	$(CARGO) build --release --locked -p tacsushi-server -p tacsushi-bench -p tacsushi-executor -p tacsushi-dataset -p tacsushi-eval

## All set-up (the trainer's PyTorch venv included), then every test of the workspace, and a
## compile check of the feature-off builds (the executor without ROS, the hand without parry3d).
test: setup-train
	$(CARGO) test --workspace --locked
	$(CARGO) check --locked -p tacsushi-executor --no-default-features
	$(CARGO) check --locked -p tacsushi-hand --no-default-features

BENCH_MODELS ?=
BENCH_JSON ?=
BENCH_ITERS ?=
BENCH_THREADS ?=

## Benchmarks (needs the `small` reference model as well). Medians, never fails on speed.
bench: setup-small
	TACSUSHI_BENCH_JSON="$(BENCH_JSON)" TACSUSHI_BENCH_ITERS="$(BENCH_ITERS)" TACSUSHI_BENCH_THREADS="$(BENCH_THREADS)" \
	  $(CARGO) bench --locked -p tacsushi-tests --bench serving -- $(BENCH_MODELS)
	$(CARGO) bench --locked -p tacsushi-hand
	$(CARGO) bench --locked -p tacsushi-executor

## The trained-policy loop on the sim task: demonstrations, dataset, training (M3/M5/M6-like),
## export, parity, closed-loop evaluation (docs/train-your-own-policy.md), set-up included (the
## trainer's venv, the loop's binaries in target/loop/).
train-loop:
	scripts/train-loop.sh

## LeRobot 0.4.4 itself (a throw-away venv, about 8 GB with torch; not part of `make test`)
## loads, merges and trains ACT for 2 steps on a dataset tacsushi-dataset wrote.
check-lerobot: build
	scripts/check-lerobot.sh

setup:
	scripts/setup.sh

setup-small:
	scripts/setup.sh --small

setup-train:
	scripts/setup.sh --train

clean-generated:
	rm -rf models/generated
