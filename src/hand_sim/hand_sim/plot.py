"""Pictures of a recorded run: setpoint vs position per finger, and the hand at one instant.

Drawn with matplotlib's object API (``Figure`` + Agg canvas), never pyplot, so it works
headless and does not touch global state. Inputs are ``hand_sim.run_csv.RunRecord``.

The hand drawing is a right hand seen from the palm: a palm, four fingers and an
opposed thumb. Each finger is a chain of phalanges whose joints flex in proportion to
the position: 0 straight (open), 1 every joint at its flexion limit. Limits are round
numbers from the range of motion of a human hand (MCP 90 deg, PIP 100 deg, DIP 70 deg;
thumb MCP 60 deg, IP 80 deg). Seen from the palm a flexing finger shortens and its tip
folds down over the palm (the x of :func:`finger_chain` is what the eye sees); the
thumb swings across the palm towards the little finger as it closes. The picture shows
what the numbers mean, it is not a kinematic model of any prosthesis. The reached pose
is drawn solid, the target gesture as a dashed orange ghost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from node_common.hand_graph import FINGER_NAMES

from hand_sim.errors import HandSimError
from hand_sim.run_csv import RunRecord

# Per finger: phalanx lengths (arbitrary units) and joint flexion limits (degrees).
_PHALANGES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "thumb": ((1.4, 1.1), (60.0, 80.0)),
    "index": ((1.6, 1.0, 0.8), (90.0, 100.0, 70.0)),
    "middle": ((1.8, 1.1, 0.85), (90.0, 100.0, 70.0)),
    "ring": ((1.7, 1.05, 0.8), (90.0, 100.0, 70.0)),
    "pinky": ((1.3, 0.85, 0.7), (90.0, 100.0, 70.0)),
}
_SETPOINT_COLOUR = "tab:orange"
_POSITION_COLOUR = "tab:blue"
_TARGET_COLOUR = "tab:green"
_SKIN = "#f1c7a1"
_SKIN_DARK = "#e0a980"
_OUTLINE = "#7a4b2e"
# Palm view of a right hand (thumb on the right): knuckle position, pointing direction
# (degrees from vertical, positive = towards the thumb) and half-width of each finger.
_FINGER_BASES: dict[str, tuple[tuple[float, float], float, float]] = {
    "index": ((1.35, 0.0), -7.0, 0.42),
    "middle": ((0.45, 0.15), -1.0, 0.44),
    "ring": ((-0.45, 0.05), 5.0, 0.41),
    "pinky": ((-1.3, -0.3), 12.0, 0.35),
}
_THUMB_BASE = (1.5, -3.05)
_THUMB_OPEN_DEG, _THUMB_CLOSED_DEG = -42.0, 40.0  # swings across the palm when closed
_THUMB_SCALE = 0.72  # the thumb's phalanges (finger_chain units) in the palm view
_PALM = np.array([(-1.75, -0.45), (-1.75, -2.7), (-1.25, -3.9), (1.05, -3.95),
                  (1.85, -3.0), (1.85, -0.35), (1.2, 0.35), (-1.2, 0.2)])


@dataclass(frozen=True)
class WordMark:
    """A spoken word on the time axis: when, what, what the graph decided, its gesture."""

    time_s: float
    word: str
    decision: str = ""
    target: Sequence[float] | None = None
    heard_as: str = ""


@dataclass(frozen=True)
class HandPose:
    """One panel of a contact sheet: the pose reached, the target and a title."""

    positions: Sequence[float]
    target: Sequence[float] | None
    title: str


def finger_chain(finger: str, position: float) -> np.ndarray:
    """Joint coordinates (k + 1, 2) of ``finger`` flexed to ``position`` in [0, 1].

    The knuckle is at the origin, the finger points along +x when open and curls
    towards -y (the palm side) as it closes.
    """
    lengths, limits = _PHALANGES[finger]
    p = min(1.0, max(0.0, float(position)))
    points = [(0.0, 0.0)]
    angle = 0.0
    for length, limit in zip(lengths, limits, strict=True):
        angle -= math.radians(limit * p)
        x, y = points[-1]
        points.append((x + length * math.cos(angle), y + length * math.sin(angle)))
    return np.array(points)


def _save(fig: Figure, out_png: str | Path) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, format="png")
    return out


def _word_label(mark: WordMark) -> str:
    heard = f" \u2192 '{mark.heard_as}'" if mark.heard_as and mark.heard_as != mark.word else ""
    return f"'{mark.word}'{heard}\n{mark.decision}" if mark.decision else f"'{mark.word}'"


def plot_run(run: RunRecord, out_png: str | Path, title: str | None = None,
             marks: Sequence[WordMark] = ()) -> Path:
    """Setpoint (steps) and measured position per finger over time, one row per finger.

    Each ``mark`` draws a vertical line where its word was said, labelled above the
    plot with the word and the decision, and the word's gesture (``target``) as a green
    band per finger until the next word, so a wrong or missing move shows as a gap
    between the band and the blue line.
    """
    fig = Figure(figsize=(13.0, 9.0), dpi=100, layout="constrained")
    axes = fig.subplots(len(FINGER_NAMES), 1, sharex=True)
    end_s = float(run.time_s[-1]) if len(run.time_s) else 0.0
    for i, (ax, name) in enumerate(zip(axes, FINGER_NAMES, strict=True)):
        for k, mark in enumerate(marks):
            ax.axvline(mark.time_s, color="0.35", linewidth=0.9, linestyle=":")
            if mark.target is not None:
                until = marks[k + 1].time_s if k + 1 < len(marks) else end_s
                ax.plot([mark.time_s, until], [mark.target[i]] * 2, color=_TARGET_COLOUR,
                        linewidth=7, alpha=0.25, solid_capstyle="butt",
                        label="the word's gesture" if k == 0 else None)
        ax.plot(run.time_s, run.setpoints[:, i], drawstyle="steps-post",
                color=_SETPOINT_COLOUR, linestyle="--", label="setpoint (published)")
        ax.plot(run.time_s, run.positions[:, i], color=_POSITION_COLOUR, label="position")
        ax.set_ylim(-0.08, 1.08)
        ax.set_yticks([0.0, 0.5, 1.0], ["0 open", "0.5", "1 closed"], fontsize="small")
        ax.set_ylabel(name, fontsize="medium")
        ax.grid(True, axis="y", alpha=0.3)
    if len(marks):
        top = axes[0]
        for k, mark in enumerate(marks):  # two staggered rows so neighbours never collide
            top.annotate(_word_label(mark), xy=(mark.time_s, 1.0),
                         xycoords=("data", "axes fraction"), xytext=(2, 4 + 26 * (k % 2)),
                         textcoords="offset points", fontsize="small", ha="left",
                         va="bottom")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=3,
               fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or "setpoint vs position (0 = open, 1 = closed)")
    return _save(fig, out_png)


def _capsule(p: np.ndarray, q: np.ndarray, half_width: float, n: int = 10) -> np.ndarray:
    """Outline of a segment p-q with round ends: one phalanx seen from the palm."""
    d = q - p
    length = float(np.hypot(*d))
    along = d / length if length > 1e-9 else np.array([0.0, 1.0])
    base = math.atan2(along[1], along[0])
    arc_q = [base - math.pi / 2 + math.pi * k / n for k in range(n + 1)]
    arc_p = [base + math.pi / 2 + math.pi * k / n for k in range(n + 1)]
    pts = [q + half_width * np.array([math.cos(a), math.sin(a)]) for a in arc_q]
    pts += [p + half_width * np.array([math.cos(a), math.sin(a)]) for a in arc_p]
    return np.array(pts)


def _digit_segments(finger: str, position: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Phalanges of one digit in the palm view: (start, end, half-width), proximal first."""
    p = min(1.0, max(0.0, float(position)))
    chain = finger_chain(finger, p)
    if finger == "thumb":
        angle = math.radians(_THUMB_OPEN_DEG + (_THUMB_CLOSED_DEG - _THUMB_OPEN_DEG) * p)
        origin, half = np.array(_THUMB_BASE), 0.47
        direction = np.array([-math.sin(angle), math.cos(angle)])
        # the metacarpal (thenar) rides along, then the two phalanges flex
        mcp = origin + direction * 1.05
        segments = [(origin, mcp, half + 0.08)]
        start = mcp
        chain = chain * _THUMB_SCALE
    else:
        (bx, by), deg, half = _FINGER_BASES[finger]
        angle = math.radians(deg)
        direction = np.array([-math.sin(angle), math.cos(angle)])
        start = np.array([bx, by])
        segments = []
    xs = chain[:, 0]
    for k in range(len(xs) - 1):
        a, b = start + direction * xs[k], start + direction * xs[k + 1]
        segments.append((a, b, half * (0.96 - 0.06 * k)))
    return segments


