"""The hand's parameter files, launch, URDF and the demo; the toolbox is speech_hand_cli."""
