"""The benchmarks that measure the product refuse bad arguments before any work."""

import importlib
import importlib.util

import numpy as np
import pytest
from script_runner import refusal, run_main
from tone_corpus import write_clips


@pytest.mark.parametrize("script, flags, message", [
    ("personalize_product_check", ["--words", "on"], "already in the shipped vocabulary"),
    ("personalize_product_check", ["--k", "2"], "--k must be >= 3"),
    ("personalize_product_check", ["--trajectory", "1,2"], "--trajectory must be"),
    ("personalize_product_check", ["--trajectory", "0,1,1,1,x"], "--trajectory must be"),
    ("personalize_product_check", ["--data", "{tmp}/nowhere"], "no data at"),
    ("word_network_latency", ["--utterances", "0"], "--utterances and --threads"),
    ("word_network_latency", ["--threads", "0"], "--utterances and --threads"),
    ("word_network_latency", ["--data", "{tmp}/nowhere"], "no data at"),
])
def test_a_benchmark_refuses_bad_arguments_before_any_work(
        tmp_path, monkeypatch, capsys, script, flags, message):
    assert message in refusal(importlib.import_module(script), flags, tmp_path, monkeypatch,
                              capsys)


def test_the_word_network_benchmark_says_how_to_install_a_missing_network(
        tmp_path, monkeypatch, capsys):
    write_clips(tmp_path, "stop", [np.zeros(16000)])
    module = importlib.import_module("word_network_latency")
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    out = tmp_path / "r.json"
    argv = ["word_network_latency.py", "--data", str(tmp_path), "--out", str(out)]
    assert run_main(module, argv, monkeypatch) == 2
    assert "pip install --no-deps EfficientWord-Net==1.0.5" in capsys.readouterr().err
    assert not out.exists()
