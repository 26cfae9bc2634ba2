"""What the ros2cli-shaped commands share: a short-lived hidden node and graph discovery.

ros2cli keeps a daemon that already knows the graph; here each command starts a fresh
node, so it must wait for DDS discovery itself. It spins until what it asked about has
stopped changing for a moment (or until ``spin_time_s``), which on a busy machine is
both faster and more reliable than one fixed sleep.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

# A leading underscore hides the node from `node list` (as ros2cli's own nodes are).
HIDDEN_PREFIX = "_speech_hand_cli"


class GraphCliError(Exception):
    """A mistake the user can fix (unknown node, bad value); printed as one line."""


@contextmanager
def cli_node(purpose: str, parameter_services: bool = False) -> Iterator[Any]:
    """An initialised rclpy context and a hidden node, shut down on exit."""
    import rclpy

    owns = not rclpy.ok()
    if owns:
        rclpy.init()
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


def fail(command: str, err: Exception | str) -> int:
    """Print the one-line error of ``speech-hand COMMAND`` and return status 1."""
    print(f"speech-hand {command}: {err}", file=sys.stderr)
    return 1
