"""The speaker gate: profiles, the GE2E encoder, the gate's decisions and `speech-hand enroll`.

Voices come from two offline TTS engines (espeak-ng and flite, skipped with a message
when not installed) and, where ../shared is present, from real Speech Commands speakers.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess

import numpy as np
import pytest
import torch
from traj_cnn.cli import enroll_command
from traj_cnn.datasets.speech_commands import read_wav
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import to_mono_16k
from traj_cnn.speaker import speaker_gate
from traj_cnn.speaker.speaker_cohort import (
    Cohort,
    ScoreNormaliser,
    as_norm,
    cohort_speakers,
    default_cohort_path,
)
from traj_cnn.speaker.speaker_gate import (
    DEFAULT_THRESHOLDS,
    EMBEDDING_SIZE,
    EXPECTED_RATES,
    NoVoiceError,
    SpeakerEncoder,
    SpeakerGate,
    VoiceProfile,
    default_threshold,
    enrollment_quality,
    leave_one_out_scores,
    mean_embedding,
    mutual_scores,
)

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[3]
REAL_DATA = REPO / ".." / "shared" / "data" / "speech_commands_real"
BENCH_RESULT = REPO / "bench" / "results" / "speaker_gate.json"
WORDS = ("zero", "one", "two", "three", "four", "five", "on", "off")
VOICES = {  # two clearly different voices: a male formant synthesizer, a female diphone one
    "espeak": lambda word, path: ["espeak-ng", "-v", "en-us", "-w", str(path), word],
    "flite": lambda word, path: ["flite", "-voice", "slt", "-t", word, "-o", str(path)],
}


def _int16(path: pathlib.Path) -> np.ndarray:
    samples, rate = read_wav(path)
    return np.clip(np.rint(to_mono_16k(samples, rate)), -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def encoder() -> SpeakerEncoder:
    return SpeakerEncoder()


@pytest.fixture(scope="module")
def voices(tmp_path_factory) -> pathlib.Path:
    """A Speech Commands-layout folder: <word>/<voice>_nohash_0.wav for both voices."""
    for program in ("espeak-ng", "flite"):
        if shutil.which(program) is None:
            pytest.skip(f"{program} is not installed (Debian: apt-get install espeak-ng flite)")
    root = tmp_path_factory.mktemp("voices")
    for word in WORDS:
        (root / word).mkdir()
        for voice, command in VOICES.items():
            subprocess.run(command(word, root / word / f"{voice}_nohash_0.wav"), check=True,
                           capture_output=True, timeout=30)
    return root


def _voice(root: pathlib.Path, voice: str) -> list[np.ndarray]:
    return [_int16(root / word / f"{voice}_nohash_0.wav") for word in WORDS]


def _unit(vector: np.ndarray) -> np.ndarray:
    return (vector / np.linalg.norm(vector)).astype(np.float32)


def _profile(**changes) -> VoiceProfile:
    rng = np.random.default_rng(3)
    voice = rng.random(EMBEDDING_SIZE)
    enrollment = np.array([_unit(voice + 0.2 * rng.random(EMBEDDING_SIZE)) for _ in range(5)])
    fields = dict(embedding=mean_embedding(enrollment),
                  encoder_name="resemblyzer-ge2e/partials/float32",
                  encoder_version="0.1.4+0123456789abcdef", threshold=2.5, n_utterances=5,
                  created="2026-01-02T03:04:05+00:00", source="test", enrollment=enrollment)
    fields.update(changes)
    return VoiceProfile(**fields)


def _format_1(profile: VoiceProfile, threshold: float = 0.791) -> dict:
    """The profile as the format-1 writer (before cohort normalisation) wrote it."""
    return {"format": "speech_hand_voice_profile", "format_version": 1,
            "encoder_name": profile.encoder_name, "encoder_version": profile.encoder_version,
            "threshold": threshold, "n_utterances": profile.n_utterances,
            "created": profile.created, "source": profile.source,
            "embedding": [float(x) for x in profile.embedding]}


def test_profile_round_trips_through_its_json_file(tmp_path):
    profile = _profile()
    path = profile.save(tmp_path / "deep" / "voice_profile.json")
    again = VoiceProfile.load(path)
    np.testing.assert_array_equal(again.embedding, profile.embedding)
    assert (again.encoder_name, again.encoder_version, again.threshold, again.n_utterances,
            again.created, again.source) == (profile.encoder_name, profile.encoder_version,
                                             2.5, 5, profile.created, "test")
    np.testing.assert_allclose(again.enrollment, profile.enrollment, atol=1e-6)
    assert again.format_version == 2 and again.notes == []
    assert not list(path.parent.glob(".voice_profile.*"))  # no temporary left behind


def test_missing_profile_is_an_error_naming_enroll(tmp_path):
    with pytest.raises(TrajCnnError, match="does not exist.*speech-hand enroll"):
        VoiceProfile.load(tmp_path / "nothing.json")


@pytest.mark.parametrize("corrupt", [
    lambda data: "{not json",
    lambda data: json.dumps({**data, "format": "something_else"}),
    lambda data: json.dumps({key: v for key, v in data.items() if key != "threshold"}),
    lambda data: json.dumps({**data, "embedding": data["embedding"][:10]}),
    lambda data: json.dumps({**data, "embedding": [2 * x for x in data["embedding"]]}),
    lambda data: json.dumps({**data, "threshold": 25.0}),
    lambda data: json.dumps({**data, "threshold": 0.791}),
    lambda data: json.dumps({**data, "score": "cosine"}),
    lambda data: json.dumps({**data, "enrollment": data["enrollment"][:4]}),
    lambda data: json.dumps({**data, "embedding": data["enrollment"][0]}),
    lambda data: json.dumps({**data, "n_utterances": 0}),
    lambda data: json.dumps({**data, "format_version": 99}),
    lambda data: json.dumps([1, 2, 3]),
])
def test_corrupt_profile_is_an_error_naming_enroll(tmp_path, corrupt):
    path = tmp_path / "voice_profile.json"
    path.write_text(corrupt(_profile().to_json()))
    with pytest.raises(TrajCnnError, match="corrupt.*speech-hand enroll"):
        VoiceProfile.load(path)


def test_profile_of_another_encoder_version_is_refused(encoder):
    with pytest.raises(TrajCnnError, match="re-enroll"):
        SpeakerGate(_profile(encoder_name=encoder.name))  # version 0123456789abcdef
    with pytest.raises(TrajCnnError, match="re-enroll"):
        SpeakerGate(_profile(encoder_name="another-model/partials/float32"))


def test_threshold_outside_the_normalised_range_is_refused(encoder):
    profile = _profile(encoder_name=encoder.name, encoder_version=encoder.version)
    for wrong in (0.0, 0.791):  # 0.791: a cosine threshold from before normalisation
        with pytest.raises(TrajCnnError, match=r"\[1, 20\].*cosine thresholds"):
            SpeakerGate(profile, threshold=wrong, encoder=encoder)
    gate = SpeakerGate(profile, encoder=encoder)
    with pytest.raises(TrajCnnError, match="normalised score"):
        gate.set_threshold(25.0)
    assert gate.threshold == 2.5  # a refused value changes nothing
    gate.set_threshold(3.0)
    assert gate.threshold == 3.0


def test_format_1_profile_still_loads_at_the_default_threshold_and_says_so(tmp_path,
                                                                           encoder):
    old = _profile(encoder_name=encoder.name, encoder_version=encoder.version)
    path = tmp_path / "voice_profile.json"
    path.write_text(json.dumps(_format_1(old)))
    profile = VoiceProfile.load(path)
    assert profile.format_version == 1 and profile.enrollment is None
    np.testing.assert_allclose(profile.embedding, old.embedding)
    assert profile.threshold == default_threshold(encoder.name.partition("/")[2], 5)
    assert len(profile.notes) == 1
    assert "format 1" in profile.notes[0] and "0.791 does not apply" in profile.notes[0]
    assert "speech-hand enroll --overwrite" in profile.notes[0]
    assert profile.quality() is None
    gate = SpeakerGate(profile, encoder=encoder)  # the centroid is all AS-norm needs
    assert gate.decide(np.zeros(16000, np.int16)).accepted is False
    with pytest.raises(TrajCnnError, match="re-enroll"):
        profile.save(tmp_path / "again.json")


@pytest.mark.parametrize("change, message", [
    (dict(threshold=1.5), "threshold must be in"),
    (dict(format_version=3), "format version 3, this build reads 1 and 2"),
])
def test_format_1_profile_that_is_broken_or_newer_is_refused_clearly(tmp_path, change,
                                                                     message):
    path = tmp_path / "voice_profile.json"
    path.write_text(json.dumps({**_format_1(_profile()), **change}))
    with pytest.raises(TrajCnnError, match=f"corrupt.*{message}.*speech-hand enroll"):
        VoiceProfile.load(path)


def test_gate_scores_are_the_cosine_and_its_as_norm_against_the_cohort(encoder, voices):
    rng = np.random.default_rng(5)
    cohort = Cohort(np.array([_unit(rng.random(EMBEDDING_SIZE)) for _ in range(50)]),
                    encoder.window_scheme, encoder.version, "float32", 50)
    own = _voice(voices, "espeak")
    profile = VoiceProfile.enroll(encoder, own[:5])
    gate = SpeakerGate(profile, encoder=encoder, cohort=cohort, top_k=10)
    decision = gate.decide(own[6])
    embedding = encoder.embed(own[6]).astype(np.float64)
    raw = float(embedding @ profile.embedding)
    assert decision.raw_score == pytest.approx(raw, abs=1e-6)
    normaliser = ScoreNormaliser(cohort, 10)
    side, test = normaliser.stats(profile.embedding), normaliser.stats(embedding)
    assert decision.score == pytest.approx(
        float(as_norm(raw, side.mean, side.std, test.mean, test.std)), rel=1e-5)
    assert decision.accepted == (decision.score >= gate.threshold)


def test_cohort_of_another_encoder_is_refused(encoder):
    profile = _profile(encoder_name=encoder.name, encoder_version=encoder.version)
    cohort = Cohort(np.eye(4, EMBEDDING_SIZE), encoder.window_scheme, "0.0.1+other",
                    "float32", 4)
    with pytest.raises(TrajCnnError, match="rebuild it with bench/speaker_cohort.py"):
        SpeakerGate(profile, encoder=encoder, cohort=cohort)


def test_shipped_thresholds_and_rates_are_the_benchmarks():
    if not BENCH_RESULT.is_file():
        pytest.skip(f"{BENCH_RESULT} not found (installed package without the repository)")
    shipped = json.loads(BENCH_RESULT.read_text())["shipped"]
    assert {s: {int(k): v["threshold"] for k, v in t.items()} for s, t in shipped.items()
            } == DEFAULT_THRESHOLDS
    assert {s: {int(k): (v["test_false_accept"], v["test_false_reject"])
                for k, v in t.items()} for s, t in shipped.items()} == EXPECTED_RATES


def test_default_threshold_rises_with_the_clip_count_between_the_evaluated_ones():
    table = DEFAULT_THRESHOLDS["partials/float32"]
    assert default_threshold("partials/float32", 5) == table[5]
    assert table[5] < default_threshold("partials/float32", 7) < table[10]
    assert default_threshold("partials/float32", 40) == table[10]
    with pytest.raises(TrajCnnError, match="no evaluated threshold"):
        default_threshold("other/float32", 5)


def _spread_set(cosine: float, n: int = 6, seed: int = 0) -> np.ndarray:
    """n unit embeddings whose mutual cosines are all ``cosine`` (a shared part plus
    orthogonal private parts)."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.normal(size=(EMBEDDING_SIZE, n + 1)))
    shared, private = basis[:, 0], basis[:, 1:].T
    return np.sqrt(cosine) * shared + np.sqrt(1 - cosine) * private


