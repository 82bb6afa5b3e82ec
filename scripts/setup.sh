#!/usr/bin/env bash
# One-time, idempotent set-up of everything the project needs beyond cargo:
#   .ort/lib/libonnxruntime.so  ONNX Runtime from the pinned PyPI wheel (sha256-checked);
#                               ORT_FLAVOR=gpu takes the pinned onnxruntime-gpu wheel (CUDA and
#                               TensorRT providers) instead
#   --ort-only                  only that step (the server's container build runs it)
#   .venv/                      Python with the pinned generator, interop-test and dataset-check packages,
#                               and the Python peer's of scripts/bench-peer.sh (grpcio-tools, onnxruntime)
#   --python-only               only the venv (scripts/bench-peer.sh runs it when the peer's are missing)
#   --train                     also .venv-train/: the trainer's Python (train/requirements.txt: PyTorch
#                               from PyPI, about 7 GB with its CUDA libraries, 2 minutes), for
#                               `make test` (the trained-policy loop's smoke test) and scripts/train-loop.sh
#   models/generated/{tiny,small,...}   reference model packages (seeded random weights;
#                               tiny-* are test variants: concat, nan, static-batch, slow)
#   ROS 1 (Debian packages)     roscore and rospy for the --hand shadow-ros test
#                               (tests/ros_hand.rs), installed with apt-get when missing
#   haproxy                     Debian's package, for tests/balancer.rs (apt-get, only when missing)
# Called by `make demo`, `make test` and `make bench`; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

ORT_VERSION=1.31.1
ORT_FLAVOR=${ORT_FLAVOR:-cpu}
case $ORT_FLAVOR in
  cpu)
    ORT_PROJECT=onnxruntime
    ORT_WHEEL="onnxruntime-${ORT_VERSION}-cp311-cp311-manylinux_2_28_x86_64.whl"
    ORT_SHA256=5752bd508126ae7c49894d3b9d2e83f0c3d487319246d04c444b393308d7ad7f
    ORT_LIBS="libonnxruntime.so.${ORT_VERSION} libonnxruntime_providers_shared.so" ;;
  gpu)
    ORT_PROJECT=onnxruntime-gpu
    ORT_WHEEL="onnxruntime_gpu-${ORT_VERSION}-cp311-cp311-manylinux_2_28_x86_64.whl"
    ORT_SHA256=e26c475fe361b2015f45b4b824bd13f0bb20204e59b62814e6f0acd5f3d491a6
    ORT_LIBS="libonnxruntime.so.${ORT_VERSION} libonnxruntime_providers_shared.so libonnxruntime_providers_cuda.so libonnxruntime_providers_tensorrt.so" ;;
  *) echo "setup: ORT_FLAVOR=${ORT_FLAVOR}: give cpu or gpu" >&2; exit 2 ;;
esac
PYTHON=${PYTHON:-python3}

say() { printf '[setup] %s\n' "$*" >&2; }

install_ort() {
  local lib=.ort/lib/libonnxruntime.so.${ORT_VERSION} flavor
  # Checkouts set up before the GPU flavor existed have no stamp: CPU.
  flavor=$(cat .ort/lib/.flavor 2>/dev/null || echo cpu)
  if [[ -f $lib && -L .ort/lib/libonnxruntime.so && $flavor == "$ORT_FLAVOR" ]]; then return; fi
  say "ONNX Runtime ${ORT_VERSION} (${ORT_FLAVOR}): fetching ${ORT_WHEEL} from PyPI"
  mkdir -p .cache/wheels .ort/lib
  local whl=.cache/wheels/${ORT_WHEEL}
  if [[ ! -f $whl ]] || ! echo "${ORT_SHA256}  ${whl}" | sha256sum -c --quiet - 2>/dev/null; then
    rm -f "$whl"
    "$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: \
      --python-version 3.11 --platform manylinux_2_28_x86_64 \
      -d .cache/wheels "${ORT_PROJECT}==${ORT_VERSION}"
  fi
  echo "${ORT_SHA256}  ${whl}" | sha256sum -c --quiet - || {
    echo "setup: ${whl} does not match the pinned sha256 ${ORT_SHA256}; refusing to use it" >&2; exit 1; }
  # Another flavor's provider libraries must not linger beside this one.
  rm -f .ort/lib/libonnxruntime_providers_*.so .ort/lib/.flavor
  "$PYTHON" - "$whl" $ORT_LIBS <<'PY'
import sys, zipfile, os
whl, names = sys.argv[1], sys.argv[2:]
with zipfile.ZipFile(whl) as z:
    for base in names:
        name = f"onnxruntime/capi/{base}"
        if name not in z.namelist():
            sys.exit(f"setup: {whl} has no {name}")
        dst = os.path.join(".ort/lib", base)
        with z.open(name) as src, open(dst + ".tmp", "wb") as out:
            while chunk := src.read(1 << 20):
                out.write(chunk)
        os.replace(dst + ".tmp", dst)
PY
  ln -sfn "libonnxruntime.so.${ORT_VERSION}" .ort/lib/libonnxruntime.so
  echo "$ORT_FLAVOR" > .ort/lib/.flavor
  say "ONNX Runtime (${ORT_FLAVOR}) installed in .ort/lib"
}

