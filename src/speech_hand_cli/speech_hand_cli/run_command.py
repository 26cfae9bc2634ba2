"""Run an installed node: `speech-hand run PKG EXECUTABLE [--ros-args ...]`.

The same lookup as `ros2 run`: the package's prefix from the ament index, then the
executable in `<prefix>/lib/<PKG>/`. The process is replaced, so signals and the exit
status are the node's own.
"""

from __future__ import annotations

import argparse
import os
import sys

# The lookup is the launcher's too (hand_bringup, which the demo and launch need).
from hand_bringup.launcher import RunError, find_executable


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `run`'s arguments."""
    parser.add_argument("package", help="package name, e.g. traj_cnn")
    parser.add_argument("executable", help="executable name, e.g. traj_cnn_node")
    parser.add_argument(
        "argv", nargs=argparse.REMAINDER, help="passed to the node, e.g. --ros-args -p a:=1"
    )


def run(args: argparse.Namespace) -> int:
    """Replace this process with the node."""
    try:
        path = find_executable(args.package, args.executable)
    except RunError as err:
        print(f"speech-hand run: {err}", file=sys.stderr)
        return 1
    sys.stdout.flush()
    os.execv(str(path), [str(path), *args.argv])
    return 0  # not reached
