"""The synthetic corpus: Speech Commands layout, exact format, determinism, speaker ids."""

from __future__ import annotations

import argparse
import csv
import re
import subprocess
import wave
from pathlib import Path

import numpy as np
import pytest
from traj_cnn.cli import synth_command
from traj_cnn.datasets import synth

LAYOUT = re.compile(r"^(?P<word>[a-z_]+)/(?P<speaker>[0-9a-f]{8})_nohash_(?P<n>\d+)\.wav$")
TWO_ENGINES = ("espeak", "flite")


def _skip_without(engines: tuple[str, ...]) -> None:
    missing = synth.missing_engine_binaries(engines)
    if missing:
        packages = " ".join(synth.ENGINE_DEBIAN_PACKAGES[e] for e in missing)
        pytest.skip(f"TTS engine(s) {', '.join(missing)} not installed "
                    f"(scripts/setup.sh installs them: apt-get install {packages})")


def _tiny_config(out_dir: Path, noise_dir: Path, seed: int = 7) -> synth.SynthConfig:
    return synth.SynthConfig(
        out_dir=out_dir, seed=seed, words=("zero", "one"), clips_per_word=4,
        unknown_words=("hello",), unknown_clips_per_word=2, silence_clips=5,
        engines=TWO_ENGINES, engine_weights=(("espeak", 1.0), ("flite", 1.0)),
        max_speakers=4, timbres_per_voice=3, noise_dir=noise_dir,
        variation=synth.Variation(noise_prob=1.0, reverb_prob=0.5))


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _manifest(root: Path) -> list[dict[str, str]]:
    with (root / synth.MANIFEST_NAME).open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _samples(path: Path) -> np.ndarray:
    with wave.open(str(path), "rb") as wav:
        return np.frombuffer(wav.readframes(wav.getnframes()), dtype="<i2").astype(np.float64)


@pytest.fixture(scope="module")
def noise_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("noise")
    brown = synth.colored_noise(np.random.default_rng(3), "brown", 3 * synth.SAMPLE_RATE_HZ)
    synth.write_wav(folder / "hum.wav", np.round(brown * 3000).astype(np.int16))
    return folder


@pytest.fixture(scope="module")
def corpora(tmp_path_factory: pytest.TempPathFactory, noise_dir: Path) -> dict[str, Path]:
    """The same tiny corpus made twice (2 workers, then inline) and once with another seed."""
    _skip_without(TWO_ENGINES)
    root = tmp_path_factory.mktemp("synth")
    made = {}
    for name, seed, jobs in (("pool", 7, 2), ("inline", 7, 1), ("reseeded", 8, 2)):
        made[name] = root / name
        synth.synthesize_corpus(_tiny_config(made[name], noise_dir, seed), jobs=jobs)
    return made


def test_tiny_corpus_has_the_speech_commands_layout(corpora: dict[str, Path]) -> None:
    root = corpora["pool"]
    wavs = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.wav"))
    assert len(wavs) == 2 * 4 + 2 + 5
    assert all(LAYOUT.match(path) for path in wavs), wavs
    assert {path.split("/")[0] for path in wavs} == {"zero", "one", "hello", "_silence_"}
    rows = _manifest(root)
    assert sorted(row["path"] for row in rows) == wavs
    assert {row["engine"] for row in rows} == {"espeak", "flite", "noise"}
    assert {row["category"] for row in rows if row["word"] == "hello"} == {"unknown"}
    assert {(root / synth.INFO_NAME).exists(), (root / synth.SPEAKERS_NAME).exists()} == {True}


def test_every_clip_is_one_second_of_16khz_int16_mono(corpora: dict[str, Path]) -> None:
    for path in corpora["pool"].rglob("*.wav"):
        with wave.open(str(path), "rb") as wav:
            assert (wav.getnchannels(), wav.getsampwidth(), wav.getframerate()) == (1, 2, 16000)
            assert wav.getnframes() == 16000
        assert path.stat().st_size == 44 + 2 * 16000  # plain PCM header, nothing else


def test_the_word_sits_where_the_manifest_says(corpora: dict[str, Path]) -> None:
    root = corpora["pool"]
    for row in _manifest(root):
        samples = _samples(root / row["path"])
        assert np.max(np.abs(samples)) > 0
        if row["category"] == "silence":
            continue
        start = int(round(float(row["onset_ms"]) * 16))
        stop = start + int(round(float(row["speech_ms"]) * 16))
        inside = samples[start:stop]
        outside = np.concatenate([samples[:start], samples[stop:]])
        assert float(row["snr_db"]) >= 5.0
        assert np.sqrt(np.mean(inside ** 2)) > 1.5 * np.sqrt(np.mean(outside ** 2)), row["path"]
        assert 20 * np.log10(np.max(np.abs(samples)) / 32767) == pytest.approx(
            float(row["peak_dbfs"]), abs=0.01)


def test_same_seed_gives_identical_bytes_whatever_the_worker_count(
        corpora: dict[str, Path]) -> None:
    assert _files(corpora["pool"]) == _files(corpora["inline"])


def test_another_seed_gives_other_clips(corpora: dict[str, Path]) -> None:
    first, second = _files(corpora["pool"]), _files(corpora["reseeded"])
    assert first[synth.MANIFEST_NAME] != second[synth.MANIFEST_NAME]
    shared = [p for p in first if p.endswith(".wav") and p in second]
    assert all(first[p] != second[p] for p in shared)