def _draw_hand_on(ax, positions: Sequence[float], target: Sequence[float] | None) -> None:
    """The palm-view hand at ``positions`` on ``ax``, ``target`` as a dashed ghost."""
    from matplotlib.patches import Polygon

    ax.add_patch(Polygon(_PALM, closed=True, facecolor=_SKIN, edgecolor=_OUTLINE,
                         linewidth=1.2, zorder=2, joinstyle="round"))
    ax.plot([-1.2, 1.3], [-3.1, -3.15], color=_SKIN_DARK, linewidth=1.0, zorder=2.5)
    for i, name in enumerate(FINGER_NAMES):
        p = float(positions[i])
        for k, (a, b, half) in enumerate(_digit_segments(name, p)):
            # a phalanx folded back over the palm points towards the viewer: draw it later
            folded = float(np.dot(b - a, _pointing(name, p))) < 0
            colour = _SKIN_DARK if folded else _SKIN
            ax.add_patch(Polygon(_capsule(a, b, half), closed=True, facecolor=colour,
                                 edgecolor=_OUTLINE, linewidth=1.0,
                                 zorder=3 + k + (3 if folded else 0)))
        if target is not None:
            for a, b, half in _digit_segments(name, float(target[i])):
                ax.add_patch(Polygon(_capsule(a, b, half), closed=True, facecolor="none",
                                     edgecolor=_SETPOINT_COLOUR, linewidth=1.6,
                                     linestyle=(0, (3, 2)), zorder=20))
    ax.set_xlim(-3.3, 4.3)
    ax.set_ylim(-4.3, 4.3)
    ax.set_aspect("equal")
    ax.axis("off")


