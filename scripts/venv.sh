#!/usr/bin/env bash
# Create (or refresh) the project-local virtual environment .venv and install mbac_dssm into it.
#
# torch is installed first and pinned to 2.13.0: on CPU-only machines of this kind that takes
# the CPU wheel lying on disk, where a bare `torch` (or a range admitting 2.14) would pull a
# multi-GB CUDA build. The package is then installed in editable mode with its test and plot
# extras. Re-running is cheap: it reinstalls only when setup.cfg changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[venv] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install --quiet --upgrade pip
fi
stamp=.venv/.mbac_dssm-installed
want=$(cat setup.cfg pyproject.toml scripts/venv.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[venv] installing torch==2.13.0 and mbac_dssm (editable, with tests and plots extras)"
  .venv/bin/python -m pip install --quiet "torch==2.13.0"
  .venv/bin/python -m pip install --quiet -e ".[tests,plots]"
  echo "$want" > "$stamp"
fi
