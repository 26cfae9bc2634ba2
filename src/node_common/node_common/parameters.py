"""Declared parameters with ranges and choices, checked at start and on every set.

Each node lists its parameters once as :class:`Param` entries. :func:`declare_all`
declares them with a ParameterDescriptor that carries the description, the range
(``floating_point_range`` / ``integer_range``, so ``ros2 param describe`` shows it and
rclpy itself refuses a value outside it, NaN included) and ``read_only`` for everything
not marked ``live``; it turns a wrong type or value given at start into one
:class:`ParameterError` sentence, which the node's ``main`` prints as one FATAL line
before exiting with status 2.

:class:`LiveParameters` keeps validation and application apart, as rclpy's hooks
intend: the on-set callback checks the candidate configuration (current values with the
requested changes) with the node's own ``validate`` and refuses with the reason; the
post-set callback hands what was accepted to the node's ``apply``. So no set reports
success and is then ignored, and a refused set leaves the node as it was.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

FATAL_EXIT_CODE = 2


class ParameterError(Exception):
    """A parameter value the node cannot run with; the message names the fix."""


@dataclass(frozen=True)
class Param:
    """One declared parameter.

    ``range`` bounds a number, or every element of a number array (inclusive);
    ``choices`` lists the allowed strings; ``live`` parameters may be set at run time
    (the node applies them), all others are read-only; ``nan_means`` documents a NaN
    sentinel (e.g. "use gains.default"), which then bypasses the range.
    """

    default: Any
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None
    live: bool = False
    nan_means: str = ""

    def constraint(self) -> str:
        """The allowed values as a phrase for descriptors and error messages."""
        parts = []
        if self.range is not None:
            each = "each " if isinstance(self.default, (list, tuple)) else ""
            parts.append(f"{each}in [{self.range[0]:g}, {self.range[1]:g}]")
        if self.choices is not None:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.nan_means:
            parts.append(f"or NaN ({self.nan_means})")
        return " ".join(parts)

    def descriptor(self) -> ParameterDescriptor:
        """The ParameterDescriptor that ``ros2 param describe`` shows."""
        d = ParameterDescriptor(description=self.description, read_only=not self.live,
                                additional_constraints=self.constraint())
        scalar = not isinstance(self.default, (list, tuple, bool))
        if self.range is not None and scalar and not self.nan_means:
            lo, hi = self.range
            if isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
            else:
                d.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        return d

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is not allowed (None when it is); type is rclpy's business."""
        value = _plain(value)
        if self.choices is not None and value not in self.choices:
            return f"{value!r} is not {self.constraint()}"
        if self.range is None or isinstance(value, (bool, str)):
            return None
        values = list(value) if isinstance(value, (list, tuple)) else [value]
        if isinstance(self.default, (list, tuple)) and len(values) != len(self.default):
            return f"needs {len(self.default)} values, got {len(values)}"
        lo, hi = self.range
        for v in values:
            if self.nan_means and isinstance(v, float) and math.isnan(v):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                return f"{v!r} is not {self.constraint()}"
        return None


def _example(default: Any) -> str:
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, str):
        return default or "''"
    return repr(default).replace(" ", "")


def declare_all(node: Node, specs: Mapping[str, Param]) -> dict[str, Any]:
    """Declare every parameter; ParameterError (one sentence) for a bad start value."""
    values: dict[str, Any] = {}
    for name, spec in specs.items():
        default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        try:
            value = node.declare_parameter(name, default, spec.descriptor()).value
        except ParameterException as err:
            text = str(err.args[0]) if err.args else str(err)
            if "Trying to set parameter" in text:  # a wrong type
                why = text.split(" to ", 1)[-1].replace("expecting", "expected")
            else:
                why = text.split("Reason: ", 1)[-1].split(" Min:")[0]
            raise ParameterError(
                f"parameter {name}: {why}; allowed: "
                f"{spec.constraint() or type(default).__name__} (e.g. -p {name}:="
                f"{_example(default)})") from None
        if value is None:  # `-p name:=[]`: rcl reads an empty list as no value at all
            raise ParameterError(f"parameter {name}: no value (an empty list reads as none);"
                                 f" e.g. -p {name}:={_example(default)}")
        problem = spec.problem(value)
        if problem:
            raise ParameterError(f"parameter {name}: {problem} (e.g. -p {name}:="
                                 f"{_example(default)})")
        values[name] = _plain(value)
    problem = undeclared_overrides(node)
    if problem:
        raise ParameterError(problem)
    return values


# Declared by rclpy itself, or per publisher/subscription when QoS overrides are allowed.
_RCLPY_PREFIXES = ("qos_overrides.",)
_RCLPY_OWN = ("use_sim_time", "start_type_description_service")


def undeclared_overrides(node: Node) -> str | None:
    """A sentence naming each ``-p`` / params-file value the node has not declared, or None.

    rclpy keeps an override for an undeclared name and never applies it, so a typo such
    as ``-p speaker_gate_mode:=disabled`` would run with the default: accepted and
    ignored. Call after every parameter is declared.
    """
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy has no public getter
    unknown = sorted(name for name in overrides if not node.has_parameter(name)
                     and not name.startswith(_RCLPY_PREFIXES))
    if not unknown:
        return None
    declared = sorted(node.get_parameters_by_prefix(""))
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name.split(".")[-1], declared, n=1)
        hints.append(f"{name} (did you mean {close[0]}?)" if close else name)
    return (f"{node.get_name()} has no parameter {', '.join(hints)}; its parameters: "
            f"{', '.join(n for n in declared if n not in _RCLPY_OWN)}")


def _plain(value: Any) -> Any:
    """A parameter value as plain Python (arrays come back as array.array or lists)."""
    return list(value) if not isinstance(value, (str, bytes, bool, int, float)) else value


class LiveParameters:
    """Validate a run-time set as a whole configuration, then apply it.

    ``validate(candidate)`` raises one of ``errors`` with the reason when the candidate
    configuration (all current values with the requested ones) cannot run; ``apply(
    candidate, changed)`` makes the node use it. Both run in the executor thread that
    serves the SetParameters service.
    """

    def __init__(self, node: Node, specs: Mapping[str, Param], values: dict[str, Any],
                 validate: Callable[[dict[str, Any]], None],
                 apply: Callable[[dict[str, Any], set[str]], None],
                 errors: tuple[type[BaseException], ...] = (ValueError,)) -> None:
        self.node, self.specs, self.values = node, specs, values
        self._validate, self._apply, self._errors = validate, apply, errors
        self._pending: dict[str, Any] | None = None
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def _on_set(self, params: Sequence[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        for p in params:
            spec = self.specs.get(p.name)
            if spec is None:
                return SetParametersResult(successful=False, reason=f"unknown parameter {p.name}")
            problem = spec.problem(p.value)
            if problem:
                return SetParametersResult(successful=False, reason=f"{p.name}: {problem}")
            candidate[p.name] = _plain(p.value)
        try:
            self._validate(candidate)
        except self._errors as err:
            return SetParametersResult(successful=False, reason=str(err))
        self._pending = candidate
        return SetParametersResult(successful=True)

    def _post_set(self, params: Sequence[Parameter]) -> None:
        candidate = self._pending if self._pending is not None else dict(self.values)
        self._pending = None
        changed = {p.name for p in params}
        self._apply(candidate, changed)
        self.values.update({k: candidate[k] for k in changed})
        self.node.get_logger().info(
            "parameters set: " + ", ".join(f"{k}={candidate[k]!r}" for k in sorted(changed)))