def _pointing(finger: str, position: float) -> np.ndarray:
    if finger == "thumb":
        angle = math.radians(_THUMB_OPEN_DEG + (_THUMB_CLOSED_DEG - _THUMB_OPEN_DEG) * position)
    else:
        angle = math.radians(_FINGER_BASES[finger][1])
    return np.array([-math.sin(angle), math.cos(angle)])


def _pose_caption(positions: Sequence[float], target: Sequence[float] | None) -> str:
    got = " ".join(f"{v:.2f}" for v in positions)
    line = f"reached  {got}"
    if target is not None:
        line += "\ntarget   " + " ".join(f"{v:.2f}" for v in target)
    return line + "\n(thumb..pinky, 0 open, 1 closed)"


def draw_hand(
    positions: Sequence[float],
    out_png: str | Path,
    setpoints: Sequence[float] | None = None,
    title: str | None = None,
) -> Path:
    """The hand at ``positions`` (palm view), ``setpoints`` ghosted as a dashed outline."""
    if len(positions) != len(FINGER_NAMES) or (
        setpoints is not None and len(setpoints) != len(FINGER_NAMES)
    ):
        raise HandSimError("the hand drawing needs 5 positions (and 5 setpoints) thumb..pinky")
    fig = Figure(figsize=(4.2, 5.4), dpi=100, layout="constrained")
    ax = fig.subplots()
    _draw_hand_on(ax, positions, setpoints)
    ax.set_title(title or "hand (solid: reached, dashed orange: target)", fontsize="medium")
    ax.text(0.5, 0.0, _pose_caption(positions, setpoints), transform=ax.transAxes,
            ha="center", va="top", fontsize="x-small", family="monospace")
    return _save(fig, out_png)


def contact_sheet(poses: Sequence[HandPose], out_png: str | Path, title: str,
                  columns: int = 5) -> Path:
    """All the hands of a run side by side, one panel per pose, in one PNG."""
    if not poses:
        raise HandSimError("a contact sheet needs at least one pose")
    for pose in poses:
        if len(pose.positions) != len(FINGER_NAMES) or (
                pose.target is not None and len(pose.target) != len(FINGER_NAMES)):
            raise HandSimError("each pose needs 5 positions (and 5 targets) thumb..pinky")
    cols = min(columns, len(poses))
    rows = math.ceil(len(poses) / cols)
    fig = Figure(figsize=(3.1 * cols, 4.3 * rows), dpi=100, layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, pose in zip(axes, poses, strict=False):
        _draw_hand_on(ax, pose.positions, pose.target)
        ax.set_title(pose.title, fontsize="small")
        ax.text(0.5, 0.02, _pose_caption(pose.positions, pose.target), transform=ax.transAxes,
                ha="center", va="top", fontsize="x-small", family="monospace")
    for ax in axes[len(poses):]:
        ax.axis("off")
    fig.suptitle(title)
    return _save(fig, out_png)


def draw_hand_at(run: RunRecord, time_s: float, out_png: str | Path) -> Path:
    """``draw_hand`` for the pose recorded at ``time_s`` (clamped to the recorded span)."""
    shown_s = min(max(time_s, float(run.time_s[0])), float(run.time_s[-1]))
    setpoints, positions = run.pose_at(shown_s)
    return draw_hand(positions, out_png, setpoints, title=f"hand at t = {shown_s:.2f} s")
