"""Workstation training and evaluation: the Table I training loop, the speech_embedding
head training and cross-validation, personalisation, the front end's top tuned on word
identities (a probe's, not shipped), metrics, evaluation and MAC counts.

May import: ``traj_cnn.runtime``, ``traj_cnn.datasets`` and ``traj_cnn.errors``.
"""
