"""The live view's rules, without a graph: what a gesture may be, which parameters the
page may set, and which addresses count as this machine only."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("foxglove")
from speech_hand_cli.view_capabilities import (  # noqa: E402
    coerce,
    gesture_from_json,
    is_fitting,
    split_name,
)
from speech_hand_cli.view_web import is_loopback, page_host  # noqa: E402


def test_a_gesture_is_five_finite_values_in_0_1():
    assert gesture_from_json(b'{"data": [0, 0.5, 1, 1, 0]}') == [0.0, 0.5, 1.0, 1.0, 0.0]


@pytest.mark.parametrize("data, reason", [
    ({"data": [0, 0, 0, 0, 1.01]}, "must lie in [0, 1]"),
    ({"data": [0, 0, 0, 0, -0.1]}, "must lie in [0, 1]"),
    ({"data": [0, 0, 0, 0]}, "5 numbers"),
    ({"data": [0, 0, 0, 0, True]}, "must be numbers"),
    ({"data": [0, 0, 0, 0, "1"]}, "must be numbers"),
    ([0, 0, 0, 0, 0], "5 numbers"),
])
def test_a_gesture_outside_the_rules_is_refused_not_clamped(data, reason):
    with pytest.raises(ValueError, match=reason.replace("[", r"\[").replace("]", r"\]")):
        gesture_from_json(json.dumps(data).encode())


def test_nan_and_text_that_is_not_json_are_refused():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        gesture_from_json(b'{"data": [NaN, 0, 0, 0, 0]}')
    with pytest.raises(ValueError, match="not JSON"):
        gesture_from_json(b"close the hand")


def test_only_the_fitting_parameters_are_settable():
    assert split_name("/hand_driver.gains.thumb.p") == ("/hand_driver", "gains.thumb.p")
    assert is_fitting("/hand_driver", "gains.thumb.p")
    assert is_fitting("/hand_driver", "limits.max")
    assert is_fitting("/traj_cnn", "max_distance")
    assert not is_fitting("/hand_driver", "backend")
    assert not is_fitting("/hand_driver", "gains.thumb.output_max")
    assert not is_fitting("/hand_sim", "rate_hz")
    with pytest.raises(ValueError, match="/node.parameter"):
        split_name("hand_driver")


def test_a_json_integer_becomes_the_double_the_parameter_is():
    assert coerce(1, 3) == 1.0 and isinstance(coerce(1, 3), float)
    assert coerce([1, 1, 0.5], 8) == [1.0, 1.0, 0.5]
    assert coerce("relax", 4) == "relax"


def test_loopback_is_this_machine_only():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")
    assert page_host("127.0.0.1") == "localhost"
    assert page_host("fd00::2") == "[fd00::2]"
