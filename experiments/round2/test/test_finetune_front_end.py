"""Round 2l's rows and schedule, without the corpora."""

import finetune_front_end as round2l


def test_the_reference_leads_and_every_row_is_named_once_per_offset():
    names = round2l.names()
    assert names[0] == round2l.REFERENCE == "shipped|1.5"
    assert round2l.CANDIDATE in names
    assert len(names) == len(set(names)) == 4 * len(round2l.OFFSETS)


def test_the_learning_rate_decays_from_the_recipe_s_rate_to_zero():
    total = 100
    rates = [round2l.cosine_rate(step, total) for step in range(total + 1)]
    assert rates[0] == round2l.LEARNING_RATE
    assert abs(rates[-1]) < 1e-12
    assert all(a >= b for a, b in zip(rates[:-1], rates[1:], strict=True))
