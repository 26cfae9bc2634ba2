"""Score normalisation against the impostor cohort: the arithmetic and the shipped files."""

from __future__ import annotations

import math

import numpy as np
import pytest
from traj_cnn.errors import TrajCnnError
from traj_cnn.speaker.speaker_cohort import (
    Cohort,
    ScoreNormaliser,
    as_norm,
    cohort_speakers,
    default_cohort_path,
    top_k_stats,
)

DIM = 256


def _basis(i: int) -> np.ndarray:
    vector = np.zeros(DIM)
    vector[i] = 1.0
    return vector


def _known_cohort() -> tuple[Cohort, np.ndarray, np.ndarray]:
    """A cohort whose scores against the profile e0 are .1 .2 .3 .4 and against the test
    embedding t = .6 e0 + .8 e1 are .38 .36 .34 .32 (rows a e0 + b e1 + c e_(2+i))."""
    a, b = [0.1, 0.2, 0.3, 0.4], [0.4, 0.3, 0.2, 0.1]
    rows = [a_i * _basis(0) + b_i * _basis(1) + math.sqrt(1 - a_i**2 - b_i**2) * _basis(2 + i)
            for i, (a_i, b_i) in enumerate(zip(a, b, strict=True))]
    cohort = Cohort(np.array(rows), "partials", "test", "float32", 4)
    return cohort, _basis(0), 0.6 * _basis(0) + 0.8 * _basis(1)


def test_known_cohort_gives_the_known_normalised_score():
    cohort, profile, test = _known_cohort()
    normaliser = ScoreNormaliser(cohort, top_k=4)  # every cohort row: plain s-norm
    stats = normaliser.stats(profile)
    assert (stats.mean, stats.std) == pytest.approx((0.25, math.sqrt(0.0125)))
    # raw 0.6; profile side mean .25 std sqrt(.0125); test side mean .35 std sqrt(.0005)
    expected = 0.5 * ((0.6 - 0.25) / math.sqrt(0.0125) + (0.6 - 0.35) / math.sqrt(0.0005))
    assert normaliser.normalise(0.6, stats, test) == pytest.approx(expected, rel=1e-6)
    assert expected == pytest.approx(7.1554, abs=1e-4)


def test_adaptive_top_k_uses_only_the_closest_cohort_voices():
    cohort, profile, test = _known_cohort()
    normaliser = ScoreNormaliser(cohort, top_k=2)
    # top 2: profile side .3 .4 (mean .35 std .05), test side .38 .36 (mean .37 std .01)
    assert normaliser.normalise(0.6, normaliser.stats(profile), test) == pytest.approx(
        0.5 * (0.25 / 0.05 + 0.23 / 0.01), rel=1e-6)


def test_a_trial_scoring_like_the_closest_impostors_normalises_to_zero():
    mean, std = top_k_stats(np.array([[0.1, 0.5, 0.7, 0.3]]), 2)
    assert as_norm(0.6, mean, std, mean, std) == pytest.approx(0.0)
    assert as_norm(0.7, mean, std, mean, std) == pytest.approx(1.0)


def test_identical_cohort_scores_do_not_divide_by_zero():
    _, std = top_k_stats(np.full(10, 0.5), 5)
    assert std > 0 and np.isfinite(as_norm(0.9, 0.5, std, 0.5, std))


def test_top_k_below_two_is_refused():
    cohort, _, _ = _known_cohort()
    with pytest.raises(TrajCnnError, match="top_k"):
        ScoreNormaliser(cohort, top_k=1)


def test_cohort_round_trips_through_its_file(tmp_path):
    cohort, _, _ = _known_cohort()
    path = tmp_path / "cohort.npz"
    cohort.save(path, ["s2", "s1"])
    again = Cohort.load(path)
    np.testing.assert_allclose(again.embeddings, cohort.embeddings, atol=1e-3)  # float16
    assert (again.window_scheme, again.encoder_version, again.n_speakers) == (
        "partials", "test", 4)
    assert cohort_speakers(path) == ["s1", "s2"]


@pytest.mark.parametrize("content", [b"not a zip", b""])
def test_corrupt_cohort_file_names_the_fix(tmp_path, content):
    path = tmp_path / "cohort.npz"
    path.write_bytes(content)
    with pytest.raises(TrajCnnError, match="corrupt.*speaker_cohort.py"):
        Cohort.load(path)
    with pytest.raises(TrajCnnError, match="missing or corrupt"):
        Cohort.load(tmp_path / "absent.npz")


@pytest.mark.parametrize("scheme", ["partials", "utterance"])
def test_shipped_cohort_is_small_and_from_this_encoder(scheme):
    from traj_cnn.speaker.speaker_gate import SpeakerEncoder

    path = default_cohort_path(scheme)
    cohort = Cohort.load(path)
    assert path.stat().st_size < 300_000
    assert cohort.window_scheme == scheme and len(cohort.embeddings) >= 200
    assert cohort.encoder_version == SpeakerEncoder(scheme, "float32").version
    np.testing.assert_allclose(np.linalg.norm(cohort.embeddings, axis=1), 1.0, atol=1e-5)
    assert len(cohort_speakers(path)) == cohort.n_speakers >= 50


@pytest.mark.parametrize("scheme", ["partials", "utterance"])
def test_shipped_cohort_holds_each_clip_clean_and_through_a_room(scheme):
    """bench/speaker_cohort.py: the clean cohort clips, then each once more through a
    simulated room, in the same order; a clip and its room copy are far closer than two
    clips of the cohort in general."""
    cohort = Cohort.load(default_cohort_path(scheme))
    half = len(cohort.embeddings) // 2
    assert len(cohort.embeddings) == 2 * half and "simulated rooms" in cohort.source
    clean, room = cohort.embeddings[:half], cohort.embeddings[half:]
    same_clip = np.einsum("ij,ij->i", clean, room)
    other_clip = np.einsum("ij,ij->i", clean, np.roll(room, 1, axis=0))
    assert float(np.median(same_clip)) > float(np.median(other_clip)) + 0.1
    assert float(np.median(same_clip)) < 0.999  # the room changed them
