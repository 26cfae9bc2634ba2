"""StreamLateness: lateness over the stream's usual delay, a sliding minimum."""

import pytest
from traj_cnn.runtime.stream_lateness import StreamLateness

S = 1_000_000_000


def test_a_backlog_is_late_and_a_constant_offset_is_not():
    lateness = StreamLateness(window_s=30.0)
    # a live stream: each 100 ms chunk arrives 5 ms after its last sample
    for k in range(20):
        assert lateness.update(k * S // 10 + 5_000_000, k * S // 10) == pytest.approx(0.0)
    assert lateness.usual_s == pytest.approx(0.005)
    # the node stalls for 3 s: the queued chunks arrive together, up to 3 s late
    backlog = [lateness.update(5 * S, (20 + k) * S // 10) for k in range(30)]
    assert backlog[0] == pytest.approx(3.0 - 0.005) and backlog[-1] < backlog[0]
    assert lateness.usual_s == pytest.approx(0.005)  # a backlog never becomes usual


def test_a_replay_with_old_stamps_is_usual_and_the_window_forgets():
    lateness = StreamLateness(window_s=2.0)
    for k in range(50):  # stamps 30 s old, every one
        assert lateness.update(k * S // 10, k * S // 10 - 30 * S) == pytest.approx(0.0)
    assert lateness.usual_s == pytest.approx(30.0)
    # live again: the smaller delay is usual at once
    assert lateness.update(6 * S, 6 * S - S // 100) == pytest.approx(0.0)
    # a lasting larger delay (a clock stepped back) is late until the window forgets
    assert lateness.update(7 * S, 7 * S - 2 * S) == pytest.approx(1.99)
    assert lateness.update(9 * S, 9 * S - 2 * S) == pytest.approx(0.0)


def test_the_window_must_be_positive():
    with pytest.raises(ValueError):
        StreamLateness(window_s=0.0)
