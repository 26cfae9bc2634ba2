"""Turn any rosidl-generated Python message into plain data and YAML (no rclpy needed).

`ros2 topic echo` does this through rosidl_runtime_py, which is not among the PyPI
wheels; the generated classes describe their own fields, so a few lines suffice.
"""

from __future__ import annotations

import importlib
from typing import Any

import yaml


def message_class(type_name: str) -> type:
    """Import ``pkg/msg/Type`` (or ``pkg/Type``) and return the message class."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"message type {type_name!r} is not of the form pkg/msg/Type")
    package, kind, name = parts
    try:
        module = importlib.import_module(f"{package}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise ValueError(
            f"message type {type_name!r} is not installed; is its package built and sourced?"
        ) from None


def to_plain(value: Any) -> Any:
    """Recursively convert a message (or field value) to dicts, lists and scalars."""
    if hasattr(value, "get_fields_and_field_types"):
        fields = value.get_fields_and_field_types()
        return {field: to_plain(getattr(value, field)) for field in fields}
    if hasattr(value, "tolist"):  # numpy arrays and array.array
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, bytes):
        return list(value)
    return value


def to_yaml(message: Any) -> str:
    """YAML text of ``message`` in field order, like `ros2 topic echo` prints it."""
    return yaml.safe_dump(to_plain(message), sort_keys=False, default_flow_style=None, width=100)


_FLOAT_TYPES = ("float", "double", "float32", "float64", "long double")


def _coerce(slot: Any, value: Any, where: str) -> Any:
    """``value`` (from YAML) as the Python type the generated setter for ``slot`` wants."""
    from rosidl_parser.definition import AbstractNestedType, BasicType, NamespacedType

    if isinstance(slot, NamespacedType):
        cls = message_class("/".join(slot.namespaced_name()))
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping for {cls.__name__}, got {value!r}")
        return from_plain(cls, value, where)
    if isinstance(slot, AbstractNestedType):
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return [_coerce(slot.value_type, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(slot, BasicType) and slot.typename in _FLOAT_TYPES:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(slot, BasicType) and slot.typename == "boolean":
        return bool(value)
    return value


def from_plain(cls: type, data: dict[str, Any] | None, where: str = "") -> Any:
    """A ``cls`` message with the fields ``data`` names (the rest left at their defaults).

    The inverse of :func:`to_plain`, what `ros2 topic pub` does with its YAML argument;
    a wrong field name or type is a ValueError naming the field and the valid ones.
    """
    msg = cls()
    fields = list(cls.get_fields_and_field_types())
    for key, value in (data or {}).items():
        path = f"{where}.{key}" if where else str(key)
        if key not in fields:
            raise ValueError(f"{cls.__name__} has no field {path!r}; fields: {', '.join(fields)}")
        slot = cls.SLOT_TYPES[fields.index(key)]
        try:
            setattr(msg, key, _coerce(slot, value, path))
        except (AssertionError, TypeError, OverflowError) as err:
            raise ValueError(f"field {path!r} cannot be {value!r}: {err}") from None
    return msg
