"""Callbacks that log and count an exception instead of ending the node.

rclpy's executor lets an exception from a callback out of ``spin``, which ends the
process: one odd message would kill a node that must keep the hand safe. Every
subscription and timer callback of the speech-hand nodes is wrapped with
:func:`guarded`: the exception is logged (rate-limited per callback), counted in the
node's ``callback_errors`` counter (on /diagnostics) and an optional ``on_error`` puts
the node's output in its safe state.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

from rclpy.node import Node


class Throttle:
    """Separate rate limits per key, so one kind of message does not hide another."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}

    def ready(self, key: str) -> bool:
        """True (and restart the key's period) when ``key`` may be logged now."""
        now = time.monotonic()
        if now - self._last.get(key, -float("inf")) < self.period_s:
            return False
        self._last[key] = now
        return True


def guarded(node: Node, callback: Callable[..., Any], counters: dict[str, int],
            on_error: Callable[[], None] | None = None,
            throttle: Throttle | None = None) -> Callable[..., Any]:
    """``callback`` that logs, counts (``counters['callback_errors']``) and survives."""
    limiter = throttle or Throttle(2.0)
    name = getattr(callback, "__name__", "callback")

    @functools.wraps(callback)
    def wrapper(*args: Any) -> Any:
        try:
            return callback(*args)
        except Exception as err:  # noqa: BLE001 - the point: no exception ends the node
            if not node.context.ok():  # shutting down (SIGTERM mid-callback): not a fault
                return None
            counters["callback_errors"] = counters.get("callback_errors", 0) + 1
            if limiter.ready(name):
                node.get_logger().error(
                    f"{name} failed ({type(err).__name__}: {err}); input dropped, node "
                    f"keeps running ({counters['callback_errors']} callback errors so far)")
            if on_error is not None:
                try:
                    on_error()
                except Exception as err2:  # noqa: BLE001
                    node.get_logger().error(f"safe-state action failed too: {err2}")
            return None

    return wrapper
