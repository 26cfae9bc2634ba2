"""levers.py's refusals, before any data is read."""

import levers
import pytest
from script_runner import run_main


@pytest.mark.parametrize("value", ["0", "-80", "5001", "nan"])
def test_a_hangover_outside_the_nodes_range_is_refused(value, monkeypatch, capsys):
    code = run_main(levers, ["levers.py", "--hangover-ms", value], monkeypatch)
    assert code == 2
    assert "--hangover-ms must be in [10, 5000] ms" in capsys.readouterr().err


def test_an_unknown_lever_is_refused(monkeypatch, capsys):
    assert run_main(levers, ["levers.py", "--levers", "bogus"], monkeypatch) == 2
    assert "unknown levers ['bogus']" in capsys.readouterr().err
