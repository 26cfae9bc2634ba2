"""The word gate: its weights, its fit and take recall, checkpoints that carry it, the
predictor that applies it, and `speech-hand personalize` choosing it from the takes.

The personalisation test runs the real word network (EfficientWord-Net's ONNX file, as
`make setup` installs it) on a tone corpus: tones are not words, but a gate must still
tell a new tone from the model's others with a handful of takes.
"""

import dataclasses

import numpy as np
import pytest
import torch
from tone_corpus import (
    NEW_HZ,
    run_command,
    tiny_tone_base,
    tone_clip,
    write_takes_of_yes,
)
from traj_cnn.cli import personalize_command
from traj_cnn.datasets.speech_commands import load_clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.runtime.word_gate import (
    GATE_FEATURE_DIM,
    WordGate,
    apply_word_gates,
    file_sha256,
    find_word_network,
    pooled_maps,
)
from traj_cnn.training.word_gate_fit import (
    CHOICE_TAKE_RECALL,
    NOISE_LEVELS,
    NOISE_WORD,
    GateNegatives,
    fit_word_gate,
    gate_path_for,
    noise_clips,
    speaker_groups,
    take_recall,
)

torch.set_num_threads(1)


def _gate(word="stop", dim=4, intercept=0.0, threshold=0.0, coef=None):
    return WordGate(word, [0, 1, 1, 1, 1], np.zeros(dim), np.ones(dim),
                    np.ones(dim) if coef is None else coef, intercept, threshold)


def test_a_gate_round_trips_through_plain_data_and_scores_linearly():
    gate = _gate(coef=np.array([1.0, -2.0, 0.0, 0.5]), intercept=0.25, threshold=1.0)
    again = WordGate.from_dict(gate.to_dict())
    rows = np.array([[1.0, 0.0, 3.0, 2.0], [0.0, 1.0, 0.0, 0.0]])
    assert np.allclose(again.scores(rows), [2.25, -1.75])
    assert again.word == "stop" and np.allclose(again.trajectory, [0, 1, 1, 1, 1])


@pytest.mark.parametrize("change, message", [
    ({"trajectory": [0, 1, 1, 1, 2]}, "trajectory"),
    ({"trajectory": [0, 1, 1]}, "trajectory"),
    ({"coef": [float("nan")] * 4}, "not finite"),
    ({"scale": [0.0] * 4}, "not positive"),
    ({"coef": [1.0] * 3}, "differ in length"),
    ({"threshold": float("inf")}, "threshold"),
    ({"word": ""}, "no word"),
])
def test_a_broken_gate_is_refused_with_its_reason(change, message):
    data = {**_gate().to_dict(), **change}
    with pytest.raises(TrajCnnError, match=message):
        WordGate.from_dict(data)
    with pytest.raises(TrajCnnError, match="incomplete"):
        WordGate.from_dict({"word": "stop"})


def test_rows_of_the_wrong_width_are_refused():
    with pytest.raises(TrajCnnError, match="reads"):
        _gate().scores(np.zeros((2, 5)))


def test_where_a_gate_fires_its_trajectory_wins_and_the_furthest_gate_of_two():
    outputs = np.full((3, 5), 0.3, np.float32)
    rows = np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0], [3.0, 0, 0, 0]])
    first = _gate("stop", threshold=0.5)                   # fires on rows 1 and 2
    second = dataclasses.replace(_gate("go", threshold=2.0),
                                 trajectory=np.array([1, 0, 0, 0, 0], np.float32))
    out, fired = apply_word_gates(outputs, rows, [first, second])
    assert fired == [None, "stop", "stop"]  # row 2: 2.5 above stop's, 1.0 above go's
    assert np.allclose(out[0], 0.3) and np.allclose(out[1:], [0, 1, 1, 1, 1])
    out, fired = apply_word_gates(outputs, rows, [])
    assert fired == [None] * 3 and np.allclose(out, outputs)


def test_on_two_grids_a_gate_fires_on_the_mean_of_its_margins():
    outputs = np.full((2, 5), 0.3, np.float32)
    # decision 0: margins +1.5 and -1.0 (mean above); decision 1: +0.5 and -1.5 (below)
    rows = np.array([[2.0, 0, 0, 0], [-0.5, 0, 0, 0], [1.0, 0, 0, 0], [-1.0, 0, 0, 0]])
    out, fired = apply_word_gates(outputs, rows, [_gate("stop", threshold=0.5)], grids=2)
    assert fired == ["stop", None]
    assert np.allclose(out[0], [0, 1, 1, 1, 1]) and np.allclose(out[1], 0.3)


