"""A node's parameters over the standard services: `speech-hand param VERB`, like `ros2 param`.

  speech-hand param list /hand_sim
  speech-hand param get /hand_driver rate_hz
  speech-hand param set /traj_cnn max_distance 0.35
  speech-hand param describe /hand_sim rate_hz
  speech-hand param dump /hand_driver > hand_driver.yaml
  speech-hand param load /hand_driver hand_driver.yaml
  speech-hand param delete /some_node some_parameter

Each verb calls the node's ``~/list_parameters``, ``~/get_parameters``,
``~/set_parameters`` or ``~/describe_parameters`` service through rclpy's
AsyncParameterClient, so it works with any ROS 2 node, not only this project's.
Values are typed as ros2cli types them (YAML; what is no parameter type stays a string).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from speech_hand_cli.graph_cli import (
    GraphCliError,
    cli_node,
    fail,
    non_negative_float,
    settle,
    visible_nodes,
    yaml_error_line,
)

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

TYPE_NAMES = {0: "not set", 1: "boolean", 2: "integer", 3: "double", 4: "string",
              5: "byte array", 6: "boolean array", 7: "integer array", 8: "double array",
              9: "string array"}
_GET_LABELS = {1: "Boolean value is", 2: "Integer value is", 3: "Double value is",
               4: "String value is", 5: "Byte values are", 6: "Boolean values are",
               7: "Integer values are", 8: "Double values are", 9: "String values are"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `param`'s verbs."""
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    p = verbs.add_parser("list", help="parameter names of one node (or of every node)")
    p.add_argument("node_name", nargs="?", help="e.g. /hand_sim (default: all nodes)")
    p.add_argument("--param-prefixes", nargs="+", default=[], help="only names with these")
    p.add_argument("--param-type", action="store_true", help="print each parameter's type")
    _common(p)
    p = verbs.add_parser("get", help="a parameter's value")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("--hide-type", action="store_true", help="print only the value")
    _common(p)
    p = verbs.add_parser("set", help="change a parameter (the node may refuse)")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("value", help="YAML value: 0.35, true, sim, [1, 2]")
    _common(p)
    p = verbs.add_parser("describe", help="a parameter's type, description and constraints")
    p.add_argument("node_name")
    p.add_argument("parameter_names", nargs="+")
    _common(p)
    p = verbs.add_parser("dump", help="all of a node's parameters as a --params-file YAML")
    p.add_argument("node_name")
    _common(p)
    p = verbs.add_parser("load", help="set the parameters a --params-file YAML gives the node")
    p.add_argument("node_name")
    p.add_argument("parameter_file", type=Path)
    p.add_argument("--no-use-wildcard", action="store_true",
                   help="ignore the file's '/**' section (used by default, as in ros2cli)")
    _common(p)
    p = verbs.add_parser("delete", help="undeclare a parameter (the node may refuse)")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    _common(p)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=non_negative_float, default=10.0,
                   help="seconds to wait for the node's parameter services")


def _full(name: str) -> str:
    return name if name.startswith("/") else "/" + name


class ParameterClient:
    """AsyncParameterClient with blocking calls that give up after ``timeout`` seconds.

    ``spin=False`` is for a thread other than the one spinning ``node`` (the live view's
    server threads): the call waits for the spinning thread to complete the future.
    """

    def __init__(self, node: Any, remote: str, timeout: float, spin: bool = True) -> None:
        from rclpy.parameter_client import AsyncParameterClient

        self.node, self.remote, self.timeout, self.spin = node, _full(remote), timeout, spin
        self.client = AsyncParameterClient(node, self.remote)
        if not self.client.wait_for_services(timeout_sec=timeout):
            running = ", ".join(visible_nodes(node)) or "none"
            raise GraphCliError(
                f"node {self.remote!r} offers no parameter services after {timeout} s "
                f"(running: {running})")

    def call(self, future: Any) -> Any:
        """The future's result, or GraphCliError after ``timeout`` seconds."""
        import rclpy

        deadline = time.monotonic() + self.timeout
        while not future.done() and time.monotonic() < deadline:  # short spins: Ctrl-C works
            if self.spin:
                rclpy.spin_once(self.node, timeout_sec=0.1)
            else:
                time.sleep(0.01)
        if not future.done() or future.result() is None:
            raise GraphCliError(f"{self.remote} did not answer in {self.timeout} s")
        return future.result()

    def names(self, prefixes: list[str] | None = None) -> list[str]:
        """The node's parameter names (those with one of ``prefixes``), sorted."""
        return sorted(self.call(self.client.list_parameters(prefixes or None)).result.names)

    def values(self, names: list[str]) -> list[Any]:
        """ParameterValues of ``names`` (type 0 for an undeclared one)."""
        return list(self.call(self.client.get_parameters(names)).values)

    def describe(self, names: list[str]) -> list[Any]:
        """ParameterDescriptors of ``names``."""
        return list(self.call(self.client.describe_parameters(names)).descriptors)


