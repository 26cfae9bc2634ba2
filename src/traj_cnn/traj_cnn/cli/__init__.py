"""The ``speech-hand`` subcommands that live in traj_cnn (train, eval, synth, enroll,
personalize): argument parsing and progress output over the other subpackages.

May import: every subpackage.
"""
