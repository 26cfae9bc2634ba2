"""The speaker gate (runs on the hand when a voice profile exists): the GE2E encoder wrapper,
profiles, AS-norm scoring and the shipped impostor cohort.

May import: ``traj_cnn.runtime`` and ``traj_cnn.errors``; resemblyzer, lazily.
"""