def test_mutual_scores_are_every_pair():
    matrix = _spread_set(0.8, n=4)
    scores = mutual_scores(matrix)
    assert scores.shape == (6,)
    np.testing.assert_allclose(scores, 0.8, atol=1e-9)


@pytest.mark.parametrize("cosine, verdict", [(0.9, "good"), (0.76, "good"),
                                             (0.72, "spread"), (0.6, "too_spread")])
def test_enrollment_quality_judges_the_spread_of_the_clips(cosine, verdict):
    quality = enrollment_quality(_spread_set(cosine))
    assert quality.mutual_mean == pytest.approx(cosine, abs=1e-9)
    assert quality.mutual_min == pytest.approx(cosine, abs=1e-9)
    assert quality.verdict == verdict
    assert quality.n_utterances == 6 and len(quality.leave_one_out) == 6
    assert verdict.replace("_", " ") in quality.summary()


def test_enrollment_quality_levels_are_the_documented_ones():
    assert (speaker_gate.SPREAD_REFUSE_MUTUAL, speaker_gate.SPREAD_WARN_MUTUAL) == (0.65, 0.75)


def test_profile_quality_comes_from_its_enrollment_clips():
    profile = _profile(enrollment=_spread_set(0.7, n=5), embedding=mean_embedding(
        _spread_set(0.7, n=5)))
    assert profile.quality().verdict == "spread"