install_python() {
  # Every package pinned, transitive ones included: the generator's (onnx, numpy),
  # the interop test's generic gRPC client (grpcio, grpcio-reflection), the dataset
  # check's parquet reader (pyarrow; it reads what tacsushi-dataset writes, as training does)
  # and the bench-peer baseline's stubs and runtime (grpcio-tools, onnxruntime).
  local reqs=(models/generator/requirements.txt tests/interop/requirements.txt dataset/tests/requirements.txt scripts/peer/requirements.txt) stamp=.venv/.requirements
  if [[ -f $stamp ]] && cmp -s <(cat "${reqs[@]}") "$stamp"; then return; fi
  say "Python venv .venv with $(cat "${reqs[@]}" | tr '\n' ' ')"
  "$PYTHON" -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check "${reqs[@]/#/-r}"
  cat "${reqs[@]}" > "$stamp"
}

install_train() {
  local req=train/requirements.txt stamp=.venv-train/.requirements
  if [[ -f $stamp ]] && cmp -s "$req" "$stamp"; then return; fi
  say "Python venv .venv-train for the trainer (train/requirements.txt: torch, about 7 GB; a few minutes)"
  # PyPI's Linux torch carries its CUDA libraries (no CPU-only build is on PyPI): about
  # 7.5 GB installed. Refuse early, with the figure, rather than fail half-way through.
  local free_kb need_kb=$((9 * 1024 * 1024))
  free_kb=$(df -Pk . | awk 'NR==2 {print $4}')
  if [[ -n $free_kb && $free_kb -lt $need_kb ]]; then
    echo "setup: the trainer's venv needs about 9 GB free here; $((free_kb / 1024)) MB are." >&2
    echo "setup: free disk space (e.g. cargo clean, old clones) and run it again." >&2
    exit 1
  fi
  "$PYTHON" -m venv .venv-train
  .venv-train/bin/pip install --quiet --no-cache-dir --disable-pip-version-check -r "$req"
  cp "$req" "$stamp"
}

generate() {
  local name=$1; shift
  local out=models/generated/$name stamp=models/generated/$name/.generator-args
  local want="$* $(sha256sum models/generator/*.py | sha256sum | cut -c1-16)"
  if [[ -f $stamp && "$(cat "$stamp")" == "$want" ]]; then return; fi
  say "reference model '$name' ($*)"
  rm -rf "$out"
  .venv/bin/python models/generator/generate.py --out "$out" "$@" >&2
  echo "$want" > "$stamp"
}

# Debian 12's ROS 1 (ros_comm 1.15, the Noetic series): a real master and rospy for
# the fake Shadow hand of tests/ros_hand.rs. Installed only when something is missing.
# libssl-dev and pkg-config build openssl-sys, which roslibrust pulls in (through reqwest).
ROS_PACKAGES=(ros-core python3-rospy python3-genpy python3-std-msgs python3-sensor-msgs python3-trajectory-msgs libssl-dev pkg-config)
install_ros() {
  local missing=() p
  for p in "${ROS_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [[ ${#missing[@]} -eq 0 ]] && command -v roscore >/dev/null; then return; fi
  local cmd="apt-get install -y --no-install-recommends ${missing[*]:-ros-core}"
  if ! command -v apt-get >/dev/null; then
    echo "setup: ROS 1 packages missing (${missing[*]}) and apt-get is not available; install them with your package manager: $cmd" >&2
    exit 1
  fi
  local sudo=()
  if [[ $(id -u) -ne 0 ]]; then
    command -v sudo >/dev/null || { echo "setup: ROS 1 packages missing (${missing[*]}); run as root: $cmd" >&2; exit 1; }
    sudo=(sudo)
  fi
  say "ROS 1 from Debian: ${missing[*]}"
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${missing[@]}" >&2 \
    || { "${sudo[@]}" apt-get update >&2 && "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${missing[@]}" >&2; } \
    || { echo "setup: could not install ROS 1; run: $cmd" >&2; exit 1; }
  command -v roscore >/dev/null || { echo "setup: roscore is still not on PATH after installing ros-core" >&2; exit 1; }
}

# Debian puts it in /usr/sbin, which is not on a normal user's PATH.
have_haproxy() { command -v haproxy >/dev/null 2>&1 || [[ -x /usr/sbin/haproxy ]]; }

install_haproxy() {
  if have_haproxy; then return; fi
  say "HAProxy (Debian package haproxy) for the balancer test: apt-get install haproxy"
  local sudo=()
  if [[ $(id -u) -ne 0 ]]; then
    command -v sudo >/dev/null 2>&1 || {
      echo "setup: haproxy is missing and this is not root (no sudo either): run \`apt-get install haproxy\` as root, then make test" >&2; exit 1; }
    sudo=(sudo)
  fi
  # The package lists may be stale or absent (fresh containers): update once on failure.
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends haproxy >&2 \
    || { "${sudo[@]}" apt-get update -q >&2 && "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends haproxy >&2; } \
    || { echo "setup: apt-get install haproxy failed; tests/balancer.rs (make test) needs it" >&2; exit 1; }
  have_haproxy || { echo "setup: haproxy not found after apt-get install" >&2; exit 1; }
}

if [[ ${1:-} == --python-only ]]; then install_python; say "ready (Python venv only)"; exit 0; fi
install_ort
if [[ ${1:-} == --ort-only ]]; then say "ready (ONNX Runtime only)"; exit 0; fi
install_haproxy
install_python
install_ros
generate tiny --size tiny
generate tiny-concat --size tiny --fusion concat
generate tiny-nan --size tiny --poison nan
generate tiny-static-batch --size tiny --static-batch
# Deliberately slow (tens of ms per chunk on one thread, cost linear in the batch), with
# outputs identical to tiny's: overload, deadline and corrected-latency tests.
generate tiny-slow --size tiny --stall 500
for arg in "$@"; do
  case $arg in
    --small) generate small --size small ;;
    --train) install_train ;;
  esac
done
say "ready"