def test_the_word_network_reads_the_central_or_the_newest_window_of_a_span():
    """A decision's span ends a hangover after the word: crop "end" reads its newest
    1.5 s, "central" its middle; a short span is padded the same either way."""
    pytest.importorskip("eff_word_net")
    from traj_cnn.runtime.word_gate import WORD_NETWORK_WINDOW, WordNetwork

    network = WordNetwork()
    rng = np.random.default_rng(3)
    span = rng.standard_normal(WORD_NETWORK_WINDOW + 8000) * 3000.0
    central, end = network.embed([span]), network.embed([span], "end")
    np.testing.assert_allclose(central, network.embed([span[4000:-4000]]), atol=1e-5)
    np.testing.assert_allclose(end, network.embed([span[-WORD_NETWORK_WINDOW:]]), atol=1e-5)
    assert not np.allclose(central, end, atol=1e-3)
    short = span[:16000]
    np.testing.assert_array_equal(network.embed([short]), network.embed([short], "end"))
    with pytest.raises(TrajCnnError, match="word crop"):
        network.embed([span], "start")


def test_pooled_maps_are_the_max_then_the_mean_over_time():
    maps = np.arange(2 * 96 * 4, dtype=np.float32).reshape(2, 96, 4)
    pooled = pooled_maps(maps)
    assert pooled.shape == (2, 192)
    assert np.allclose(pooled[:, :96], maps[..., 3]) and np.allclose(pooled[:, 96:],
                                                                     maps.mean(2))


def test_a_fitted_gate_passes_its_share_of_unseen_negatives_and_finds_the_word():
    """Many dimensions, few negatives, weak regularisation: the fit overfits its own
    negatives, so only a threshold from the cross-fitted scores lets through about the
    asked 5 % of negatives it never saw."""
    rng = np.random.default_rng(0)
    direction = rng.normal(size=200)
    direction *= 6 / np.linalg.norm(direction)
    positive = rng.normal(size=(60, 200)) + direction
    negative, unseen = rng.normal(size=(500, 200)), rng.normal(size=(4000, 200))
    gate, fitted_pass = fit_word_gate(positive, negative, np.arange(500) % 5, "stop",
                                      [0, 1, 1, 1, 1], c=1.0, pass_rate=0.05, splits=5)
    assert np.mean(gate.scores(rng.normal(size=(200, 200)) + direction) > gate.threshold) > 0.95
    assert 0.025 < np.mean(gate.scores(unseen) > gate.threshold) < 0.07
    assert fitted_pass < 0.025


def test_take_recall_misses_a_take_that_passes_only_while_it_is_in_the_fit():
    rng = np.random.default_rng(1)
    direction = np.zeros(20)
    direction[0] = 8.0
    negative = rng.normal(size=(400, 20))
    groups = np.arange(400) % 5
    takes = rng.normal(size=(40, 20)) + direction
    assert take_recall(takes, 10, negative, groups, c=1.0, pass_rate=0.01) == 1.0
    odd = takes.copy()
    odd[3::10] = rng.normal(size=(4, 20))  # take 3, all four rows, looks like a negative
    assert take_recall(odd, 10, negative, groups, c=1.0, pass_rate=0.01) == 0.9


@pytest.mark.parametrize("call, message", [
    (lambda n, g: fit_word_gate(np.ones((1, 3)), n, g), "take rows"),
    (lambda n, g: fit_word_gate(np.ones((4, 3)), n[:10], g[:10]), "negatives"),
    (lambda n, g: fit_word_gate(np.ones((4, 3)), n, g, pass_rate=1.5), "pass rate"),
    (lambda n, g: fit_word_gate(np.ones((4, 3)), n, np.zeros(len(n), int)), "speaker groups"),
    (lambda n, g: take_recall(np.ones((7, 3)), 2, n, g), "whole placements"),
])
def test_a_gate_fit_refuses_what_it_cannot_fit(call, message):
    negative = np.random.default_rng(2).normal(size=(100, 3))
    with pytest.raises(TrajCnnError, match=message):
        call(negative, np.arange(100) % 5)


def test_speaker_groups_keep_a_speaker_in_one_group():
    speakers = [f"s{i % 13}" for i in range(100)]
    groups = speaker_groups(speakers, seed=3)
    assert set(groups) == set(range(5))
    for speaker in set(speakers):
        assert len({g for s, g in zip(speakers, groups, strict=True) if s == speaker}) == 1


