"""The recorded-run CSV: one row per control step, what ``speech-hand plot`` draws.

Format (UTF-8, comma separated, one header row, no index column)::

    time_s,setpoint_thumb,...,setpoint_pinky,position_thumb,...,position_pinky[,command_thumb,...]

- ``time_s``: seconds since the start of the recording, non-decreasing.
- ``setpoint_<finger>``: the trajectory the controller was asked to follow, in [0, 1]
  (0 open, 1 closed), fingers thumb, index, middle, ring, pinky.
- ``position_<finger>``: the measured finger position, in [0, 1].
- ``command_<finger>`` (optional, all five or none): the actuator command in [-1, 1].

Other columns are allowed and ignored by the reader, so a recorder may add its own
(e.g. the recognised word). ``RunRecorder`` writes the file; ``read_run_csv`` reads it.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
from node_common.hand_graph import FINGER_NAMES

from hand_sim.errors import HandSimError

TIME_COLUMN = "time_s"
SETPOINT_COLUMNS = tuple(f"setpoint_{name}" for name in FINGER_NAMES)
POSITION_COLUMNS = tuple(f"position_{name}" for name in FINGER_NAMES)
COMMAND_COLUMNS = tuple(f"command_{name}" for name in FINGER_NAMES)


@dataclass(frozen=True)
class RunRecord:
    """A run in memory: ``time_s`` of shape (n,), the others (n, 5) in thumb..pinky order."""

    time_s: np.ndarray
    setpoints: np.ndarray
    positions: np.ndarray
    commands: np.ndarray | None = None

    def pose_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Setpoints (held from the last row at or before ``time_s``) and positions
        (linearly interpolated) at ``time_s``, clamped to the recorded span."""
        t = float(np.clip(time_s, self.time_s[0], self.time_s[-1]))
        row = max(0, int(np.searchsorted(self.time_s, t, side="right")) - 1)
        positions = np.array(
            [np.interp(t, self.time_s, self.positions[:, i]) for i in range(len(FINGER_NAMES))]
        )
        return self.setpoints[row].copy(), positions


class RunRecorder:
    """Writes the run CSV row by row (the file is flushed every ``flush_every`` rows)."""

    def __init__(self, path: str | Path, with_commands: bool = False, flush_every: int = 50):
        self.path = Path(path)
        self.with_commands = with_commands
        self.flush_every = max(1, flush_every)
        self._stream: TextIO = open(self.path, "w", encoding="utf-8", newline="")
        self._writer = csv.writer(self._stream)
        header = [TIME_COLUMN, *SETPOINT_COLUMNS, *POSITION_COLUMNS]
        if with_commands:
            header += COMMAND_COLUMNS
        self._writer.writerow(header)
        self._rows = 0
        self._last_time_s = -math.inf

    def record(
        self,
        time_s: float,
        setpoints: Sequence[float],
        positions: Sequence[float],
        commands: Sequence[float] | None = None,
    ) -> None:
        """Append one row."""
        if time_s < self._last_time_s:
            raise HandSimError(f"run rows must not go back in time ({time_s} after "
                               f"{self._last_time_s})")
        if len(setpoints) != 5 or len(positions) != 5:
            raise HandSimError("a run row needs 5 setpoints and 5 positions (thumb..pinky)")
        values = [time_s, *setpoints, *positions, *(commands if commands is not None else ())]
        if not all(math.isfinite(v) for v in values):
            raise HandSimError(f"run row at {time_s} s holds NaN or infinite values")
        row = [f"{time_s:.6f}", *(f"{v:.6f}" for v in setpoints), *(f"{v:.6f}" for v in positions)]
        if self.with_commands:
            if commands is None or len(commands) != 5:
                raise HandSimError("this recorder was opened with_commands: give 5 commands")
            row += [f"{v:.6f}" for v in commands]
        self._writer.writerow(row)
        self._last_time_s = time_s
        self._rows += 1
        if self._rows % self.flush_every == 0:
            self._stream.flush()

    def close(self) -> None:
        """Flush and close the file."""
        if not self._stream.closed:
            self._stream.close()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def read_run_csv(path: str | Path) -> RunRecord:
    """Load a run CSV, checking its columns and values."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8", newline="") as stream:
            rows = list(csv.DictReader(stream))
            header = rows[0].keys() if rows else []
    except OSError as exc:
        raise HandSimError(f"cannot read run file {path}: {exc.strerror}") from None
    required = [TIME_COLUMN, *SETPOINT_COLUMNS, *POSITION_COLUMNS]
    missing = [c for c in required if c not in header]
    if not rows:
        raise HandSimError(f"run file {path} has no data rows")
    if missing:
        raise HandSimError(
            f"run file {path} lacks column(s) {missing}; see hand_sim.run_csv for the format"
        )

    def column_block(names: Sequence[str]) -> np.ndarray:
        try:
            return np.array([[float(r[c]) for c in names] for r in rows], dtype=float)
        except (TypeError, ValueError):
            raise HandSimError(
                f"run file {path} has a non-numeric value in {list(names)}"
            ) from None

    time_s = column_block([TIME_COLUMN])[:, 0]
    setpoints = column_block(SETPOINT_COLUMNS)
    positions = column_block(POSITION_COLUMNS)
    commands = column_block(COMMAND_COLUMNS) if all(c in header for c in COMMAND_COLUMNS) else None
    if np.any(np.diff(time_s) < 0):
        raise HandSimError(f"run file {path}: time_s goes backwards")
    if not (np.all(np.isfinite(setpoints)) and np.all(np.isfinite(positions))):
        raise HandSimError(f"run file {path} holds NaN or infinite setpoints/positions")
    return RunRecord(time_s, setpoints, positions, commands)