def test_distinct_voices_get_distinct_stable_speaker_ids(corpora: dict[str, Path]) -> None:
    catalogue = synth.speaker_catalogue(synth.ENGINES, timbres_per_voice=8)
    assert len({s.speaker_id for s in catalogue}) == len({s.name for s in catalogue})
    # Pinned: the id must never change, or old and new corpora would split differently.
    assert synth.Speaker("espeak", "en-us", "f3", "espeak-f3").speaker_id == "da696b05"
    assert synth.speaker_id_for("espeak-en-us-f3") == "da696b05"
    rows = _manifest(corpora["pool"])
    ids_by_name = {}
    for row in rows:
        assert ids_by_name.setdefault(row["speaker"], row["speaker_id"]) == row["speaker_id"]
        assert row["speaker_id"] == synth.speaker_id_for(row["speaker"])
    speech = {n: i for n, i in ids_by_name.items() if not n.startswith("noise-")}
    assert len(speech) == 4 and len(set(speech.values())) == 4


def test_festival_speaks_in_the_same_layout(tmp_path: Path) -> None:
    _skip_without(("festival",))
    config = synth.SynthConfig(out_dir=tmp_path, words=("five",), clips_per_word=2,
                               unknown_words=(), silence_clips=0, engines=("festival",),
                               max_speakers=2, timbres_per_voice=2)
    summary = synth.synthesize_corpus(config)
    assert summary.per_engine == {"festival": 2}
    for row in _manifest(tmp_path):
        assert LAYOUT.match(row["path"])
        assert len(_samples(tmp_path / row["path"])) == 16000


def test_unknown_words_are_not_homophones_of_vocabulary_words() -> None:
    _skip_without(("espeak",))
    for accent in ("en-us", "en-gb"):
        def phonemes(words: tuple[str, ...], accent: str = accent) -> dict[str, str]:
            # One call per word: said alone, as the corpus says it.
            return {word: subprocess.run(["espeak-ng", "-q", "-x", "-v", accent, word],
                                         capture_output=True, text=True, check=True
                                         ).stdout.strip()
                    for word in words}
        vocabulary = set(phonemes(synth.VOCABULARY_WORDS).values())
        unknown = phonemes(synth.UNKNOWN_WORDS)
        clashes = {w: p for w, p in unknown.items() if p in vocabulary}
        assert not clashes, f"{accent}: {clashes}"
        assert phonemes(("too",))["too"] in vocabulary  # the check can fail: too == two
    assert len(set(synth.UNKNOWN_WORDS)) == len(synth.UNKNOWN_WORDS) >= 27 + 40
    assert not set(synth.UNKNOWN_WORDS) & set(synth.VOCABULARY_WORDS)
    assert not set(synth.UNKNOWN_WORDS) & set(synth.VOCABULARY_SOUNDALIKES)


def test_a_long_word_is_sped_up_and_the_speedup_recorded() -> None:
    word = np.sin(np.arange(18000) * 0.1)
    fitted, fit, speedup, cropped_ms = synth.fit_to_window(word)
    assert fit == "speedup" and len(fitted) <= 16000
    assert speedup == pytest.approx(18000 / 16000, rel=0.01) and cropped_ms == 0.0


def test_a_word_too_long_to_speed_up_is_cropped_honestly() -> None:
    word = np.sin(np.arange(30000) * 0.1)
    fitted, fit, speedup, cropped_ms = synth.fit_to_window(word)
    assert fit == "speedup+crop" and len(fitted) == 16000
    assert speedup == pytest.approx(synth.MAX_SPEEDUP, rel=0.01)
    assert cropped_ms == pytest.approx((30000 / synth.MAX_SPEEDUP - 16000) / 16, abs=1.0)
    assert abs(fitted[-1]) < 1e-9


def test_trim_keeps_the_word_and_a_little_padding() -> None:
    word = np.concatenate([np.zeros(8000), 0.5 * np.sin(np.arange(4000) * 0.2), np.zeros(9000)])
    trimmed = synth.trim_silence(word, 16000)
    assert 4000 <= len(trimmed) <= 4000 + 2 * (320 + 160)
    with pytest.raises(synth.SynthError):
        synth.trim_silence(np.zeros(16000), 16000)


def _command_args(out_dir: Path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    synth_command.add_arguments(parser)
    return parser.parse_args(["--out", str(out_dir), "--words", "two", "--clips-per-word", "2",
                              "--unknown-words", "none", "--silence-clips", "1",
                              "--engines", "espeak", "--max-speakers", "2", "--jobs", "1",
                              "--quiet", *extra])


def test_command_makes_a_corpus_and_replaces_it_only_when_asked(tmp_path: Path) -> None:
    _skip_without(("espeak",))
    out_dir = tmp_path / "corpus"
    assert synth_command.run(_command_args(out_dir)) == 0
    first = _files(out_dir)
    assert len([p for p in first if p.endswith(".wav")]) == 3
    assert synth_command.run(_command_args(out_dir)) == 2
    assert synth_command.run(_command_args(out_dir, "--overwrite")) == 0
    assert _files(out_dir) == first


def test_command_refuses_a_folder_that_is_not_a_corpus(tmp_path: Path) -> None:
    _skip_without(("espeak",))
    keep = tmp_path / "thesis.tex"
    keep.write_text("precious", encoding="utf-8")
    assert synth_command.run(_command_args(tmp_path, "--overwrite")) == 2
    assert keep.read_text(encoding="utf-8") == "precious"
    assert sorted(tmp_path.iterdir()) == [keep]
