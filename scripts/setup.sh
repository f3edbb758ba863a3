#!/usr/bin/env bash
# Create (or update) the project's virtual environment: bash scripts/setup.sh [VENV_DIR]
#
# - libusb-1.0 is a system library that `import open3d` needs: installed with apt-get when
#   missing (as root), otherwise this script stops and says how to install it.
# - torch: the CPU wheel (torch==2.13.0) where no NVIDIA GPU is present, so that a CPU-only
#   machine does not pull a multi-GB CUDA build; with a GPU, pip's default (CUDA) build.
set -euo pipefail
VENV="${1:-.venv}"
PYTHON="${PYTHON:-python3}"
cd "$(dirname "$0")/.."

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))'; then
  echo "setup: Python >= 3.10 is required ($("$PYTHON" --version 2>&1) found)" >&2
  exit 1
fi

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0 (needed by open3d)"
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "setup: open3d needs the system library libusb-1.0; install it first, e.g." >&2
    echo "         sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip >/dev/null 2>&1 || true

if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
  if command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
    echo "setup: NVIDIA GPU found: installing the default (CUDA) torch build"
    $PIP install -q "torch>=2.2"
  elif ls ${PIP_FIND_LINKS:-/opt/wheels}/torch-2.13.0+cpu-*.whl >/dev/null 2>&1; then
    echo "setup: no GPU: installing the local CPU torch wheel"
    $PIP install -q "torch==2.13.0"
  else
    echo "setup: no GPU: installing the CPU torch wheel from download.pytorch.org"
    $PIP install -q "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
  fi
fi

$PIP install -q -e ".[dev]"
"$VENV/bin/python" -c 'import open3d, torch, gtsam, kiss_icp, rosbags' \
  || { echo "setup: the environment in $VENV does not import; see the messages above" >&2; exit 1; }
echo "setup: ready ($VENV, torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)'))"
