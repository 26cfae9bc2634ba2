"""Puts ``bench/`` (for ``peers``) and the traj_cnn test helpers on ``sys.path``.

Why: the peers' unit tests run as ``python -m pytest bench/peers`` from the repo root,
where neither folder is importable; a bench script gets ``bench/`` from Python itself.
"""

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
for folder in (BENCH, BENCH / "test", BENCH.parent / "src" / "traj_cnn" / "test"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
