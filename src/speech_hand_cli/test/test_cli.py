"""The `speech-hand` command line: one entry point, --help on every subcommand."""

from __future__ import annotations

import subprocess
import sys

import pytest
from speech_hand_cli.cli import SUBCOMMANDS, build_subcommand_parser, main
from speech_hand_cli.run_command import RunError, find_executable


def test_top_level_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_subcommand_has_help(name):
    parser, module = build_subcommand_parser(name)
    assert callable(module.run)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--help"])
    assert exc.value.code == 0


def test_unknown_subcommand_is_a_usage_error():
    result = subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", "frobnicate"],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert "unknown subcommand 'frobnicate'" in result.stderr


def test_run_finds_installed_executables_like_ros2_run():
    path = find_executable("speech_hand_cli", "speech-hand")
    assert path.parent.name == "speech_hand_cli" and path.parent.parent.name == "lib"


def test_run_names_what_is_available_when_the_executable_is_wrong():
    with pytest.raises(RunError, match="available: .*speech-hand"):
        find_executable("speech_hand_cli", "no_such_node")


def test_run_names_the_fix_when_the_package_is_missing():
    with pytest.raises(RunError, match="make setup"):
        find_executable("no_such_package", "x")


def test_bench_lists_the_repository_benchmarks(monkeypatch, capsys, tmp_path):
    from speech_hand_cli import bench_command

    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "latency.py").write_text(
        '"""Latency on this CPU.\n\nMore text."""\nif __name__ == \'__main__\':\n    pass\n')
    (tmp_path / "bench" / "helpers.py").write_text("X = 1\n")
    monkeypatch.setenv("SPEECH_HAND_ROOT", str(tmp_path))
    parser, module = build_subcommand_parser("bench")
    assert module.run(parser.parse_args(["--list"])) == 0
    assert capsys.readouterr().out.splitlines() == ["latency  Latency on this CPU."]
    assert module.run(parser.parse_args(["nope"])) == 2
    assert "available: latency" in capsys.readouterr().err
    assert bench_command.run(parser.parse_args(["latency"])) == 0


def test_version_prints_the_package_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("speech-hand 0.1.0")


def test_echo_no_arr_prints_every_number_array_as_its_length():
    """Issue 15, finding 8: a 5-float trajectory was printed element by element."""
    from speech_hand_cli.echo_command import _shorten_arrays
    from speech_hand_cli.message_yaml import to_plain
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    msg = Float32MultiArray(data=[0.1, 0.2, 0.3, 0.4, 0.5])
    msg.layout.dim = [MultiArrayDimension(label="finger", size=5, stride=5)]
    short = _shorten_arrays(to_plain(msg))
    assert short["data"] == "<array of length 5>"
    assert short["layout"]["dim"][0]["label"] == "finger"  # messages in a list stay
    assert _shorten_arrays({"empty": []}) == {"empty": "<array of length 0>"}


@pytest.mark.parametrize("option", [["--rate", "0"], ["--min-subscribers", "-1"],
                                    ["--wait-for-subscribers-s", "nan"]])
def test_bag_play_refuses_a_bad_pacing_option_before_reading_the_bag(option, tmp_path):
    result = subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", "bag", "play",
                             str(tmp_path / "no_such_bag"), *option],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stderr
    assert "must be" in result.stderr and "Traceback" not in result.stderr


def _cli(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "speech_hand_cli.cli", *argv],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})


def _one_clear_line(result: subprocess.CompletedProcess) -> str:
    """The command failed with exactly one line on stderr, and no traceback."""
    assert result.returncode != 0, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    return lines[0]


