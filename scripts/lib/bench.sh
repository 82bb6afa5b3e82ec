# Shared by the benchmark scripts (sourced, not run): release binaries, free
# loopback ports, and a server that is stopped when the script exits.

BIN=${BIN:-target/release}

# need_bins NAME...: the release binaries must exist (the scripts do not build).
need_bins() {
  local b
  for b in "$@"; do
    [[ -x $BIN/$b ]] || { echo "$(basename "$0"): $BIN/$b missing; build it with: cargo build --release -p tacsushi-server -p tacsushi-client --features tacsushi-client/inproc" >&2; exit 2; }
  done
}

# need_model DIR: the model package must exist.
need_model() {
  [[ -d $1 ]] || { echo "$(basename "$0"): no model package at $1 (run scripts/setup.sh --small)" >&2; exit 2; }
}

# free_port: a TCP port on 127.0.0.1 nobody listens on right now.
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

# start_server LOG ARGS...: starts tacsushi-server on a free loopback port with
# ARGS; sets SERVER_PID and SERVER_URL, and stops it when the script exits.
start_server() {
  local log=$1 port
  shift
  port=$(free_port)
  "$BIN/tacsushi-server" --listen "127.0.0.1:$port" "$@" 2>"$log" &
  SERVER_PID=$!
  SERVER_URL=http://127.0.0.1:$port
  trap 'stop_server' EXIT
}

# stop_server: SIGTERM (the server drains) and wait.
stop_server() {
  if [[ -n ${SERVER_PID:-} ]]; then
    kill "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
    SERVER_PID=
  fi
  trap - EXIT
}
