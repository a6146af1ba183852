"""The simulator is a black-box controller: it must never import the planner."""

from __future__ import annotations

import subprocess
import sys


def test_sim_backend_never_imports_server() -> None:
    code = (
        "import sys, sim_backend, sim_backend.lockstep, sim_backend.scene, "
        "cospace.sim_backend.realtime, sim_backend.mli_server; "
        "bad = sorted(m for m in sys.modules if m == 'server' or m.startswith('server.')); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