def test_param_values_are_typed_as_ros2cli_types_them():
    """Issue 41, item 2: a mapping or a date was a TypeError, a huge int a SystemError."""
    from rcl_interfaces.msg import ParameterType as T
    from speech_hand_cli.graph_cli import GraphCliError
    from speech_hand_cli.param_command import parameter_value_from_text

    def typed(text: str) -> tuple[int, object]:
        v = parameter_value_from_text(text)
        field = {T.PARAMETER_BOOL: "bool_value", T.PARAMETER_INTEGER: "integer_value",
                 T.PARAMETER_DOUBLE: "double_value", T.PARAMETER_STRING: "string_value",
                 T.PARAMETER_INTEGER_ARRAY: "integer_array_value",
                 T.PARAMETER_DOUBLE_ARRAY: "double_array_value"}[v.type]
        value = getattr(v, field)
        return v.type, list(value) if field.endswith("array_value") else value

    assert typed("0.35") == (T.PARAMETER_DOUBLE, 0.35)
    assert typed("true") == (T.PARAMETER_BOOL, True)
    assert typed("7") == (T.PARAMETER_INTEGER, 7)
    assert typed("[1, 2]") == (T.PARAMETER_INTEGER_ARRAY, [1, 2])
    assert typed("[0.5, 1.5]") == (T.PARAMETER_DOUBLE_ARRAY, [0.5, 1.5])
    # What is no parameter type is sent as the text typed, for the node to judge.
    for text in ("{a: 1}", "2020-01-01", "[1, a]", "[", "sim"):
        assert typed(text) == (T.PARAMETER_STRING, text)
    for text in ("99999999999999999999", "[1, -99999999999999999999]"):
        with pytest.raises(GraphCliError, match="out of range: an integer parameter is 64-bit"):
            parameter_value_from_text(text)


def test_param_load_reads_the_nodes_section_the_wildcard_and_nested_names(tmp_path):
    from speech_hand_cli.graph_cli import GraphCliError
    from speech_hand_cli.param_command import parameters_from_file

    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters: {shared: 1, gain: 0.5}\n"
                    "hand_sim:\n  ros__parameters: {gain: 2.0, gains: {p: 3}}\n")
    params = parameters_from_file(path, "/hand_sim", use_wildcard=True)
    got = {p.name: (p.value.integer_value, p.value.double_value) for p in params}
    assert got == {"shared": (1, 0.0), "gain": (0, 2.0), "gains.p": (3, 0.0)}
    assert [p.name for p in parameters_from_file(path, "/hand_sim", False)] == ["gain",
                                                                               "gains.p"]
    with pytest.raises(GraphCliError, match="has no parameters for /other"):
        parameters_from_file(path, "/other", use_wildcard=False)
    path.write_text("hand_sim: {gain: 1}\n")
    with pytest.raises(GraphCliError, match="is not {ros__parameters"):
        parameters_from_file(path, "/hand_sim", True)
    path.write_text("a: [\n")
    with pytest.raises(GraphCliError, match=r"is not YAML: .* at line 2") as err:
        parameters_from_file(path, "/hand_sim", True)
    assert "\n" not in str(err.value)


def test_a_launch_override_that_is_not_yaml_is_one_clear_line():
    from hand_bringup.graph_params import ParamsError, parse_override

    with pytest.raises(ParamsError, match="is not a YAML value"):
        parse_override("traj_cnn.mode:=[")
    assert parse_override("traj_cnn.mode:='['") == ("traj_cnn", "mode", "[")
    line = _one_clear_line(_cli("launch", "-p", "traj_cnn.mode:=["))
    assert "override 'traj_cnn.mode:=['" in line and "quote a string" in line


@pytest.mark.parametrize(("message_type", "values", "says"), [
    ("std_msgs/msg/Int32", "{data: abc}", "data: expected an integer (int32), got 'abc'"),
    ("std_msgs/msg/String", "{data: 5}", "data: expected a string, got 5"),
    ("sensor_msgs/msg/JointState", "{header: {stamp: {sec: 1.5}}}",
     "header.stamp.sec: expected an integer (int32), got 1.5"),
    ("std_msgs/msg/UInt8", "{data: 300}", "data: 300 is out of range for uint8 (0 .. 255)"),
    ("std_msgs/msg/String", "{data: [", "the message is not valid YAML"),
])
def test_topic_pub_checks_every_field_before_publishing(message_type, values, says):
    """Issue 41, item 2: these crashed at publish; 300 as a uint8 was published as 44."""
    line = _one_clear_line(_cli("topic", "pub", "/unchecked", message_type, values, "--once"))
    assert line.startswith("speech-hand topic pub: ") and says in line, line