def test_embedding_is_unit_norm_and_deterministic(encoder, voices):
    samples = _voice(voices, "espeak")[0]
    first = encoder.embed(samples)
    assert first.shape == (EMBEDDING_SIZE,) and first.dtype == np.float32
    assert np.linalg.norm(first) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(encoder.embed(samples), first)
    np.testing.assert_array_equal(SpeakerEncoder(encoder.window_scheme,
                                                 encoder.precision).embed(samples), first)
    float_input = encoder.embed(samples.astype(np.float32) / 32768.0)
    assert float(first @ float_input) > 0.999  # int16 counts and +-1.0 floats are one scale


def test_partials_scheme_matches_resemblyzers_own_embed_utterance(voices):
    encoder = SpeakerEncoder("partials", "float32")
    samples = _voice(voices, "flite")[1]
    ours = encoder.embed(samples)
    encoder.load()
    theirs = encoder._network.embed_utterance(encoder._prepared(samples))
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def _front_end_inputs(voices: pathlib.Path) -> list[np.ndarray]:
    """Volume-normalised float audio as the encoder's VAD sees it: TTS words, noise of
    several lengths, and real clips where ../shared is present."""
    from resemblyzer import audio

    clips = [samples / 32768.0 for voice in VOICES for samples in _voice(voices, voice)]
    rng = np.random.default_rng(7)
    clips += [rng.normal(0.0, 0.1, n) for n in (1600, 1601, 4799, 16000, 25600, 31234)]
    clips += [_int16(path) / 32768.0 for path in sorted(REAL_DATA.glob("*/*_nohash_0.wav"))
              [:60:3]] if REAL_DATA.is_dir() else []
    return [np.clip(audio.normalize_volume(np.asarray(c, np.float32), -30,
                                           increase_only=True), -1.0, 1.0) for c in clips]


