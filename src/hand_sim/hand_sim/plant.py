"""A first-order finger plant and a hand of five, discretised exactly for any step size.

Each finger obeys ``tau_s * dx/dt = -x + gain * u``: ``u`` is the normalised actuator
command in [-1, 1] (what hand_driver publishes on ``/hand/motor_command`` or writes to
the DAC), ``x`` the finger position in [0, 1] (0 open, 1 closed), clamped at the
mechanical stops. A command held at ``u`` drives the finger towards ``gain * u``, so
``u = 0`` (the relax command, or a driver board losing its input) lets it open.

Why this discretisation is exact: the input is held constant between calls (zero-order
hold), so over a step ``h`` the solution is ``x(h) = x_inf + (x0 - x_inf) exp(-h / tau)``.
That approach is monotone, so clamping the end point at the stops gives the same result
as clamping the continuous trajectory. Dead time and friction keep this property (see
:class:`FirstOrderFinger`). The default time constant and gain come from published
full-closing times of commercial hands: see docs/hand.md#the-simulated-finger.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from node_common.hand_graph import FINGER_NAMES

from hand_sim.errors import HandSimError

DEFAULT_FULL_CLOSE_S = 0.8
"""Open-to-closed time at full command (i-limb Quantum, Vincent Evolution 2).

See docs/hand.md#the-simulated-finger for the published figures it is taken from.
"""

DEFAULT_GAIN = 1.25
"""Static gain: position the finger would reach under a held command of 1 without a stop.

Above 1, so full command pushes the finger onto its stop (a real actuator at full
voltage does); 1.25 leaves 25 % of the command range above the closed position, so the
controller can hold a closed finger against disturbances with ``u`` about 0.8.
"""


def tau_for_full_close(full_close_s: float, gain: float) -> float:
    """Time constant that closes an open finger in ``full_close_s`` at ``u = 1``."""
    if not gain > 1.0:
        raise HandSimError(
            f"gain {gain} never reaches the closed stop at full command; use gain > 1"
        )
    if not full_close_s > 0.0:
        raise HandSimError(f"full_close_s must be > 0 s, got {full_close_s}")
    return full_close_s / math.log(gain / (gain - 1.0))


DEFAULT_TAU_S = tau_for_full_close(DEFAULT_FULL_CLOSE_S, DEFAULT_GAIN)
"""0.497 s: gives ``DEFAULT_FULL_CLOSE_S`` with ``DEFAULT_GAIN``."""


@dataclass(frozen=True)
class FingerPlantParams:
    """Physical parameters of one simulated finger.

    ``friction_band`` is a Coulomb-like dead band in position units: the finger only moves
    while the drive ``gain * u - x`` exceeds it, and then as if the drive were reduced by
    it, so it comes to rest ``friction_band`` short of ``gain * u``. ``noise_std`` (position
    units) and ``adc_bits`` shape what ``measure()`` returns, never the true position.
    """

    tau_s: float = DEFAULT_TAU_S
    gain: float = DEFAULT_GAIN
    dead_time_s: float = 0.0
    friction_band: float = 0.0
    noise_std: float = 0.0
    adc_bits: int | None = None

    def __post_init__(self) -> None:
        checks = {
            "tau_s": self.tau_s > 0.0,
            "gain": self.gain > 0.0,
            "dead_time_s": self.dead_time_s >= 0.0,
            "friction_band": self.friction_band >= 0.0,
            "noise_std": self.noise_std >= 0.0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise HandSimError(f"finger plant parameter {name}={value} is out of range")
        if self.adc_bits is not None and not 1 <= self.adc_bits <= 32:
            raise HandSimError(f"adc_bits={self.adc_bits}: use 1..32, or None for no quantisation")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> FingerPlantParams:
        """Build from a parameter dict, naming any key that is not a parameter."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise HandSimError(
                f"unknown finger plant parameter(s) {unknown}; known: {sorted(known)}"
            )
        return replace(cls(), **dict(values))

    @property
    def full_close_s(self) -> float:
        """Open-to-closed time at ``u = 1`` (infinite when ``gain <= 1``)."""
        if self.gain <= 1.0 + self.friction_band:
            return math.inf
        return self.tau_s * math.log((self.gain - self.friction_band) /
                                     (self.gain - self.friction_band - 1.0))


def _check_step(dt_s: float) -> None:
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise HandSimError(f"step size dt_s must be a finite number > 0, got {dt_s}")


def _check_command(command: float) -> float:
    if not math.isfinite(command):
        raise HandSimError(f"actuator command {command} is not a finite number")
    return min(1.0, max(-1.0, float(command)))


@dataclass
class _CommandSegment:
    start_s: float
    command: float


