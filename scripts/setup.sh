#!/usr/bin/env bash
# One-time, idempotent set-up of everything the project needs beyond cargo:
#   .ort/lib/libonnxruntime.so  ONNX Runtime from the pinned PyPI wheel (sha256-checked)
#   .venv/                      Python with the pinned generator and interop-test packages
#   models/generated/{tiny,small,...}   reference model packages (seeded random weights;
#                               tiny-* are test variants: concat, nan, static-batch, slow)
#   ROS 1 (Debian packages)     roscore and rospy for the --hand shadow-ros test
#                               (tests/ros_hand.rs), installed with apt-get when missing
# Called by `make demo`, `make test` and `make bench`; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

ORT_VERSION=1.31.1
ORT_WHEEL="onnxruntime-${ORT_VERSION}-cp311-cp311-manylinux_2_28_x86_64.whl"
ORT_SHA256=5752bd508126ae7c49894d3b9d2e83f0c3d487319246d04c444b393308d7ad7f
PYTHON=${PYTHON:-python3}

say() { printf '[setup] %s\n' "$*" >&2; }

install_ort() {
  local lib=.ort/lib/libonnxruntime.so.${ORT_VERSION}
  if [[ -f $lib && -L .ort/lib/libonnxruntime.so ]]; then return; fi
  say "ONNX Runtime ${ORT_VERSION}: fetching ${ORT_WHEEL} from PyPI"
  mkdir -p .cache/wheels .ort/lib
  local whl=.cache/wheels/${ORT_WHEEL}
  if [[ ! -f $whl ]] || ! echo "${ORT_SHA256}  ${whl}" | sha256sum -c --quiet - 2>/dev/null; then
    rm -f "$whl"
    "$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: \
      --python-version 3.11 --platform manylinux_2_28_x86_64 \
      -d .cache/wheels "onnxruntime==${ORT_VERSION}"
  fi
  echo "${ORT_SHA256}  ${whl}" | sha256sum -c --quiet - || {
    echo "setup: ${whl} does not match the pinned sha256 ${ORT_SHA256}; refusing to use it" >&2; exit 1; }
  "$PYTHON" - "$whl" "$ORT_VERSION" <<'PY'
import sys, zipfile, os
whl, ver = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(whl) as z:
    for name in (f"onnxruntime/capi/libonnxruntime.so.{ver}", "onnxruntime/capi/libonnxruntime_providers_shared.so"):
        dst = os.path.join(".ort/lib", os.path.basename(name))
        with z.open(name) as src, open(dst + ".tmp", "wb") as out:
            out.write(src.read())
        os.replace(dst + ".tmp", dst)
PY
  ln -sfn "libonnxruntime.so.${ORT_VERSION}" .ort/lib/libonnxruntime.so
  say "ONNX Runtime installed in .ort/lib"
}

install_python() {
  # Every package pinned, transitive ones included: the generator's (onnx, numpy)
  # and the interop test's generic gRPC client (grpcio, grpcio-reflection).
  local reqs=(models/generator/requirements.txt tests/interop/requirements.txt) stamp=.venv/.requirements
  if [[ -f $stamp ]] && cmp -s <(cat "${reqs[@]}") "$stamp"; then return; fi
  say "Python venv .venv with $(cat "${reqs[@]}" | tr '\n' ' ')"
  "$PYTHON" -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check "${reqs[@]/#/-r}"
  cat "${reqs[@]}" > "$stamp"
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

install_ort
install_python
install_ros
generate tiny --size tiny
generate tiny-concat --size tiny --fusion concat
generate tiny-nan --size tiny --poison nan
generate tiny-static-batch --size tiny --static-batch
# Deliberately slow (tens of ms per chunk on one thread, cost linear in the batch), with
# outputs identical to tiny's: overload, deadline and corrected-latency tests.
generate tiny-slow --size tiny --stall 500
if [[ ${1:-} == --small ]]; then generate small --size small; fi
say "ready"
