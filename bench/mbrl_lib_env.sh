#!/usr/bin/env bash
# The benchmark environment for bench/mbrl_lib_yardstick.py: caldec with its `mbrl` extra, and
# Meta's mbrl-lib from PyPI beside it. mbrl-lib 0.2.0 pins gymnasium 0.26.3, hydra-core 1.0.3
# and omegaconf < 2.1, which conflict with ours, so it goes in with --no-deps, plus only what
# its planning and model modules import (hydra, omegaconf, termcolor, tqdm).
# Usage: bash bench/mbrl_lib_env.sh   (makes bench/.venv-mbrl-lib; about 3 minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
VENV=bench/.venv-mbrl-lib
test -x "$VENV/bin/python" || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet -e ".[mbrl]"
"$VENV/bin/python" -m pip install --quiet --no-deps "mbrl==0.2.0"
"$VENV/bin/python" -m pip install --quiet "hydra-core==1.3.8" "omegaconf==2.3.0" \
    "termcolor==3.4.0" "tqdm==4.67.1"
"$VENV/bin/python" -c "import mbrl.models, mbrl.planning, caldec.models.mbrl; print('ok: mbrl', __import__('mbrl').__version__)"
