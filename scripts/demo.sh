#!/usr/bin/env bash
# The README's main command: make .venv, install the project with plots and evaluation, run the
# demo (a simulated drive on the shipped KITTI 07 trajectory, with and without SGIA).
# Extra arguments go to `vggt-align demo` (e.g. --out DIR --seed 1 --gt path/to/00.txt).
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
cd "$ROOT"
pip_install -e ".[plots,eval]"
exec "$VENV/bin/vggt-align" demo "$@"
