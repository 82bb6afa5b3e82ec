# syntax=docker/dockerfile:1
# tacsushi-server on CPU only (the default ONNX Runtime wheel; no GPU needed).
#
#   docker build -f deploy/docker/server-cpu.Dockerfile -t tacsushi-server:cpu .
#   docker run -v /data/tacsushi-v3:/models:ro -v /etc/tacsushi/token:/run/secrets/tacsushi-token:ro \
#     -p 50051:50051 -p 9464:9464 tacsushi-server:cpu
#
# Same steps as server.Dockerfile with the CPU wheel (`scripts/setup.sh
# --ort-only`, what `make setup` runs). Not built in this repository's CI.

ARG RUST_IMAGE=rust:1.92-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* && python3 -m venv /opt/py
WORKDIR /src
COPY . .
RUN PYTHON=/opt/py/bin/python scripts/setup.sh --ort-only
RUN cargo build --release --locked -p tacsushi-server

FROM ${RUNTIME_IMAGE}
RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin tacsushi
COPY --from=build /src/target/release/tacsushi-server /opt/tacsushi/bin/tacsushi-server
COPY --from=build /src/.ort/lib/ /opt/tacsushi/bin/
USER 10001:10001
VOLUME ["/models"]
ENV TACSUSHI_MODEL_DIR=/models \
    TACSUSHI_DEVICE=cpu \
    TACSUSHI_LISTEN=0.0.0.0:50051 \
    TACSUSHI_METRICS_LISTEN=0.0.0.0:9464 \
    TACSUSHI_TOKEN_FILE=/run/secrets/tacsushi-token \
    TACSUSHI_UNREADY_DELAY=3s \
    TACSUSHI_DRAIN=10s
EXPOSE 50051 9464
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/tacsushi/bin/tacsushi-server"]