def _check_int64(value: int, text: str) -> int:
    if not INT64_MIN <= value <= INT64_MAX:
        raise GraphCliError(f"{text!r} is out of range: an integer parameter is 64-bit "
                            f"({INT64_MIN} .. {INT64_MAX}); quote it to send a string")
    return value


def parameter_value(parsed: Any, text: str) -> Any:
    """A ParameterValue of the YAML-parsed ``parsed``; ``text`` is what the user typed.

    ros2cli's rules: bool, int, float and lists of one of them (or of strings) keep their
    type; anything else (a mapping, a date, null, a mixed list) is sent as the string
    ``text``, for the node to accept (a string parameter) or refuse with its reason.
    Integers beyond 64 bits are a GraphCliError, not a silent overflow.
    """
    from rcl_interfaces.msg import ParameterType, ParameterValue

    value = ParameterValue()
    if isinstance(parsed, bool):
        value.type, value.bool_value = ParameterType.PARAMETER_BOOL, parsed
    elif isinstance(parsed, int):
        value.type = ParameterType.PARAMETER_INTEGER
        value.integer_value = _check_int64(parsed, text)
    elif isinstance(parsed, float):
        value.type, value.double_value = ParameterType.PARAMETER_DOUBLE, parsed
    elif isinstance(parsed, str):
        value.type, value.string_value = ParameterType.PARAMETER_STRING, parsed
    elif isinstance(parsed, list) and all(isinstance(v, bool) for v in parsed):
        value.type, value.bool_array_value = ParameterType.PARAMETER_BOOL_ARRAY, parsed
    elif isinstance(parsed, list) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in parsed):
        value.type = ParameterType.PARAMETER_INTEGER_ARRAY
        value.integer_array_value = [_check_int64(v, text) for v in parsed]
    elif isinstance(parsed, list) and all(isinstance(v, float) for v in parsed):
        value.type, value.double_array_value = ParameterType.PARAMETER_DOUBLE_ARRAY, parsed
    elif isinstance(parsed, list) and all(isinstance(v, str) for v in parsed):
        value.type, value.string_array_value = ParameterType.PARAMETER_STRING_ARRAY, parsed
    else:
        value.type, value.string_value = ParameterType.PARAMETER_STRING, text
    return value


def parameter_value_from_text(text: str) -> Any:
    """``param set``'s VALUE as ros2cli types it; text that is not YAML stays a string."""
    import yaml

    try:
        parsed = yaml.safe_load(text)
    except yaml.YAMLError:
        parsed = text
    return parameter_value(parsed, text)


def python_value(value: Any) -> Any:
    """A ParameterValue as a plain Python value (arrays as lists)."""
    from rclpy.parameter import parameter_value_to_python

    out = parameter_value_to_python(value)
    return list(out) if not isinstance(out, (str, bytes, bool, int, float)) else out


def run_list(args: argparse.Namespace, node: Any) -> None:
    """`param list`: one node, or every visible node under its name."""
    targets = [_full(args.node_name)] if args.node_name else settle(
        node, lambda: visible_nodes(node), 3.0)
    for target in targets:
        client = ParameterClient(node, target, args.timeout)
        names = client.names(args.param_prefixes)
        if not args.node_name:
            print(f"{target}:")
        types = ([d.type for d in client.describe(names)] if args.param_type and names
                 else [None] * len(names))
        for name, kind in zip(names, types, strict=True):
            print(f"  {name}" + (f" (type: {TYPE_NAMES.get(kind, kind)})" if kind else ""))


def run_get(args: argparse.Namespace, node: Any) -> None:
    """`param get`."""
    client = ParameterClient(node, args.node_name, args.timeout)
    values = client.values([args.parameter_name])  # empty for an undeclared name
    if not values or values[0].type == 0:
        raise GraphCliError(f"Parameter not set: {client.remote} has no parameter "
                            f"{args.parameter_name!r}; see `speech-hand param list`")
    value = values[0]
    shown = python_value(value)
    print(shown if args.hide_type else f"{_GET_LABELS[value.type]}: {shown}")


def run_set(args: argparse.Namespace, node: Any) -> int:
    """`param set`; status 1 with the node's reason when it refuses the value."""
    from rcl_interfaces.msg import Parameter as ParameterMsg

    value = parameter_value_from_text(args.value)  # a bad value fails before any waiting
    return _set_one(args, node, ParameterMsg(name=args.parameter_name, value=value),
                    "Set parameter successful", "Setting parameter failed")


def _set_one(args: argparse.Namespace, node: Any, msg: Any, done: str, failed: str) -> int:
    """Send one parameter to the node; print ros2cli's line; 1 with its reason if refused."""
    client = ParameterClient(node, args.node_name, args.timeout)
    result = client.call(client.client.set_parameters([msg])).results[0]
    if result.successful:
        print(done)
        return 0
    print(f"{failed}: {result.reason}")
    return 1


