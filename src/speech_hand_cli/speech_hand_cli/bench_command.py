"""Run one of the repository's benchmarks: `speech-hand bench NAME [ARGS...]`.

The benchmarks live in the repository's ``bench/`` folder (they need its data layout
and write ``bench/results/``), not in an installed package, so this finds the checkout
through ``SPEECH_HAND_ROOT`` (set by ``env.sh``) and runs ``bench/NAME.py`` with this
Python. ``speech-hand bench --list`` names them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path


def bench_dir() -> Path | None:
    """The checkout's bench/ folder, if this shell has one."""
    root = os.environ.get("SPEECH_HAND_ROOT")
    if root and (Path(root) / "bench").is_dir():
        return Path(root) / "bench"
    return None


def available(folder: Path) -> list[str]:
    """Benchmark names: the runnable scripts of bench/ (helpers excluded)."""
    return sorted(p.stem for p in folder.glob("*.py")
                  if "__main__" in p.read_text(errors="replace"))


def describe(script: Path) -> str:
    """The first line of a benchmark's module docstring (what ``--list`` prints)."""
    import ast

    try:
        doc = ast.get_docstring(ast.parse(script.read_text(errors="replace"))) or ""
    except SyntaxError:
        doc = ""
    return doc.strip().splitlines()[0] if doc.strip() else "(no description)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare `bench`'s arguments."""
    parser.add_argument("name", nargs="?", help="benchmark, e.g. latency or soak")
    parser.add_argument("--list", action="store_true", help="list the benchmarks")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="passed to the benchmark")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark as a child process and return its status."""
    folder = bench_dir()
    if folder is None:
        print("speech-hand bench: no bench/ folder; run it from a checkout after "
              "'source env.sh'", file=sys.stderr)
        return 2
    names = available(folder)
    if args.list or not args.name:
        width = max((len(n) for n in names), default=0)
        for name in names:
            print(f"{name:<{width}}  {describe(folder / f'{name}.py')}")
        return 0 if args.list else 2
    if args.name not in names:
        print(f"speech-hand bench: no benchmark {args.name!r}; available: {', '.join(names)}",
              file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, str(folder / f"{args.name}.py"), *args.args],
                           cwd=folder.parent)
