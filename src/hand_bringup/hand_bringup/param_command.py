"""A node's parameters over the standard services: `speech-hand param VERB`, like `ros2 param`.

  speech-hand param list /hand_sim
  speech-hand param get /hand_driver rate_hz
  speech-hand param set /traj_cnn max_distance 0.35
  speech-hand param describe /hand_sim rate_hz
  speech-hand param dump /hand_driver > hand_driver.yaml

Each verb calls the node's ``~/list_parameters``, ``~/get_parameters``,
``~/set_parameters`` or ``~/describe_parameters`` service through rclpy's
AsyncParameterClient, so it works with any ROS 2 node, not only this project's.
"""

from __future__ import annotations

import argparse
from typing import Any

from hand_bringup.graph_cli import GraphCliError, cli_node, fail, settle, visible_nodes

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


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for the node's parameter services")


def _full(name: str) -> str:
    return name if name.startswith("/") else "/" + name


class _Client:
    """AsyncParameterClient with blocking calls that give up after ``timeout`` seconds."""

    def __init__(self, node: Any, remote: str, timeout: float) -> None:
        from rclpy.parameter_client import AsyncParameterClient

        self.node, self.remote, self.timeout = node, _full(remote), timeout
        self.client = AsyncParameterClient(node, self.remote)
        if not self.client.wait_for_services(timeout_sec=timeout):
            running = ", ".join(visible_nodes(node)) or "none"
            raise GraphCliError(
                f"node {self.remote!r} offers no parameter services after {timeout} s "
                f"(running: {running})")

    def call(self, future: Any) -> Any:
        import rclpy

        rclpy.spin_until_future_complete(self.node, future, timeout_sec=self.timeout)
        if not future.done() or future.result() is None:
            raise GraphCliError(f"{self.remote} did not answer in {self.timeout} s")
        return future.result()

    def names(self, prefixes: list[str] | None = None) -> list[str]:
        return sorted(self.call(self.client.list_parameters(prefixes or None)).result.names)

    def values(self, names: list[str]) -> list[Any]:
        return list(self.call(self.client.get_parameters(names)).values)

    def describe(self, names: list[str]) -> list[Any]:
        return list(self.call(self.client.describe_parameters(names)).descriptors)


def _python(value: Any) -> Any:
    from rclpy.parameter import parameter_value_to_python

    out = parameter_value_to_python(value)
    return list(out) if not isinstance(out, (str, bytes, bool, int, float)) else out


def run_list(args: argparse.Namespace, node: Any) -> None:
    """`param list`: one node, or every visible node under its name."""
    targets = [_full(args.node_name)] if args.node_name else settle(
        node, lambda: visible_nodes(node), 3.0)
    for target in targets:
        client = _Client(node, target, args.timeout)
        names = client.names(args.param_prefixes)
        if not args.node_name:
            print(f"{target}:")
        types = ([d.type for d in client.describe(names)] if args.param_type and names
                 else [None] * len(names))
        for name, kind in zip(names, types, strict=True):
            print(f"  {name}" + (f" (type: {TYPE_NAMES.get(kind, kind)})" if kind else ""))


def run_get(args: argparse.Namespace, node: Any) -> None:
    """`param get`."""
    client = _Client(node, args.node_name, args.timeout)
    value = client.values([args.parameter_name])[0]
    if value.type == 0:
        raise GraphCliError(f"parameter {args.parameter_name!r} of {client.remote} is not set")
    shown = _python(value)
    print(shown if args.hide_type else f"{_GET_LABELS[value.type]}: {shown}")


def run_set(args: argparse.Namespace, node: Any) -> int:
    """`param set`; status 1 with the node's reason when it refuses the value."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rclpy.parameter import get_parameter_value

    client = _Client(node, args.node_name, args.timeout)
    msg = ParameterMsg(name=args.parameter_name, value=get_parameter_value(args.value))
    result = client.call(client.client.set_parameters([msg])).results[0]
    if result.successful:
        print("Set parameter successful")
        return 0
    print(f"Setting parameter failed: {result.reason}")
    return 1


def run_describe(args: argparse.Namespace, node: Any) -> None:
    """`param describe`: type, description, read-only and ranges."""
    client = _Client(node, args.node_name, args.timeout)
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

    client = _Client(node, args.node_name, args.timeout)
    names = client.names()
    tree: dict[str, Any] = {}
    for name, value in zip(names, client.values(names), strict=True):
        if value.type == 0:
            continue
        *parents, leaf = name.split(".")
        branch = tree
        for part in parents:
            branch = branch.setdefault(part, {})
        branch[leaf] = _python(value)
    print(yaml.safe_dump({client.remote: {"ros__parameters": tree}}, sort_keys=True,
                         default_flow_style=None), end="")


def run(args: argparse.Namespace) -> int:
    """Dispatch to the verb; a user mistake is one line on stderr and status 1."""
    try:
        with cli_node("param") as node:
            handler = {"list": run_list, "get": run_get, "set": run_set,
                       "describe": run_describe, "dump": run_dump}[args.verb]
            return int(handler(args, node) or 0)
    except GraphCliError as err:
        return fail(f"param {args.verb}", err)
    except KeyboardInterrupt:
        return 0
