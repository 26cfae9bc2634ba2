"""The shipped default model: it loads, fits the size budget, and its card's numbers hold.

The real-speaker checks read the testing split of ../shared's real subset (speakers the
model was never trained on) and skip where ../shared is absent: named command clips
come out as their gestures, and the card's whole-split report reproduces exactly.
"""

import json
import pathlib

import numpy as np
import pytest
import torch
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_clip
from traj_cnn.runtime.checkpoint import default_model_path, load_checkpoint
from traj_cnn.runtime.inference import TrajectoryPredictor
from traj_cnn.training.evaluation import evaluate

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[3]
REAL_DATA = REPO.parent / "shared" / "data" / "speech_commands_real"
CARD_REPORT = REPO / "src" / "traj_cnn" / "results" / "default_model_real_testing_eval.json"
needs_real = pytest.mark.skipif(not REAL_DATA.is_dir(),
                                reason=f"real Speech Commands subset not found at {REAL_DATA}")
# Testing-split clips of speakers the model never heard, one or more per command word it
# gets right there (the card's per-clip figures: 19 of the 21 command clips within 0.25,
# 19 by the node's decision; it misses one clip each of "two" and "on").
NAMED_COMMANDS = ("zero/ce49cb60_nohash_0.wav", "one/1f3bece8_nohash_1.wav",
                  "two/e49428d9_nohash_0.wav", "two/e49428d9_nohash_1.wav",
                  "three/0a196374_nohash_0.wav", "three/e4a2cf79_nohash_0.wav",
                  "on/67961766_nohash_0.wav", "on/e49428d9_nohash_2.wav",
                  "on/1f3bece8_nohash_0.wav")


def test_default_model_is_the_word_posterior_on_both_networks_with_a_card():
    from traj_cnn.runtime.heads import RELAXED_CLASS, PosteriorHead
    from traj_cnn.runtime.word_gate import file_sha256, find_word_network
    from traj_cnn.training.personalization import replay_path_for
    from traj_cnn.training.posterior_personalization import CodeReplay

    path = default_model_path()
    # front end 1.3 MB + its STFT basis 1 MB + the head with its word branch 1.5 MB
    assert path.stat().st_size < 4_000_000
    checkpoint = load_checkpoint(path)
    assert checkpoint.feature_config.name == "speech_embedding"
    assert checkpoint.front_end is not None
    assert isinstance(checkpoint.model, PosteriorHead) and checkpoint.model.uses_word_network
    assert checkpoint.model.word_crop == "end"  # round 2b: the span's newest 1.5 s
    assert checkpoint.model.dropout.p == pytest.approx(0.4)  # round 2c
    assert checkpoint.model.relaxed_offset == pytest.approx(1.5)  # round 2g (2e: 1.0)
    assert checkpoint.feature_config.decision_grids == 2  # round 2g
    assert checkpoint.model.classes == [*checkpoint.vocabulary.words, RELAXED_CLASS]
    assert checkpoint.word_network_sha256 == file_sha256(find_word_network())
    CodeReplay.load(replay_path_for(path)).check(checkpoint.model)  # personalize reads it
    assert checkpoint.vocabulary.words == ("zero", "one", "two", "three", "four", "five",
                                           "on", "off")
    assert (path.parent / "MODEL_CARD.md").is_file()
    output = TrajectoryPredictor(checkpoint).predict(np.zeros(16000, dtype=np.int16), 16000)
    assert output.shape == (5,) and np.all((output >= 0) & (output <= 1))
    assert np.all(output < 0.5), "digital silence moved a finger"


@needs_real
def test_named_real_commands_of_unseen_speakers_come_out_as_their_gestures():
    predictor = TrajectoryPredictor.from_checkpoint()
    folder = SpeechCommandsFolder(REAL_DATA)
    testing = {clip.relative_name for clip in folder.split("testing")}
    for name in NAMED_COMMANDS:
        assert name in testing, f"{name} is not a testing-split clip"
        word = name.split("/")[0]
        output = predictor.predict_waveforms(load_clip(REAL_DATA / name)[None])[0]
        target = predictor.vocabulary.trajectory(word)
        assert np.max(np.abs(output - target)) <= 0.25, (name, output.round(2))


@needs_real
def test_the_cards_real_speaker_numbers_reproduce():
    report = evaluate(TrajectoryPredictor.from_checkpoint(), [REAL_DATA], "testing").report
    card = json.loads(CARD_REPORT.read_text())
    assert report["n_clips"] == card["n_clips"]
    for key in ("rmse", "paper_weighted_rmse", "max_abs_error", "command_accuracy",
                "false_activation_rate", "baseline_paper_weighted_rmse"):
        assert report[key] == pytest.approx(card[key], abs=1e-4), key
