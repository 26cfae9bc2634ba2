"""Round 2k's candidates and rule, without the corpora."""

import placements_two_grids as round2k


def _counts(right, sc, tts):
    return {"moving_right": right, "moving": 100, "sc_fired": sc, "sc": 1000,
            "tts_fired": tts, "tts": 1000}


def test_the_reference_is_the_default_model_and_leads_the_tie_order():
    names = round2k.candidates()
    assert names[0] == "shipped|1.5" and len(names) == len(set(names)) == 3 * 6
    assert list(round2k.RECIPES) == ["shipped", "synth1", "real6_synth1"]
    assert round2k.RECIPES["real6_synth1"] == {"real_variants": 6, "synth_variants": 1}


def test_a_recipe_that_fires_more_than_the_bar_is_not_chosen():
    pooled = {n: _counts(80, 10, 10) for n in round2k.candidates()}
    pooled["shipped|1.5"] = _counts(88, 10, 10)
    pooled["real6_synth1|2.0"] = _counts(95, 14, 10)  # 0.4 points more on Speech Commands
    pooled["synth1|1.0"] = _counts(90, 12, 13)  # within 0.3 points on both
    assert round2k.choose(pooled) == "synth1|1.0"
    pooled["synth1|1.0"] = _counts(88.4, 12, 13)  # within the 0.5-point tie: the reference
    assert round2k.choose(pooled) == "shipped|1.5"
