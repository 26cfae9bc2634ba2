"""Puts the checkout's ``bench/`` on ``sys.path``, for the helpers the experiments share.

Why: an experiment runs as ``python experiments/personalize/NAME.py``, which puts only its
own folder on the path, and the word network's finder lives in ``bench/word_network.py``
beside the benchmark that times it. Importing this module is the whole effect.
"""

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench"
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))
