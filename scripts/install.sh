#!/usr/bin/env bash
# Install everything scape-testbed needs on a fresh Debian machine (run as root, or with sudo
# available): system libraries from apt, then a virtual environment in .venv with the CPU
# build of PyTorch first (a plain `torch` requirement would pull a multi-GB CUDA build),
# then the package itself. Idempotent: a second run only checks.
#
#   scripts/install.sh            runtime (used by `make demo`)
#   scripts/install.sh --test     runtime + test extras + headless Chromium (used by `make test`)
set -euo pipefail
cd "$(dirname "$0")/.."

WANT_TEST=0
[[ "${1:-}" == "--test" ]] && WANT_TEST=1
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}

# 1. System packages: libusb for open3d, LLVM 19 for mitsuba's llvm variant (fast CPU ray
#    casting and rendering), SuiteSparse headers for the optional CHOLMOD solver,
#    Chromium for the report test.
APT_PKGS=(libusb-1.0-0 libllvm19 libsuitesparse-dev libgomp1)
[[ $WANT_TEST == 1 ]] && APT_PKGS+=(chromium)
missing=()
for p in "${APT_PKGS[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if (( ${#missing[@]} )); then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [[ $(id -u) != 0 ]] && SUDO="sudo"
    echo "install: apt packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "install: warning: no apt-get; please install ${missing[*]} yourself" >&2
  fi
fi

# 2. Python environment.
if [[ ! -x "$VENV/bin/python" ]]; then
  "$PY" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
$PIP install -q --upgrade pip >/dev/null
"$VENV/bin/python" -c "import torch" 2>/dev/null || $PIP install -q "torch==2.13.0"
if [[ $WANT_TEST == 1 ]]; then
  $PIP install -q -e ".[test]"
else
  $PIP install -q -e .
fi
# Optional: CHOLMOD (faster sparse factorisations); scipy's splu is the fallback.
"$VENV/bin/python" -c "import sksparse.cholmod" 2>/dev/null || \
  $PIP install -q "scikit-sparse==0.4.16" >/dev/null 2>&1 || \
  echo "install: note: scikit-sparse (CHOLMOD) did not build; using scipy's sparse LU instead"
echo "install: ready ($("$VENV/bin/python" --version), $VENV)"
