#!/usr/bin/env bash
# Installs posesplat and its dependencies into the current Python (use a venv if you like).
# torch is pinned to 2.13.0 so that machines holding its CPU wheel locally take it instead of
# a multi-GB CUDA build; elsewhere pip fetches torch 2.13.0 from its index as usual.
# POSESPLAT_TORCH_INDEX=https://download.pytorch.org/whl/cpu asks that index for the CPU build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extra=()
if [ -n "${POSESPLAT_TORCH_INDEX:-}" ]; then extra=(--index-url "$POSESPLAT_TORCH_INDEX"); fi
if ! "$PY" -c 'import torch' 2>/dev/null; then
  "$PY" -m pip install -q "${extra[@]}" "torch==2.13.0"
fi
# build requirements first: the extension is built without isolation, against this Python
"$PY" -m pip install -q "scikit-build-core>=0.10" "nanobind>=2.4" "cmake>=3.18" ninja
"$PY" -m pip install -q --no-build-isolation -e ".[test]"
