"""What runs on the hand: audio ring, features, the pretrained front end, heads and models,
checkpoints, inference, the vocabulary, the decision rule and the utterance detector.

May import: numpy, scipy, torch, yaml and ``traj_cnn.errors`` only (no other subpackage),
so the node never pulls in training, data or synthesis code.
"""
