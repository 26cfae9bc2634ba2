"""Round 2d's decision-time offset and its rule, without data."""

import numpy as np
import relaxed_offset

TABLE = np.array([[1, 1, 1, 1, 1], [1, 0, 0, 0, 0], [0, 0, 0, 0, 0]], np.float32)


def test_no_offset_is_the_heads_own_trajectory_and_an_offset_moves_mass_off_relaxed():
    logits = np.array([[0.5, -1.0, 1.0], [3.0, 0.0, -2.0]])
    posterior = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(relaxed_offset.trajectories(logits, TABLE, 0.0),
                               posterior @ TABLE, rtol=1e-6)
    lowered = relaxed_offset.trajectories(logits, TABLE, 2.0)
    assert np.all(lowered.sum(axis=1) > relaxed_offset.trajectories(logits, TABLE, 0.0)
                  .sum(axis=1))
    assert lowered.min() >= 0.0 and lowered.max() <= 1.0


def pooled(right: float, sc_fired: int, tts_fired: int) -> dict:
    """Counts: ``right`` per cent of 1,000 moving commands, FA per mille of 1,000."""
    return {"moving_right": round(10 * right), "moving": 1000, "sc_fired": sc_fired,
            "sc": 1000, "tts_fired": tts_fired, "tts": 1000}


def test_the_rule_takes_the_best_offset_within_the_false_activation_rise():
    base = pooled(85, 5, 20)
    grid = {"0.0": base, "0.5": pooled(86, 5, 21), "1.0": pooled(88, 6, 21),
            "1.5": pooled(90, 7, 22), "2.0": pooled(92, 7, 30), "3.0": pooled(94, 15, 40)}
    assert relaxed_offset.choose(grid) == "1.5"  # 2.0 raises the TTS rate by 1 point
    # within 0.5 points of the best: the smaller offset
    assert relaxed_offset.choose({**grid, "1.0": pooled(89.6, 6, 21)}) == "1.0"
    # every offset over the bar: no offset
    worse = {b: pooled(95, 5, 40) for b in grid}
    assert relaxed_offset.choose({**worse, "0.0": base}) == "0.0"
