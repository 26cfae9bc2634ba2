"""`speech-hand personalize` on a tiny tone model: a new word from a handful of takes,
bad takes refused with their reasons, a trajectory-only change without takes.

Tones are not speech, but the frozen front end separates them, so a head trained on a
few tone "words" must learn one more tone from six takes and keep the old ones right.
"""

import argparse
import collections
import importlib.util
import json
import pathlib
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from tone_corpus import tiny_tone_model, tone_clip, write_clips
from traj_cnn.cli import personalize_command
from traj_cnn.datasets.speech_commands import load_clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import Checkpoint, load_checkpoint
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.heads import TemporalConvHead
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.normalisation import FeatureNormaliser
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.personalization import (
    EXTRAPOLATE_MAX,
    HARD_FRACTION,
    MASK_DIMS,
    MASK_FRAMES,
    PersonalizeConfig,
    ReplaySet,
    _hard_weights,
    embed_takes,
    expand_head,
    level_problem,
    mask_maps,
    merge_expansions,
    mix_takes,
    outlier_takes,
    personalize_head,
    replay_path_for,
    shift_takes,
    take_rng,
    voices_of,
    word_deviations,
)

torch.set_num_threads(1)
BENCH = pathlib.Path(__file__).resolve().parents[3] / "bench"  # the benches a test runs
NEW_HZ = 1200.0  # between "one" (900) and "on" (1600); the front end separates it


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tone corpus and a tiny model trained on it (default vocabulary)."""
    root = tmp_path_factory.mktemp("personalize")
    tones, model = tiny_tone_model(root)
    return root, tones, model


def _run_cli(monkeypatch, tmp_path, argv):
    """`speech-hand personalize ARGV` in-process, its embedding cache under tmp_path."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    parser = argparse.ArgumentParser()
    personalize_command.add_arguments(parser)
    return personalize_command.run(parser.parse_args(["--no-progress", "--threads", "1"]
                                                     + [str(a) for a in argv]))


def _personalize(monkeypatch, tmp_path, **options):
    argv = ["--variants", "3"] if "takes" in options else []  # fewer placements: faster
    for key, value in options.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return _run_cli(monkeypatch, tmp_path, argv)


def _four_takes_of_yes(tmp_path, rng):
    """Four takes of the new tone word and the vocabulary YAML that adds it."""
    write_clips(tmp_path / "takes", "yes", [tone_clip(NEW_HZ, rng) for _ in range(4)])
    (tmp_path / "new.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')


def _accuracy(model, folder, word):
    """Share of ``folder/word`` clips whose five fingers are all within 0.25 of the
    word's trajectory in the model's own vocabulary."""
    predictor = TrajectoryPredictor.from_checkpoint(model)
    waves = np.stack([load_clip(p) for p in sorted((folder / word).glob("*.wav"))])
    error = np.abs(predictor.predict_waveforms(waves) - predictor.vocabulary.trajectory(word))
    return float(np.mean(np.all(error <= 0.25, axis=1)))


def test_a_new_word_from_six_takes_is_learnt_and_the_old_words_kept(base, tmp_path,
                                                                      monkeypatch):
    root, tones, model = base
    rng = np.random.default_rng(42)
    write_clips(tmp_path / "takes", "yes", [tone_clip(NEW_HZ * rng.uniform(0.99, 1.01), rng)
                                       for _ in range(6)])
    (tmp_path / "new.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')
    out = tmp_path / "personal.pt"
    code = _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "new.yaml",
                        takes=tmp_path / "takes", data=tones, out=out)
    assert code == 0
    assert out.is_file() and replay_path_for(out).is_file()
    predictor = TrajectoryPredictor.from_checkpoint(out)
    assert "yes" in predictor.vocabulary and "zero" in predictor.vocabulary
    # fresh clips (other draws, other "speakers") of the new word and two old ones the
    # base gets right: "one" (900 Hz) is the old command nearest the new tone, the one a
    # forgetful method loses first (fine-tuning the whole head at lr 3e-2 gets 0 of 6)
    fresh = tmp_path / "fresh"
    write_clips(fresh, "yes", [tone_clip(NEW_HZ, rng) for _ in range(6)], "spk99zz")
    write_clips(fresh, "zero", [tone_clip(400.0, rng) for _ in range(6)], "spk99zz")
    write_clips(fresh, "one", [tone_clip(900.0, rng) for _ in range(6)], "spk99zz")
    assert _accuracy(model, fresh, "zero") >= 5 / 6  # the base got them right
    assert _accuracy(model, fresh, "one") >= 5 / 6
    assert _accuracy(model, fresh, "yes") == 0.0  # and did not know the new word
    assert _accuracy(out, fresh, "yes") >= 5 / 6
    assert _accuracy(out, fresh, "zero") >= 5 / 6
    assert _accuracy(out, fresh, "one") >= 5 / 6
    replay = ReplaySet.load(replay_path_for(out))
    assert "yes" in replay.words  # the next personalisation replays the new word too
    # the shipped method widens the head and leaves every old weight as it was
    old_head, new_head = load_checkpoint(model).model, load_checkpoint(out).model
    width = old_head.channels
    assert new_head.channels > width
    assert torch.equal(new_head.conv1.weight[:width], old_head.conv1.weight)
    assert torch.equal(new_head.conv2.weight[:width, :width], old_head.conv2.weight)
    assert torch.equal(new_head.output.weight[:, :width], old_head.output.weight)
    assert not new_head.conv2.weight[:width, width:].any()


def test_a_widened_head_answers_as_its_base_until_trained():
    torch.manual_seed(0)
    base_head = TemporalConvHead((96, 16), channels=24).eval()
    wide, fixed = expand_head(base_head, 8)
    wide.eval()
    maps = torch.randn(32, 96, 16)
    assert wide.channels == 32
    assert torch.equal(wide(maps), base_head(maps))
    assert bool(fixed["conv1.weight"][:24].all()) and not fixed["conv1.weight"][24:].any()
    assert bool(fixed["output.weight"][:, :24].all())
    assert not fixed["output.weight"][:, 24:].any()
    assert bool(fixed["output.bias"].all())


def test_hard_negatives_put_their_share_on_the_relaxed_clips_answered_most():
    torch.manual_seed(0)
    head = TemporalConvHead((96, 16), channels=8).eval()
    maps = np.random.default_rng(0).standard_normal((60, 96, 16)).astype(np.float32)
    relaxed = np.arange(60) >= 20  # 40 relaxed rows, 20 of command words
    base_p = np.full(60, 1 / 60)
    weights = _hard_weights(head, maps, relaxed, base_p, 0.5)
    assert weights.sum() == pytest.approx(1.0)
    assert np.allclose(weights[:20], base_p[:20])  # command rows untouched
    assert weights[relaxed].sum() == pytest.approx(base_p[relaxed].sum())
    with torch.inference_mode():
        score = head(torch.from_numpy(maps[20:])).numpy().max(axis=1)
    hard = 20 + np.argsort(-score)[:int(np.ceil(HARD_FRACTION * 40))]
    # half of the relaxed mass on the hardest tenth, the other half spread as before
    assert weights[hard].sum() == pytest.approx(0.5 * 40 / 60 + 0.5 * 4 / 60)
    assert weights[hard].min() > weights[relaxed].max() / 2
    assert np.allclose(_hard_weights(head, maps, relaxed, base_p, 0.0), base_p)


@pytest.mark.parametrize("field, value", [("relaxed_weight", 0.0), ("relaxed_weight", -1.0),
                                          ("hard_negatives", 1.0), ("hard_negatives", -0.1),
                                          ("ensemble", 0), ("ensemble", 9),
                                          ("bag_takes", 0.0), ("bag_takes", 1.5),
                                          ("synthetic_share", 1.0),
                                          ("synthetic_share", -0.1),
                                          ("take_masking", -0.1), ("take_masking", 1.5),
                                          ("take_mixup", -0.1), ("take_mixup", 1.5),
                                          ("take_extrapolate", -0.1),
                                          ("take_extrapolate", 1.5),
                                          ("take_shift", -0.1), ("take_shift", 1.5),
                                          ("take_shift_scale", 0.0),
                                          ("take_shift_scale", 2.5),
                                          ("take_shift_nearest", -1),
                                          ("shift_replay", True),
                                          ("loss", "l1")])
def test_bad_relaxed_weights_are_refused(field, value):
    with pytest.raises(TrajCnnError):
        PersonalizeConfig(**{field: value}).validate()


def test_take_masking_masks_the_chosen_share_of_rows_within_its_bounds():
    maps = np.random.default_rng(0).normal(size=(400, 96, 16)).astype(np.float32) + 5.0
    masked = mask_maps(maps, 0.5, np.random.default_rng(1))
    assert masked.shape == maps.shape and not np.shares_memory(masked, maps)
    changed = np.any(masked != maps, axis=(1, 2))
    assert 0.4 < changed.mean() < 0.6
    for row in np.flatnonzero(changed):
        zero = masked[row] == 0.0
        dims = np.flatnonzero(zero.all(axis=1))
        frames = np.flatnonzero(zero.all(axis=0))
        assert 1 <= len(dims) <= MASK_DIMS and 1 <= len(frames) <= MASK_FRAMES
        assert np.all(np.diff(frames) == 1)  # one contiguous time mask
        keep = np.ones((96, 16), bool)
        keep[dims] = False
        keep[:, frames] = False
        assert np.array_equal(masked[row][keep], maps[row][keep])  # nothing else moved
    assert np.array_equal(masked[~changed], maps[~changed])
    assert np.array_equal(mask_maps(maps, 0.0, np.random.default_rng(1)), maps)


def test_take_mixup_mixes_the_chosen_share_of_rows_between_takes_of_the_word():
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(4, 5, 96, 16)).astype(np.float32)  # (variants, takes, ...)
    drawn = maps[rng.integers(0, 4, 300), rng.integers(0, 5, 300)]
    mixed = mix_takes(maps, drawn, 0.5, np.random.default_rng(1))
    assert mixed.shape == drawn.shape and not np.shares_memory(mixed, drawn)
    changed = np.any(mixed != drawn, axis=(1, 2))
    assert 0.4 < changed.mean() < 0.6
    pool = maps.reshape(-1, 96, 16)
    for row in np.flatnonzero(changed)[:20]:
        # w * row + (1 - w) * some take: one of the pool solves it with w in [0, 1]
        fits = []
        for other in pool:
            d = drawn[row] - other
            w = float(np.sum((mixed[row] - other) * d) / max(np.sum(d * d), 1e-9))
            fits.append((np.abs(w * drawn[row] + (1 - w) * other - mixed[row]).max(), w))
        error, w = min(fits)
        assert error < 1e-4 and -1e-4 <= w <= 1 + 1e-4
    assert np.array_equal(mixed[~changed], drawn[~changed])
    assert np.array_equal(mix_takes(maps, drawn, 0.0, np.random.default_rng(1)), drawn)


