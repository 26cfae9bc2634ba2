import pytest
from hand_driver.errors import HandDriverError
from hand_driver.setpoint_profile import (
    HandSetpointProfile,
    ProfileLimits,
    SetpointProfile,
)


def follow(profile, target, dt_s, steps):
    return [profile.update(target, dt_s) for _ in range(steps)]


def test_rate_limiter_ramps_at_the_velocity_limit_and_lands_on_the_target():
    profile = SetpointProfile(ProfileLimits(max_velocity_per_s=2.0, max_acceleration_per_s2=None))
    xs = follow(profile, 1.0, 0.01, 60)
    assert xs[0] == pytest.approx(0.02)
    assert xs[24] == pytest.approx(0.5)
    assert xs[49] == pytest.approx(1.0) and xs[-1] == 1.0
    assert all(b - a <= 0.02 + 1e-12 for a, b in zip(xs, xs[1:], strict=False))


def test_trapezoidal_profile_respects_both_limits_and_never_overshoots():
    v_max, a_max, dt = 1.25, 8.0, 0.01
    profile = SetpointProfile(ProfileLimits(v_max, a_max))
    xs, vs = [], []
    for _ in range(200):
        xs.append(profile.update(0.9, dt))
        vs.append(profile.velocity_per_s)
    assert max(xs) <= 0.9 and xs[-1] == 0.9
    assert max(abs(v) for v in vs) <= v_max + 1e-12
    accelerations = [abs(b - a) / dt for a, b in zip([0.0] + vs, vs, strict=False)]
    arrival_step = next(k for k, x in enumerate(xs) if x == 0.9)
    assert max(accelerations[:arrival_step]) <= a_max * (1 + 1e-9)
    assert accelerations[arrival_step] < 2 * a_max  # the arriving step may brake harder
    assert max(accelerations[arrival_step + 1:]) == 0.0
    arrival = arrival_step * dt
    ideal = 0.9 / v_max + v_max / a_max  # trapezoid with a cruise phase
    assert arrival == pytest.approx(ideal, abs=0.05)


def test_profile_follows_a_target_that_changes_mid_motion():
    profile = SetpointProfile()
    follow(profile, 1.0, 0.01, 30)
    assert 0.0 < profile.position < 1.0 and profile.velocity_per_s > 0.0
    xs = follow(profile, 0.2, 0.01, 300)
    assert xs[-1] == 0.2
    assert max(xs) < 1.0  # braked and turned round before reaching the old target


def test_reset_starts_from_the_given_position_at_rest():
    profile = SetpointProfile()
    profile.reset(0.4)
    assert profile.update(0.4, 0.01) == 0.4 and profile.velocity_per_s == 0.0


def test_bad_limits_and_targets_are_rejected():
    with pytest.raises(HandDriverError, match="max_velocity_per_s"):
        ProfileLimits(max_velocity_per_s=0.0)
    with pytest.raises(HandDriverError, match="max_acceleration_per_s2"):
        ProfileLimits(max_acceleration_per_s2=-1.0)
    with pytest.raises(HandDriverError, match="finite"):
        SetpointProfile().update(float("nan"), 0.01)
    with pytest.raises(HandDriverError, match="dt_s"):
        SetpointProfile().update(0.5, 0.0)
    with pytest.raises(HandDriverError, match="unknown profile key"):
        ProfileLimits.from_mapping({"max_speed": 1.0})


def test_hand_profile_smooths_five_fingers():
    hand = HandSetpointProfile(positions=[0.0, 1.0, 0.5, 0.5, 0.0])
    out = hand.update([1.0, 0.0, 0.5, 0.5, 0.0], 0.01)
    assert 0.0 < out[0] < 0.1 and 0.9 < out[1] < 1.0 and out[2:] == [0.5, 0.5, 0.0]
    with pytest.raises(HandDriverError, match="5 targets"):
        hand.update([1.0] * 4, 0.01)


def test_a_target_that_reverses_near_a_bound_never_carries_the_setpoint_past_it():
    """Found by the chaos soak (-0.0035 in a loaded run): moving fast towards 0 with late
    control cycles (50 ms), the target jumps to 1; braking at the acceleration limit
    would carry the setpoint below 0."""
    steps = [0.0] * 17 + [1.0] * 60 + [0.0] * 60
    for limits in (ProfileLimits(1.25, 8.0), ProfileLimits(1.25, None)):
        profile = SetpointProfile(limits, position=1.0)
        seen = [profile.update(target, 0.05) for target in steps]
        assert 0.0 <= min(seen) and max(seen) <= 1.0, (limits, min(seen), max(seen))
        assert seen[-1] == 0.0
    unbounded = SetpointProfile(ProfileLimits(1.25, 8.0), position=1.0)
    free = [unbounded.update(t, 0.05, -1.0, 2.0) for t in steps]
    assert min(free) < -0.001  # without the bound the same run does go below 0


def test_a_start_outside_the_bounds_moves_in_without_a_jump():
    """A bumpless reset may start outside the limits (limits.max 0.8, finger at 0.9)."""
    profile = SetpointProfile(ProfileLimits(1.25, 8.0), position=0.9)
    first = profile.update(0.8, 0.01, 0.0, 0.8)
    assert 0.8 < first < 0.9