def _flatten(tree: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``{a: {b: 1}}`` -> ``[("a.b", 1)]``, as a --params-file nests dotted names."""
    out: list[tuple[str, Any]] = []
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out += _flatten(value, name + ".")
        else:
            out.append((name, value))
    return out


def parameters_from_file(path: Path, node_name: str, use_wildcard: bool) -> list[Any]:
    """The Parameter messages a --params-file gives ``node_name`` (ros2cli's `param load`).

    The node's section may be spelled with or without the leading slash; ``/**`` applies
    to every node and comes first, so the node's own section wins.
    """
    import yaml
    from rcl_interfaces.msg import Parameter as ParameterMsg

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise GraphCliError(f"cannot read parameter file {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise GraphCliError(f"{path} is not YAML: {yaml_error_line(err)}") from None
    if not isinstance(data, dict):
        raise GraphCliError(f"{path} is not in the form 'node_name: {{ros__parameters: ...}}'")
    keys = (["/**"] if use_wildcard and "/**" in data else []) + [
        k for k in (node_name, node_name.lstrip("/")) if k in data]
    if not keys:
        raise GraphCliError(f"{path} has no parameters for {node_name}, only for "
                            f"{', '.join(map(str, data)) or 'no node'}")
    merged: dict[str, Any] = {}
    for key in keys:
        section = data[key]
        if not isinstance(section, dict) or not isinstance(
                section.get("ros__parameters"), dict):
            raise GraphCliError(f"{path}: section {key!r} is not {{ros__parameters: {{...}}}} "
                                "(the form `speech-hand param dump` writes)")
        merged.update(section["ros__parameters"])
    return [ParameterMsg(name=name, value=parameter_value(value, str(value)))
            for name, value in _flatten(merged)]


def run_load(args: argparse.Namespace, node: Any) -> int:
    """`param load`: one line per parameter; status 1 when the node refused any."""
    client_name = args.node_name if args.node_name.startswith("/") else "/" + args.node_name
    params = parameters_from_file(args.parameter_file, client_name, not args.no_use_wildcard)
    if not params:
        raise GraphCliError(f"{args.parameter_file} gives {client_name} no parameters")
    client = ParameterClient(node, args.node_name, args.timeout)
    results = client.call(client.client.set_parameters(params)).results
    refused = 0
    for param, result in zip(params, results, strict=True):
        if result.successful:
            print(f"Set parameter {param.name} successful"
                  + (f": {result.reason}" if result.reason else ""))
        else:
            refused += 1
            print(f"Set parameter {param.name} failed"
                  + (f": {result.reason}" if result.reason else ""), file=sys.stderr)
    return 1 if refused else 0


def run_delete(args: argparse.Namespace, node: Any) -> int:
    """`param delete`: set the parameter to NOT_SET, which a node takes as undeclare."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue

    msg = ParameterMsg(name=args.parameter_name,
                       value=ParameterValue(type=ParameterType.PARAMETER_NOT_SET))
    return _set_one(args, node, msg, "Deleted parameter successfully",
                    "Deleting parameter failed")


def run_describe(args: argparse.Namespace, node: Any) -> None:
    """`param describe`: type, description, read-only and ranges."""
    client = ParameterClient(node, args.node_name, args.timeout)
    known = set(client.names())
    for name in args.parameter_names:
        if name not in known:
            raise GraphCliError(f"{client.remote} has no parameter {name!r}; "
                                "see `speech-hand param list`")
    for d in client.describe(list(args.parameter_names)):
        lines = [f"Parameter name: {d.name}", f"  Type: {TYPE_NAMES.get(d.type, d.type)}"]
        if d.description:
            lines.append(f"  Description: {d.description}")
        lines.append("  Constraints:")
        if d.read_only:
            lines.append("    Read only: true")
        if d.dynamic_typing:
            lines.append("    Dynamic typing: true")
        for r in list(d.floating_point_range) + list(d.integer_range):
            lines += [f"    Min value: {r.from_value}", f"    Max value: {r.to_value}",
                      f"    Step: {r.step}"]
        if d.additional_constraints:
            lines.append(f"    Additional constraints: {d.additional_constraints}")
        print("\n".join(lines))


def run_dump(args: argparse.Namespace, node: Any) -> None:
    """`param dump`: ``/node: {ros__parameters: {...}}`` with dotted names nested."""
    import yaml

    client = ParameterClient(node, args.node_name, args.timeout)
    names = client.names()
    tree: dict[str, Any] = {}
    for name, value in zip(names, client.values(names), strict=True):
        if value.type == 0:
            continue
        *parents, leaf = name.split(".")
        branch = tree
        for part in parents:
            branch = branch.setdefault(part, {})
        branch[leaf] = python_value(value)
    print(yaml.safe_dump({client.remote: {"ros__parameters": tree}}, sort_keys=True,
                         default_flow_style=None), end="")


def run(args: argparse.Namespace) -> int:
    """Dispatch to the verb; a user mistake is one line on stderr and status 1."""
    try:
        with cli_node("param") as node:
            handler = {"list": run_list, "get": run_get, "set": run_set,
                       "describe": run_describe, "dump": run_dump, "load": run_load,
                       "delete": run_delete}[args.verb]
            return int(handler(args, node) or 0)
    except GraphCliError as err:
        return fail(f"param {args.verb}", err)
    except KeyboardInterrupt:
        return 0
