"""`speech-hand adapt` on a posterior-head tone model: a user whose "one" sounds unlike
everyone else's (a tone at 650 Hz: the corpus says "zero" at 400 Hz and "one" at 900, and
the base hears "one") gets it right
after a few takes, and the words not given keep their rows bit for bit.

Tones are not speech, but the frozen front end separates them (see test_personalization).
"""

import argparse

import numpy as np
import pytest
import scipy.io.wavfile
import torch
from tone_corpus import (
    WORD_TONES_HZ,
    option_argv,
    run_command,
    tiny_tone_model,
    tone_clip,
    write_clips,
)
from traj_cnn.cli import adapt_command, personalize_command
from traj_cnn.datasets.speech_commands import load_clip
from traj_cnn.runtime.checkpoint import describe_adaptations, load_checkpoint
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.runtime.trajectory_decision import decide
from traj_cnn.training.personalization import replay_path_for
from traj_cnn.training.posterior_personalization import CodeReplay

torch.set_num_threads(1)
USER_ZERO_HZ = 650.0  # this user's "zero"; the base hears "one" in it
NEW_WORD_HZ = 1200.0  # a word personalize adds beside the adaptation


def _cli(module, monkeypatch, tmp_path, variants=True, **options) -> int:
    return run_command(module, monkeypatch, tmp_path, option_argv(options, variants))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tiny posterior tone model with its code replay beside it."""
    root = tmp_path_factory.mktemp("adapt")
    tones, model = tiny_tone_model(root, head="posterior")
    parser = argparse.ArgumentParser()
    personalize_command.add_arguments(parser)
    args = parser.parse_args(["--no-progress", "--threads", "1", "--data", str(tones),
                              "--model", str(model),
                              "--write-replay", str(replay_path_for(model))])
    assert personalize_command.run(args) == 0
    return tones, model


def _user_clips(word_hz: dict, count: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {w: [tone_clip(hz * rng.uniform(0.99, 1.01), rng) for _ in range(count)]
            for w, hz in word_hz.items()}


def _right(model, waves, word) -> float:
    """Share of ``waves`` the node's rule decides as ``word``."""
    predictor = TrajectoryPredictor.from_checkpoint(model)
    vocabulary = predictor.vocabulary
    said = [decide(o, vocabulary) for o in predictor.predict_waveforms(np.stack(waves))]
    return float(np.mean([d.decision == "command" and np.array_equal(  # "off" is "five"'s
        vocabulary.trajectory(d.nearest_word), vocabulary.trajectory(word)) for d in said]))


def test_adapt_learns_the_users_word_and_leaves_the_others_alone(base, tmp_path,
                                                                   monkeypatch, capsys):
    tones, model = base
    takes = tmp_path / "takes"
    for word, clips in _user_clips({"zero": USER_ZERO_HZ, "on": WORD_TONES_HZ["on"]},
                                   4, 1).items():
        write_clips(takes, word, clips, "user7777")
    others = tmp_path / "others"
    write_clips(others, "cat", _user_clips({"cat": WORD_TONES_HZ["cat"]}, 3, 2)["cat"],
                "user7777")
    out = tmp_path / "adapted.pt"
    assert _cli(adapt_command, monkeypatch, tmp_path, takes=takes, others=others,
                model=model, out=out, user="ada") == 0
    printed = capsys.readouterr().out
    assert "takes of 'zero': 4 used" in printed and "other word 'cat'" in printed
    later = _user_clips({"zero": USER_ZERO_HZ}, 6, 3)["zero"]  # what the user says later
    assert _right(model, later, "zero") < 0.5, "the base already knew this voice"
    assert _right(out, later, "zero") >= 5 / 6
    corpus = _user_clips({w: WORD_TONES_HZ[w] for w in ("one", "on", "off")}, 6, 4)
    for word, clips in corpus.items():  # everyone else's words still right
        assert _right(out, clips, word) >= 5 / 6, word
    before, after = load_checkpoint(model), load_checkpoint(out)
    assert after.model.classes == before.model.classes
    for row, name in enumerate(before.model.classes):
        same = torch.equal(after.model.logits_layer.weight[row],
                           before.model.logits_layer.weight[row])
        assert same == (name not in ("zero", "on")), name
    entry, = after.metrics["adaptations"]
    assert entry["user"] == "ada" and entry["takes"] == {"on": 4, "zero": 4}
    assert entry["others"] == 3 and entry["when"].endswith("+00:00")
    assert describe_adaptations(after.metrics) == [
        f"adapted to ada on {entry['when']}: 8 takes of on, zero, 3 of other words"]
    grown = CodeReplay.load(replay_path_for(out))
    assert len(grown.words) == len(CodeReplay.load(replay_path_for(model)).words) + 4 * (
        4 + 4 + 3)  # every placement (1 + 3 variants) of every take joins the replay