def test_vad_trim_and_mel_are_bit_identical_to_resemblyzers(voices):
    from resemblyzer import audio

    for wav in _front_end_inputs(voices):
        trimmed = speaker_gate._trim_long_silences(wav)
        np.testing.assert_array_equal(trimmed, audio.trim_long_silences(wav))
        for signal in (wav, trimmed):
            if signal.size > 200:
                np.testing.assert_array_equal(speaker_gate._mel_spectrogram(signal),
                                              audio.wav_to_mel_spectrogram(signal))


def test_utterance_scheme_is_resemblyzers_network_on_its_own_front_end(voices):
    from resemblyzer import audio

    encoder = SpeakerEncoder("utterance", "float32")
    encoder.load()
    for samples in _voice(voices, "espeak")[:3]:
        wav = np.clip(audio.normalize_volume((samples / 32768.0).astype(np.float32), -30,
                                             increase_only=True), -1.0, 1.0)
        mel = audio.wav_to_mel_spectrogram(audio.trim_long_silences(wav))
        with torch.inference_mode():
            theirs = encoder._network(torch.from_numpy(mel[None])).numpy()[0]
        np.testing.assert_allclose(encoder.embed(samples), theirs, atol=1e-6)


def test_default_encoder_is_the_utterance_scheme_with_evaluated_thresholds():
    encoder = SpeakerEncoder()
    assert encoder.window_scheme == speaker_gate.DEFAULT_WINDOW_SCHEME == "utterance"
    assert encoder.name.partition("/")[2] in DEFAULT_THRESHOLDS
    for setting, (fa, fr) in ((s, EXPECTED_RATES[s][5]) for s in DEFAULT_THRESHOLDS):
        assert fa <= 0.03 and fr <= 0.10, setting  # the target, k = 5


