#!/usr/bin/env bash
# Install ColDE into ./.venv.   scripts/install.sh [serve|render|dev]
#   serve:  the base install (numpy, OpenCV, ONNX Runtime, Open3D, FastAPI ...), no torch
#   render: serve + the second image engine (Mitsuba 3, and LLVM 19 for its fast CPU variant)
#   dev:    serve + render + training (torch, onnx) + the test tools
# torch: COLDE_TORCH (default torch==2.13.0) is installed first so that pip never pulls a
# multi-GB CUDA build; on a machine without that wheel at hand, point pip at a CPU index, e.g.
#   COLDE_TORCH_INDEX=https://download.pytorch.org/whl/cpu scripts/install.sh dev
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-serve}"
case "$mode" in serve|render|dev) ;; *) echo "usage: scripts/install.sh [serve|render|dev]" >&2; exit 2 ;; esac

# Open3D's wheel links against libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "== installing libusb-1.0-0 (needed by Open3D)"
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q libusb-1.0-0 >/dev/null; }
fi

# The viewer test drives Debian's Chromium (browser downloads do not work everywhere).
if [ "$mode" = dev ] && ! command -v chromium >/dev/null 2>&1; then
  echo "== installing chromium (for the viewer test)"
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get install -y -q chromium >/dev/null 2>&1 || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q chromium >/dev/null; } \
    || echo "   (could not install chromium: the viewer test will be skipped)"
fi

# The two-server test puts Debian's nginx in front of two colde-serve processes.
if [ "$mode" = dev ] && ! command -v nginx >/dev/null 2>&1 && [ ! -x /usr/sbin/nginx ]; then
  echo "== installing nginx-light (for the two-server test)"
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get install -y -q nginx-light >/dev/null 2>&1 || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q nginx-light >/dev/null; } \
    || echo "   (could not install nginx: the two-server test will be skipped)"
fi

# Mitsuba's LLVM variant needs LLVM 16 or newer; Debian 12's default is 15 (without it the slower
# scalar variant renders).
if [ "$mode" != serve ] && ! ls /usr/lib/*/libLLVM.so.1[6-9]* /usr/lib/*/libLLVM-1[6-9].so >/dev/null 2>&1; then
  echo "== installing libllvm19 (for the mitsuba engine's LLVM variant)"
  sudo=""; [ "$(id -u)" = 0 ] || sudo="sudo"
  $sudo apt-get install -y -q libllvm19 >/dev/null 2>&1 || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q libllvm19 >/dev/null; } \
    || echo "   (could not install libllvm19: the mitsuba engine will use its scalar variant)"
fi

PY="${PYTHON:-python3}"
[ -x .venv/bin/python ] || { echo "== creating .venv"; "$PY" -m venv .venv; }
pip=(.venv/bin/python -m pip install -q --disable-pip-version-check)
if [ "$mode" = dev ]; then
  echo "== installing ${COLDE_TORCH:-torch==2.13.0} (CPU build)"
  if [ -n "${COLDE_TORCH_INDEX:-}" ]; then
    "${pip[@]}" --index-url "$COLDE_TORCH_INDEX" "${COLDE_TORCH:-torch==2.13.0}"
  else
    "${pip[@]}" "${COLDE_TORCH:-torch==2.13.0}"
  fi
  echo "== installing colde[train,render,dev]"
  "${pip[@]}" -e ".[train,render,dev]"
elif [ "$mode" = render ]; then
  echo "== installing colde[render]"
  "${pip[@]}" -e ".[render]"
else
  echo "== installing colde"
  "${pip[@]}" -e .
fi
