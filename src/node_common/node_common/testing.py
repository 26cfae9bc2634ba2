"""Parameter fuzzing and node processes shared by the nodes' tests and benchmarks.

No test framework imports here.

For every declared parameter :func:`bad_values` gives a wrong type, NaN, infinity, a
negative and an out-of-range value (choices: an unknown string). Each is judged by the
same :meth:`Param.problem` the node uses, plus the type rule rclpy applies, so a test
knows whether the node must refuse it or may accept it: a negative gain feed-forward or
a NaN per-finger override is legal, and then the node must start (at start) or apply it
(at run time) instead of refusing.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from node_common.parameters import Param


def _same_type(value: Any, default: Any) -> bool:
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(default, bool)
    if isinstance(default, list):
        return isinstance(value, list) and all(
            type(v) is type(default[0]) for v in value) if value else True
    return type(value) is type(default)


def bad_values(spec: Param) -> list[tuple[str, Any]]:
    """(label, value) pairs: wrong type, NaN, inf, negative, out of range."""
    d = spec.default
    hi = spec.range[1] if spec.range else 1e6
    if isinstance(d, bool):
        return [("wrong type", 2.5), ("nan", math.nan), ("inf", math.inf),
                ("negative", -1), ("out of range", "maybe")]
    if isinstance(d, str):
        return [("wrong type", 1.5), ("nan", math.nan), ("inf", math.inf),
                ("negative", "-1"), ("out of range", "bogus-choice")]
    if isinstance(d, int):
        return [("wrong type", "x"), ("nan", math.nan), ("inf", math.inf),
                ("negative", -1000), ("out of range", int(hi) * 10 + 1)]
    if isinstance(d, list):
        n = len(d)
        return [("wrong type", "x"), ("nan", [math.nan] * n), ("inf", [math.inf] * n),
                ("negative", [-1.0] * n), ("out of range", [hi * 10 + 1.0] * n)]
    return [("wrong type", "abc"), ("nan", math.nan), ("inf", math.inf),
            ("negative", -1.0), ("out of range", hi * 10 + 1.0)]


def must_refuse(spec: Param, value: Any) -> bool:
    """Whether a node has to refuse ``value`` for ``spec`` on its own (type or range)."""
    return not _same_type(value, spec.default) or spec.problem(value) is not None


def cases(specs: Mapping[str, Param]) -> Iterator[tuple[str, str, Any, bool]]:
    """(name, label, value, must_refuse) for every parameter and every bad value."""
    for name, spec in specs.items():
        for label, value in bad_values(spec):
            yield name, label, value, must_refuse(spec, value)


# a service answer normally takes milliseconds. Right after discovery a request can be
# lost (the server's reply writer has not matched the client yet), which happened once on
# a CI rehearsal with both cores busy: so a request without an answer is sent again every
# REMOTE_RETRY_S, until a generous deadline. Getting and setting a parameter are both
# idempotent, so a repeated request answers as the first would have.
REMOTE_DEADLINE_S = 60.0
REMOTE_RETRY_S = 5.0


def _call_until_answered(node: Any, send: Any, what: str, timeout_s: float) -> Any:
    import rclpy

    deadline = time.monotonic() + timeout_s
    while True:
        future = send()
        left = deadline - time.monotonic()
        rclpy.spin_until_future_complete(node, future, timeout_sec=min(REMOTE_RETRY_S,
                                                                       max(left, 0.0)))
        if future.done():
            return future.result()
        if time.monotonic() >= deadline:
            raise TimeoutError(f"no answer to {what} within {timeout_s} s")


def set_remote(node: Any, client: Any, name: str, value: Any,
               timeout_s: float = REMOTE_DEADLINE_S):
    """Set ``name`` on a running node through its SetParameters service; the result."""
    from rclpy.parameter import Parameter

    answer = _call_until_answered(
        node, lambda: client.set_parameters([Parameter(name, value=value)]),
        f"set {name}={value!r}", timeout_s)
    return answer.results[0]


def get_remote(node: Any, client: Any, name: str,
               timeout_s: float = REMOTE_DEADLINE_S) -> Any:
    """The current value of ``name`` on a running node (plain Python)."""
    return get_remote_values(node, client, [name], timeout_s)[name]


def get_remote_values(node: Any, client: Any, names: Sequence[str],
                      timeout_s: float = REMOTE_DEADLINE_S) -> dict[str, Any]:
    """The current values of ``names`` on a running node (plain Python), in one request."""
    from rclpy.parameter import parameter_value_to_python

    answer = _call_until_answered(node, lambda: client.get_parameters(list(names)),
                                  f"get {', '.join(names)}", timeout_s)
    values = {}
    for name, message in zip(names, answer.values, strict=True):
        value = parameter_value_to_python(message)
        values[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(
            value, "tolist") else value
    return values


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def fuzz_start(make_node: Any, specs: Mapping[str, Param],
               node_errors: tuple[type[BaseException], ...]) -> list[str]:
    """Build the node with each bad value; the problems found (empty: all well).

    ``make_node(overrides)`` constructs the node with a list of rclpy Parameters.
    A must-refuse value has to raise ParameterError naming the parameter in one line;
    a legal value may only raise one of ``node_errors`` (an impossible combination).
    """
    from rclpy.parameter import Parameter

    from node_common.parameters import ParameterError

    problems = []
    for name, label, value, refuse in cases(specs):
        try:
            node = make_node([Parameter(name, value=value)])
        except ParameterError as err:
            if name not in str(err) or "\n" in str(err):
                problems.append(f"{name} {label}: unclear error {err}")
            continue
        except node_errors as err:
            if refuse:
                problems.append(f"{name} {label}: not a parameter error: {err}")
            continue
        if refuse:
            problems.append(f"{name} accepted {label} value {value!r} at start")
        node.destroy_node()
    return problems


def fuzz_run_time(node: Any, client: Any, specs: Mapping[str, Param]) -> list[str]:
    """Set each bad value on a running node; the problems found (empty: all well). Each
    accepted value is set back, so the values read once at the start stay the ones to
    compare with."""
    problems = []
    values = get_remote_values(node, client, list(specs))
    for name, label, value, refuse in cases(specs):
        before = values[name]
        result = set_remote(node, client, name, value)
        after = get_remote(node, client, name)
        if (refuse or not specs[name].live) and result.successful:
            problems.append(f"{name} accepted {label} value {value!r} at run time")
        if not result.successful:
            if not result.reason:
                problems.append(f"{name} {label}: refused without a reason")
            if not _same(after, before):
                problems.append(f"{name} {label}: refused but changed")
            continue
        if not _same(after, value):
            problems.append(f"{name} {label}: accepted but reads back {after!r}")
        if not set_remote(node, client, name, before).successful:
            problems.append(f"{name}: {before!r} could not be set back after {label}")
    return problems


def start_node(module: str, *params: str, ros_args: Sequence[str] = (),
               output: bool = True) -> subprocess.Popen:
    """``python -m MODULE --ros-args -p P ...`` as its own process group.

    ``params`` are ``name:=value`` strings. Output (stdout and stderr together) is piped
    for :func:`stop_node` to return, or discarded with ``output=False`` (a long benchmark
    would otherwise fill the pipe and block the node).
    """
    argv = [sys.executable, "-m", module, "--ros-args", *ros_args]
    for param in params:
        argv += ["-p", param]
    sink = subprocess.PIPE if output else subprocess.DEVNULL
    return subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(proc: subprocess.Popen, timeout_s: float = 10.0) -> str:
    """Ctrl-C the process group, as a terminal does, SIGKILL if it lingers; its output."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.stdout.read().decode(errors="replace") if proc.stdout else ""