def test_gate_cpu_time_per_utterance_is_far_inside_a_generous_bound(encoder, voices):
    """The budget is 10 ms p95 (bench/speaker_gate_latency.py measures it); this only
    catches a gross regression (BLAS threads, a per-call weight cast, the slow LSTM path
    took 15-60 ms) and times the calling thread's CPU, not the wall clock, so a busy
    machine cannot fail it."""
    import time

    gate = SpeakerGate(VoiceProfile.enroll(encoder, _voice(voices, "espeak")[:5]),
                       encoder=encoder)
    second = np.zeros(16000, np.int16)
    word = _voice(voices, "flite")[0][:16000]
    second[:word.size] = word
    gate.decide(second)
    times = []
    for _ in range(9):
        start = time.thread_time()
        gate.decide(second)
        times.append((time.thread_time() - start) * 1000.0)
    assert float(np.median(times)) < 40.0, times


def test_new_profile_records_its_cohort_and_the_gate_keeps_its_threshold(encoder, voices,
                                                                        tmp_path):
    profile = VoiceProfile.enroll(encoder, _voice(voices, "espeak")[:5])
    shipped = Cohort.load(default_cohort_path(encoder.window_scheme)).digest
    assert profile.cohort == shipped
    loaded = VoiceProfile.load(profile.save(tmp_path / "voice_profile.json"))
    assert loaded.cohort == shipped
    gate = SpeakerGate(loaded, encoder=encoder)
    assert gate.threshold == profile.threshold and loaded.notes == []


def _earlier_profile(encoder: SpeakerEncoder, voices: pathlib.Path, tmp_path: pathlib.Path,
                     threshold: float) -> VoiceProfile:
    """A format-2 profile as written before profiles recorded their cohort."""
    data = VoiceProfile.enroll(encoder, _voice(voices, "espeak")[:5]).to_json()
    del data["cohort"]
    data["threshold"] = threshold
    path = tmp_path / "voice_profile.json"
    path.write_text(json.dumps(data))
    return VoiceProfile.load(path)


def test_earlier_profile_at_the_earlier_default_gets_todays_default(encoder, voices,
                                                                    tmp_path):
    setting = encoder.name.partition("/")[2]
    old = speaker_gate.PREVIOUS_DEFAULT_THRESHOLDS[setting][5]
    profile = _earlier_profile(encoder, voices, tmp_path, old)
    assert profile.cohort == "" and profile.notes == []
    gate = SpeakerGate(profile, encoder=encoder)
    assert gate.threshold == default_threshold(setting, 5) != old
    assert len(profile.notes) == 1 and "earlier score-normalisation cohort" in \
        profile.notes[0]


def test_earlier_profile_with_its_own_threshold_keeps_it_and_says_so(encoder, voices,
                                                                     tmp_path):
    profile = _earlier_profile(encoder, voices, tmp_path, 3.3)
    gate = SpeakerGate(profile, encoder=encoder)
    assert gate.threshold == 3.3
    assert len(profile.notes) == 1 and "may pass more or fewer" in profile.notes[0]
    assert "speech-hand enroll --overwrite" in profile.notes[0]


def test_profile_with_a_malformed_cohort_field_is_refused(encoder, voices, tmp_path):
    data = VoiceProfile.enroll(encoder, _voice(voices, "espeak")[:5]).to_json()
    data["cohort"] = 12
    path = tmp_path / "voice_profile.json"
    path.write_text(json.dumps(data))
    with pytest.raises(TrajCnnError, match="corrupt.*cohort"):
        VoiceProfile.load(path)


def test_silence_scores_zero_and_is_rejected(encoder):
    profile = _profile(encoder_name=encoder.name, encoder_version=encoder.version)
    gate = SpeakerGate(profile, encoder=encoder)
    with pytest.raises(NoVoiceError):
        encoder.embed(np.zeros(16000, dtype=np.int16))
    for silent in (np.zeros(16000, dtype=np.int16), np.full(100, 1000, dtype=np.int16)):
        decision = gate.decide(silent)  # digital silence; 6 ms, too short
        assert (decision.accepted, decision.raw_score, decision.score) == (
            False, 0.0, float("-inf"))


