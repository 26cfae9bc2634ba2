"""`speech-hand personalize` on a posterior-head tone model: a new word is a new class,
a new trajectory a table edit, a removed word a relaxed alias; the old rows never move.

Tones are not speech, but the frozen front end separates them (see test_personalization).
"""


import numpy as np
import pytest
import torch
from tone_corpus import (
    option_argv,
    run_command,
    share_right,
    tiny_tone_base,
    write_fresh_clips,
    write_takes_of_yes,
)
from traj_cnn.cli import personalize_command
from traj_cnn.datasets.speech_commands import load_clip
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.checkpoint import load_checkpoint, save_checkpoint
from traj_cnn.runtime.heads import RELAXED_CLASS
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.vocabulary import Vocabulary
from traj_cnn.training.personalization import replay_path_for
from traj_cnn.training.posterior_personalization import (
    CodeReplay,
    class_targets,
    posterior_classes,
    relaxed_alias,
    trunk_fingerprint,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tone corpus, a tiny posterior model trained on it and its code replay."""
    return tiny_tone_base(tmp_path_factory, "posterior", head="posterior")


def _personalize(monkeypatch, tmp_path, **options):
    return run_command(personalize_command, monkeypatch, tmp_path,
                       option_argv(options, "takes" in options))


def _decisions(model, folder, word):
    """Trajectories of ``folder/word`` clips."""
    predictor = TrajectoryPredictor.from_checkpoint(model)
    waves = np.stack([load_clip(p) for p in sorted((folder / word).glob("*.wav"))])
    return predictor.predict_waveforms(waves)


def test_a_new_word_is_a_new_class_and_the_old_rows_stay_bit_for_bit(base, tmp_path,
                                                                        monkeypatch):
    root, tones, model = base
    rng = np.random.default_rng(42)
    write_takes_of_yes(tmp_path, rng)
    out = tmp_path / "personal.pt"
    assert _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "new.yaml",
                        takes=tmp_path / "takes", data=tones, out=out) == 0
    before, after = load_checkpoint(model).model, load_checkpoint(out).model
    assert after.classes == [*before.classes[:-1], "yes", RELAXED_CLASS]
    old = len(before.classes) - 1
    assert torch.equal(after.logits_layer.weight[:old], before.logits_layer.weight[:old])
    assert torch.equal(after.logits_layer.weight[-1], before.logits_layer.weight[-1])
    assert torch.equal(after.conv1.weight, before.conv1.weight)
    assert after.table[-2].tolist() == [0, 1, 1, 1, 1]
    fresh = write_fresh_clips(tmp_path / "fresh", rng)
    assert share_right(model, fresh, "zero") >= 5 / 6 and share_right(model, fresh, "one") >= 5 / 6
    assert share_right(model, fresh, "yes") == 0.0  # the base relaxed or said another word
    assert share_right(out, fresh, "yes") >= 5 / 6
    assert share_right(out, fresh, "zero") >= 5 / 6 and share_right(out, fresh, "one") >= 5 / 6
    replay = CodeReplay.load(replay_path_for(out))
    assert "yes" in replay.words and replay.trunk == trunk_fingerprint(after)


def test_a_personalised_model_keeps_its_relaxed_offset(base, tmp_path, monkeypatch):
    """Round 2e's decision-time offset is the base's; a new word must not drop it."""
    root, tones, model = base
    payload = torch.load(model, map_location="cpu", weights_only=False)
    payload["model_config"]["relaxed_offset"] = 0.5
    shifted = tmp_path / "shifted.pt"
    torch.save(payload, shifted)
    assert load_checkpoint(shifted).model.relaxed_offset == 0.5
    write_takes_of_yes(tmp_path, np.random.default_rng(7))
    out = tmp_path / "personal.pt"
    assert _personalize(monkeypatch, tmp_path, model=shifted, vocabulary=tmp_path / "new.yaml",
                        takes=tmp_path / "takes", data=tones, out=out) == 0
    assert load_checkpoint(out).model.relaxed_offset == 0.5


def test_a_new_trajectory_is_a_table_edit_and_a_removed_word_an_alias(base, tmp_path,
                                                                        monkeypatch):
    root, tones, model = base
    (tmp_path / "hand.yaml").write_text(
        'words:\n  "zero": [1, 1, 1, 1, 1]\n  "off": [1, 0, 0, 0, 0]\n'
        '  "on": [1, 1, 0, 0, 0]\n')
    out = tmp_path / "hand.pt"
    assert _personalize(monkeypatch, tmp_path, model=model, vocabulary=tmp_path / "hand.yaml",
                        replace_vocabulary=True, data=tones, out=out) == 0
    before, after = load_checkpoint(model).model, load_checkpoint(out).model
    removed = [c for c in before.classes[:-1] if c not in ("zero", "off", "on")]
    assert after.classes == ["zero", "off", "on", *map(relaxed_alias, removed), RELAXED_CLASS]
    for name in before.classes:  # every row the same, only reordered and renamed
        row = after.classes.index(name if name in after.classes else relaxed_alias(name))
        assert torch.equal(after.logits_layer.weight[row],
                           before.logits_layer.weight[before.classes.index(name)])
    assert load_checkpoint(out).metrics["personalization"]["steps"] == 0
    rng = np.random.default_rng(7)
    fresh = write_fresh_clips(tmp_path / "fresh", rng, ("off", "one", "zero"), "spk98zz")
    assert share_right(model, fresh, "off") >= 5 / 6
    assert share_right(model, fresh, "one") >= 5 / 6
    assert share_right(out, fresh, "off") >= 5 / 6  # [1, 0, 0, 0, 0] now, by the table alone
    assert share_right(out, fresh, "zero") >= 5 / 6
    # "one" was removed: the model still hears it and relaxes, not "zero" or "on"
    assert np.all(_decisions(out, fresh, "one").max(axis=1) < 0.5)
    # and a later run brings the alias back as a word, without takes
    (tmp_path / "back.yaml").write_text('words:\n  "one": [0, 1, 1, 0, 0]\n')
    back = tmp_path / "back.pt"
    assert _personalize(monkeypatch, tmp_path, model=out, vocabulary=tmp_path / "back.yaml",
                        out=back) == 0
    assert share_right(back, fresh, "one") >= 5 / 6


def test_temporal_conv_settings_are_refused_for_a_posterior_model(base, tmp_path,
                                                                  monkeypatch, capsys):
    root, tones, model = base
    (tmp_path / "hand.yaml").write_text('words:\n  "on": [1, 1, 0, 0, 0]\n')
    for flags in ({"train": "head"}, {"distill": 1.0}, {"expand_channels": 16},
                  {"word_gate": "off"}):
        code = _personalize(monkeypatch, tmp_path, model=model, data=tones,
                            vocabulary=tmp_path / "hand.yaml", out=tmp_path / "x.pt", **flags)
        assert code == 2
        assert "posterior head" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_a_replay_of_another_trunk_is_refused(base, tmp_path, monkeypatch, capsys):
    root, tones, model = base
    target = tmp_path / "model.replay.npz"
    assert _personalize(monkeypatch, tmp_path, model=model, data=tones,
                        write_replay=target) == 0
    replay = CodeReplay.load(target)
    assert {"zero", "on", "cat"} <= set(replay.words)
    CodeReplay(replay.codes, replay.words, "0" * 64).save(target)
    (tmp_path / "hand.yaml").write_text('words:\n  "on": [1, 1, 0, 0, 0]\n')
    assert _personalize(monkeypatch, tmp_path, model=model, replay=target,
                        vocabulary=tmp_path / "hand.yaml", out=tmp_path / "x.pt") == 2
    assert "computed by another model's head" in capsys.readouterr().err


def test_classes_and_targets_follow_the_vocabulary():
    vocabulary = Vocabulary({"zero": [1, 1, 1, 1, 1], "yes": [0, 1, 1, 1, 1]})
    classes = posterior_classes(["zero", "one", relaxed_alias("two"), RELAXED_CLASS],
                                vocabulary)
    assert classes == ["zero", "yes", relaxed_alias("one"), relaxed_alias("two"),
                       RELAXED_CLASS]
    assert class_targets(["zero", "yes", "one", "two", "cat"], classes).tolist() == [
        0, 1, 2, 3, 4]


def test_a_checkpoint_whose_aliases_are_not_relaxed_is_refused(base, tmp_path):
    root, tones, model = base
    checkpoint = load_checkpoint(model)
    head = checkpoint.model
    head.classes = [*head.classes[:-1], relaxed_alias("yes"), RELAXED_CLASS]
    table = torch.cat([head.table[:-1], torch.ones(1, 5), head.table[-1:]])
    head.table = table
    head.logits_layer = torch.nn.Linear(head.logits_layer.in_features, len(head.classes))
    with pytest.raises(TrajCnnError, match="trajectory table does not match"):
        save_checkpoint(tmp_path / "bad.pt", head, checkpoint.feature_config,
                        checkpoint.normaliser, checkpoint.vocabulary, {},
                        front_end=checkpoint.front_end)


@pytest.mark.parametrize("field,value", [("take_shift", 1.5), ("take_shift_scale", 0.0),
                                         ("relaxed_weight", 0.0), ("learning_rate", 0.0),
                                         ("take_share", 1.0), ("steps", 0),
                                         ("rows", "some")])
def test_bad_posterior_settings_are_refused(field, value):
    from traj_cnn.training.posterior_personalization import PosteriorPersonalizeConfig

    with pytest.raises(TrajCnnError, match="must"):
        PosteriorPersonalizeConfig(**{field: value}).validate()


def test_rows_all_lets_every_row_learn_anchored_and_given_only_the_takes_word(base):
    """A known word's takes: "given" moves only that word's row, "all" every row."""
    from traj_cnn.training.posterior_personalization import (
        PosteriorPersonalizeConfig,
        personalize_posterior,
    )

    _, _, model = base
    checkpoint = load_checkpoint(model)
    head = checkpoint.model
    rng = np.random.default_rng(3)
    width = head.logits_layer.in_features
    replay = CodeReplay(rng.random((64, width)).astype(np.float16),
                        ["zero", "one", "on", "cat"] * 16, trunk_fingerprint(head))
    takes = {"one": rng.random((12, width)).astype(np.float32)}
    moved = {}
    for rows in ("given", "all"):
        config = PosteriorPersonalizeConfig(steps=20, rows=rows)
        new, _ = personalize_posterior(head, checkpoint.vocabulary, checkpoint.vocabulary,
                                       takes, replay, config)
        moved[rows] = [c for i, c in enumerate(head.classes) if not torch.equal(
            new.logits_layer.weight[i], head.logits_layer.weight[i])]
    assert moved["given"] == ["one"]
    assert moved["all"] == head.classes
