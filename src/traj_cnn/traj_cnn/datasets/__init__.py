"""Workstation data: the Speech Commands loader and splits, offline TTS synthesis, word
lists, waveform augmentation and the feature caches.

May import: ``traj_cnn.runtime`` and ``traj_cnn.errors``.
"""