def test_gate_accepts_the_enrolled_voice_and_rejects_another(encoder, voices):
    own, other = _voice(voices, "espeak"), _voice(voices, "flite")
    gate = SpeakerGate(VoiceProfile.enroll(encoder, own[:5]), encoder=encoder)
    assert gate.threshold == default_threshold(encoder.name.partition("/")[2], 5)
    genuine = [gate.accept(samples) for samples in own[5:]]
    impostor = [gate.accept(samples) for samples in other[5:]]
    assert all(accepted for accepted, _ in genuine), genuine
    assert not any(accepted for accepted, _ in impostor), impostor
    assert max(score for _, score in impostor) < min(score for _, score in genuine)


def test_gate_on_real_speakers_it_never_met_passes_few_others():
    """Eight real speakers outside the cohort, each enrolled from 5 clips: their next 10
    clips are genuine, 10 clips of each of the other seven impostors (80 and 560 trials).
    The evaluated rates are FA ~2.7 %, FR ~6 % (bench/results/speaker_gate.json); the
    bounds are three times that, loose enough for eight speakers, tight enough to catch
    a broken normalisation or threshold."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real Speech Commands clips not found at {REAL_DATA} (../shared absent)")
    encoder = SpeakerEncoder()
    met = set(cohort_speakers(default_cohort_path(encoder.window_scheme)))
    files: dict[str, list[pathlib.Path]] = {}
    for path in sorted(REAL_DATA.glob("*/*_nohash_*.wav"), key=lambda p: p.name):
        files.setdefault(path.name.split("_")[0], []).append(path)
    speakers = sorted(s for s, paths in files.items() if len(paths) >= 15 and s not in met)[:8]
    assert len(speakers) == 8
    embeddings = {s: [encoder.embed(_int16(path)) for path in files[s][:15]] for s in speakers}
    false_rejects = false_accepts = 0
    for speaker in speakers:
        gate = SpeakerGate(VoiceProfile.from_embeddings(encoder, embeddings[speaker][:5]),
                           encoder=encoder)

        def accepted(embedding: np.ndarray, gate: SpeakerGate = gate) -> bool:
            raw = float(embedding @ gate.profile.embedding)
            return gate.normaliser.normalise(raw, gate.profile_stats, embedding) >= \
                gate.threshold

        false_rejects += sum(not accepted(e) for e in embeddings[speaker][5:])
        false_accepts += sum(accepted(e) for other in speakers if other != speaker
                             for e in embeddings[other][:10])
    assert false_rejects <= 16, f"{false_rejects} of 80 genuine trials rejected"
    assert false_accepts <= 56, f"{false_accepts} of 560 impostor trials accepted"


def test_leave_one_out_flags_the_odd_utterance_out():
    rng = np.random.default_rng(0)
    voice = rng.random(EMBEDDING_SIZE)
    same = [voice + 0.1 * rng.random(EMBEDDING_SIZE) for _ in range(4)]
    odd = rng.random(EMBEDDING_SIZE)
    matrix = np.array([v / np.linalg.norm(v) for v in [*same, odd]])
    scores = leave_one_out_scores(matrix)
    assert int(np.argmin(scores)) == 4 and scores[4] < scores[:4].min() - 0.05


def _enroll_args(**options) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    enroll_command.add_arguments(parser)
    argv = []
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    return parser.parse_args(argv)


def test_enroll_from_folder_needs_a_speaker_when_it_holds_several(voices, tmp_path, capsys):
    out = tmp_path / "voice_profile.json"
    assert enroll_command.run(_enroll_args(from_folder=voices, out=out)) == 2
    assert "--speaker" in capsys.readouterr().err and not out.exists()


def test_enroll_from_folder_writes_a_profile_that_gates_that_speaker(
        encoder, voices, tmp_path, capsys):
    out = tmp_path / "config" / "voice_profile.json"
    args = _enroll_args(from_folder=voices, speaker="espeak", out=out)
    assert enroll_command.run(args) == 0
    assert "wrote voice profile" in capsys.readouterr().out
    profile = VoiceProfile.load(out)
    assert profile.n_utterances == len(WORDS)
    assert profile.threshold == default_threshold(profile.encoder_name.partition("/")[2],
                                                  len(WORDS))
    gate = SpeakerGate(profile)
    assert gate.score(_voice(voices, "espeak")[2]) > gate.score(_voice(voices, "flite")[2])
    assert enroll_command.run(args) == 2  # exists: needs --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           overwrite=True, threshold=3.0)) == 0
    assert VoiceProfile.load(out).threshold == 3.0


def test_enroll_from_folder_of_an_unknown_speaker_lists_the_speakers(voices, tmp_path,
                                                                     capsys):
    args = _enroll_args(from_folder=voices, speaker="nobody", out=tmp_path / "p.json")
    assert enroll_command.run(args) == 2
    assert "espeak (8 files)" in capsys.readouterr().err


class FakeSoundDevice:
    """sounddevice's recording calls, playing back prepared recordings at 48 kHz."""

    PortAudioError = type("PortAudioError", (Exception,), {})

    def __init__(self, recordings: list[np.ndarray]) -> None:
        self.recordings = list(recordings)
        self.rates: list[int] = []

    def query_devices(self, device, kind):
        return {"name": "fake mic", "default_samplerate": 48000.0}

    def check_input_settings(self, **settings):
        raise self.PortAudioError("16 kHz not supported")

    def rec(self, frames, samplerate, channels, dtype, device):
        self.rates.append(samplerate)
        audio = np.zeros((frames, channels), dtype=np.int16)
        clip = self.recordings.pop(0)
        audio[24000:24000 + clip.size, 0] = clip[: frames - 24000]
        return audio

    def wait(self):
        pass


