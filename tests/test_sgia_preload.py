"""SGIA's solves import scipy on first use; a run starts that import on a background thread."""

from __future__ import annotations

import subprocess
import sys


def test_importing_sgia_leaves_scipy_for_the_solve_and_a_run_preloads_it():
    code = (
        "import sys\n"
        "import sgia_plugin\n"
        "assert 'scipy' not in sys.modules, 'imported at import time'\n"
        "from sgia_plugin.solve.preload import preload_solver_modules\n"
        "t = preload_solver_modules(attitude=True)\n"
        "assert t is not None and t.daemon and t.name == 'sgia-preload'\n"
        "t.join(60)\n"
        "assert 'scipy.linalg' in sys.modules and 'scipy.spatial.transform' in sys.modules\n"
        "assert preload_solver_modules(attitude=True) is None       # once per process\n"
        "from sgia_plugin import SGIAPlugin\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"