def test_take_extrapolation_moves_the_chosen_share_of_rows_away_from_another_take():
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(4, 5, 96, 16)).astype(np.float32)
    drawn = maps[rng.integers(0, 4, 300), rng.integers(0, 5, 300)]
    moved = mix_takes(maps, drawn, 0.5, np.random.default_rng(1), 1.0, 1.0 + EXTRAPOLATE_MAX)
    changed = np.any(moved != drawn, axis=(1, 2))
    assert 0.4 < changed.mean() < 0.6
    pool = maps.reshape(-1, 96, 16)
    weights = []
    for row in np.flatnonzero(changed)[:20]:
        fits = []
        for other in pool:
            d = drawn[row] - other
            if not np.any(d):
                continue
            w = float(np.sum((moved[row] - other) * d) / np.sum(d * d))
            fits.append((np.abs(w * drawn[row] + (1 - w) * other - moved[row]).max(), w))
        error, w = min(fits)
        assert error < 1e-4 and 1 - 1e-4 <= w <= 1 + EXTRAPOLATE_MAX + 1e-4  # past the row
        weights.append(w)
    assert max(weights) > 1.1  # they do move
    assert np.array_equal(moved[~changed], drawn[~changed])


def test_take_shift_adds_other_words_deviations_from_their_own_mean():
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(30, 96, 16)).astype(np.float32)
    words = ["on"] * 10 + ["dog"] * 12 + ["off"] * 8
    deviations = word_deviations(maps[:29], words[:29])  # "off" has 7 rows: too few
    assert deviations.shape == (22, 96, 16)
    np.testing.assert_allclose(deviations[:12].mean(axis=0), 0, atol=1e-5)  # "dog" first
    np.testing.assert_allclose(deviations[12:] + maps[:10].mean(axis=0), maps[:10],
                               atol=1e-5)
    assert word_deviations(maps[:5], ["on"] * 5).shape == (0, 96, 16)
    drawn = rng.normal(size=(400, 96, 16)).astype(np.float32)
    shifted = shift_takes(drawn, deviations, 0.5, np.random.default_rng(1))
    assert not np.shares_memory(shifted, drawn)
    changed = np.any(shifted != drawn, axis=(1, 2))
    assert 0.4 < changed.mean() < 0.6
    for row in np.flatnonzero(changed)[:20]:
        assert np.min(np.abs(shifted[row] - drawn[row] - deviations).max(axis=(1, 2))) < 1e-5
    assert np.array_equal(shift_takes(drawn, deviations, 0.0, np.random.default_rng(1)), drawn)
    assert np.array_equal(shift_takes(drawn, deviations[:0], 1.0, np.random.default_rng(1)),
                          drawn)


def test_take_shift_nearest_keeps_the_words_nearest_the_takes():
    rng = np.random.default_rng(3)
    centres = {"far": 9.0, "near": 1.0, "mid": 4.0}
    maps = np.concatenate([rng.normal(c, 1.0, size=(10, 96, 16)) for c in centres.values()])
    words = [w for w in centres for _ in range(10)]
    near = np.zeros((96, 16), np.float32)  # the takes' mean
    every = word_deviations(maps, words)
    kept = word_deviations(maps, words, near=near, nearest=1)
    assert every.shape[0] == 30 and kept.shape[0] == 10
    np.testing.assert_allclose(kept, maps[10:20] - maps[10:20].mean(axis=0), atol=1e-5)
    two = word_deviations(maps, words, near=near, nearest=2)
    np.testing.assert_allclose(np.sort(two.ravel()), np.sort(np.concatenate(
        [maps[10:20] - maps[10:20].mean(axis=0),
         maps[20:30] - maps[20:30].mean(axis=0)]).ravel()), atol=1e-5)


def test_a_bad_relaxed_weight_stops_the_command_before_any_work(tmp_path, monkeypatch,
                                                                capsys):
    code = _personalize(monkeypatch, tmp_path, model=tmp_path / "missing.pt",
                        relaxed_weight=0, vocabulary=tmp_path / "v.yaml", out=tmp_path / "o.pt")
    assert code == 2
    assert "--relaxed-weight" in capsys.readouterr().err  # not the missing model