def _at_48k(samples: np.ndarray) -> np.ndarray:
    return np.repeat(samples, 3)  # crude but audible: the level test only needs energy


def test_record_cuts_the_loudest_second_at_16k(voices):
    words = _voice(voices, "espeak")[:3]
    backend = FakeSoundDevice([_at_48k(w) for w in words])
    clips, said = enroll_command.record_utterances(3, "", 2.0, prompt=lambda text: None,
                                                   backend=backend)
    assert backend.rates == [48000] * 3 and said == ["zero", "one", "two"]
    assert all(clip.dtype == np.int16 and clip.size == 16000 for clip in clips)
    for clip, word in zip(clips, words, strict=True):  # the word, not the silence around it
        assert np.sum(clip.astype(float) ** 2) > 0.9 * np.sum(word.astype(float) ** 2)


def test_record_asks_again_when_too_quiet_and_gives_up_after_three_tries():
    quiet = np.full(16000, 3, dtype=np.int16)
    backend = FakeSoundDevice([_at_48k(quiet)] * 3)
    with pytest.raises(TrajCnnError, match="no word heard"):
        enroll_command.record_utterances(3, "", 2.0, prompt=lambda text: None,
                                         backend=backend)
    assert len(backend.rates) == 3


def test_record_without_a_terminal_says_to_use_a_folder():
    def no_terminal(text):
        raise EOFError

    with pytest.raises(TrajCnnError, match="--from-folder"):
        enroll_command.record_utterances(3, "", 2.0, prompt=no_terminal,
                                         backend=FakeSoundDevice([]))


def test_enroll_record_writes_a_profile(voices, tmp_path, monkeypatch, capsys):
    words = _voice(voices, "flite")[:4]
    monkeypatch.setattr(enroll_command, "_sounddevice",
                        lambda: FakeSoundDevice([_at_48k(w) for w in words]))
    monkeypatch.setattr("builtins.input", lambda text: "")
    out, saved = tmp_path / "voice_profile.json", tmp_path / "recordings"
    args = _enroll_args(record=4, out=out, save_recordings=saved)
    assert enroll_command.run(args) == 0, capsys.readouterr().err
    assert VoiceProfile.load(out).n_utterances == 4
    assert sorted(p.relative_to(saved).as_posix() for p in saved.rglob("*.wav")) == [
        "one/user_nohash_0.wav", "three/user_nohash_0.wav", "two/user_nohash_0.wav",
        "zero/user_nohash_0.wav"]


