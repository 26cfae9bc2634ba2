"""The comparison systems the benchmarks score beside the product, and what they count.

The keyword classifier with a trajectory table (``keyword_classifier``), its training
through the regressor's training code (``keyword_training``), the PocketSphinx recogniser
(``sphinx_recognizer``) and per-layer multiply-accumulate counts (``mac_count``). Not
installed and not on the hand: bench scripts import it as ``peers`` (``python
bench/x.py`` puts ``bench/`` on ``sys.path``; ``bench/conftest.py`` does for the tests).
It may import ``traj_cnn``; nothing in ``src/`` may import it (``test_layout.py``).
"""
