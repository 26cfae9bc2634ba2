"""Smooth the stair-shaped trajectory before the PID sees it.

The speech model emits a new five-finger target whenever it recognises a word, so the
setpoint is a staircase; the paper's low-level controller smooths it. Feeding a raw
stair to the PID saturates the actuator and jerks the finger. ``SetpointProfile`` turns
each jump into a motion limited in velocity and, optionally, acceleration: a plain rate
limiter when ``max_acceleration_per_s2`` is None, else a trapezoidal velocity profile
computed online, so a target that changes mid-motion is followed without restarting
(how, and why it never passes the target: :class:`SetpointProfile`).

Units are those of the trajectory: position in [0, 1], velocity in 1/s.
Defaults (``DEFAULT_PROFILE_LIMITS``): 1.25 /s and 8 /s^2 move the whole range in
``1 / 1.25 + 1.25 / 8 = 0.96`` s, about the full-close time of the simulated finger
(0.8 s), so the PID tracks a profiled stair mostly without saturating.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from node_common.hand_graph import FINGER_NAMES

from hand_driver.errors import HandDriverError


@dataclass(frozen=True)
class ProfileLimits:
    """Velocity and optional acceleration limit of one finger's setpoint."""

    max_velocity_per_s: float = 1.25
    max_acceleration_per_s2: float | None = 8.0

    def __post_init__(self) -> None:
        v = self.max_velocity_per_s
        if not (math.isfinite(v) and v > 0.0):
            raise HandDriverError(f"profile max_velocity_per_s must be > 0, got {v}")
        a = self.max_acceleration_per_s2
        if a is not None and not (math.isfinite(a) and a > 0.0):
            raise HandDriverError(
                f"profile max_acceleration_per_s2 must be > 0 (or null for a rate limiter), got {a}"
            )


    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ProfileLimits:
        """Build from a ``profile`` parameter tree (missing keys keep their defaults)."""
        known = {"max_velocity_per_s", "max_acceleration_per_s2"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise HandDriverError(f"unknown profile key(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(values))


DEFAULT_PROFILE_LIMITS = ProfileLimits()


class SetpointProfile:
    """Online velocity/acceleration-limited follower of one finger's target.

    With an acceleration limit, each update picks the velocity that could still stop at
    the target under the acceleration limit (``sqrt(2 a |e|)`` in continuous time; its
    exact discrete counterpart here), capped by ``v_max`` and by ``|e| / dt``, and moves
    the current velocity towards it by at most ``a * dt``. The ``|e| / dt`` cap lands
    exactly on the target instead of orbiting it. The profile never passes the target:
    an update that would cross it stops on it. So the deceleration may exceed the limit
    on the one step that arrives (by less than ``a`` on a plain approach; more when the
    target jumps back towards a fast-moving setpoint) rather than overshoot.
    """

    def __init__(self, limits: ProfileLimits = DEFAULT_PROFILE_LIMITS, position: float = 0.0):
        self.limits = limits
        self.position = float(position)
        self.velocity_per_s = 0.0

    def reset(self, position: float, velocity_per_s: float = 0.0) -> None:
        """Restart from ``position`` (e.g. the measured finger position, for a bumpless start)."""
        if not (math.isfinite(position) and math.isfinite(velocity_per_s)):
            raise HandDriverError("profile reset needs finite position and velocity")
        self.position = float(position)
        self.velocity_per_s = float(velocity_per_s)

    def update(self, target: float, dt_s: float, lower: float = 0.0,
               upper: float = 1.0) -> float:
        """Advance by ``dt_s`` towards ``target``; return the smoothed setpoint, which
        never leaves [``lower``, ``upper``] further than it already was (a target that
        reverses while the finger moves near a bound would carry it past)."""
        if not math.isfinite(target):
            raise HandDriverError(f"profile target must be finite, got {target}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise HandDriverError(f"profile dt_s must be > 0 s, got {dt_s}")
        error = target - self.position
        v_max = self.limits.max_velocity_per_s
        accel = self.limits.max_acceleration_per_s2
        if accel is None:
            step = min(abs(error), v_max * dt_s)
            self.velocity_per_s = math.copysign(step / dt_s, error) if step else 0.0
            old_position = self.position
            self.position += math.copysign(step, error)
            return self._bounded(lower, upper, old_position)
        # Fastest speed that can still brake to rest at the target in whole steps of
        # ``accel * dt_s`` (the discrete form of sqrt(2 a |e|), which would brake late).
        step_dv = accel * dt_s
        braking = step_dv * (math.sqrt(0.25 + 2.0 * abs(error) / (step_dv * dt_s)) - 0.5)
        wanted = math.copysign(min(v_max, braking, abs(error) / dt_s), error)
        v = min(self.velocity_per_s + step_dv, max(self.velocity_per_s - step_dv, wanted))
        new_position = self.position + v * dt_s
        if (new_position - target) * (self.position - target) < 0.0 or new_position == target:
            new_position, v = target, 0.0
        old_position = self.position
        self.position, self.velocity_per_s = new_position, v
        return self._bounded(lower, upper, old_position)

    def _bounded(self, lower: float, upper: float, old_position: float) -> float:
        """Keep the new position within the bounds widened to where it was; at a bound
        the finger's setpoint stops there (velocity 0)."""
        low, high = min(lower, old_position), max(upper, old_position)
        if not low <= self.position <= high:
            self.position = min(high, max(low, self.position))
            self.velocity_per_s = 0.0
        return self.position


class HandSetpointProfile:
    """Five ``SetpointProfile`` in ``FINGER_NAMES`` order."""

    def __init__(
        self,
        limits: ProfileLimits | Sequence[ProfileLimits] = DEFAULT_PROFILE_LIMITS,
        positions: Sequence[float] | None = None,
    ) -> None:
        per_finger = [limits] * 5 if isinstance(limits, ProfileLimits) else list(limits)
        if len(per_finger) != len(FINGER_NAMES):
            raise HandDriverError(f"need profile limits for 5 fingers, got {len(per_finger)}")
        start = [0.0] * 5 if positions is None else list(positions)
        self.profiles = [SetpointProfile(lim, x) for lim, x in zip(per_finger, start, strict=True)]

    def reset(self, positions: Sequence[float]) -> None:
        """Restart every finger from ``positions`` at rest."""
        if len(positions) != len(self.profiles):
            raise HandDriverError(f"need 5 positions, got {len(positions)}")
        for profile, x in zip(self.profiles, positions, strict=True):
            profile.reset(x)

    def update(self, targets: Sequence[float], dt_s: float,
               bounds: Sequence[tuple[float, float]] | None = None) -> list[float]:
        """Smoothed setpoints for this iteration, each within its (lower, upper) bound
        (default [0, 1])."""
        if len(targets) != len(self.profiles):
            raise HandDriverError(f"need 5 targets (thumb..pinky), got {len(targets)}")
        bounds = [(0.0, 1.0)] * len(self.profiles) if bounds is None else list(bounds)
        return [p.update(t, dt_s, lo, hi)
                for p, t, (lo, hi) in zip(self.profiles, targets, bounds, strict=True)]
