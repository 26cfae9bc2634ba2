"""Discrete PID per finger: the low-level controller of the paper's Fig. 3.

Evaluated once per loop iteration with that iteration's measured period ``dt_s`` (a real
loop jitters, so a fixed nominal period would mis-scale I and D): derivative on
measurement through a first-order filter, forward-Euler integration with a choice of
anti-windup (``back_calculation``, ``clamping``, ``none``), output saturation. The law
and its discretisation are in :class:`Pid`.

Units: positions and setpoints are normalised to [0, 1], outputs to the actuator range
[-1, 1], so ``p`` is dimensionless, ``i`` is 1/s and ``d`` is s.

``DEFAULT_GAINS`` is a PI whose integral time ``Ti = p / i`` equals the time constant of
``hand_sim.plant``'s default finger, sampled at 100 Hz, with back-calculation
anti-windup; why, and what it settles in: docs/hand.md#the-default-gains.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from typing import Any

from node_common.hand_graph import FINGER_NAMES

from hand_driver.errors import HandDriverError, read_yaml_mapping

ACTUATOR_MIN = -1.0
ACTUATOR_MAX = 1.0


class AntiWindup(StrEnum):
    """How the integrator behaves while the output is saturated."""

    NONE = "none"
    CLAMPING = "clamping"
    BACK_CALCULATION = "back_calculation"


def _finite(name: str, value: float) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise HandDriverError(f"{name} must be a finite number, got {value!r}")
    return number


@dataclass(frozen=True)
class PidGains:
    """Gains and limits of one finger's PID (see :class:`Pid` for the law)."""

    p: float
    i: float = 0.0
    d: float = 0.0
    d_filter_tau_s: float = 0.02
    ff: float = 0.0
    output_min: float = ACTUATOR_MIN
    output_max: float = ACTUATOR_MAX
    antiwindup: AntiWindup = AntiWindup.CLAMPING
    tracking_tau_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("p", "i", "d", "d_filter_tau_s", "ff", "output_min", "output_max"):
            _finite(f"PID gain {name}", getattr(self, name))
        for name in ("p", "i", "d", "d_filter_tau_s"):
            if getattr(self, name) < 0.0:
                raise HandDriverError(f"PID gain {name} must be >= 0, got {getattr(self, name)}")
        if not ACTUATOR_MIN <= self.output_min < self.output_max <= ACTUATOR_MAX:
            raise HandDriverError(
                f"PID output limits [{self.output_min}, {self.output_max}] must satisfy "
                f"{ACTUATOR_MIN} <= output_min < output_max <= {ACTUATOR_MAX} "
                "(the actuator range)"
            )
        try:
            object.__setattr__(self, "antiwindup", AntiWindup(self.antiwindup))
        except ValueError:
            choices = ", ".join(a.value for a in AntiWindup)
            raise HandDriverError(
                f"unknown antiwindup {self.antiwindup!r}; choose one of {choices}"
            ) from None
        if self.tracking_tau_s is not None:
            tt = _finite("PID tracking_tau_s", self.tracking_tau_s)
            if tt <= 0.0:
                raise HandDriverError(f"PID tracking_tau_s must be > 0 s, got {tt}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PidGains:
        """Build from a parameter dict (e.g. one finger's entry in ``pid_gains.yaml``)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise HandDriverError(f"unknown PID gain key(s) {unknown}; known: {sorted(known)}")
        if "p" not in values:
            raise HandDriverError("PID gains need at least 'p'")
        return cls(**dict(values))

    def effective_tracking_tau_s(self) -> float | None:
        """Back-calculation time constant actually used (None without integral action)."""
        if self.i <= 0.0:
            return None
        if self.tracking_tau_s is not None:
            return self.tracking_tau_s
        ti = self.p / self.i if self.p > 0.0 else 1.0 / self.i
        if self.d > 0.0 and self.p > 0.0:
            return math.sqrt(ti * self.d / self.p)
        return ti


DEFAULT_GAINS = PidGains(p=3.0, i=3.0 / 0.497, d=0.0, antiwindup=AntiWindup.BACK_CALCULATION)
"""PI tuned for ``hand_sim.plant``'s default finger (see docs/hand.md#the-default-gains)."""


@dataclass(frozen=True)
class PidState:
    """One evaluation of the law, for the controller-state topic and for tuning."""

    setpoint: float
    measurement: float
    error: float
    p_term: float
    i_term: float
    d_term: float
    ff_term: float
    output: float
    saturated: bool


class Pid:
    """One finger's controller. Call ``update`` once per loop iteration.

    The control law, evaluated with the iteration's measured period ``dt_s``::

        e  = r - y
        P  = p * e
        D  = filtered  -d * dy/dt          (derivative on measurement: no kick on setpoint steps)
        FF = ff * r + feedforward          (static setpoint feed-forward plus a per-call term)
        v  = P + I + D + FF                (unsaturated output)
        u  = clip(v, output_min, output_max)

    and then the integrator is advanced with the current error (forward Euler):
    ``I += i * e * dt_s``, subject to the chosen anti-windup:

    - ``clamping`` (conditional integration): no integration while the output is
      saturated and the error would push it further into saturation.
    - ``back_calculation``: ``I += dt_s * i * e + min(dt_s / tracking_tau_s, 1) * (u - v)``;
      the integrator is pulled back at rate ``1 / tracking_tau_s`` while saturated (Astrom
      & Hagglund's tracking anti-windup; the default ``tracking_tau_s`` is
      ``sqrt(Ti * Td)``, or ``Ti`` for a PI controller, with ``Ti = p / i`` and
      ``Td = d / p``).
    - ``none``: plain integration, kept for comparison (the tests show why not to use it).

    The derivative filter is first order with time constant ``d_filter_tau_s``,
    discretised with the backward difference, which is stable for any ``dt_s``::

        D_k = tau_f / (tau_f + dt) * D_{k-1} - d / (tau_f + dt) * (y_k - y_{k-1})
    """

    def __init__(self, gains: PidGains) -> None:
        self.gains = gains
        self._integral = 0.0
        self._d_term = 0.0
        self._last_measurement: float | None = None
        self.last_state: PidState | None = None

    @property
    def integral(self) -> float:
        """Integrator contents (output units)."""
        return self._integral

    def set_gains(self, gains: PidGains) -> None:
        """Swap gains at run time without a bump: the integrator keeps the current output."""
        if self.last_state is not None:
            s = self.last_state
            self.gains = gains
            self.reset(s.setpoint, s.measurement, output=s.output)
        else:
            self.gains = gains

    def reset(
        self,
        setpoint: float | None = None,
        measurement: float | None = None,
        output: float = 0.0,
    ) -> None:
        """Restart the controller; bumpless when told where it stands.

        With ``setpoint`` and ``measurement`` given, the integrator is preset so that the
        next ``update`` with those values returns ``output`` (e.g. the command the hand
        was holding, or 0 after the relax state), and the derivative starts from
        ``measurement`` so it does not kick. Without them the state is simply cleared.
        """
        self._d_term = 0.0
        self.last_state = None
        if setpoint is None or measurement is None:
            self._integral = 0.0
            self._last_measurement = None
            return
        r = _finite("setpoint", setpoint)
        y = _finite("measurement", measurement)
        u = _finite("output", output)
        g = self.gains
        self._integral = u - g.p * (r - y) - g.ff * r
        self._last_measurement = y

    def update(
        self, setpoint: float, measurement: float, dt_s: float, feedforward: float = 0.0
    ) -> float:
        """Return the saturated output for this iteration and advance the state by ``dt_s``."""
        r = _finite("setpoint", setpoint)
        y = _finite("measurement", measurement)
        ff_extra = _finite("feedforward", feedforward)
        dt = _finite("dt_s", dt_s)
        if dt <= 0.0:
            raise HandDriverError(
                f"loop period dt_s must be > 0 s, got {dt}; skip the update when the clock "
                "did not advance"
            )
        g = self.gains
        error = r - y
        p_term = g.p * error
        if g.d > 0.0 and self._last_measurement is not None:
            tau_f = g.d_filter_tau_s
            self._d_term = (tau_f * self._d_term - g.d * (y - self._last_measurement)) / (
                tau_f + dt
            )
        else:
            self._d_term = 0.0
        self._last_measurement = y
        ff_term = g.ff * r + ff_extra
        unsaturated = p_term + self._integral + self._d_term + ff_term
        output = min(g.output_max, max(g.output_min, unsaturated))
        saturated = output != unsaturated
        self.last_state = PidState(
            setpoint=r,
            measurement=y,
            error=error,
            p_term=p_term,
            i_term=self._integral,
            d_term=self._d_term,
            ff_term=ff_term,
            output=output,
            saturated=saturated,
        )
        self._advance_integral(error, unsaturated, output, dt)
        return output

    def _advance_integral(self, error: float, unsaturated: float, output: float, dt: float) -> None:
        g = self.gains
        if g.i <= 0.0:
            return  # no integral action: keep any bias a bumpless reset preset
        if g.antiwindup == AntiWindup.NONE:
            self._integral += g.i * error * dt
        elif g.antiwindup == AntiWindup.CLAMPING:
            pushing_up = unsaturated > g.output_max and error > 0.0
            pushing_down = unsaturated < g.output_min and error < 0.0
            if not (pushing_up or pushing_down):
                self._integral += g.i * error * dt
        else:
            tracking_tau_s = g.effective_tracking_tau_s()
            assert tracking_tau_s is not None
            # Cap the correction at one full step so a long dt cannot overshoot the limit.
            pull = min(dt / tracking_tau_s, 1.0) * (output - unsaturated)
            self._integral += g.i * error * dt + pull


class HandPid:
    """Five ``Pid`` in ``FINGER_NAMES`` order, with one set of gains or one per finger."""

    def __init__(self, gains: PidGains | Mapping[str, PidGains] = DEFAULT_GAINS) -> None:
        if isinstance(gains, PidGains):
            per_finger = {name: gains for name in FINGER_NAMES}
        else:
            missing = [n for n in FINGER_NAMES if n not in gains]
            unknown = sorted(set(gains) - set(FINGER_NAMES))
            if missing or unknown:
                raise HandDriverError(
                    f"per-finger gains need exactly {list(FINGER_NAMES)}; "
                    f"missing {missing}, unknown {unknown}"
                )
            per_finger = dict(gains)
        self.controllers = [Pid(per_finger[name]) for name in FINGER_NAMES]

    def update(
        self,
        setpoints: Sequence[float],
        measurements: Sequence[float],
        dt_s: float,
        feedforward: Sequence[float] | None = None,
    ) -> list[float]:
        """Five outputs in [-1, 1]; every input is checked before any state changes."""
        _check_five("setpoints", setpoints)
        _check_five("measurements", measurements)
        extra = [0.0] * 5 if feedforward is None else list(feedforward)
        _check_five("feedforward", extra)
        return [
            c.update(r, y, dt_s, f)
            for c, r, y, f in zip(self.controllers, setpoints, measurements, extra, strict=True)
        ]

    def reset(
        self,
        setpoints: Sequence[float] | None = None,
        measurements: Sequence[float] | None = None,
        outputs: Sequence[float] | None = None,
    ) -> None:
        """Reset every finger (bumpless when setpoints and measurements are given)."""
        if setpoints is None or measurements is None:
            for c in self.controllers:
                c.reset()
            return
        _check_five("setpoints", setpoints)
        _check_five("measurements", measurements)
        held = [0.0] * 5 if outputs is None else list(outputs)
        _check_five("outputs", held)
        for c, r, y, u in zip(self.controllers, setpoints, measurements, held, strict=True):
            c.reset(r, y, u)

    @property
    def states(self) -> list[PidState | None]:
        """Last evaluation per finger (None before the first update)."""
        return [c.last_state for c in self.controllers]


def _check_five(name: str, values: Sequence[float]) -> None:
    if len(values) != len(FINGER_NAMES):
        raise HandDriverError(f"{name} must have 5 values (thumb..pinky), got {len(values)}")
    for finger, value in zip(FINGER_NAMES, values, strict=True):
        _finite(f"{name}[{finger}]", value)


def gains_from_mapping(values: Mapping[str, Any]) -> PidGains | dict[str, PidGains]:
    """Parse a ``gains`` tree: one set of keys for all fingers, or one entry per finger.

    Per-finger form: ``{default: {...}, thumb: {...}}`` where any finger not named
    takes ``default`` (itself optional, falling back to ``DEFAULT_GAINS``), and a
    finger's entry overrides only the keys it names.
    """
    named = set(values) & (set(FINGER_NAMES) | {"default"})
    if not named:
        return _merged(DEFAULT_GAINS, values)
    stray = sorted(set(values) - set(FINGER_NAMES) - {"default"})
    if stray:
        raise HandDriverError(
            f"gains mix per-finger entries with other keys {stray}; put shared gains "
            "under 'default'"
        )
    base = dict(values.get("default", {}))
    default = _merged(DEFAULT_GAINS, base)
    return {name: _merged(default, dict(values.get(name, {}))) for name in FINGER_NAMES}


def _merged(base: PidGains, overrides: Mapping[str, Any]) -> PidGains:
    known = {f.name for f in fields(PidGains)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise HandDriverError(f"unknown PID gain key(s) {unknown}; known: {sorted(known)}")
    return replace(base, **overrides)


def load_gains(path: str) -> PidGains | dict[str, PidGains]:
    """Read gains from a YAML file: a bare ``gains`` tree or a ROS parameter file.

    A ROS parameter file (``hand_driver_node: {ros__parameters: {gains: ...}}``) is
    accepted so the same file serves the node and offline tuning.
    """
    document = read_yaml_mapping(path, "gains")
    for node_params in document.values():
        if isinstance(node_params, dict) and "ros__parameters" in node_params:
            document = node_params["ros__parameters"]
            break
    if "gains" not in document:
        raise HandDriverError(f"gains file {path} has no 'gains' key")
    return gains_from_mapping(document["gains"])