def test_personalize_after_adapt_and_adapt_after_personalize_keep_both(base, tmp_path,
                                                                        monkeypatch):
    tones, model = base
    takes = tmp_path / "takes"
    write_clips(takes, "zero", _user_clips({"zero": USER_ZERO_HZ}, 4, 5)["zero"], "user7777")
    new = tmp_path / "new"
    write_clips(new, "yes", _user_clips({"yes": NEW_WORD_HZ}, 8, 6)["yes"])
    (tmp_path / "yes.yaml").write_text('words:\n  "yes": [0, 1, 1, 1, 1]\n')
    later = _user_clips({"zero": USER_ZERO_HZ, "yes": NEW_WORD_HZ}, 6, 7)

    adapted = tmp_path / "adapted.pt"
    assert _cli(adapt_command, monkeypatch, tmp_path, takes=takes, model=model,
                out=adapted) == 0
    both = tmp_path / "adapted_then_yes.pt"
    assert _cli(personalize_command, monkeypatch, tmp_path, model=adapted, takes=new,
                vocabulary=tmp_path / "yes.yaml", out=both) == 0
    assert _right(both, later["zero"], "zero") >= 5 / 6
    assert _right(both, later["yes"], "yes") >= 5 / 6
    assert len(load_checkpoint(both).metrics["adaptations"]) == 1

    personal = tmp_path / "yes.pt"
    assert _cli(personalize_command, monkeypatch, tmp_path, model=model, takes=new,
                vocabulary=tmp_path / "yes.yaml", out=personal) == 0
    reverse = tmp_path / "yes_then_adapted.pt"
    assert _cli(adapt_command, monkeypatch, tmp_path, takes=takes, model=personal,
                out=reverse) == 0
    assert _right(reverse, later["zero"], "zero") >= 5 / 6
    assert _right(reverse, later["yes"], "yes") >= 5 / 6
    assert "personalization" in load_checkpoint(reverse).metrics


def test_refused_takes_are_named_and_too_few_good_ones_write_nothing(base, tmp_path,
                                                                      monkeypatch, capsys):
    tones, model = base
    takes = tmp_path / "takes"
    rng = np.random.default_rng(8)
    good = _user_clips({"one": USER_ZERO_HZ}, 3, 9)["one"]
    silent = np.zeros(16000, np.int16)
    clipped = np.clip(tone_clip(USER_ZERO_HZ, rng).astype(np.int32) * 40, -32768, 32767)
    write_clips(takes, "one", [*good, silent, clipped], "user7777")
    (takes / "one" / "user7777_nohash_9.wav").write_bytes(b"not a wave file")
    header_cut = (takes / "one" / "user7777_nohash_0.wav").read_bytes()[:30]
    (takes / "one" / "user7777_nohash_8.wav").write_bytes(header_cut)
    out = tmp_path / "adapted.pt"
    assert _cli(adapt_command, monkeypatch, tmp_path, takes=takes, model=model, out=out) == 0
    err = capsys.readouterr().err
    assert "user7777_nohash_3.wav: empty" in err and "user7777_nohash_4.wav: clipped" in err
    assert "user7777_nohash_9.wav: unreadable" in err
    assert "user7777_nohash_8.wav: unreadable" in err and "truncated fmt chunk" in err
    assert load_checkpoint(out).metrics["adaptations"][0]["takes"] == {"one": 3}
    assert load_checkpoint(out).metrics["adaptations"][0]["refused_takes"] == 4

    few = tmp_path / "few"
    write_clips(few, "one", [good[0], silent], "user7777")
    assert _cli(adapt_command, monkeypatch, tmp_path, takes=few, model=model,
                out=tmp_path / "x.pt") == 1
    assert "each word needs 2 good takes" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_bad_folders_are_one_line_and_exit_2_and_write_nothing(base, tmp_path, monkeypatch,
                                                               capsys):
    tones, model = base
    clips = _user_clips({"one": USER_ZERO_HZ}, 2, 10)["one"]
    cases = {}
    cases["missing"] = ({"takes": tmp_path / "nowhere"}, "does not exist")
    (tmp_path / "empty").mkdir()
    cases["empty"] = ({"takes": tmp_path / "empty"}, "holds no takes")
    (tmp_path / "flat").mkdir()
    scipy.io.wavfile.write(tmp_path / "flat" / "a.wav", 16000, clips[0])
    cases["flat"] = ({"takes": tmp_path / "flat"}, "at its top")
    write_clips(tmp_path / "unknown", "banana", clips)
    cases["unknown word"] = ({"takes": tmp_path / "unknown"}, "put them under --others")
    write_clips(tmp_path / "single", "one", clips[:1])
    cases["one take"] = ({"takes": tmp_path / "single"}, "needs 2 or more")
    write_clips(tmp_path / "good", "one", clips)
    write_clips(tmp_path / "others_known", "zero", clips)
    cases["known other"] = ({"takes": tmp_path / "good", "others": tmp_path / "others_known"},
                            "belong under --takes")
    cases["out is model"] = ({"takes": tmp_path / "good", "out": model}, "write a new file")
    for name, (options, message) in cases.items():
        options = {"model": model, "out": tmp_path / "x.pt", **options}
        assert _cli(adapt_command, monkeypatch, tmp_path, **options) == 2, name
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (name, err)
        assert not (tmp_path / "x.pt").exists(), name
    assert load_clip(tmp_path / "good" / "one" / "user0001_nohash_0.wav").size == 16000
