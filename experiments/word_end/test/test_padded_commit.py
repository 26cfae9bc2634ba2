"""Round 3's padded spans and rule reading, without the corpora."""

import numpy as np
import padded_commit
from traj_cnn.runtime.embedding_feature import place_clip
from traj_cnn.runtime.utterance_detector import DetectorConfig
from traj_cnn.runtime.vocabulary import load_vocabulary


def _word(gap_ms: float = 0.0) -> np.ndarray:
    """A 1 s clip: a 300 Hz "word" at 0.25 s, split by ``gap_ms`` of its floor."""
    rng = np.random.default_rng(0)
    t = np.arange(16000) / 16000.0
    wave = 20 * rng.standard_normal(16000)
    tone = 6000 * np.sin(2 * np.pi * 300 * t)
    gap = int(gap_ms * 16)
    wave[4000:7000] += tone[4000:7000]
    wave[7000 + gap:10000 + gap] += tone[7000 + gap:10000 + gap]
    return wave


def test_an_ended_word_is_judged_on_the_shipped_span_early():
    wave = _word()
    spans, valid, after = padded_commit.padded_spans(wave, 0)
    base, _ = place_clip(wave, 16, DetectorConfig(), grid_offset=640)
    assert valid.all()
    # the instant is the early hangover after the speech end (to a 10 ms frame)
    np.testing.assert_allclose(after, padded_commit.HANGOVERS_MS, atol=10.0)
    assert padded_commit.base_after(wave) > after.max()
    for per_grid in spans:
        padded = per_grid[padded_commit.GRIDS.index(640)]
        assert padded.size == base.size
        # the same audio until the early instant, then the fill: a span the size of
        # the 250 ms one, ending where the shipped detector would end it
        head = int((250.0 - 160.0) * 16)
        np.testing.assert_array_equal(padded[:-head - 1280], base[:-head - 1280])
        assert np.std(padded[-head:]) < 3 * np.std(wave[:3000])


def test_a_dip_longer_than_the_early_hangover_is_judged_on_the_first_part():
    wave = _word(gap_ms=120.0)
    spans, valid, after = padded_commit.padded_spans(wave, 0)
    k40, k160 = padded_commit.HANGOVERS_MS.index(40.0), padded_commit.HANGOVERS_MS.index(160.0)
    assert valid[k40] and valid[k160]
    # 40 ms commits inside the gap (far before the word's end), 160 ms after the word
    assert after[k40] < -100.0 and 100.0 < after[k160] < 200.0


def test_the_rule_commits_early_only_when_confident_and_decided():
    vocabulary = load_vocabulary()
    words = list(vocabulary.words)
    table = np.stack([*(vocabulary.trajectory(w) for w in words), np.zeros(5, np.float32)])
    two = words.index("two")

    def logits_for(word_index: int, margin: float) -> np.ndarray:
        row = np.zeros(len(words) + 1)
        row[word_index] = margin
        row[-1] = -5.0  # the relaxed class far below
        return np.stack([row[None], row[None]])  # two grids x one clip x classes

    # instants: the three early hangovers, then the 250 ms decision
    logits = np.stack([logits_for(two, 3.0), logits_for(two, 12.0), logits_for(two, 3.0),
                       logits_for(words.index("four"), 12.0)])
    valid = np.ones((1, 3), bool)
    after = np.array([[40.0, 80.0, 160.0, 250.0]])
    say = padded_commit.apply_rule
    # confident at 80 ms: committed there with its word
    assert say("pad80(p=0.95)", logits, valid, after, table, vocabulary)[0] == ["two"]
    assert say("pad80(p=0.95)", logits, valid, after, table, vocabulary)[2][0] == 80.0
    # not confident enough at 40 ms (top posterior about 0.7): the 250 ms decision
    words_40, _, when_40 = say("pad40(p=0.95)", logits, valid, after, table, vocabulary)
    assert words_40 == ["four"] and when_40[0] == 250.0
    assert say("pad40(p=0.00)", logits, valid, after, table, vocabulary)[0] == ["two"]
    # no early instant (no speech found by the short detector): never committed early
    assert say("pad80(p=0.00)", logits, np.zeros((1, 3), bool), after, table,
               vocabulary)[0] == ["four"]
    assert say("base", logits, valid, after, table, vocabulary)[0] == ["four"]
    assert len(padded_commit.RULES) == len(set(padded_commit.RULES)) == 12
