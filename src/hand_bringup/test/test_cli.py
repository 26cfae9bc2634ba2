"""The `speech-hand` command line: one entry point, --help on every subcommand."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hand_bringup.cli import SUBCOMMANDS, build_subcommand_parser, main
from hand_bringup.run_command import RunError, find_executable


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
    result = subprocess.run([sys.executable, "-m", "hand_bringup.cli", "frobnicate"],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert "unknown subcommand 'frobnicate'" in result.stderr


def test_run_finds_installed_executables_like_ros2_run():
    path = find_executable("hand_bringup", "speech-hand")
    assert path.parent.name == "hand_bringup" and path.parent.parent.name == "lib"


def test_run_names_what_is_available_when_the_executable_is_wrong():
    with pytest.raises(RunError, match="available: .*speech-hand"):
        find_executable("hand_bringup", "no_such_node")


def test_run_names_the_fix_when_the_package_is_missing():
    with pytest.raises(RunError, match="make setup"):
        find_executable("no_such_package", "x")


def test_bench_lists_the_repository_benchmarks(monkeypatch, capsys, tmp_path):
    from hand_bringup import bench_command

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
    from hand_bringup.echo_command import _shorten_arrays
    from hand_bringup.message_yaml import to_plain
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
    result = subprocess.run([sys.executable, "-m", "hand_bringup.cli", "bag", "play",
                             str(tmp_path / "no_such_bag"), *option],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stderr
    assert "must be" in result.stderr and "Traceback" not in result.stderr
