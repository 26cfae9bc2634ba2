"""Round 2's nested selection: its refusals and its rule, without data."""

import nested
import pytest
from script_runner import run_main


@pytest.mark.parametrize("candidates", ["bogus", "end,bogus", " , "])
def test_unknown_or_no_candidates_are_refused_before_any_data_is_read(
        candidates, monkeypatch, capsys):
    code = run_main(nested, ["nested.py", "--candidates", candidates], monkeypatch)
    assert code == 2
    assert "--candidates from central, end, " in capsys.readouterr().err


def test_every_recipe_is_a_lever_on_both_networks():
    assert nested.RECIPES["central"] == {}
    assert nested.RECIPES["end"] == {"word_crop": "end"}
    assert nested.RECIPES["end_dropout4"] == {"word_crop": "end", "dropout": 0.4}
    assert "end_ens3" not in nested.RECIPES  # an ensemble is not one training's options


def counts(right: float, sc_fired: int, tts_fired: int) -> dict:
    """Pooled inner counts: ``right`` per cent of the moving commands, FA per mille."""
    return {"moving_right": round(10 * right), "moving": 1000, "sc_fired": sc_fired, "sc": 1000,
            "tts_fired": tts_fired, "tts": 1000}


def test_the_rule_picks_the_most_accurate_passing_recipe_and_falls_back(monkeypatch):
    monkeypatch.setattr(nested, "CANDIDATES", {n: nested.RECIPES[n]
                                               for n in ("end", "end_dropout4")})
    monkeypatch.setattr(nested, "FALLBACK", "end")
    assert nested.choose({"end": counts(83, 5, 22), "end_dropout4": counts(85, 6, 24)}) \
        == "end_dropout4"
    # within the tie margin (0.5 points): the one listed first
    assert nested.choose({"end": counts(83, 5, 22), "end_dropout4": counts(83.4, 4, 20)}) \
        == "end"
    # more than 0.5 points above the shipped recipe's TTS rate: it does not pass
    assert nested.choose({"end": counts(83, 5, 22), "end_dropout4": counts(90, 5, 28)}) \
        == "end"
    # over the 1 % bar on Speech Commands' unknown words: it does not pass
    assert nested.choose({"end": counts(83, 5, 22), "end_dropout4": counts(90, 11, 22)}) \
        == "end"
    # the rule as written: an absolute 1.5 % TTS bar, which both fail here, so the fallback
    assert nested.choose({"end": counts(83, 5, 22), "end_dropout4": counts(90, 5, 22)},
                         corrected=False) == "end"
