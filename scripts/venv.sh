#!/usr/bin/env bash
# Create (or refresh) the project-local virtual environment .venv and install mbac_dssm into it.
#
# torch is installed first, pinned to 2.13.0, and its build is chosen on purpose:
#   MBAC_TORCH=auto (default)  the CUDA build when a CUDA driver is present (nvidia-smi runs),
#                              the CPU build otherwise;
#   MBAC_TORCH=cpu | cuda      force one of them.
# The CPU build comes from pip's own configuration, which on the CPU-only machines of this project
# holds the CPU wheel on disk; elsewhere set MBAC_TORCH_CPU_INDEX to PyTorch's CPU wheel index
# (PyPI's Linux wheel is the CUDA build, and the check below stops the script if pip took it). The CUDA build is PyPI's default torch==2.13.0 wheel (MBAC_TORCH_CUDA_INDEX
# picks another CUDA index, e.g. https://download.pytorch.org/whl/cu126). Either way the installed
# build is checked, so a CPU-only request never ends with a multi-GB CUDA wheel or the reverse.
# The package is then installed in editable mode with its test and plot extras. Re-running is
# cheap: it reinstalls only when setup.cfg, pyproject.toml, this script or the torch choice changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_VERSION=2.13.0
choice=${MBAC_TORCH:-auto}
case "$choice" in
  auto) if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
          build=cuda; else build=cpu; fi ;;
  cpu|cuda) build=$choice ;;
  *) echo "[venv] MBAC_TORCH must be auto, cpu or cuda, got '$choice'" >&2; exit 2 ;;
esac
if [ ! -x .venv/bin/python ]; then
  echo "[venv] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install --quiet --upgrade pip
fi

installed_build() {  # cpu, cuda or none: what torch in .venv was built for
  .venv/bin/python -c "import torch; print('cuda' if torch.version.cuda else 'cpu')" 2>/dev/null \
    || echo none
}

install_torch() {
  local pip=(.venv/bin/python -m pip install --quiet)
  if [ "$build" = cpu ] && [ -n "${MBAC_TORCH_CPU_INDEX:-}" ]; then
    "${pip[@]}" "torch==$TORCH_VERSION" --index-url "$MBAC_TORCH_CPU_INDEX"
  elif [ "$build" = cpu ]; then
    "${pip[@]}" "torch==$TORCH_VERSION"  # pip's configuration (here: the CPU wheel on disk)
  elif [ -n "${MBAC_TORCH_CUDA_INDEX:-}" ]; then
    "${pip[@]}" "torch==$TORCH_VERSION" --index-url "$MBAC_TORCH_CUDA_INDEX"
  else
    "${pip[@]}" "torch==$TORCH_VERSION"
  fi
  local got
  got=$(installed_build)
  if [ "$got" != "$build" ]; then
    echo "[venv] asked for the $build build of torch $TORCH_VERSION but pip installed '$got'." >&2
    echo "[venv] Point MBAC_TORCH_${build^^}_INDEX at an index that serves it." >&2
    exit 1
  fi
}

stamp=.venv/.mbac_dssm-installed
want=$( (cat setup.cfg pyproject.toml scripts/venv.sh; echo "torch=$TORCH_VERSION+$build") \
  | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[venv] installing torch==$TORCH_VERSION ($build build, MBAC_TORCH=$choice) and mbac_dssm" \
       "(editable, with tests and plots extras)"
  if [ "$(installed_build)" != "$build" ] || \
     ! .venv/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
    install_torch
  fi
  .venv/bin/python -m pip install --quiet -e ".[tests,plots]"
  echo "$want" > "$stamp"
fi
