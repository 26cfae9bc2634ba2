"""Spin a node until Ctrl-C or SIGTERM, whichever way rclpy reports the shutdown.

rclpy's signal handler shuts the context down from its own thread. When that lands
between the executor's "is the context still valid?" check and its building of the next
wait set, ``spin`` raises ``RCLError`` ("the given context is not valid") instead of
``ExternalShutdownException``, and a node stopped on purpose printed a traceback (seen
once in CI under load). This module treats that error as the shutdown it is, and only
then: an ``RCLError`` while the context is still valid is a real failure and propagates.
"""

from __future__ import annotations

from typing import Any

from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

RCLError = _rclpy.RCLError


def spin_until_shutdown(node: Node, future: Any = None, spin: Any = None) -> bool:
    """Spin ``node`` (until ``future`` completes, if given); True when a shutdown ended it.

    ``spin`` replaces the spin function (``rclpy.spin`` or, with a future,
    ``rclpy.spin_until_future_complete``); tests pass one that raises.
    """
    import rclpy

    if spin is None:
        spin = rclpy.spin if future is None else rclpy.spin_until_future_complete
    try:
        spin(node) if future is None else spin(node, future)
    except (KeyboardInterrupt, ExternalShutdownException):
        return True
    except RCLError:
        if node.context.ok():
            raise
        return True
    return False
