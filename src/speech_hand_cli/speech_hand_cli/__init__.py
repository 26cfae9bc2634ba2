"""The speech-hand command line: the ros2cli stand-ins; launch and the demo are hand_bringup's."""
