"""The graph's shared parameter file: find it, override a few values, write a copy.

`speech-hand launch --source file --file x.wav` must still hand every node one standard
``ros__parameters`` file, so overrides are merged into a copy of the base file.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import yaml

GRAPH_NODES = ("audio_capture", "traj_cnn", "hand_driver", "hand_sim")


class ParamsError(Exception):
    """A parameter file or override that cannot be used; the message names the fix."""


def default_params_file() -> Path:
    """The installed ``share/hand_bringup/config/speech_hand.yaml``."""
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("hand_bringup")) / "config" / "speech_hand.yaml"


def load_params(path: Path) -> dict[str, Any]:
    """Read a ``node: {ros__parameters: {...}}`` file."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ParamsError(f"cannot read parameter file {path}: {err}") from None
    if not isinstance(data, dict) or not all(
        isinstance(v, dict) and "ros__parameters" in v for v in data.values()
    ):
        raise ParamsError(f"{path} is not in the form 'node_name: {{ros__parameters: ...}}'")
    return data


def parse_override(text: str) -> tuple[str, str, Any]:
    """``node.param:=value`` -> (node, param, YAML-typed value)."""
    if ":=" not in text or "." not in text.split(":=", 1)[0]:
        raise ParamsError(f"override {text!r} is not of the form node.param:=value")
    key, raw = text.split(":=", 1)
    node, param = key.split(".", 1)
    if raw == "":
        return node, param, ""
    try:
        return node, param, yaml.safe_load(raw)
    except yaml.YAMLError as err:
        where = f" ({err.problem})" if getattr(err, "problem", None) else ""
        raise ParamsError(f"override {text!r}: {raw!r} is not a YAML value{where}; quote a "
                          f"string, e.g. {node}.{param}:=\"'{raw}'\"") from None


def merged_params_file(base: Path, overrides: dict[str, dict[str, Any]]) -> Path:
    """Write base + overrides to a temporary file and return its path."""
    data = load_params(base)
    for node, values in overrides.items():
        data.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(values)
    handle = tempfile.NamedTemporaryFile(
        "w", prefix="speech_hand_params_", suffix=".yaml", delete=False)
    with handle:
        yaml.safe_dump(data, handle, sort_keys=False)
    return Path(handle.name)
