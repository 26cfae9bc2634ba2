"""What the ros2cli-shaped commands share: a short-lived hidden node and graph discovery.

ros2cli keeps a daemon that already knows the graph; here each command starts a fresh
node, so it must wait for DDS discovery itself. It spins until what it asked about has
stopped changing for a moment (or until ``spin_time_s``), which on a busy machine is
both faster and more reliable than one fixed sleep.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

# A leading underscore hides the node from `node list` (as ros2cli's own nodes are).
HIDDEN_PREFIX = "_speech_hand_cli"


class GraphCliError(Exception):
    """A mistake the user can fix (unknown node, bad value); printed as one line."""


def _interrupt(signum: int, frame: Any) -> None:
    """SIGINT or SIGTERM: raise KeyboardInterrupt once, where Python code runs next.

    The defaults come back at once, so a second signal still ends a stuck cleanup.
    """
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    raise KeyboardInterrupt


def install_interrupt_handlers() -> None:
    """SIGINT and SIGTERM both become one KeyboardInterrupt the command catches.

    rclpy's own handlers shut the context down from the signal, so whatever the command
    was doing (publish, create a timer, spin) failed with RCLError or
    ExternalShutdownException; with ours the context stays valid until the command's
    own cleanup destroys the node and shuts down.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _interrupt)
        signal.signal(signal.SIGTERM, _interrupt)


@contextmanager
def cli_node(purpose: str, parameter_services: bool = False) -> Iterator[Any]:
    """An initialised rclpy context and a hidden node, shut down on exit.

    rclpy installs no signal handlers here (see ``install_interrupt_handlers``).
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    owns = not rclpy.ok()
    if owns:
        install_interrupt_handlers()
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"{HIDDEN_PREFIX}_{purpose}_{os.getpid()}",
                             start_parameter_services=parameter_services)
    try:
        yield node
    finally:
        node.destroy_node()
        if owns:
            rclpy.try_shutdown()


def settle(node: Any, snapshot: Callable[[], Any], spin_time_s: float,
           quiet_s: float = 1.0, ready: Callable[[Any], bool] | None = bool,
           min_s: float = 2.0) -> Any:
    """Spin at least ``min_s``, until ``snapshot()`` is unchanged for ``quiet_s``.

    Node names travel on their own topic after the participants are matched, so the
    first snapshots can be partial; ``ready(snapshot)`` (default: non-empty) must also
    hold, so an empty answer waits the whole ``spin_time_s``.

    Returns the last snapshot when it settled or when ``spin_time_s`` ran out.
    """
    import rclpy

    start = time.monotonic()
    deadline = start + max(spin_time_s, min_s)
    last = snapshot()
    since = time.monotonic()
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        now = snapshot()
        if now != last:
            last, since = now, time.monotonic()
        elif (time.monotonic() - since >= quiet_s and time.monotonic() - start >= min_s
              and (ready is None or ready(now))):
            break
    return last


def visible_nodes(node: Any, include_hidden: bool = False) -> list[str]:
    """Fully qualified names of the graph's nodes, sorted, this command's own excluded."""
    names = []
    for name, ns in node.get_node_names_and_namespaces():
        if name == node.get_name() and ns == node.get_namespace():
            continue
        if name.startswith("_") and not include_hidden:
            continue
        names.append(ns.rstrip("/") + "/" + name)
    return sorted(set(names))


def split_node_name(full: str) -> tuple[str, str]:
    """'/ns/name' -> ('name', '/ns'); 'name' -> ('name', '/')."""
    full = full if full.startswith("/") else "/" + full
    ns, _, name = full.rpartition("/")
    return name, ns or "/"


def absolute_topic(topic: str) -> str:
    """Topic names are given with or without the leading slash."""
    return topic if topic.startswith("/") else "/" + topic


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0 (a negative duration is refused, not 'forever')."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (0 keeps meaning 'no limit' where the help says so)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def yaml_error_line(err: Exception) -> str:
    """A PyYAML error as one line: what is wrong and where (its str() spans several)."""
    problem = getattr(err, "problem", None)
    mark = getattr(err, "problem_mark", None)
    if problem and mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return " ".join(str(err).split())


def fail(command: str, err: Exception | str) -> int:
    """Print the one-line error of ``speech-hand COMMAND`` and return status 1."""
    print(f"speech-hand {command}: {err}", file=sys.stderr)
    return 1