@dataclass
class FirstOrderFinger:
    """One finger: ``step()`` advances the true position, ``measure()`` reads the sensor.

    Dead time and friction keep the step exact: the delayed command is piecewise constant
    (each piece is integrated exactly), and the friction band only moves the asymptote
    (see ``FingerPlantParams.friction_band``).
    """

    params: FingerPlantParams = field(default_factory=FingerPlantParams)
    position: float = 0.0
    rng: np.random.Generator | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.position <= 1.0:
            raise HandSimError(f"initial position {self.position} is outside [0, 1]")
        self.time_s = 0.0
        self.velocity_per_s = 0.0
        # Commands applied so far, as segments of constant value (for the dead time).
        self._history: deque[_CommandSegment] = deque([_CommandSegment(-math.inf, 0.0)])
        if self.rng is None:
            self.rng = np.random.default_rng(0)

    def reset(self, position: float = 0.0) -> None:
        """Put the finger at ``position`` at rest, with no command in the dead-time pipe."""
        if not 0.0 <= position <= 1.0:
            raise HandSimError(f"reset position {position} is outside [0, 1]")
        self.position = float(position)
        self.velocity_per_s = 0.0
        self._history = deque([_CommandSegment(-math.inf, 0.0)])

    def _advance_constant(self, x: float, command: float, h: float) -> float:
        p = self.params
        drive = p.gain * command - x
        if drive > p.friction_band:
            target = p.gain * command - p.friction_band
        elif drive < -p.friction_band:
            target = p.gain * command + p.friction_band
        else:
            return x  # static friction holds the finger
        x = target + (x - target) * math.exp(-h / p.tau_s)
        return min(1.0, max(0.0, x))

    def step(self, command: float, dt_s: float) -> float:
        """Hold ``command`` (clipped to [-1, 1]) for ``dt_s`` seconds; return the new position."""
        _check_step(dt_s)
        command = _check_command(command)
        if command != self._history[-1].command:
            self._history.append(_CommandSegment(self.time_s, command))
        delay = self.params.dead_time_s
        start, end = self.time_s - delay, self.time_s + dt_s - delay
        x = self.position
        segments = list(self._history)
        for index, segment in enumerate(segments):
            seg_end = segments[index + 1].start_s if index + 1 < len(segments) else math.inf
            lo, hi = max(start, segment.start_s), min(end, seg_end)
            if hi > lo:
                x = self._advance_constant(x, segment.command, hi - lo)
        # Drop segments that ended before the delayed window that the next step starts at.
        while len(self._history) > 1 and self._history[1].start_s <= end:
            self._history.popleft()
        self.velocity_per_s = (x - self.position) / dt_s
        self.position = x
        self.time_s += dt_s
        return x

    def measure(self) -> float:
        """Sensor reading in [0, 1]: true position plus noise, clipped and quantised."""
        p = self.params
        value = self.position
        if p.noise_std > 0.0:
            assert self.rng is not None
            value += float(self.rng.normal(0.0, p.noise_std))
        value = min(1.0, max(0.0, value))
        if p.adc_bits is not None:
            levels = (1 << p.adc_bits) - 1
            value = round(value * levels) / levels
        return value


class FirstOrderHand:
    """Five ``FirstOrderFinger`` in ``FINGER_NAMES`` order, stepped together."""

    def __init__(
        self,
        params: FingerPlantParams | Sequence[FingerPlantParams] | None = None,
        positions: Sequence[float] | None = None,
        seed: int = 0,
    ) -> None:
        if params is None:
            params = FingerPlantParams()
        per_finger = [params] * 5 if isinstance(params, FingerPlantParams) else list(params)
        if len(per_finger) != len(FINGER_NAMES):
            raise HandSimError(f"need plant parameters for 5 fingers, got {len(per_finger)}")
        start = [0.0] * 5 if positions is None else [float(p) for p in positions]
        if len(start) != len(FINGER_NAMES):
            raise HandSimError(f"need 5 initial positions, got {len(start)}")
        # One independent noise stream per finger, all derived from ``seed``.
        streams = np.random.SeedSequence(seed).spawn(len(FINGER_NAMES))
        self.fingers = [
            FirstOrderFinger(p, x, np.random.default_rng(s))
            for p, x, s in zip(per_finger, start, streams, strict=True)
        ]

    @property
    def time_s(self) -> float:
        """Simulated time since construction."""
        return self.fingers[0].time_s

    @property
    def positions(self) -> tuple[float, ...]:
        """True positions in [0, 1]."""
        return tuple(f.position for f in self.fingers)

    @property
    def velocities_per_s(self) -> tuple[float, ...]:
        """Mean velocities over the last step."""
        return tuple(f.velocity_per_s for f in self.fingers)

    def step(self, commands: Sequence[float], dt_s: float) -> tuple[float, ...]:
        """Hold the five ``commands`` for ``dt_s`` seconds; return the new true positions."""
        if len(commands) != len(self.fingers):
            raise HandSimError(f"need 5 actuator commands (thumb..pinky), got {len(commands)}")
        for command in commands:
            _check_command(command)  # reject before any finger moves
        return tuple(f.step(u, dt_s) for f, u in zip(self.fingers, commands, strict=True))

    def measure(self) -> tuple[float, ...]:
        """Sensor readings of the five fingers."""
        return tuple(f.measure() for f in self.fingers)

    def reset(self, positions: Sequence[float] | None = None) -> None:
        """Put every finger at rest at ``positions`` (default open)."""
        start = [0.0] * 5 if positions is None else list(positions)
        if len(start) != len(self.fingers):
            raise HandSimError(f"need 5 reset positions, got {len(start)}")
        for finger, x in zip(self.fingers, start, strict=True):
            finger.reset(x)
