"""The one exception type hand_driver raises for errors a user (or the hardware) can cause."""

from __future__ import annotations

from typing import Any


class HandDriverError(Exception):
    """Bad parameters, board file or command, or a persistent I2C failure; names the fix."""


def read_yaml_mapping(path: str, what: str) -> dict[str, Any]:
    """The mapping a YAML file holds; HandDriverError naming ``what`` file it is otherwise."""
    import yaml

    try:
        with open(path, encoding="utf-8") as stream:
            document = yaml.safe_load(stream)
    except OSError as exc:
        raise HandDriverError(f"cannot read {what} file {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise HandDriverError(f"{what} file {path} is not valid YAML: {exc}") from None
    if not isinstance(document, dict):
        raise HandDriverError(f"{what} file {path} must hold a mapping")
    return document