def test_gate_negatives_round_trip_and_refuse_a_broken_file(tmp_path):
    rows = np.random.default_rng(3).normal(size=(6, GATE_FEATURE_DIM))
    negatives = GateNegatives(rows, ["a"] * 3 + ["b"] * 3, ["s1", "s2", "s3"] * 2)
    path = negatives.save(tmp_path / "m.gate.npz")
    again = GateNegatives.load(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.gate.npz"]  # no temporary left
    assert again.words == negatives.words and np.allclose(again.features, rows, atol=1e-2)
    assert again.without(["a"]).words == ["b"] * 3
    (tmp_path / "bad.gate.npz").write_bytes(b"not a zip")
    with pytest.raises(TrajCnnError, match="not a gate negatives file"):
        GateNegatives.load(tmp_path / "bad.gate.npz")
    with pytest.raises(TrajCnnError, match="do not exist"):
        GateNegatives.load(tmp_path / "none.gate.npz")
    with pytest.raises(TrajCnnError, match="non-finite"):
        GateNegatives(rows * np.nan, ["a"] * 6, ["s"] * 6)
    assert gate_path_for(tmp_path / "m.pt") == tmp_path / "m.gate.npz"


def test_noise_clips_cut_each_recording_at_three_gains_and_add_coloured_noise_and_silence():
    recording = np.random.default_rng(4).normal(0, 1000, 5 * 16000)
    clips, sources = noise_clips([recording], seed=0, every_s=2.0, per_level=2)
    assert len(clips) == len(sources) == 3 * 3 + 3 * len(NOISE_LEVELS) * 2 + 1
    assert sources.count("noise:recording0") == 9 and sources[-1] == "noise:silence"
    assert all(c.shape == (16000,) and np.all(np.abs(c) <= 32768) for c in clips)
    white = [c for c, s in zip(clips, sources, strict=True) if s == "noise:white"]
    assert np.allclose([np.std(c) for c in white[::2]], NOISE_LEVELS, rtol=0.05)
    assert not np.any(clips[-1])


def test_the_command_line_uses_the_fitting_codes_take_recall_bar():
    assert personalize_command.CHOICE_TAKE_RECALL == CHOICE_TAKE_RECALL


# --- models that carry gates ------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tone corpus and a tiny model trained on it."""
    return tiny_tone_base(tmp_path_factory, "word_gate")


def _run(monkeypatch, tmp_path, *argv):
    return run_command(personalize_command, monkeypatch, tmp_path, argv)


def _gated_copy(model, tmp_path, gate: WordGate, sha256=None):
    ck = load_checkpoint(model)
    vocabulary = Vocabulary({**ck.vocabulary.to_dict(), gate.word: gate.trajectory.tolist()})
    return save_checkpoint(tmp_path / "gated.pt", ck.model, ck.feature_config, ck.normaliser,
                           vocabulary, ck.metrics, front_end=ck.front_end, word_gates=[gate],
                           word_network_sha256=sha256 or file_sha256(find_word_network()))


def _full_gate(intercept: float) -> WordGate:
    dim = GATE_FEATURE_DIM
    return WordGate("stop", [0, 1, 1, 1, 1], np.zeros(dim), np.ones(dim), np.zeros(dim),
                    intercept, 0.0)


def test_a_gated_checkpoint_round_trips_and_its_gate_decides_where_it_fires(base, tmp_path):
    _, tones, model = base
    waves = np.stack([load_clip(p) for p in sorted((tones / "zero").glob("*.wav"))[:3]])
    plain = TrajectoryPredictor.from_checkpoint(model).predict_waveforms(waves)
    never = TrajectoryPredictor.from_checkpoint(_gated_copy(model, tmp_path, _full_gate(-1.0)))
    assert load_checkpoint(never.checkpoint.path).word_gates[0].word == "stop"
    assert np.allclose(never.predict_waveforms(waves), plain, atol=1e-6)
    assert never.last_gate_words == [None] * 3
    always = TrajectoryPredictor.from_checkpoint(_gated_copy(model, tmp_path, _full_gate(1.0)))
    assert np.allclose(always.predict_waveforms(waves), [0, 1, 1, 1, 1])
    assert always.last_gate_words == ["stop"] * 3
    with pytest.raises(TrajCnnError, match="audio span"):
        always.predict_features(always.embedding_maps(waves))


def test_a_gate_that_does_not_match_its_model_or_network_is_refused(base, tmp_path):
    _, _, model = base
    ck = load_checkpoint(model)
    with pytest.raises(TrajCnnError, match="does not match the vocabulary"):
        save_checkpoint(tmp_path / "x.pt", ck.model, ck.feature_config, ck.normaliser,
                        ck.vocabulary, front_end=ck.front_end, word_gates=[_full_gate(1.0)],
                        word_network_sha256="0" * 64)
    with pytest.raises(TrajCnnError, match="SHA-256"):
        save_checkpoint(tmp_path / "x.pt", ck.model, ck.feature_config, ck.normaliser,
                        ck.vocabulary, front_end=ck.front_end, word_gates=[_full_gate(1.0)])
    with pytest.raises(TrajCnnError, match="reads 4 features"):
        _gated_copy(model, tmp_path, _gate())
    other = _gated_copy(model, tmp_path, _full_gate(1.0), sha256="0" * 64)
    with pytest.raises(TrajCnnError, match="another word network"):
        TrajectoryPredictor.from_checkpoint(other)
    payload = torch.load(other, weights_only=True)
    payload["word_gates"]["gates"][0]["coef"][0] = float("nan")
    torch.save(payload, tmp_path / "nan.pt")
    with pytest.raises(TrajCnnError, match="not finite"):
        load_checkpoint(tmp_path / "nan.pt")


def test_personalize_fits_a_word_gate_and_uses_it_on_the_head_as_it_was(base, tmp_path,
                                                                       monkeypatch, capsys):
    """Six takes of a new tone: the gate passes every take left out, so the new model
    is the base head (not widened) with the gate; fresh takes of the new tone come out
    as its trajectory and an old word stays right. A later trajectory-only change
    keeps the gate, with the new trajectory, and needs no takes."""
    root, tones, model = base
    assert _run(monkeypatch, tmp_path, "--model", model, "--data", tones,
                "--write-gate-negatives", gate_path_for(model)) == 0
    assert NOISE_WORD in GateNegatives.load(gate_path_for(model)).words
    rng = np.random.default_rng(5)
    write_takes_of_yes(tmp_path, rng)
    out = tmp_path / "gated.pt"
    assert _run(monkeypatch, tmp_path, "--model", model, "--vocabulary", tmp_path / "new.yaml",
                "--takes", tmp_path / "takes", "--variants", "3", "--data", tones,
                "--out", out) == 0
    said = capsys.readouterr().out
    assert "word gate 'yes': passes 100% of its takes" in said, said
    personal = load_checkpoint(out)
    assert [g.word for g in personal.word_gates] == ["yes"]
    assert personal.model.channels == load_checkpoint(model).model.channels
    summary = personal.metrics["personalization"]["word_gate"]
    assert summary["used"] and summary["take_recall"]["yes"] >= CHOICE_TAKE_RECALL
    assert gate_path_for(out).is_file()
    assert GateNegatives.load(gate_path_for(out)).words.count("yes") == 6
    predictor = TrajectoryPredictor.from_checkpoint(out)
    fresh = np.stack([tone_clip(NEW_HZ, rng) for _ in range(4)]).astype(np.float64)
    assert np.all(np.abs(predictor.predict_waveforms(fresh) - [0, 1, 1, 1, 1]) <= 0.25)
    zero = np.stack([tone_clip(400.0, rng) for _ in range(4)]).astype(np.float64)
    assert np.all(np.abs(predictor.predict_waveforms(zero) - 1.0) <= 0.25)
    # noise and silence it never saw: the gate stays shut, as the head does
    noise = np.stack([rng.normal(0, level, 16000) for level in (10, 100, 1000, 5000)
                      for _ in range(3)] + [np.zeros(16000)])
    predictor.predict_waveforms(np.clip(noise, -32768, 32767))
    assert predictor.last_gate_words == [None] * len(noise)

    (tmp_path / "grasp.yaml").write_text('words:\n  "yes": [1, 1, 0, 0, 0]\n')
    changed = tmp_path / "changed.pt"
    assert _run(monkeypatch, tmp_path, "--model", out, "--vocabulary", tmp_path / "grasp.yaml",
                "--out", changed, "--steps", "20") == 0
    again = load_checkpoint(changed)
    assert np.allclose(again.word_gates[0].trajectory, [1, 1, 0, 0, 0])
    assert np.allclose(TrajectoryPredictor.from_checkpoint(changed).predict_waveforms(fresh),
                       [1, 1, 0, 0, 0])


def test_without_gate_negatives_or_with_word_gate_off_the_head_learns_the_word(
        base, tmp_path, monkeypatch, capsys):
    _, tones, model = base
    rng = np.random.default_rng(6)
    write_takes_of_yes(tmp_path, rng, count=4, jitter=False)
    for extra, said in (([ "--gate-negatives", tmp_path / "none.gate.npz"],
                         "word gate not tried: gate negatives"),
                        (["--word-gate", "off"], "")):
        out = tmp_path / "head.pt"
        assert _run(monkeypatch, tmp_path, "--model", model, "--vocabulary",
                    tmp_path / "new.yaml", "--takes", tmp_path / "takes", "--variants", "2",
                    "--steps", "30", "--data", tones, "--out", out, *extra) == 0
        printed = capsys.readouterr().out
        assert said in printed and "word gate 'yes'" not in printed, printed
        personal = load_checkpoint(out)
        assert personal.word_gates == [] and personal.model.channels > 32


def test_writing_gate_negatives_needs_data(base, tmp_path, monkeypatch, capsys):
    _, _, model = base
    assert _run(monkeypatch, tmp_path, "--model", model,
                "--write-gate-negatives", tmp_path / "x.gate.npz") == 2
    assert "--data" in capsys.readouterr().err
