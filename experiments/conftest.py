"""Puts each experiment's folder, ``bench/`` and the traj_cnn test helpers on ``sys.path``.

Why: an experiment's scripts import their neighbours by bare name, as ``python
experiments/NAME/x.py`` lets them; their tests run as ``python -m pytest experiments``
from the repo root, where none of these folders is importable.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
FOLDERS = [*(p for p in sorted(HERE.iterdir()) if (p / "test").is_dir()),
           HERE.parent / "bench", HERE.parent / "bench" / "test",
           HERE.parent / "src" / "traj_cnn" / "test"]
for folder in FOLDERS:
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
