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
    """Recursively convert a message (or field value) to dicts, lists and scalars.

    ``byte`` fields (Python ``bytes``) become text of one character per byte, as
    rosidl_runtime_py shows them (``level: "\\0"``), not a list.
    """
    if hasattr(value, "get_fields_and_field_types"):
        fields = value.get_fields_and_field_types()
        return {field: to_plain(getattr(value, field)) for field in fields}
    if hasattr(value, "tolist"):  # numpy arrays and array.array
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, bytes):
        return "".join(chr(c) for c in value)
    return value


def dump_yaml(data: Any, flow_style: bool = False) -> str:
    """``data`` as `ros2 topic echo` prints it: block style, no line wrapping, field order.

    rosidl_runtime_py's message_to_yaml is ``yaml.dump(..., default_flow_style=False,
    width=sys.maxsize, allow_unicode=True)``; ``flow_style`` is echo's --flow-style.
    """
    if not isinstance(data, (dict, list)):  # a --field scalar: its YAML text, no "..."
        text = yaml.safe_dump(data, allow_unicode=True, width=2**31 - 1)
        return text[:-len("...\n")].rstrip("\n") + "\n" if text.endswith("...\n") else text
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=flow_style,
                          width=2**31 - 1, allow_unicode=True)


def to_yaml(message: Any, flow_style: bool = False) -> str:
    """YAML text of ``message`` in field order, like `ros2 topic echo` prints it."""
    return dump_yaml(to_plain(message), flow_style)


_FLOAT32_MAX = 3.4028234663852886e38
# Ranges of the integer types by rosidl typename (the .msg "char" is uint8, "byte" octet).
_INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1), "uint8": (0, 2**8 - 1), "char": (0, 2**8 - 1),
    "octet": (0, 2**8 - 1), "int16": (-(2**15), 2**15 - 1), "short": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1), "unsigned short": (0, 2**16 - 1), "wchar": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1), "long": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1), "unsigned long": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1), "long long": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1), "unsigned long long": (0, 2**64 - 1),
}


def _basic(typename: str, value: Any, where: str) -> Any:
    """A checked scalar of rosidl type ``typename``: the type and range a publish needs.

    The generated setters check nothing unless ROS_PYTHON_CHECK_FIELDS is set, so a bad
    value otherwise fails at publish (TypeError) or wraps silently (300 as a uint8 is 44).
    """
    if typename in ("float", "double", "long double"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number ({typename}), got {value!r}")
        value = float(value)
        if typename == "float" and abs(value) > _FLOAT32_MAX and abs(value) != float("inf"):
            raise ValueError(f"{where}: {value!r} is out of range for a float32")
        return value
    if typename == "boolean":
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if typename in _INT_RANGES:
        low, high = _INT_RANGES[typename]
        if typename == "octet" and isinstance(value, bytes) and len(value) == 1:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer ({typename}), got {value!r}")
        if not low <= value <= high:
            raise ValueError(f"{where}: {value} is out of range for {typename} "
                             f"({low} .. {high})")
        return bytes([value]) if typename == "octet" else value
    return value


def _coerce(slot: Any, value: Any, where: str) -> Any:
    """``value`` (from YAML) as the Python type the generated setter for ``slot`` wants."""
    from rosidl_parser.definition import (
        AbstractGenericString,
        AbstractNestedType,
        AbstractSequence,
        Array,
        BasicType,
        NamespacedType,
    )

    if isinstance(slot, NamespacedType):
        cls = message_class("/".join(slot.namespaced_name()))
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping for {cls.__name__}, got {value!r}")
        return from_plain(cls, value, where)
    if isinstance(slot, AbstractNestedType):
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if isinstance(slot, Array) and len(value) != slot.size:
            raise ValueError(f"{where}: expected exactly {slot.size} elements, got {len(value)}")
        if (isinstance(slot, AbstractSequence) and slot.has_maximum_size()
                and len(value) > slot.maximum_size):
            raise ValueError(f"{where}: at most {slot.maximum_size} elements, got {len(value)}")
        return [_coerce(slot.value_type, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(slot, AbstractGenericString):
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r} (quote it: "
                             f"'{value}')")
        if slot.has_maximum_size() and len(value) > slot.maximum_size:
            raise ValueError(f"{where}: at most {slot.maximum_size} characters, "
                             f"got {len(value)}")
        return value
    if isinstance(slot, BasicType):
        return _basic(slot.typename, value, where)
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
        coerced = _coerce(slot, value, path)
        try:
            setattr(msg, key, coerced)
        except (AssertionError, TypeError, OverflowError) as err:
            raise ValueError(f"field {path!r} cannot be {value!r}: {err}") from None
    return msg
