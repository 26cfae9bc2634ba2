"""The graph's nodes: `speech-hand node list|info`, shaped like `ros2 node`.

  speech-hand node list
  speech-hand node info /hand_sim
"""

from __future__ import annotations

import argparse

from speech_hand_cli.graph_cli import (
    GraphCliError,
    cli_node,
    fail,
    non_negative_float,
    settle,
    split_node_name,
    visible_nodes,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `node`'s verbs."""
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    p = verbs.add_parser("list", help="the running nodes")
    p.add_argument("-a", "--all", action="store_true", help="include hidden nodes")
    p.add_argument("-c", "--count-nodes", action="store_true", help="print only the count")
    p.add_argument("--spin-time", type=non_negative_float, default=3.0,
                   help="longest discovery wait (s)")
    p = verbs.add_parser("info", help="a node's publishers, subscribers and services")
    p.add_argument("node_name", help="e.g. /hand_sim")
    p.add_argument("--include-hidden", action="store_true",
                   help="include hidden topics and services")
    p.add_argument("--spin-time", type=non_negative_float, default=3.0,
                   help="longest discovery wait (s)")


def _endpoints(node, name: str, ns: str, hidden: bool) -> dict[str, list[tuple[str, str]]]:
    from rclpy._rclpy_pybind11 import NodeNameNonExistentError

    def rows(pairs) -> list[tuple[str, str]]:
        return sorted((n, ", ".join(t)) for n, t in pairs
                      if hidden or not any(p.startswith("_") for p in n.split("/")))

    try:
        return {
            "Subscribers": rows(node.get_subscriber_names_and_types_by_node(name, ns)),
            "Publishers": rows(node.get_publisher_names_and_types_by_node(name, ns)),
            "Service Servers": rows(node.get_service_names_and_types_by_node(name, ns)),
            "Service Clients": rows(node.get_client_names_and_types_by_node(name, ns)),
        }
    except NodeNameNonExistentError:  # not (yet) discovered by this process
        return {}


def run(args: argparse.Namespace) -> int:
    """`node list` / `node info`."""
    try:
        with cli_node("node") as node:
            if args.verb == "list":
                names = settle(node, lambda: visible_nodes(node, args.all), args.spin_time)
                if args.count_nodes:
                    print(len(names))
                for name in [] if args.count_nodes else names:  # no nodes: no output at all
                    print(name)
                return 0
            name, ns = split_node_name(args.node_name)
            full = (ns.rstrip("/") + "/" + name)
            info = settle(node, lambda: _endpoints(node, name, ns, args.include_hidden),
                          args.spin_time, ready=bool)
            if full not in visible_nodes(node, include_hidden=True) or not info:
                known = ", ".join(visible_nodes(node)) or "none"
                raise GraphCliError(f"unable to find node {full!r}; running: {known}")
        print(full)
        for section, rows in info.items():
            print(f"  {section}:")
            for topic, types in rows:
                print(f"    {topic}: {types}")
        return 0
    except GraphCliError as err:
        return fail(f"node {args.verb}", err)
    except KeyboardInterrupt:
        return 0
