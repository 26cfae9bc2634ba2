"""Round 2f's candidates and rule, without the corpora."""

import variants

REF = variants.REFERENCE


def pooled(right: float, sc_fired: int, tts_fired: int) -> dict:
    """Counts: ``right`` per cent of 1,000 moving commands, FA per mille of 1,000."""
    return {"moving_right": round(10 * right), "moving": 1000, "sc_fired": sc_fired,
            "sc": 1000, "tts_fired": tts_fired, "tts": 1000}


def grid(**overrides: dict) -> dict:
    """Every candidate far below the reference, except ``overrides`` ("recipe__b")."""
    out = {n: pooled(50, 0, 0) for n in variants.candidates()}
    out[variants.REFERENCE] = pooled(85, 5, 20)
    for name, counts in overrides.items():
        out[name.replace("__", "|")] = counts
    return out


def test_every_recipe_is_a_candidate_at_every_offset_the_reference_first():
    names = variants.candidates()
    assert names[0] == variants.REFERENCE == "shipped|1.0"
    assert len(names) == len(set(names)) == len(variants.RECIPES) * len(variants.OFFSETS)


def test_the_rule_bounds_both_false_activation_rates_by_the_reference():
    # real6 at b=1.5 is best but raises the TTS rate by 0.4 points; real6 at b=1 passes
    chosen = variants.choose(grid(**{"real6__1.5": pooled(90, 5, 24),
                                     "real6__1.0": pooled(88, 8, 23)}))
    assert chosen == "real6|1.0"
    assert variants.choose(grid(**{"synth1__0.5": pooled(95, 8, 10)})) == "synth1|0.5"
    assert variants.choose(grid(**{"synth1__0.5": pooled(95, 9, 10)})) == REF


def test_a_tie_goes_to_the_reference_then_the_earlier_recipe_and_the_smaller_offset():
    assert variants.choose(grid(**{"real6__1.0": pooled(85.4, 5, 20)})) == REF
    tied = grid(**{"real6__0.5": pooled(88, 5, 20), "real6__1.0": pooled(88.4, 5, 20),
                   "synth1__0.0": pooled(88.3, 5, 20)})
    assert variants.choose(tied) == "real6|0.5"
