"""`speech-hand`: the project's one command line.

Each subcommand lives in the package it belongs to, as a module with ``add_arguments``
and ``run``; this dispatcher imports only the chosen one, so ``speech-hand echo`` does
not pay for importing torch and ``speech-hand --help`` answers at once.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, one-line summary). Summaries are here, not read from the modules,
# so the top-level help imports nothing heavy.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": ("speech_hand_cli.run_command", "run an installed node, like `ros2 run`"),
    "echo": ("speech_hand_cli.echo_command", "print messages as YAML, like `ros2 topic echo`"),
    "demo": ("hand_bringup.demo_command", "speak commands to the simulated hand (make demo)"),
    "synth": ("traj_cnn.cli.synth_command", "synthesize a speech corpus offline (TTS engines)"),
    "train": ("traj_cnn.cli.train_command", "train the speech-to-trajectory CNN"),
    "eval": ("traj_cnn.cli.eval_command", "evaluate a model on a Speech Commands-layout folder"),
    "record": ("audio_capture.record_command", "record your own training words"),
    "personalize": ("traj_cnn.cli.personalize_command",
                    "add a word from takes, or new trajectories"),
    "adapt": ("traj_cnn.cli.adapt_command", "fit the model's words to your voice from takes"),
    "enroll": ("traj_cnn.cli.enroll_command", "enroll your voice for the speaker gate"),
    "bench": ("speech_hand_cli.bench_command",
              "run a benchmark of bench/ (accuracy, latency, ...)"),
    "plot": ("hand_sim.plot_command", "plot a recorded run: setpoints vs positions, the hand"),
    "launch": ("hand_bringup.launch_command", "start the whole graph as separate processes"),
    "topic": ("speech_hand_cli.topic_command", "topic list|info|hz|echo|pub, like `ros2 topic`"),
    "node": ("speech_hand_cli.node_command", "node list|info, like `ros2 node`"),
    "param": ("speech_hand_cli.param_command",
              "param list|get|set|describe|dump|load|delete, like `ros2 param`"),
    "bag": ("speech_hand_cli.bag_command",
            "bag record|play|info|reindex (rosbag2, MCAP), like `ros2 bag`"),
    "view": ("speech_hand_cli.view_command", "live view in Foxglove: topics, URDF, TF (WebSocket)"),
}


def _top_level_parser() -> argparse.ArgumentParser:
    lines = [f"  {name:<10} {summary}" for name, (_, summary) in SUBCOMMANDS.items()]
    parser = argparse.ArgumentParser(
        prog="speech-hand",
        description="Voice-controlled prosthetic hand: ROS 2 graph tools, training and demos.",
        epilog="subcommands:\n" + "\n".join(lines) + "\n\n'speech-hand NAME --help' for each.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("subcommand", choices=sorted(SUBCOMMANDS), metavar="SUBCOMMAND")
    return parser


def build_subcommand_parser(name: str) -> tuple[argparse.ArgumentParser, object]:
    """Import subcommand ``name`` and return its parser and module."""
    module_name, summary = SUBCOMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(
        prog=f"speech-hand {name}",
        description=(module.__doc__ or summary).strip(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    module.add_arguments(parser)
    return parser, module


def _chosen_parser(parser: argparse.ArgumentParser,
                   args: argparse.Namespace) -> argparse.ArgumentParser:
    """The deepest (sub)parser ``args`` went through, e.g. `topic echo`'s for `topic echo`."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = action.choices.get(getattr(args, action.dest, None) or "")
            if chosen is not None:
                return _chosen_parser(chosen, args)
    return parser


def parse(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    """``parser.parse_args``, but an unknown option is reported with its verb's usage.

    argparse leaves unknown arguments to the top parser, whose usage does not show the
    options the verb does take.
    """
    args, extras = parser.parse_known_args(list(argv))
    if extras:
        _chosen_parser(parser, args).error(f"unrecognized arguments: {' '.join(extras)}")
    return args


def version() -> str:
    """speech_hand_cli's version (package.xml, as installed) and the ROS distribution."""
    import os

    try:
        from importlib.metadata import version as dist_version

        number = dist_version("speech_hand_cli")
    except Exception:  # not installed as a distribution: read package.xml
        import re
        from pathlib import Path

        xml = (Path(__file__).resolve().parents[1] / "package.xml")
        found = re.search(r"<version>([^<]+)</version>", xml.read_text()) if xml.is_file() \
            else None
        number = found.group(1) if found else "unknown"
    return f"speech-hand {number} (ROS 2 {os.environ.get('ROS_DISTRO', 'jazzy')})"


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``argv`` to a subcommand and return its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_level_parser()
    if argv[:1] == ["--version"]:
        print(version())
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        top.error(f"unknown subcommand {name!r}; choose from {', '.join(sorted(SUBCOMMANDS))}")
    parser, module = build_subcommand_parser(name)
    args = parse(parser, rest)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
