#!/usr/bin/env bash
# One-shot set-up on a fresh Debian/Ubuntu machine: headless-rendering system libraries,
# a virtual environment in .venv, and the project installed (editable) with its dev tools.
set -euo pipefail
cd "$(dirname "$0")"
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if ! dpkg -s libegl-mesa0 libosmesa6 libgl1 libegl1 >/dev/null 2>&1; then
    $SUDO apt-get update -q
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q libegl1 libegl-mesa0 libgl1 libosmesa6
  fi
fi
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip
# The CPU build of torch by default: on Linux, PyPI's torch is the multi-GB CUDA build. PyTorch's CPU index is
# an extra index, so its "+cpu" wheel wins where it is reachable, and PyPI's (or a local mirror's) build is
# installed where it is not. TORCH_INDEX=https://download.pytorch.org/whl/cu128 ./setup.sh installs a CUDA build
# (the paper preset on a GPU); TORCH_INDEX=pypi installs whatever PyPI serves.
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
if [ "$TORCH_INDEX" = pypi ]; then
  .venv/bin/pip install -q torch==2.13.0
else
  echo "installing torch 2.13.0 from $TORCH_INDEX or PyPI (warnings that the first is unreachable are harmless)"
  .venv/bin/pip install -q --timeout 20 --retries 1 --extra-index-url "$TORCH_INDEX" torch==2.13.0
fi
.venv/bin/pip install -q -e ".[dev]"
# robosuite warns in every process that imports it until it has a private macros file; its set-up script
# (robosuite/scripts/setup_macros.py) makes one by copying the shipped defaults, unchanged, as this does.
RS=$(.venv/bin/python -c "import os, robosuite; print(os.path.dirname(robosuite.__file__))" 2>/dev/null)
[ -f "$RS/macros_private.py" ] || cp "$RS/macros.py" "$RS/macros_private.py"
.venv/bin/python -c "import torch, zarr, libero.libero; print('set-up ok: torch', torch.__version__, 'zarr', zarr.__version__)"
