"""Spin a node until Ctrl-C or SIGTERM, whichever way rclpy reports the shutdown; run it.

rclpy's signal handler shuts the context down from its own thread. When that lands
between the executor's "is the context still valid?" check and its building of the next
wait set, ``spin`` raises ``RCLError`` ("the given context is not valid") instead of
``ExternalShutdownException``, and a node stopped on purpose printed a traceback (seen
once in CI under load). This module treats that error as the shutdown it is, and only
then: an ``RCLError`` while the context is still valid is a real failure and propagates.
"""

from __future__ import annotations

from collections.abc import Callable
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


def run_node(make_node: Callable[[], Node], name: str,
             fatal_errors: tuple[type[Exception], ...] = (), *,
             args: list[str] | None = None,
             stop: Callable[[Any], None] | None = None) -> int:
    """The one ``main`` of every speech-hand node; returns the process exit status.

    ``make_node()`` builds the node; a ``ParameterError`` or one of ``fatal_errors`` from
    it is one FATAL line under logger ``name`` and status 2. A node with ``start()`` is
    started; one with a ``finished`` future is spun until it completes (or Ctrl-C), and
    its ``exit_code`` is the status. On the way out ``stop(node)`` (default: the node's
    own ``stop()``, if any) runs before the node is destroyed.
    """
    import rclpy

    from node_common.parameters import FATAL_EXIT_CODE, ParameterError

    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = make_node()
        if hasattr(node, "start"):
            node.start()
        spin_until_shutdown(node, getattr(node, "finished", None))
    except (ParameterError, *fatal_errors) as err:  # a bad setting: nothing was started
        rclpy.logging.get_logger(name).fatal(str(err))
        code = FATAL_EXIT_CODE
    except KeyboardInterrupt:  # Ctrl-C while the node was still being built
        pass
    finally:
        if node is not None:
            if stop is not None:
                stop(node)
            elif hasattr(node, "stop"):
                node.stop()
            if code != FATAL_EXIT_CODE:
                code = getattr(node, "exit_code", code)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
