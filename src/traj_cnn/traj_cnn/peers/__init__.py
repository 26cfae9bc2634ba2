"""Comparison systems that only ``bench/`` (and their own tests) use: the keyword classifier
with a trajectory table, its training, and the PocketSphinx recogniser.

May import: ``traj_cnn.runtime``, ``traj_cnn.datasets``, ``traj_cnn.training``,
``traj_cnn.errors``. Nothing outside ``bench/`` and the tests may import it.
"""
