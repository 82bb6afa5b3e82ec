# Fragment for the top-level Makefile (replaces its `bench` target): the serving
# benchmark with optional model selection and JSON output, then the executor's.
#   make bench                               # tiny and small, human table
#   make bench BENCH_MODELS=tiny             # only tiny
#   make bench BENCH_JSON=target/serving.json BENCH_ITERS=600
BENCH_MODELS ?=
BENCH_JSON ?=
BENCH_ITERS ?=
BENCH_THREADS ?=

## Benchmarks (needs the `small` reference model as well). Medians, never fails on speed.
bench: setup-small
	TACSUSHI_BENCH_JSON="$(BENCH_JSON)" TACSUSHI_BENCH_ITERS="$(BENCH_ITERS)" TACSUSHI_BENCH_THREADS="$(BENCH_THREADS)" \
	  $(CARGO) bench --locked -p tacsushi-tests --bench serving -- $(BENCH_MODELS)
	$(CARGO) bench --locked -p tacsushi-executor
