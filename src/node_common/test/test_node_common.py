"""Param rules, the start-time sentence and guarded callbacks (issue 15, findings 1-3)."""

from __future__ import annotations

import math

import pytest

rclpy = pytest.importorskip("rclpy")
from node_common.guards import Throttle, guarded  # noqa: E402
from node_common.parameters import LiveParameters, Param, ParameterError, declare_all  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

SPECS = {
    "rate_hz": Param(100.0, "loop rate", (1.0, 1000.0)),
    "mode": Param("a", "mode", choices=("a", "b"), live=True),
    "gain": Param(1.0, "gain", (0.0, 10.0), live=True),
    "limits": Param([1.0] * 3, "per axis", (0.0, 1.0), live=True),
    "override": Param(math.nan, "override", (0.0, 5.0), live=True, nan_means="use gain"),
}


@pytest.fixture
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


def test_param_problems_cover_choices_ranges_arrays_and_nan():
    assert SPECS["mode"].problem("c") and SPECS["mode"].problem("a") is None
    assert SPECS["limits"].problem([0.5, 2.0, 0.5]) and SPECS["limits"].problem([0.5]) \
        and SPECS["limits"].problem([0.1, 0.2, 0.3]) is None
    assert SPECS["override"].problem(math.nan) is None and SPECS["override"].problem(9.0)
    d = SPECS["rate_hz"].descriptor()
    assert d.read_only and d.floating_point_range[0].from_value == 1.0
    assert not SPECS["gain"].descriptor().read_only


@pytest.mark.parametrize("name,value", [("rate_hz", 0.0), ("rate_hz", "x"), ("mode", "c"),
                                        ("limits", [2.0] * 3), ("rate_hz", math.nan)])
def test_a_bad_start_value_is_one_sentence_naming_the_parameter(ros, name, value):
    node = rclpy.create_node("p", parameter_overrides=[Parameter(name, value=value)])
    with pytest.raises(ParameterError, match=name) as err:
        declare_all(node, SPECS)
    assert "\n" not in str(err.value) and "e.g. -p" in str(err.value)
    node.destroy_node()


def test_an_undeclared_override_is_refused_with_the_nearest_name(ros):
    """rclpy would keep -p gian:=2.0 and never apply it: accepted and ignored."""
    node = rclpy.create_node("p", parameter_overrides=[Parameter("gian", value=2.0)])
    with pytest.raises(ParameterError, match=r"no parameter gian \(did you mean gain\?\)"):
        declare_all(node, SPECS)
    node.destroy_node()
    ok = rclpy.create_node("q", parameter_overrides=[
        Parameter("gain", value=2.0), Parameter("use_sim_time", value=False),
        Parameter("qos_overrides./x.publisher.depth", value=5)])
    assert declare_all(ok, SPECS)["gain"] == 2.0
    ok.destroy_node()


def test_live_sets_are_validated_as_a_whole_and_applied_or_refused(ros):
    node = rclpy.create_node("p")
    values = declare_all(node, SPECS)
    applied = []

    def validate(cfg):
        if cfg["mode"] == "b" and cfg["gain"] > 5:
            raise ValueError("mode b needs gain <= 5")

    LiveParameters(node, SPECS, values, validate, lambda cfg, changed: applied.append(changed))
    assert node.set_parameters([Parameter("gain", value=7.0)])[0].successful
    refused = node.set_parameters([Parameter("mode", value="b")])[0]
    assert not refused.successful and "gain <= 5" in refused.reason
    assert node.get_parameter("mode").value == "a" and values["mode"] == "a"
    ro = node.set_parameters([Parameter("rate_hz", value=50.0)])[0]
    assert not ro.successful and "read-only" in ro.reason
    nan = node.set_parameters([Parameter("gain", value=math.nan)])[0]
    assert not nan.successful and values["gain"] == 7.0
    assert applied == [{"gain"}]
    node.destroy_node()


def test_a_guarded_callback_logs_counts_and_runs_the_safe_action(ros):
    node = rclpy.create_node("g")
    counters: dict[str, int] = {}
    safe = []

    def explode(_msg):
        raise MemoryError("hundreds of GiB")

    wrapped = guarded(node, explode, counters, on_error=lambda: safe.append(True))
    assert wrapped(None) is None and wrapped(None) is None
    assert counters["callback_errors"] == 2 and safe == [True, True]
    node.destroy_node()


def test_an_error_after_shutdown_is_not_counted_as_a_callback_error():
    """SIGTERM during a callback makes its next publish fail: the node is stopping,
    which is no fault to log (found by the chaos soak)."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("s", context=context)
    counters: dict[str, int] = {}
    safe = []

    def publish_after_shutdown(_msg):
        raise RuntimeError("publisher's context is invalid")

    wrapped = guarded(node, publish_after_shutdown, counters, on_error=lambda: safe.append(1))
    rclpy.shutdown(context=context)
    assert wrapped(None) is None
    assert counters.get("callback_errors", 0) == 0 and safe == []
    node.destroy_node()


def test_throttles_are_separate_per_key():
    t = Throttle(60.0)
    assert t.ready("a") and t.ready("b") and not t.ready("a")


def test_a_parameter_request_without_an_answer_is_sent_again_until_answered(ros, monkeypatch):
    """A request lost right after discovery is repeated (get and set are idempotent)."""
    from rclpy.task import Future

    from node_common import testing

    monkeypatch.setattr(testing, "REMOTE_RETRY_S", 0.05)
    node = rclpy.create_node("retry_probe")
    sent = []

    def send():
        future = Future()
        sent.append(future)
        if len(sent) == 3:  # the first two requests are lost
            future.set_result("answer")
        return future

    try:
        assert testing._call_until_answered(node, send, "get x", 5.0) == "answer"
        assert len(sent) == 3
        with pytest.raises(TimeoutError, match="no answer to get y within 0.2 s"):
            testing._call_until_answered(node, lambda: Future(), "get y", 0.2)
    finally:
        node.destroy_node()


def test_a_shutdown_racing_the_wait_set_ends_the_spin_quietly():
    """rclpy's signal thread can shut the context down between the executor's check and
    its wait set: the RCLError then is the shutdown (CI saw a traceback from it)."""
    from node_common.spinning import RCLError, spin_until_shutdown

    rclpy.init()
    node = rclpy.create_node("spin_race")

    def shut_down_then_fail(spun):
        spun.context.shutdown()
        raise RCLError("failed to initialize wait set: the given context is not valid")

    try:
        assert spin_until_shutdown(node, spin=shut_down_then_fail) is True
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def test_an_rcl_error_while_the_context_is_alive_propagates(ros):
    from node_common.spinning import RCLError, spin_until_shutdown

    node = rclpy.create_node("spin_error")

    def fail(_spun):
        raise RCLError("a real failure")

    with pytest.raises(RCLError, match="a real failure"):
        spin_until_shutdown(node, spin=fail)
    assert spin_until_shutdown(node, spin=lambda _n: None) is False
    node.destroy_node()
