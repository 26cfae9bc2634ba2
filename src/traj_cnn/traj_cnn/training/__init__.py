"""Workstation training and evaluation: the Table I training loop, the speech_embedding
head training and cross-validation, personalisation, metrics and evaluation.

May import: ``traj_cnn.runtime``, ``traj_cnn.datasets`` and ``traj_cnn.errors``.
"""
