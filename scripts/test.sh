#!/usr/bin/env bash
# The README's test command: make .venv, install everything (torch CPU, the project with its
# dev, tta, batch, export, view and browser-tests extras), run the whole test suite.  Extra arguments go to pytest.
set -euo pipefail
source "$(dirname "$0")/_venv.sh"
cd "$ROOT"
pip_install "torch==${TORCH_VERSION:-2.13.0}"
pip_install -e ".[dev,tta,batch,export,view,browser-tests]"
exec "$VENV/bin/python" -m pytest -q "$@"
