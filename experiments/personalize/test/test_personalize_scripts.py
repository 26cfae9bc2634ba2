"""The personalisation experiments' scripts: refusals, pooling and tables, without data."""

import collections
import importlib
import importlib.util
import json
import pathlib
import subprocess
import sys
import types

import numpy as np
import pytest
from script_runner import refusal, run_main
from tone_corpus import write_clips

HERE = pathlib.Path(__file__).resolve().parents[1]  # the scripts a test runs


@pytest.mark.parametrize("script, flags, message", [
    ("personalize_new_word", ["--take-vtlp", "1.2", "1.1"], "--take-vtlp LOW HIGH needs"),
    ("personalize_new_word", ["--take-vtlp", "0.4", "1.1"], "--take-vtlp LOW HIGH needs"),
    ("personalize_new_word", ["--take-speed", "0", "1.1"], "--take-speed MIN MAX needs"),
    ("personalize_new_word", ["--take-eq", "-1"], "the EQ range must be in [0, 20] dB"),
    ("personalize_new_word", ["--take-voices", "1.5"], "--take-voices must be in [0, 1]"),
    ("personalize_new_word", ["--take-voice-neighbours", "0"], "--take-voice-neighbours"),
    ("personalize_new_word", ["--take-reverb", "1.5"], "the reverb probability must be in"),
    ("personalize_new_word", ["--take-shift-scale", "0.5"], "needs --take-shift > 0"),
    ("personalize_new_word", ["--take-shift", "1.5"], "--take-shift must be in [0, 1]"),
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
    ("personalize_word_gate", ["--pass-rate", "0"], "--pass-rate must lie"),
    ("personalize_word_gate", ["--C", "-1"], "--C must be"),
    ("personalize_word_gate", ["--k", "0"], "--k and --draws"),
    ("personalize_word_gate", ["--splits", "1"], "--splits must be"),
    ("personalize_word_gate", ["--protocol", "peek"], "invalid choice"),
    ("personalize_word_gate", ["--folds", "5"], "--folds must lie"),
    ("personalize_word_gate", ["--data", "{tmp}/nowhere"], "no data at"),
    ("personalize_word_gate", ["--word", "on"], "is already in the vocabulary"),
])
def test_a_personalisation_experiment_refuses_bad_arguments_before_any_work(
        tmp_path, monkeypatch, capsys, script, flags, message):
    assert message in refusal(importlib.import_module(script), flags, tmp_path, monkeypatch,
                              capsys)


@pytest.mark.parametrize(("script", "flags"), [
    ("personalize_wordnet_probe", []), ("personalize_word_gate", []),
    ("personalize_new_word", ["--word-gate", "both"])])
def test_the_word_network_experiments_say_how_to_install_a_missing_network(
        tmp_path, monkeypatch, capsys, script, flags):
    write_clips(tmp_path, "stop", [np.zeros(16000)])
    module = importlib.import_module(script)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    argv = [f"{script}.py", *flags, "--data", str(tmp_path), "--out", str(tmp_path / "r.json")]
    assert run_main(module, argv, monkeypatch) == 2
    assert "pip install --no-deps EfficientWord-Net==1.0.5" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_the_word_gate_bench_fits_and_scores_with_the_products_code(monkeypatch):
    """The benches' gate is `speech-hand personalize`'s (test_word_gate.py tests it):
    the same threshold and take recall from the same rows."""
    from traj_cnn.training import word_gate_fit

    gate_bench = importlib.import_module("personalize_word_gate")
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
    gate_bench = importlib.import_module("personalize_word_gate")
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
    bench = HERE / "personalize_selection_table.py"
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
    bench = HERE / "personalize_words_table.py"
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
    bench = importlib.import_module("personalize_new_word")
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
    bench = importlib.import_module("personalize_one_user")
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


def test_stage_14_pools_each_personalisation_with_the_arm_its_take_recall_chose(monkeypatch):
    """Two personalisations of 10 new-word clips, 20 command and 100 relaxed clips each:
    the first's takes all passed the gate (it takes the gate's counts), the second's did
    not (it keeps the head's). Changes are against the base's pooled counts."""
    bench = importlib.import_module("personalize_new_word")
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
    bench = HERE / "personalize_words_table.py"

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