def test_enroll_reports_the_spread_and_the_rates_per_clip_count(voices, tmp_path, capsys):
    out = tmp_path / "voice_profile.json"
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak",
                                           out=out)) == 0
    printed = capsys.readouterr().out
    quality = VoiceProfile.load(out).quality()
    assert f"mutual scores mean {quality.mutual_mean:.3f}" in printed
    for k in (3, 5, 10):
        assert f"{k} clips: " in printed
    assert "enroll --add --record 2" in printed  # 8 clips: two more reach 10


def test_enroll_refuses_a_profile_too_spread_to_be_reliable(voices, tmp_path, capsys,
                                                           monkeypatch):
    # Levels above any real set's spread make the TTS voice's clips "too spread".
    monkeypatch.setattr(speaker_gate, "SPREAD_REFUSE_MUTUAL", 0.999)
    monkeypatch.setattr(speaker_gate, "SPREAD_WARN_MUTUAL", 0.9995)
    out = tmp_path / "voice_profile.json"
    args = dict(from_folder=voices, speaker="espeak", out=out)
    assert enroll_command.run(_enroll_args(**args)) == 2
    error = capsys.readouterr().err
    assert "too spread" in error and "re-record" in error and "--accept-spread" in error
    assert not out.exists()
    assert enroll_command.run(_enroll_args(**args, accept_spread=True)) == 0
    assert "kept because of --accept-spread" in capsys.readouterr().out and out.exists()


def test_enroll_warns_on_a_spread_profile_and_writes_it(voices, tmp_path, capsys,
                                                        monkeypatch):
    monkeypatch.setattr(speaker_gate, "SPREAD_WARN_MUTUAL", 0.999)
    out = tmp_path / "voice_profile.json"
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak",
                                           out=out)) == 0
    assert "warning: the clips are spread" in capsys.readouterr().out and out.exists()


def test_enroll_add_appends_clips_to_the_existing_profile(voices, tmp_path, capsys):
    folder = tmp_path / "takes"
    for word in WORDS[:3]:
        (folder / word).mkdir(parents=True)
        shutil.copy(voices / word / "espeak_nohash_0.wav", folder / word / "user_nohash_0.wav")
    out = tmp_path / "voice_profile.json"
    assert enroll_command.run(_enroll_args(from_folder=folder, out=out)) == 0
    first = VoiceProfile.load(out)
    assert first.n_utterances == 3
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           add=True)) == 0, capsys.readouterr().err
    grown = VoiceProfile.load(out)
    assert grown.n_utterances == 3 + len(WORDS)
    np.testing.assert_allclose(grown.enrollment[:3], first.enrollment, atol=1e-6)
    assert grown.threshold == default_threshold(grown.encoder_name.partition("/")[2], 11)
    assert "added folder" in grown.source


def test_enroll_add_keeps_the_profiles_window_scheme_unless_told(voices, tmp_path, capsys):
    """A partials profile (the default before) grows with partials embeddings: the
    default scheme changed, the profile's did not."""
    out = tmp_path / "voice_profile.json"
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           window_scheme="partials",
                                           precision="float32")) == 0
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           add=True)) == 0, capsys.readouterr().err
    grown = VoiceProfile.load(out)
    assert grown.encoder_name == "resemblyzer-ge2e/partials/float32"
    assert grown.n_utterances == 2 * len(WORDS)
    capsys.readouterr()
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           add=True, window_scheme="utterance")) == 2
    assert "same --window-scheme/--precision" in capsys.readouterr().err


def test_enroll_add_to_a_format_1_profile_says_to_start_anew(voices, tmp_path, capsys,
                                                             encoder):
    out = tmp_path / "voice_profile.json"
    out.write_text(json.dumps(_format_1(_profile(encoder_name=encoder.name,
                                                 encoder_version=encoder.version))))
    assert enroll_command.run(_enroll_args(from_folder=voices, speaker="espeak", out=out,
                                           add=True)) == 2
    assert "--overwrite instead of --add" in capsys.readouterr().err


def test_enroll_help_says_its_spread_limits_in_numbers():
    """Issue 37: the help printed constant names a user cannot look up."""
    from traj_cnn.speaker import speaker_gate

    text = enroll_command.__doc__
    assert "SPREAD_" not in text
    assert f"below a mean of {speaker_gate.SPREAD_WARN_MUTUAL}" in text
    assert f"below {speaker_gate.SPREAD_REFUSE_MUTUAL} it writes" in text