def test_message_fields_are_checked_against_type_size_and_range():
    from diagnostic_msgs.msg import DiagnosticStatus
    from speech_hand_cli.message_yaml import from_plain
    from std_msgs.msg import Bool, ByteMultiArray, Float32, Int8

    assert from_plain(DiagnosticStatus, {"level": 2}).level == b"\x02"
    assert list(from_plain(ByteMultiArray, {"data": [1, 255]}).data) == [b"\x01", b"\xff"]
    assert from_plain(Float32, {"data": 1}).data == 1.0
    for cls, data, says in [(Int8, {"data": -129}, "out of range for int8"),
                            (Bool, {"data": "yes"}, "expected true or false"),
                            (Float32, {"data": 1e39}, "out of range for a float32"),
                            (DiagnosticStatus, {"level": 256}, "out of range for octet"),
                            (ByteMultiArray, {"data": [1, -1]}, r"data\[1\]: -1 is out")]:
        with pytest.raises(ValueError, match=says):
            from_plain(cls, data)


def test_echo_prints_the_block_yaml_ros2cli_prints():
    """Issue 41, item 7: nested mappings were flow style and a scalar byte printed [0]."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import JointState
    from speech_hand_cli.echo_command import field_path, format_message
    from speech_hand_cli.graph_cli import GraphCliError

    msg = JointState(name=["thumb", "index"], position=[0.5, 1.0])
    msg.header.stamp.sec = 3
    text = format_message(msg, [])
    assert text.startswith("header:\n  stamp:\n    sec: 3\n    nanosec: 0\n  frame_id: ''\n"
                           "name:\n- thumb\n- index\nposition:\n- 0.5\n- 1.0\n"), text
    assert format_message(msg, [], flow_style=True).startswith(  # all of it, as ros2cli's
        "{header: {stamp: {sec: 3, nanosec: 0}, frame_id: ''}, name: [thumb, index], ")
    assert "position: <array of length 2>" in format_message(msg, [], no_arr=True)
    assert 'level: "\\0"\n' in format_message(DiagnosticStatus(), [])  # as rosidl_runtime_py
    assert format_message(msg, field_path(JointState, "position")) == "- 0.5\n- 1.0\n"
    assert format_message(msg, field_path(JointState, "header.stamp.sec")) == "3\n"
    assert format_message(msg, field_path(JointState, "header.stamp")) == "sec: 3\nnanosec: 0\n"
    with pytest.raises(GraphCliError, match="header has no field 'nope'; fields: stamp, frame"):
        field_path(JointState, "header.nope")


@pytest.mark.parametrize("argv", [
    ["topic", "echo", "/x", "--bogus"],
    ["topic", "echo", "/x", "a/msg/B", "extra"],
    ["param", "get", "/n", "p", "--frob"],
])
def test_an_unknown_argument_is_reported_with_the_verbs_usage(argv, capsys):
    """Issue 41, item 7: the usage shown was the parent's, without the verb's options."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: speech-hand {argv[0]} {argv[1]} ") and "unrecognized" in err


@pytest.mark.parametrize("argv", [
    ["topic", "hz", "/x", "--reports", "-1"],
    ["topic", "hz", "/x", "--timeout-s", "-1"],
    ["topic", "echo", "/x", "--count", "-1"],
    ["topic", "echo", "/x", "--timeout-s", "-0.5"],
    ["topic", "pub", "/x", "std_msgs/msg/String", "--times=-1"],  # -1 is also --once
    ["param", "get", "/n", "p", "--timeout", "-1"],
])
def test_negative_counts_and_durations_are_refused(argv, capsys):
    """Issue 41, item 7: -1 was accepted and meant forever."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and "must be" in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--duration-s", "-1"], ["--max-messages", "-1"],
                                    ["-x", "["]])
def test_bag_record_refuses_bad_options_before_creating_the_bag(option, tmp_path, capsys):
    """Issue 41, item 2: `-x "["` was a re.error after the folder existed."""
    bag = tmp_path / "bag"
    assert main(["bag", "record", "-a", *option, "-o", str(bag)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("must be >= 0" in err or "not a regular expression" in err)
    assert not bag.exists()


def test_bag_record_names_the_bag_as_ros2_bag_does_without_o():
    import datetime as dt
    from pathlib import Path

    from speech_hand_cli.bag_command import default_bag_name

    assert default_bag_name(dt.datetime(2026, 12, 22, 9, 5, 7)) == Path(
        "rosbag2_2026_12_22-09_05_07")


def test_node_list_with_no_nodes_prints_nothing():
    """Issue 41, item 7: it printed one blank line."""
    import random

    # A domain of its own, so no other test's nodes are seen.
    env = {"ROS_DOMAIN_ID": str(random.randint(1, 100)),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    result = _cli("node", "list", "--spin-time", "1", env=env)
    assert result.returncode == 0 and result.stdout == "", result