def test_bad_takes_are_refused_with_their_reasons(base, tmp_path, monkeypatch, capsys):
    root, tones, model = base
    rng = np.random.default_rng(3)
    good = [tone_clip(NEW_HZ, rng) for _ in range(2)]
    empty = np.zeros(16000)
    quiet = tone_clip(NEW_HZ, rng).astype(float) / 9000 * 200  # peak ~ -44 dBFS
    clipped = np.clip(tone_clip(NEW_HZ, rng).astype(float) * 20, -32768, 32767)
    write_clips(tmp_path / "takes", "yes", [*good, empty, quiet, clipped])
    (tmp_path / "new.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')
    code = _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "new.yaml",
                        takes=tmp_path / "takes", data=tones, out=tmp_path / "no.pt")
    err = capsys.readouterr().err
    assert code == 1
    assert "user0001_nohash_2.wav: empty" in err
    assert "user0001_nohash_3.wav: too quiet" in err
    assert "user0001_nohash_4.wav: clipped" in err
    assert "at least 3 good takes" in err
    assert not (tmp_path / "no.pt").exists()


def test_a_take_unlike_the_others_is_named():
    rng = np.random.default_rng(0)
    common = rng.standard_normal((96, 16))
    maps = [common + 0.3 * rng.standard_normal((96, 16)) for _ in range(7)]
    maps.append(rng.standard_normal((96, 16)))  # another word
    assert [i for i, _ in outlier_takes(np.stack(maps))] == [7]
    assert outlier_takes(np.stack(maps[:7])) == []


def test_level_checks_pass_a_normal_take():
    rng = np.random.default_rng(1)
    assert level_problem(tone_clip(900.0, rng)) is None
    assert level_problem(np.zeros(16000)).startswith("empty")


def test_a_trajectory_only_change_needs_no_takes(base, tmp_path, monkeypatch):
    root, tones, model = base
    (tmp_path / "hand.yaml").write_text('words:\n  "on": [1, 1, 0, 0, 0]\n')
    out = tmp_path / "hand.pt"
    code = _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "hand.yaml",
                        data=tones, out=out)
    assert code == 0
    predictor = TrajectoryPredictor.from_checkpoint(out)
    assert predictor.vocabulary.trajectory("on").tolist() == [1, 1, 0, 0, 0]
    # widened, not retrained: the base's weights are all still there, unchanged
    before, after = load_checkpoint(model).model, load_checkpoint(out).model
    assert after.channels == before.channels + 32
    assert torch.equal(after.output.weight[:, :before.channels], before.output.weight)
    assert torch.equal(after.conv2.weight[:before.channels, :before.channels],
                       before.conv2.weight)
    rng = np.random.default_rng(7)
    fresh = tmp_path / "fresh"
    write_clips(fresh, "on", [tone_clip(1600.0, rng) for _ in range(6)], "spk98zz")
    write_clips(fresh, "zero", [tone_clip(400.0, rng) for _ in range(6)], "spk98zz")
    assert _accuracy(out, fresh, "on") >= 5 / 6
    assert _accuracy(out, fresh, "zero") >= 5 / 6
    # the new-word settings (hard negatives, masked and shifted takes, relaxed weight)
    # are not used: it was measured without them
    config = load_checkpoint(out).metrics["personalization"]["config"]
    assert config["hard_negatives"] == 0.0 and config["take_masking"] == 0.0
    assert config["take_shift"] == 0.0 and config["relaxed_weight"] == 1.0


def test_a_new_word_without_takes_is_refused(base, tmp_path, monkeypatch, capsys):
    root, tones, model = base
    (tmp_path / "new.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')
    code = _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "new.yaml",
                        data=tones, out=tmp_path / "no.pt")
    assert code == 1
    assert "speech-hand record --words yes" in capsys.readouterr().err


def test_write_replay_builds_a_replay_set_that_a_later_run_reads(base, tmp_path,
                                                                  monkeypatch):
    root, tones, model = base
    target = tmp_path / "model.replay.npz"
    assert _personalize(monkeypatch, tmp_path, model=model, data=tones,
                        write_replay=target) == 0
    replay = ReplaySet.load(target)
    assert {"zero", "on", "cat"} <= set(replay.words)
    assert replay.maps.shape[1:] == (96, 16) and replay.maps.dtype == np.float16


def test_a_replay_can_leave_the_testing_speakers_out(base, tmp_path, monkeypatch, capsys):
    root, tones, model = base
    every, learnt = tmp_path / "all.replay.npz", tmp_path / "learnt.replay.npz"
    assert _personalize(monkeypatch, tmp_path, model=model, data=tones,
                        write_replay=every) == 0
    assert _personalize(monkeypatch, tmp_path, model=model, data=tones,
                        data_splits="training,validation", write_replay=learnt) == 0
    # the fixture's corpus has one testing speaker with 2 clips per word
    words = ReplaySet.load(every).words
    assert len(ReplaySet.load(learnt).words) == len(words) - 2 * len(set(words)) * 3
    assert _personalize(monkeypatch, tmp_path, model=model, data=tones, data_splits="tests",
                        write_replay=tmp_path / "x.npz") == 2
    assert "unknown split 'tests'" in capsys.readouterr().err
    assert _personalize(monkeypatch, tmp_path, model=model, data_splits="testing",
                        write_replay=tmp_path / "y.npz") == 2
    assert "pass --data DIR too" in capsys.readouterr().err


def test_merged_widenings_answer_the_mean_of_their_logits():
    torch.manual_seed(0)
    base_head = TemporalConvHead((96, 16), channels=8).eval()
    members = []
    for seed in range(3):
        wide, _ = expand_head(base_head, 4, seed=seed)
        with torch.no_grad():  # stand in for training: new columns and new channels move
            wide.output.weight[:, 8:] = torch.randn(5, 4)
            wide.conv2.weight[8:, 8:] += 0.1
        members.append(wide.eval())
    merged = merge_expansions(base_head, members)
    maps = torch.randn(16, 96, 16)

    def logits(head):
        with torch.inference_mode():
            return head.output(head.pooled(maps))

    expected = logits(base_head) + sum(logits(m) - logits(base_head) for m in members) / 3
    assert merged.channels == 8 + 3 * 4
    assert torch.allclose(logits(merged), expected, atol=1e-5)
    # the old channels still read only old channels, a block reads no other block
    assert not merged.conv2.weight[:8, 8:].any()
    assert not merged.conv2.weight[8:12, 12:].any() and not merged.conv2.weight[12:16, 8:12].any()
    with pytest.raises(TrajCnnError, match="widened copies"):
        merge_expansions(base_head, [base_head])


