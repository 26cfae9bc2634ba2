"""Runs a bench or experiment script's ``main()`` in the test's own process.

Why: a refusal test per argument row would pay ~3 s of interpreter and torch start-up as
a subprocess; the scripts' entry lines are the same ``sys.exit(main())`` either way.
"""

from __future__ import annotations

import pathlib
import sys
from types import ModuleType

import numpy as np
import pytest
import torch
from tone_corpus import write_clips


def run_main(module: ModuleType, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    """``module.main()`` with ``argv``: its exit status, argparse's own refusals included.
    Torch's thread count is put back: a script sets its own, the other tests keep theirs."""
    monkeypatch.setattr(sys, "argv", argv)
    threads = torch.get_num_threads()
    try:
        return module.main()
    except SystemExit as exit_:
        return int(exit_.code or 0)
    finally:
        torch.set_num_threads(threads)


def refusal(module: ModuleType, flags: list[str], tmp_path: pathlib.Path,
            monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``module`` on a data folder without the word (``{tmp}`` in a flag is
    ``tmp_path``); assert it exits 2 and writes nothing; return what it printed on stderr."""
    out = tmp_path / "result.json"
    write_clips(tmp_path, "dog", [np.zeros(16000)])
    flags = [flag.format(tmp=tmp_path) for flag in flags]
    data = [] if "--data" in flags else ["--data", str(tmp_path)]
    code = run_main(module, ["script.py", *flags, *data, "--out", str(out)], monkeypatch)
    assert code == 2 and not out.exists()
    return capsys.readouterr().err
