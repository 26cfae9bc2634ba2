import argparse
import math

import numpy as np
import pytest
from hand_sim.errors import HandSimError
from hand_sim.plot import (
    HandPose,
    WordMark,
    contact_sheet,
    draw_hand,
    draw_hand_at,
    finger_chain,
    plot_run,
)
from hand_sim.run_csv import RunRecorder, read_run_csv

from hand_sim import plot_command

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_small_run(path, with_commands=False):
    with RunRecorder(path, with_commands=with_commands) as recorder:
        for k in range(50):
            t = k * 0.02
            setpoints = [1.0 if t >= 0.2 else 0.0, 0.0, 0.5, 0.5, 1.0]
            positions = [min(1.0, max(0.0, (t - 0.2) * 1.2)), 0.0, 0.5, 0.49, 0.98]
            commands = [1.0, 0.0, 0.1, 0.1, 0.8] if with_commands else None
            recorder.record(t, setpoints, positions, commands)
    return path


def test_recorder_and_reader_round_trip(tmp_path):
    path = write_small_run(tmp_path / "run.csv", with_commands=True)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["time_s", "setpoint_thumb", "setpoint_index"]
    assert header[6:8] == ["position_thumb", "position_index"]
    assert header[-1] == "command_pinky"
    run = read_run_csv(path)
    assert run.time_s.shape == (50,) and run.setpoints.shape == (50, 5)
    assert run.setpoints[20, 0] == 1.0 and run.positions[10, 0] == 0.0
    assert run.commands is not None and run.commands[0, 4] == 0.8


def test_reader_ignores_extra_columns_and_treats_commands_as_optional(tmp_path):
    path = tmp_path / "run.csv"
    cols = ["time_s"] + [f"setpoint_{f}" for f in ("thumb", "index", "middle", "ring", "pinky")]
    cols += [f"position_{f}" for f in ("thumb", "index", "middle", "ring", "pinky")] + ["word"]
    path.write_text(",".join(cols) + "\n" + ",".join(["0"] * 11 + ["five"]) + "\n")
    run = read_run_csv(path)
    assert run.commands is None and run.positions.shape == (1, 5)


@pytest.mark.parametrize(("text", "message"), [
    ("", "no data rows"),
    ("time_s,setpoint_thumb\n0,0\n", "lacks column"),
])
def test_reader_names_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(HandSimError, match=message):
        read_run_csv(path)


def test_reader_rejects_time_going_backwards(tmp_path):
    path = write_small_run(tmp_path / "run.csv")
    lines = path.read_text().splitlines()
    lines[1], lines[2] = lines[2], lines[1]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(HandSimError, match="backwards"):
        read_run_csv(path)


def test_recorder_rejects_rows_that_go_back_in_time(tmp_path):
    with RunRecorder(tmp_path / "run.csv") as recorder:
        recorder.record(1.0, [0] * 5, [0] * 5)
        with pytest.raises(HandSimError, match="back in time"):
            recorder.record(0.5, [0] * 5, [0] * 5)


def test_pose_at_holds_setpoints_and_interpolates_positions(tmp_path):
    run = read_run_csv(write_small_run(tmp_path / "run.csv"))
    setpoints, positions = run.pose_at(0.51)
    assert setpoints[0] == 1.0
    assert positions[0] == pytest.approx((0.51 - 0.2) * 1.2, abs=1e-6)
    setpoints, _ = run.pose_at(0.19)
    assert setpoints[0] == 0.0
    assert run.pose_at(-5.0)[1][0] == 0.0  # clamped to the recorded span


def test_plot_run_writes_a_png(tmp_path):
    run = read_run_csv(write_small_run(tmp_path / "run.csv"))
    out = plot_run(run, tmp_path / "plots" / "run.png")
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_draw_hand_writes_a_png(tmp_path):
    out = draw_hand([0.0, 0.25, 0.5, 0.75, 1.0], tmp_path / "hand.png", setpoints=[1.0] * 5)
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 5_000
    run = read_run_csv(write_small_run(tmp_path / "run.csv"))
    assert draw_hand_at(run, 0.5, tmp_path / "at.png").read_bytes().startswith(PNG_MAGIC)


def test_open_finger_is_straight_and_closed_finger_curls_to_the_palm():
    open_chain = finger_chain("index", 0.0)
    assert np.allclose(open_chain[:, 1], 0.0)
    assert open_chain[-1, 0] == pytest.approx(1.6 + 1.0 + 0.8)
    closed = finger_chain("index", 1.0)
    assert closed[-1, 0] < 0.0 and closed[-1, 1] < 0.0  # tip tucked under the palm
    segment = np.diff(closed, axis=0)
    assert np.allclose(np.hypot(segment[:, 0], segment[:, 1]), [1.6, 1.0, 0.8])
    first_angle = math.degrees(math.atan2(segment[0, 1], segment[0, 0]))
    assert first_angle == pytest.approx(-90.0)


def parse(argv):
    parser = argparse.ArgumentParser()
    plot_command.add_arguments(parser)
    return parser.parse_args(argv)


def test_plot_command_writes_both_pictures(tmp_path, capsys):
    csv_path = write_small_run(tmp_path / "demo.csv")
    assert plot_command.run(parse([str(csv_path), "--hand-at", "0.5"])) == 0
    assert (tmp_path / "demo.png").read_bytes().startswith(PNG_MAGIC)
    assert (tmp_path / "demo_hand_0.5s.png").read_bytes().startswith(PNG_MAGIC)
    assert "demo.png" in capsys.readouterr().out


def test_plot_command_reports_a_missing_file(tmp_path, capsys):
    assert plot_command.run(parse([str(tmp_path / "absent.csv")])) == 1
    assert "cannot read run file" in capsys.readouterr().err


def test_recorder_rejects_nan_rows(tmp_path):
    with RunRecorder(tmp_path / "run.csv") as recorder:
        with pytest.raises(HandSimError, match="NaN"):
            recorder.record(0.0, [0.0] * 5, [0.0, 0.0, float("nan"), 0.0, 0.0])


def test_draw_hand_needs_five_fingers(tmp_path):
    with pytest.raises(HandSimError, match="5 positions"):
        draw_hand([0.0] * 4, tmp_path / "hand.png")


def test_plot_run_marks_words_with_their_gesture(tmp_path):
    run = read_run_csv(write_small_run(tmp_path / "run.csv"))
    marks = [WordMark(0.2, "zero", "command", [1.0] * 5, "zero"),
             WordMark(0.6, "five", "uncertain_relaxed", [0.0] * 5, "two")]
    out = plot_run(run, tmp_path / "marked.png", marks=marks)
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_contact_sheet_has_one_panel_per_pose_and_checks_its_input(tmp_path):
    poses = [HandPose([0.0] * 5, [1.0] * 5, "1. 'zero'"), HandPose([1.0] * 5, None, "2.")]
    out = contact_sheet(poses, tmp_path / "sheet.png", "two words")
    assert out.read_bytes().startswith(PNG_MAGIC)
    with pytest.raises(HandSimError, match="at least one pose"):
        contact_sheet([], tmp_path / "empty.png", "none")
    with pytest.raises(HandSimError, match="5 positions"):
        contact_sheet([HandPose([0.0] * 4, None, "bad")], tmp_path / "bad.png", "bad")