def _noise_base():
    """A random 8-channel head that knows "one", its replay (20 clips of "one", 20
    unknown) and 6 takes of "yes" that lie apart from them (+2 in every value): the
    smallest setting a widening can be trained in. Returns (head, checkpoint, the new
    vocabulary, takes, replay, rng)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    head = TemporalConvHead((96, 16), channels=8).eval()
    replay_maps = rng.standard_normal((40, 96, 16)).astype(np.float16)
    old = Vocabulary({"one": [0, 1, 0, 0, 0]})
    new = Vocabulary({"one": [0, 1, 0, 0, 0], "yes": [0, 1, 1, 1, 1]})
    normaliser = FeatureNormaliser.fit(replay_maps.astype(np.float32))
    checkpoint = Checkpoint(head, FeatureConfig(name="speech_embedding", embedding_frames=16),
                            normaliser, old, {})
    replay = ReplaySet(replay_maps, ["one"] * 20 + ["_unknown_"] * 20)
    takes = {"yes": (rng.standard_normal((3, 6, 96, 16)) + 2.0).astype(np.float16)}
    return head, checkpoint, new, takes, replay, rng


def test_an_ensemble_of_additive_widenings_keeps_its_new_columns_non_negative():
    head, checkpoint, new, takes, replay, _ = _noise_base()
    model, summary = personalize_head(
        checkpoint, new, takes, replay,
        PersonalizeConfig(steps=20, batch_size=16, ensemble=2, additive=True,
                          bag_takes=0.5))
    assert model.channels == 8 + 2 * 32 and summary["ensemble"] == 2
    assert summary["takes"] == {"yes": 6}
    assert bool((model.output.weight[:, 8:] >= 0).all())
    assert torch.equal(model.output.weight[:, :8], head.output.weight)
    assert torch.equal(model.conv1.weight[:8], head.conv1.weight)


@pytest.mark.parametrize("loss, mixup, shift, extrapolate",
                         [("bce", 0.0, 0.0, 0.0), ("mse", 1.0, 0.0, 0.0),
                          ("bce", 0.5, 0.0, 0.0), ("mse", 0.0, 0.5, 0.0),
                          ("mse", 0.0, 0.0, 1.0)])
def test_the_bce_loss_take_mixup_shift_and_extrapolation_learn_the_new_word(
        loss, mixup, shift, extrapolate):
    head, checkpoint, new, takes, replay, rng = _noise_base()
    model, summary = personalize_head(
        checkpoint, new, takes, replay,
        PersonalizeConfig(steps=400, batch_size=32, loss=loss, take_mixup=mixup,
                          take_shift=shift, take_extrapolate=extrapolate))
    assert summary["config"]["loss"] == loss and summary["config"]["take_mixup"] == mixup
    assert summary["config"]["take_shift"] == shift
    assert summary["config"]["take_extrapolate"] == extrapolate
    assert np.isfinite(summary["final_train_rmse"])
    fresh = checkpoint.normaliser.apply((rng.standard_normal((6, 96, 16)) + 2.0)
                                        .astype(np.float32))
    with torch.inference_mode():
        out = model(torch.from_numpy(fresh)).numpy()
    assert np.all(np.abs(out - new.trajectory("yes")) <= 0.25)
    assert torch.equal(model.output.weight[:, :8], head.output.weight)  # old weights kept


def test_negatives_keep_the_base_answers_on_their_words_while_the_new_word_is_learnt(
        base, tmp_path, monkeypatch, capsys):
    """``--negatives``: the tones beside the new one (1100 and 1300 Hz, which the base
    answers as it answers them) are where a new word spills over; with them as negatives
    the new channels learn to add (almost) nothing there, without them they do not."""
    root, tones, model = base
    rng = np.random.default_rng(42)
    write_clips(tmp_path / "takes", "yes", [tone_clip(NEW_HZ * rng.uniform(0.99, 1.01), rng)
                                       for _ in range(6)])
    for hz in (1100.0, 1300.0):
        write_clips(tmp_path / "negatives", f"hum{int(hz)}",
               [tone_clip(hz * rng.uniform(0.98, 1.02), rng) for _ in range(12)], "negs0001")
        write_clips(tmp_path / "fresh", f"hum{int(hz)}", [tone_clip(hz, rng) for _ in range(8)],
               "spk99zz")
    write_clips(tmp_path / "fresh", "yes", [tone_clip(NEW_HZ, rng) for _ in range(6)], "spk99zz")
    write_clips(tmp_path / "fresh", "zero", [tone_clip(400.0, rng) for _ in range(6)], "spk99zz")
    (tmp_path / "new.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')
    plain, guarded = tmp_path / "plain.pt", tmp_path / "guarded.pt"
    common = dict(model=model, vocabulary=tmp_path / "new.yaml", takes=tmp_path / "takes",
                  data=tones)
    assert _personalize(monkeypatch, tmp_path, out=plain, **common) == 0
    capsys.readouterr()
    assert _personalize(monkeypatch, tmp_path, out=guarded, negatives=tmp_path / "negatives",
                        **common) == 0
    printed = capsys.readouterr().out
    assert "negatives: 72 embedding maps of 2 words" in printed
    assert "negatives: fire (a finger > 0.5) on" in printed
    record = load_checkpoint(guarded).metrics["personalization"]
    assert record["config"]["distill"] == 1.0 and record["config"]["take_share"] == 0.3
    assert record["negative_maps"] == 72 and record["negatives"] == [str(tmp_path / "negatives")]
    # the negatives trained this run only: the replay written beside it does not hold them
    assert not any(w.startswith("hum") for w in ReplaySet.load(replay_path_for(guarded)).words)
    assert _accuracy(guarded, tmp_path / "fresh", "yes") >= 5 / 6
    assert _accuracy(guarded, tmp_path / "fresh", "zero") >= 5 / 6

    def change(personal):
        before = TrajectoryPredictor.from_checkpoint(model)
        after = TrajectoryPredictor.from_checkpoint(personal)
        waves = np.stack([load_clip(p) for p in sorted((tmp_path / "fresh").glob("hum*/*.wav"))])
        return float(np.mean(np.abs(after.predict_waveforms(waves)
                                    - before.predict_waveforms(waves))))

    assert change(plain) > 0.15  # without negatives the new word spills onto them
    assert change(guarded) < 0.5 * change(plain)


@pytest.mark.parametrize("extra, message", [
    (["--negatives", "{tmp}/nowhere"], "does not exist"),
    (["--negatives", "{tmp}/known"], "no clips of words outside the vocabulary"),
    (["--negatives", "{tmp}/known", "--negatives-clips", "0"], "--negatives-clips must be >= 1"),
    (["--take-share", "1.5"], "take and other shares must be in (0, 1)"),
    (["--take-masking", "1.5"], "--take-masking must be in [0, 1]"),
    (["--hard-negatives", "1"], "--hard-negatives must be in [0, 1)"),
    (["--take-shift", "-0.5"], "--take-shift must be in [0, 1]"),
    (["--take-shift-scale", "0"], "--take-shift-scale must be in (0, 2]"),
    (["--relaxed-weight", "0"], "--relaxed-weight must be positive"),
    (["--negatives", "{tmp}/known", "--take-shift-scale", "0.7"],
     "--take-shift-scale scales the shifted take rows"),
    (["--negatives", "{tmp}/known", "--take-share", "0"], "take and other shares must be in"),
])
def test_bad_negatives_are_refused(base, tmp_path, monkeypatch, capsys, extra, message):
    root, tones, model = base
    rng = np.random.default_rng(3)
    _four_takes_of_yes(tmp_path, rng)
    write_clips(tmp_path / "known", "zero", [tone_clip(400.0, rng) for _ in range(3)])
    argv = ["--model", model, "--vocabulary", tmp_path / "new.yaml", "--takes",
            tmp_path / "takes", "--data", tones, "--out", tmp_path / "x.pt"]
    assert _run_cli(monkeypatch, tmp_path, argv + [a.format(tmp=tmp_path) for a in extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize("negatives, placements, hard, masking, shift, scale, relaxed",
                         [(False, 17, 0.5, 1.0, 1.0, 0.5, 2.0),
                          (True, 9, 0.0, 0.0, 0.0, 1.0, 1.0)])
def test_takes_get_the_measured_settings_by_default(base, tmp_path, monkeypatch, negatives,
                                                    placements, hard, masking, shift, scale,
                                                    relaxed):
    """A new word: 16 augmented placements per take plus the evaluation one, hard negatives
    0.5, every take row masked and shifted by half a replay deviation, relaxed clips
    weighted 2 (with --negatives: 8 placements, none of the others; each setting as the
    model card measured it)."""
    root, tones, model = base
    rng = np.random.default_rng(11)
    _four_takes_of_yes(tmp_path, rng)
    write_clips(tmp_path / "negatives", "hum", [tone_clip(1300.0, rng) for _ in range(3)])
    argv = ["--steps", "20", "--model", model, "--vocabulary", tmp_path / "new.yaml",
            "--takes", tmp_path / "takes", "--data", tones, "--out", tmp_path / "x.pt"]
    if negatives:
        argv += ["--negatives", tmp_path / "negatives"]
    assert _run_cli(monkeypatch, tmp_path, argv) == 0
    record = load_checkpoint(tmp_path / "x.pt").metrics["personalization"]
    assert record["take_variants"] == {"yes": placements}
    assert record["config"]["hard_negatives"] == hard
    assert record["config"]["take_masking"] == masking
    assert record["config"]["take_shift"] == shift
    assert record["config"]["take_shift_scale"] == scale
    assert record["config"]["relaxed_weight"] == relaxed


def test_the_new_word_settings_can_be_turned_off(base, tmp_path, monkeypatch):
    root, tones, model = base
    _four_takes_of_yes(tmp_path, np.random.default_rng(12))
    argv = ["--steps", "20", "--model", model, "--vocabulary", tmp_path / "new.yaml",
            "--takes", tmp_path / "takes", "--data", tones, "--out", tmp_path / "x.pt",
            "--hard-negatives", "0", "--take-masking", "0", "--take-shift", "0",
            "--relaxed-weight", "1"]
    assert _run_cli(monkeypatch, tmp_path, argv) == 0
    config = load_checkpoint(tmp_path / "x.pt").metrics["personalization"]["config"]
    assert config["hard_negatives"] == 0.0 and config["take_masking"] == 0.0
    assert config["take_shift"] == 0.0 and config["relaxed_weight"] == 1.0


def test_a_written_replay_holds_every_relaxed_clip_unless_capped(base, tmp_path,
                                                                  monkeypatch, capsys):
    root, tones, model = base
    vocabulary = load_checkpoint(model).vocabulary
    written = {}
    for n in ("2", None):  # None: the default, every relaxed clip
        out = tmp_path / f"replay{n}.npz"
        argv = ["--model", model, "--data", tones, "--write-replay", out,
                "--replay-placements", "1"] + (["--replay-relaxed", n] if n else [])
        assert _run_cli(monkeypatch, tmp_path, argv) == 0
        written[n] = sum(w not in vocabulary for w in ReplaySet.load(out).words)
    relaxed_in_corpus = sum(1 for folder in tones.iterdir() if folder.is_dir()
                            and folder.name not in vocabulary and not folder.name.startswith("_")
                            for _ in folder.glob("*.wav"))
    assert written == {"2": 2, None: relaxed_in_corpus} and relaxed_in_corpus > 2
    capsys.readouterr()
    argv = ["--model", model, "--data", tones, "--write-replay", tmp_path / "bad.npz",
            "--replay-relaxed", "-1"]
    assert _run_cli(monkeypatch, tmp_path, argv) == 2
    assert "--replay-relaxed must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()


def test_the_takes_augmentation_can_be_chosen_and_leaves_the_clean_placement(base):
    """``embed_takes(augment=...)`` (the bench's ``--take-speed``): a wider speed range
    changes the augmented placements only; the evaluation placement is the same. So does
    a vocal tract warp (``vtlp``, the bench's ``--take-vtlp``)."""
    import dataclasses

    from traj_cnn.runtime.embedding_feature import DEFAULT_AUGMENT

    root, tones, model = base
    checkpoint = load_checkpoint(model)
    rng = np.random.default_rng(5)
    waves = {"yes": [tone_clip(NEW_HZ, rng).astype(np.float64) for _ in range(4)]}
    paths = {"yes": [root / f"take{n}.wav" for n in range(4)]}
    frames = checkpoint.model.in_shape[1]
    wide = dataclasses.replace(DEFAULT_AUGMENT, speed_prob=1.0, speed_range=(0.6, 0.7))
    plain = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser)
    again = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser)
    slow = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                       augment=wide)
    np.testing.assert_array_equal(plain.maps["yes"], again.maps["yes"])  # seeded
    np.testing.assert_array_equal(plain.maps["yes"][0], slow.maps["yes"][0])
    assert not np.array_equal(plain.maps["yes"][1:], slow.maps["yes"][1:])
    warped = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                         vtlp=(0.85, 0.9))
    np.testing.assert_array_equal(plain.maps["yes"][0], warped.maps["yes"][0])
    assert not np.array_equal(plain.maps["yes"][1:], warped.maps["yes"][1:])
    with pytest.raises(TrajCnnError, match="vocal tract"):
        embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                    vtlp=(1.2, 1.1))
    from traj_cnn.datasets.augmentation import ChannelAugment

    roomy = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                        channel=ChannelAugment(eq_db=6.0, reverb_prob=1.0))
    np.testing.assert_array_equal(plain.maps["yes"][0], roomy.maps["yes"][0])
    assert not np.array_equal(plain.maps["yes"][1:], roomy.maps["yes"][1:])
    off = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                      channel=ChannelAugment())
    np.testing.assert_array_equal(plain.maps["yes"], off.maps["yes"])  # off: unchanged
    others = {"b": [tone_clip(900.0, rng).astype(np.float64) for _ in range(2)]}
    voices = voices_of(checkpoint.front_end, others, frames)
    assert len(voices) == 1 and voices[0].frames.shape[1] == 32
    said = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                       voices=voices, voice_share=1.0)
    np.testing.assert_array_equal(plain.maps["yes"][0], said.maps["yes"][0])
    assert not np.array_equal(plain.maps["yes"][1:], said.maps["yes"][1:])
    checkpoint.front_end.train()  # a front end left in training mode: same maps, mode kept
    again = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                        voices=voices_of(checkpoint.front_end, others, frames), voice_share=1.0)
    assert checkpoint.front_end.training
    checkpoint.front_end.eval()
    np.testing.assert_array_equal(said.maps["yes"], again.maps["yes"])
    unsaid = embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                         voices=voices, voice_share=0.0)
    np.testing.assert_array_equal(plain.maps["yes"], unsaid.maps["yes"])
    for share, given, message in ((1.5, voices, "voice share"), (0.5, [], "needs voices")):
        with pytest.raises(TrajCnnError, match=message):
            embed_takes(checkpoint.front_end, waves, paths, frames, 2, checkpoint.normaliser,
                        voices=given, voice_share=share)


