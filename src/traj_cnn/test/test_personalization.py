"""`speech-hand personalize` on a tiny tone model: a new word from a handful of takes,
bad takes refused with their reasons, a trajectory-only change without takes.

Tones are not speech, but the frozen front end separates them, so a head trained on a
few tone "words" must learn one more tone from six takes and keep the old ones right.
"""

import pathlib

import numpy as np
import pytest
import torch
from tone_corpus import (
    NEW_HZ,
    NEW_WORD_YAML,
    option_argv,
    run_command,
    share_right,
    tiny_tone_base,
    tone_clip,
    write_clips,
    write_fresh_clips,
    write_takes_of_yes,
)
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
    outlier_takes,
    personalize_head,
    replay_path_for,
    shift_takes,
    take_rng,
    voices_of,
    word_deviations,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tone corpus and a tiny model trained on it (default vocabulary)."""
    return tiny_tone_base(tmp_path_factory, "personalize")


def _run_cli(monkeypatch, tmp_path, argv):
    """`speech-hand personalize ARGV` in-process."""
    return run_command(personalize_command, monkeypatch, tmp_path, argv)


def _personalize(monkeypatch, tmp_path, **options):
    return _run_cli(monkeypatch, tmp_path, option_argv(options, "takes" in options))


def test_a_new_word_from_six_takes_is_learnt_and_the_old_words_kept(base, tmp_path,
                                                                      monkeypatch):
    root, tones, model = base
    rng = np.random.default_rng(42)
    write_takes_of_yes(tmp_path, rng)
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
    fresh = write_fresh_clips(tmp_path / "fresh", rng)
    assert share_right(model, fresh, "zero") >= 5 / 6  # the base got them right
    assert share_right(model, fresh, "one") >= 5 / 6
    assert share_right(model, fresh, "yes") == 0.0  # and did not know the new word
    assert share_right(out, fresh, "yes") >= 5 / 6
    assert share_right(out, fresh, "zero") >= 5 / 6
    assert share_right(out, fresh, "one") >= 5 / 6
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
                                          ("take_masking", -0.1), ("take_masking", 1.5),
                                          ("take_shift", -0.1), ("take_shift", 1.5),
                                          ("take_shift_scale", 0.0),
                                          ("take_shift_scale", 2.5),
                                          ])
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
    (tmp_path / "new.yaml").write_text(NEW_WORD_YAML)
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
    fresh = write_fresh_clips(tmp_path / "fresh", rng, ("on", "zero"), "spk98zz")
    assert share_right(out, fresh, "on") >= 5 / 6
    assert share_right(out, fresh, "zero") >= 5 / 6
    # the new-word settings (hard negatives, masked and shifted takes, relaxed weight)
    # are not used: it was measured without them
    config = load_checkpoint(out).metrics["personalization"]["config"]
    assert config["hard_negatives"] == 0.0 and config["take_masking"] == 0.0
    assert config["take_shift"] == 0.0 and config["relaxed_weight"] == 1.0


def test_a_new_word_without_takes_is_refused(base, tmp_path, monkeypatch, capsys):
    root, tones, model = base
    (tmp_path / "new.yaml").write_text(NEW_WORD_YAML)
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


@pytest.mark.parametrize("shift", [0.0, 0.5])
def test_with_or_without_shifted_takes_the_new_word_is_learnt(shift):
    head, checkpoint, new, takes, replay, rng = _noise_base()
    model, summary = personalize_head(
        checkpoint, new, takes, replay,
        PersonalizeConfig(steps=400, batch_size=32, take_shift=shift))
    assert summary["config"]["take_shift"] == shift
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
    write_takes_of_yes(tmp_path, rng)
    for hz in (1100.0, 1300.0):
        write_clips(tmp_path / "negatives", f"hum{int(hz)}",
               [tone_clip(hz * rng.uniform(0.98, 1.02), rng) for _ in range(12)], "negs0001")
        write_clips(tmp_path / "fresh", f"hum{int(hz)}", [tone_clip(hz, rng) for _ in range(8)],
               "spk99zz")
    write_fresh_clips(tmp_path / "fresh", rng, ("yes", "zero"))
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
    assert share_right(guarded, tmp_path / "fresh", "yes") >= 5 / 6
    assert share_right(guarded, tmp_path / "fresh", "zero") >= 5 / 6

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
    write_takes_of_yes(tmp_path, rng, count=4, jitter=False)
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
    write_takes_of_yes(tmp_path, rng, count=4, jitter=False)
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
    write_takes_of_yes(tmp_path, np.random.default_rng(12), count=4, jitter=False)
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


def test_a_takes_placements_are_keyed_by_its_file_name_and_word():
    first = take_rng(0, 1, pathlib.Path("a/take_03.wav"), "yes").random(4)
    np.testing.assert_array_equal(take_rng(0, 1, pathlib.Path("b/take_03.wav"), "yes")
                                  .random(4), first)
    for other in (take_rng(0, 2, pathlib.Path("take_03.wav"), "yes"),
                  take_rng(1, 1, pathlib.Path("take_03.wav"), "yes"),
                  take_rng(0, 1, pathlib.Path("take_04.wav"), "yes"),
                  take_rng(0, 1, pathlib.Path("take_03.wav"), "stop")):
        assert not np.array_equal(other.random(4), first)


def test_the_take_shift_scale_changes_what_is_learnt_and_a_rerun_does_not():
    head, checkpoint, new, takes, replay, _ = _noise_base()  # 2 replay words of 20 rows
    weights = []
    for scale in (1.0, 0.5, 0.5):
        model, summary = personalize_head(
            checkpoint, new, takes, replay,
            PersonalizeConfig(steps=20, batch_size=32, take_shift=1.0, take_shift_scale=scale))
        assert summary["config"]["take_shift_scale"] == scale
        weights.append(model.output.weight.detach().clone())
    assert not torch.equal(weights[0], weights[1]) and torch.equal(weights[1], weights[2])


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