@pytest.mark.parametrize("bench, flags, message", [
    ("personalize_new_word", ["--take-vtlp", "1.2", "1.1"], "--take-vtlp LOW HIGH needs"),
    ("personalize_new_word", ["--take-vtlp", "0.4", "1.1"], "--take-vtlp LOW HIGH needs"),
    ("personalize_new_word", ["--take-speed", "0", "1.1"], "--take-speed MIN MAX needs"),
    ("personalize_new_word", ["--take-eq", "-1"], "the EQ range must be in [0, 20] dB"),
    ("personalize_new_word", ["--take-voices", "1.5"], "--take-voices must be in [0, 1]"),
    ("personalize_new_word", ["--take-voice-neighbours", "0"], "--take-voice-neighbours"),
    ("personalize_new_word", ["--take-reverb", "1.5"], "the reverb probability must be in"),
    ("personalize_new_word", ["--take-shift-scale", "0.5"], "need --take-shift > 0"),
    ("personalize_new_word", ["--take-mixup", "1.5"], "--take-mixup must be in [0, 1]"),
    ("personalize_new_word", ["--take-extrapolate", "-0.5"],
     "--take-extrapolate must be in [0, 1]"),
    ("personalize_new_word", ["--take-shift", "1", "--take-shift-nearest", "-1"],
     "--take-shift-nearest must be >= 0"),
    ("personalize_new_word", ["--take-shift", "0", "--take-shift-nearest", "4"],
     "need --take-shift > 0"),
    ("personalize_one_user", ["--takes", "2"], "--takes must be >= 3"),
    ("personalize_one_user", ["--nested"], "--nested is not offered"),
    ("personalize_one_user", ["--word", "on"], "is already in the vocabulary"),
    ("personalize_one_user", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_one_user", ["--word", "banana"], "no speaker in"),
    ("personalize_one_user", ["--trajectory", "0,1"], "give one per finger"),
    ("personalize_new_word", ["--trajectory", "0,1,1,1,2"], "outside [0, 1]"),
    ("personalize_new_word", ["--trajectory", "open"], "give five comma-separated"),
    ("personalize_new_word", ["--word", "on"], "is already in the vocabulary"),
    ("personalize_layer_probe", ["--layers", "20"], "--layers needs distinct"),
    ("personalize_layer_probe", ["--layers", "6", "6"], "--layers needs distinct"),
    ("personalize_layer_probe", ["--fa", "0"], "--fa rates"),
    ("personalize_layer_probe", ["--C", "0"], "--C must be"),
    ("personalize_layer_probe", ["--k", "0"], "--k and --draws"),
    ("personalize_layer_probe", ["--folds", "5"], "--folds must lie"),
    ("personalize_layer_probe", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_layer_probe", ["--word", "on"], "is already in the vocabulary"),
    ("personalize_layer_probe", ["--word", "banana"], "0 speakers of 'banana'"),
    ("personalize_frontend_top_probe", ["--first", "0"], "--first must lie"),
    ("personalize_frontend_top_probe", ["--fa", "1"], "--fa rates"),
    ("personalize_frontend_top_probe", ["--lr", "0"], "--C and --lr must be"),
    ("personalize_frontend_top_probe", ["--epochs", "0"], "--k, --draws, --epochs"),
    ("personalize_frontend_top_probe", ["--folds", "7"], "--folds must lie"),
    ("personalize_frontend_top_probe", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_frontend_top_probe", ["--word", "on"], "is already in the vocabulary"),
    ("personalize_frontend_top_probe", ["--word", "banana"], "no clips of 'banana'"),
    ("personalize_wordnet_probe", ["--fa", "0"], "--fa rates"),
    ("personalize_wordnet_probe", ["--C", "0"], "--C must be"),
    ("personalize_wordnet_probe", ["--draws", "0"], "--k and --draws"),
    ("personalize_wordnet_probe", ["--threads", "0"], "--threads must be"),
    ("personalize_wordnet_probe", ["--folds", "5"], "--folds must lie"),
    ("personalize_wordnet_probe", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_wordnet_probe", ["--word", "on"], "is already in the vocabulary"),
    ("personalize_new_word", ["--word-gate", "both", "--word-gate-pass-rate", "1"],
     "--word-gate-pass-rate must lie"),
    ("personalize_new_word", ["--word-gate", "all"], "invalid choice"),
    ("personalize_new_word", ["--word-gate-choice"], "--word-gate-choice needs --word-gate"),
    ("personalize_new_word", ["--word-gate-noise"], "--word-gate-noise needs --word-gate"),
    ("personalize_product_check", ["--words", "on"], "already in the shipped vocabulary"),
    ("personalize_product_check", ["--k", "2"], "--k must be >= 3"),
    ("personalize_product_check", ["--trajectory", "1,2"], "--trajectory must be"),
    ("personalize_product_check", ["--trajectory", "0,1,1,1,x"], "--trajectory must be"),
    ("personalize_product_check", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_word_gate", ["--pass-rate", "0"], "--pass-rate must lie"),
    ("personalize_word_gate", ["--C", "-1"], "--C must be"),
    ("personalize_word_gate", ["--k", "0"], "--k and --draws"),
    ("personalize_word_gate", ["--splits", "1"], "--splits must be"),
    ("personalize_word_gate", ["--protocol", "peek"], "invalid choice"),
    ("personalize_word_gate", ["--folds", "5"], "--folds must lie"),
    ("personalize_word_gate", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_word_gate", ["--word", "on"], "is already in the vocabulary"),
    ("word_network_latency", ["--utterances", "0"], "--utterances and --threads"),
    ("word_network_latency", ["--threads", "0"], "--utterances and --threads"),
    ("word_network_latency", ["--data", "{tmp}/nowhere"], "no data at")])
def test_a_personalisation_bench_refuses_bad_arguments_before_any_work(
        tmp_path, monkeypatch, capsys, bench, flags, message):
    """Run in this process (its main() with the arguments), not as a subprocess: ~3 s of
    interpreter and torch start-up saved per row. The benches' entry lines are the
    same ``sys.exit(main())`` that other tests here run as subprocesses."""
    out = tmp_path / "result.json"
    write_clips(tmp_path, "dog", [np.zeros(16000)])  # a data folder without the word
    flags = [flag.format(tmp=tmp_path) for flag in flags]
    data = [] if "--data" in flags else ["--data", str(tmp_path)]
    module = _bench_module(bench, monkeypatch)
    monkeypatch.setattr(sys, "argv", [f"{bench}.py", *flags, *data, "--out", str(out)])
    threads = torch.get_num_threads()
    try:
        code = module.main()
    except SystemExit as exit_:  # argparse's own refusals
        code = exit_.code
    finally:
        torch.set_num_threads(threads)  # a bench sets its own; the other tests keep theirs
    assert code == 2 and message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(("bench", "flags"), [
    ("personalize_wordnet_probe", []), ("personalize_word_gate", []),
    ("personalize_new_word", ["--word-gate", "both"]), ("word_network_latency", [])])
def test_the_word_network_benches_say_how_to_install_a_missing_network(
        tmp_path, monkeypatch, capsys, bench, flags):
    write_clips(tmp_path, "stop", [np.zeros(16000)])
    module = _bench_module(bench, monkeypatch)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    monkeypatch.setattr(sys, "argv", [f"{bench}.py", *flags, "--data", str(tmp_path),
                                      "--out", str(tmp_path / "result.json")])
    threads = torch.get_num_threads()
    try:
        assert module.main() == 2
    finally:
        torch.set_num_threads(threads)
    assert "pip install --no-deps EfficientWord-Net==1.0.5" in capsys.readouterr().err
    assert not (tmp_path / "result.json").exists()


def test_the_word_gate_bench_fits_and_scores_with_the_products_code(monkeypatch):
    """The benches' gate is `speech-hand personalize`'s (test_word_gate.py tests it):
    the same threshold and take recall from the same rows."""
    from traj_cnn.training import word_gate_fit

    gate_bench = _bench_module("personalize_word_gate", monkeypatch)
    rng = np.random.default_rng(1)
    negative, groups = rng.normal(size=(200, 12)), np.arange(200) % 5
    takes = rng.normal(size=(20, 12)) + 3.0
    bench_gate, _ = gate_bench.fitted_gate(takes, negative, groups, 0.5, 0.02, 5)
    product_gate, _ = word_gate_fit.fit_word_gate(takes, negative, groups, c=0.5,
                                                  pass_rate=0.02, splits=5)
    assert bench_gate.threshold == product_gate.threshold
    assert gate_bench.take_recall(takes, 10, negative, groups, 0.5, 0.02, 5) == \
        word_gate_fit.take_recall(takes, 10, negative, groups, c=0.5, pass_rate=0.02)


def test_word_gate_features_are_cached_for_the_same_clips_only(tmp_path, monkeypatch):
    gate_bench = _bench_module("personalize_word_gate", monkeypatch)
    clips = [types.SimpleNamespace(path=pathlib.Path(f"w/{i}.wav")) for i in range(3)]
    features = {"speech_embedding": np.ones((3, 2)), "word network": np.zeros((3, 4))}
    calls = []

    def compute():
        calls.append(1)
        return features | {"both": np.concatenate(list(features.values()), 1)}

    cache = tmp_path / "features.npz"
    first = gate_bench.cached_features(cache, clips, compute)
    again = gate_bench.cached_features(cache, clips, compute)
    assert len(calls) == 1 and again["both"].shape == (3, 6)
    np.testing.assert_array_equal(again["both"], first["both"])
    gate_bench.cached_features(cache, clips[:2] + clips[:1], compute)  # other clips
    assert len(calls) == 2


def _bench_module(name: str, monkeypatch):
    """A bench script loaded as a module (bench/ on the path for its own imports)."""
    monkeypatch.syspath_prepend(str(BENCH))
    spec = importlib.util.spec_from_file_location(f"{name}_bench", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_takes_placements_are_keyed_by_its_file_name_and_word():
    first = take_rng(0, 1, pathlib.Path("a/take_03.wav"), "yes").random(4)
    np.testing.assert_array_equal(take_rng(0, 1, pathlib.Path("b/take_03.wav"), "yes")
                                  .random(4), first)
    for other in (take_rng(0, 2, pathlib.Path("take_03.wav"), "yes"),
                  take_rng(1, 1, pathlib.Path("take_03.wav"), "yes"),
                  take_rng(0, 1, pathlib.Path("take_04.wav"), "yes"),
                  take_rng(0, 1, pathlib.Path("take_03.wav"), "stop")):
        assert not np.array_equal(other.random(4), first)


@pytest.mark.parametrize("unmeasured", [None, float("nan")])
def test_the_selection_table_writes_an_unmeasured_inner_figure_as_null(tmp_path, unmeasured):
    """A nested run whose replay holds every relaxed clip has no inner relaxed clips; its
    inner false-activation change (null, or NaN from runs before the fix) stays null."""
    entry = {"new_word_right": 30, "commands_right": 40, "false_activations": 4}
    fold = {"fold": 0, "scored_fold": 1, "test_new_word_clips": 38, "test_command_clips": 57,
            "test_relaxed_clips": 323, "base": {"false_activation_rate": 0.01},
            "k": {"10": [entry]}}
    summary = {"pooled_base_command_accuracy": 0.7, "pooled_base_false_activation_rate": 0.01,
               "pooled_new_word_accuracy": 0.79, "pooled_command_accuracy_change": -0.01,
               "worst_fold_command_accuracy_change": -0.02,
               "pooled_false_activation_change": 0.004, "inner_new_word_accuracy": 0.8,
               "inner_false_activation_change": unmeasured, "relaxed_clips_per_draw": 323.0,
               "personalisations": 1, "mean_seconds_total": 9.0}
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"command": "python bench/personalize_new_word.py --nested "
                                          "--steps 150", "word": "stop", "nested": True,
                               "folds": [fold], "summary": {"10": summary}}))
    bench = BENCH / "personalize_selection_table.py"
    out = tmp_path / "table.json"
    done = subprocess.run([sys.executable, str(bench), f"steps={run}",
                           "--what", "test", "--chosen", "none", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert "NaN" not in text
    (row,) = json.loads(text)["rows"]
    assert row["inner_false_activation_change_pts"] is None
    assert row["inner_new_word_accuracy"] == 0.8 and row["flags"] == "--steps 150"


def _scored_run(path, right, commands_change, false_change, seconds=9.0, reference=None):
    entry = {"new_word_right": right}
    fold = {"fold": 0, "test_new_word_clips": 40, "k": {"10": [entry, entry]}}
    summary = {"10": {"pooled_new_word_accuracy": right / 40,
                      "pooled_command_accuracy_change": commands_change,
                      "worst_fold_command_accuracy_change": commands_change,
                      "pooled_false_activation_change": false_change,
                      "mean_seconds_total": seconds, "max_seconds_total": seconds}}
    if reference is not None:
        summary["reference"] = {"pooled_new_word_accuracy": reference}
    path.write_text(json.dumps({"folds": [fold], "summary": summary}))
    return path


def test_the_words_table_says_per_word_whether_the_targets_hold(tmp_path):
    """One row per word: right (per fold), changes in points, reference, and the verdict
    on #19's targets, which fails on any one of them; a bad argument exits 2."""
    bench = BENCH / "personalize_words_table.py"
    good = _scored_run(tmp_path / "good.json", 36, -0.005, 0.004)
    missed = _scored_run(tmp_path / "missed.json", 31, 0.0, 0.001, reference=0.87)
    noisy = _scored_run(tmp_path / "noisy.json", 38, 0.0, 0.006)
    slow = _scored_run(tmp_path / "slow.json", 38, 0.0, 0.0, seconds=200.0)
    reference = _scored_run(tmp_path / "ref.json", 0, 0.0, 0.0, reference=0.94)
    done = subprocess.run([sys.executable, str(bench), "--reference", f"good={reference}",
                           f"good={good}", f"missed={missed}", f"noisy={noisy}",
                           f"slow={slow}"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.split("|")[1].strip(): line for line in done.stdout.splitlines()[2:]}
    assert rows["good"].startswith("| good | 90.0 % (90) | -0.50 (worst fold -0.5) | +0.40 "
                                   "| 94.0 % |")
    assert rows["good"].endswith("| yes |")
    assert "| 87.0 % |" in rows["missed"]
    for word in ("missed", "noisy", "slow"):
        assert rows[word].endswith("| no |"), rows[word]
    for bad in (["nothing"], [f"x={tmp_path / 'absent.json'}"], ["--k", "5", f"good={good}"]):
        done = subprocess.run([sys.executable, str(bench), *bad], capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 2 and "personalize_words_table:" in done.stderr


def test_the_bench_reads_no_clips_as_unmeasured_not_nan(tmp_path, monkeypatch):
    bench = _bench_module("personalize_new_word", monkeypatch)
    assert bench._share(np.zeros(0, dtype=bool)) is None
    assert bench._share(np.array([True, False, False, False])) == 0.25
    assert bench._mean_known([None, None]) is None
    assert bench._mean_known([0.1, None, 0.3]) == pytest.approx(0.2)
    bench.write_result(tmp_path / "deep" / "run.json", {"summary": {"right": None}})
    assert json.loads((tmp_path / "deep" / "run.json").read_text()) == {
        "summary": {"right": None}}
    with pytest.raises(ValueError):  # strict JSON: a NaN is a bug to fix, not a figure
        bench.write_result(tmp_path / "nan.json", {"summary": {"right": float("nan")}})


def test_the_one_user_bench_takes_a_speakers_first_clips_and_pools_by_clips(monkeypatch):
    bench = _bench_module("personalize_one_user", monkeypatch)
    clip = collections.namedtuple("clip", "path speaker")
    clips = [clip(pathlib.Path(f"stop/{s}_nohash_{n}.wav"), s)
             for s, n in (("b", 2), ("a", 1), ("b", 0), ("a", 0), ("b", 1), ("b", 3),
                          ("c", 0), ("a", 2))]
    users = bench.users_of(clips, np.arange(len(clips)), 2)
    assert users == {"a": [3, 1, 7], "b": [2, 4, 0, 5]}  # c has too few; by file name
    assert bench.users_of(clips, np.array([0, 2, 4]), 3) == {}
    first = {"user_clips": 1, "user_right": 1, "commands_right": 40,
             "base_commands_right": 41, "command_clips": 50, "false_activations": 3,
             "base_false_activations": 2, "relaxed_clips": 300, "user_relaxed_clips": 10,
             "user_false_activations": 1, "base_user_false_activations": 0,
             "user_again_relaxed_clips": 2, "user_again_false_activations": 1,
             "base_user_again_false_activations": 1,
             "user_heldout_relaxed_clips": 5, "user_heldout_false_activations": 1,
             "base_user_heldout_false_activations": 0, "seconds": 9.0}
    entries = [first, {**first, "user_clips": 3, "commands_right": 41, "false_activations": 2,
                       "user_relaxed_clips": 12, "user_false_activations": 0,
                       "user_again_relaxed_clips": 0, "user_again_false_activations": 0,
                       "base_user_again_false_activations": 0,
                       "user_heldout_relaxed_clips": 6, "user_heldout_false_activations": 0,
                       "seconds": 11.0}]
    summary = bench.pooled(entries)
    assert summary["user_accuracy"] == 0.5  # 2 of 4 clips
    assert summary["user_accuracy_mean_of_users"] == pytest.approx((1 + 1 / 3) / 2)
    assert summary["users_all_right"] == 1
    assert summary["command_accuracy_change"] == pytest.approx(-1 / 100)
    assert summary["false_activation_change"] == pytest.approx(1 / 600)
    assert (summary["user_relaxed_clips"], summary["user_false_activations_before"],
            summary["user_false_activations_after"]) == (22, 0, 1)
    assert (summary["user_heldout_relaxed_clips"], summary["user_heldout_false_activations_after"]
            ) == (11, 1)
    assert (summary["user_again_relaxed_clips"], summary["user_again_false_activations_before"]
            ) == (2, 1)
    assert bench.pooled([]) == {"users": 0}
    own = [clip(pathlib.Path(f"{w}/a_nohash_{n}.wav"), "a")
           for w, n in (("dog", 1), ("bed", 0), ("up", 0), ("dog", 0), ("cat", 0), ("go", 0),
                        ("up", 1), ("cat", 1))]
    recorded, again, never = bench.split_own_clips(own, [c.path.parent.name for c in own],
                                                   np.arange(len(own)))
    # words bed, cat, dog, go, up: bed, dog, up recorded once (their first clip by name)
    assert recorded.tolist() == [1, 2, 3] and again.tolist() == [0, 6]
    assert never.tolist() == [4, 5, 7]  # cat and go, every clip
    shipped = bench.SETTINGS["shipped"]
    assert shipped.take_shift > 0 and bench.SETTINGS["no-shift"].take_shift == 0
    assert bench.SETTINGS["no-shift"].hard_negatives == shipped.hard_negatives


def test_the_take_shift_scale_nearest_and_replay_shift_change_what_is_learnt():
    head, checkpoint, new, takes, replay, _ = _noise_base()  # 2 replay words of 20 rows
    weights = []
    for scale, nearest, on_replay in ((1.0, 0, False), (0.5, 0, False), (0.5, 0, False),
                                      (0.5, 1, False), (0.5, 0, True)):
        model, summary = personalize_head(
            checkpoint, new, takes, replay,
            PersonalizeConfig(steps=20, batch_size=32, take_shift=1.0, take_shift_scale=scale,
                              take_shift_nearest=nearest, shift_replay=on_replay))
        assert summary["config"]["take_shift_scale"] == scale
        assert summary["config"]["take_shift_nearest"] == nearest
        weights.append(model.output.weight.detach().clone())
    assert not torch.equal(weights[0], weights[1]) and torch.equal(weights[1], weights[2])
    assert not torch.equal(weights[2], weights[3]) and not torch.equal(weights[2], weights[4])


@pytest.mark.parametrize("flags", [["--take-masking", "0.5"], ["--variants", "4"],
                                   ["--take-shift", "1", "--take-share", "0.3"]])
def test_take_settings_without_takes_are_refused(base, tmp_path, monkeypatch, capsys, flags):
    """A trajectory-only change has no takes: a take setting would be accepted and ignored."""
    root, tones, model = base
    (tmp_path / "on.yaml").write_text('words:\n  "on": [1, 1, 0, 0, 0]\n')
    argv = ["--model", model, "--vocabulary", tmp_path / "on.yaml", "--data", tones,
            "--out", tmp_path / "x.pt", *flags]
    assert _run_cli(monkeypatch, tmp_path, argv) == 2
    assert "act on the takes and there are none" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_stage_14_pools_each_personalisation_with_the_arm_its_take_recall_chose(monkeypatch):
    """Two personalisations of 10 new-word clips, 20 command and 100 relaxed clips each:
    the first's takes all passed the gate (it takes the gate's counts), the second's did
    not (it keeps the head's). Changes are against the base's pooled counts."""
    bench = _bench_module("personalize_new_word", monkeypatch)
    head = [{"new_word_right": 6, "commands_right": 15, "false_activations": 2},
            {"new_word_right": 7, "commands_right": 14, "false_activations": 3}]
    gate = {"new_word_right": 9, "commands_right": 16, "false_activations": 1,
            "take_recall": 1.0}
    pooled = bench._pooled_choice([gate, head[1]], 20, 40, 200, base_right=30.0,
                                  base_false=2.0)
    assert pooled["personalisations_gated"] == 1
    assert pooled["new_word_accuracy"] == pytest.approx(16 / 20)
    assert pooled["command_change_points"] == pytest.approx(0.0)
    assert pooled["false_activation_change_points"] == pytest.approx(100 * 2 / 200)


def test_the_words_table_recomputes_stage_14_s_choice_from_the_entries(tmp_path):
    """Two personalisations of one fold (40 new-word, 50 command, 200 relaxed clips each):
    take recalls 1.0 and 0.8, so at R = 0.9 the first takes the gate on the base and the
    second the head; at R = 0 both take the gate. A run without the gate's arm exits 2."""
    bench = BENCH / "personalize_words_table.py"

    def arm(right, commands, false, change, recall=None):
        counts = {"new_word_right": right, "commands_right": commands,
                  "false_activations": false, "command_accuracy_change": change}
        return counts if recall is None else counts | {"take_recall": recall}

    entries = [arm(30, 35, 3, -0.02) | {"word_gate_on_base": arm(38, 36, 2, 0.0, 1.0)},
               arm(32, 35, 3, -0.02) | {"word_gate_on_base": arm(20, 36, 2, 0.0, 0.8)}]
    fold = {"fold": 0, "test_new_word_clips": 40, "test_command_clips": 50,
            "test_relaxed_clips": 200,
            "base": {"command_accuracy": 0.72, "false_activation_rate": 0.01},
            "k": {"10": entries}}
    summary = {"10": {"mean_seconds_total": 20.0, "max_seconds_total": 25.0}}
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"folds": [fold], "summary": summary}))
    for recall, expected in (("0.9", "| stop | 87.5 % (88) | -1.00 (worst fold -1.0) | +0.25 "),
                             ("0", "| stop | 72.5 % (72) | +0.00 (worst fold +0.0) | +0.00 ")):
        done = subprocess.run([sys.executable, str(bench), "--take-recall", recall,
                               f"stop={run}"], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert done.stdout.splitlines()[2].startswith(expected), done.stdout
    plain = _scored_run(tmp_path / "plain.json", 36, -0.005, 0.004)
    done = subprocess.run([sys.executable, str(bench), "--take-recall", "0.9",
                           f"stop={plain}"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "--word-gate-choice" in done.stderr
