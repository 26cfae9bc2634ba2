"""Time the speaker gate per utterance on one torch thread, quiet and beside a busy core.

    .venv/bin/python bench/speaker_gate_latency.py \
        --data ../shared/data/speech_commands_real --out bench/results/speaker_gate_latency.json

What is timed: ``SpeakerGate.decide`` (the node's call: encoder, cosine, AS-norm) on the
first --utterances clips (by file name) of evaluation set B (bench/speaker_gate_data.py),
each a 1 s Speech Commands clip like the node's 1 s gate window, against a profile
enrolled from 5 other clips. torch runs on one thread (as the node's latency figures
assume); BLAS is held to one thread by the encoder itself.

Two conditions per encoder setting, in alternating blocks of --block utterances so that
the shared machine's other work falls on both alike: ``quiet`` (nothing started by this
script) and ``one_burner`` (one ``yes > /dev/null`` process started here, stopped after
its block, which keeps one core of this 2-core machine busy). The load average is
recorded; "quiet" means only that this script adds nothing. Unless --no-pin, the gate runs
on the first core it may use and the burner on the second. ``gate_cpu`` is the calling
thread's CPU time (what the gate costs when it has a core to itself). With --realtime
the gate runs under SCHED_FIFO, so the machine's other jobs leave its core to it, while
the burner (normal priority) keeps the other core busy: on a shared machine that is the
nearest to "the gate has its core, the other one is busy".

Where the time goes: a second pass times the stages separately (volume normalisation +
WebRTC VAD trim, mel windows, LSTM network, normalisation against the cohort), and
resemblyzer's own functions for the first two (``resemblyzer_prepare``, and
``resemblyzer_mel`` on the trimmed audio), which the encoder repeats bit for bit.

Writes the JSON to --out and its table (.md) beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import torch  # noqa: E402
from speaker_gate_data import speaker_split  # noqa: E402
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder, load_waveforms  # noqa: E402
from traj_cnn.speaker.speaker_gate import (  # noqa: E402
    DEFAULT_WINDOW_SCHEME,
    SpeakerEncoder,
    SpeakerGate,
    VoiceProfile,
    native_bfloat16,
)

BUDGET_P95_MS = 10.0
CONDITIONS = ("quiet", "one_burner")
STAGES = ("prepare", "mel", "network", "normalise", "resemblyzer_prepare",
          "resemblyzer_mel")
DEFAULT_ENCODERS = "utterance/auto,partials/auto,utterance/float32,partials/float32"


def _default_priority() -> None:
    """In the burner's child process: the normal scheduler, nice 0."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _percentiles(values: list[float]) -> dict:
    return {"p50_ms": round(float(np.percentile(values, 50)), 2),
            "p95_ms": round(float(np.percentile(values, 95)), 2),
            "max_ms": round(float(np.max(values)), 2)}


def _volume_normalised(encoder: SpeakerEncoder, samples: np.ndarray) -> np.ndarray:
    """The encoder's input to the VAD trim (as SpeakerEncoder._prepared makes it)."""
    wav = (np.asarray(samples, np.float64) / 32768.0).astype(np.float32)
    return np.clip(encoder._audio.normalize_volume(wav, -30.0, increase_only=True), -1, 1)


def _stage_times(gate: SpeakerGate, samples: np.ndarray) -> dict[str, float]:
    """ms per stage of one decide() call, the stages called one by one (as decide does)."""
    encoder = gate.encoder
    times = {}
    with encoder._blas.limit(limits=1, user_api="blas"):  # as SpeakerEncoder.embed does
        start = time.perf_counter()
        prepared = encoder._prepared(samples)
        times["prepare"] = time.perf_counter() - start
        start = time.perf_counter()
        windows = encoder._windows(prepared)
        times["mel"] = time.perf_counter() - start
        start = time.perf_counter()
        embedding = encoder._embed_windows(windows)
        times["network"] = time.perf_counter() - start
        # What resemblyzer's own functions take for the same two stages (the encoder
        # repeats them bit for bit without their per-call set-up): volume normalisation
        # and VAD trim; the mel spectrogram of the trimmed audio (the utterance scheme's
        # input; partials pads it to 1.6 s first).
        start = time.perf_counter()
        encoder._audio.trim_long_silences(_volume_normalised(encoder, samples))
        times["resemblyzer_prepare"] = time.perf_counter() - start
        start = time.perf_counter()
        encoder._audio.wav_to_mel_spectrogram(prepared)
        times["resemblyzer_mel"] = time.perf_counter() - start
    start = time.perf_counter()
    raw = float(embedding @ gate.profile.embedding)
    gate.normaliser.normalise(raw, gate.profile_stats, embedding)
    times["normalise"] = time.perf_counter() - start
    return {key: value * 1000.0 for key, value in times.items()} | {
        "frames": float(windows.shape[0] * windows.shape[1])}


def measure(setting: str, waveforms: np.ndarray, block: int, burner_cpu: int | None
            ) -> dict:
    """Whole-gate and per-stage times of one encoder setting, quiet and with one burner."""
    scheme, _, precision = setting.partition("/")
    encoder = SpeakerEncoder(scheme, precision)
    profile = VoiceProfile.enroll(encoder, list(waveforms[:5]))
    gate = SpeakerGate(profile, encoder=encoder)
    trials = waveforms[5:]
    for samples in trials[:5]:  # first calls pay one-off allocations: not timed
        gate.decide(samples)
    total: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    cpu: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    stages: dict[str, dict[str, list[float]]] = {c: {s: [] for s in STAGES}
                                                 for c in CONDITIONS}
    frames: list[float] = []
    loads = {c: [] for c in CONDITIONS}
    for first in range(0, len(trials), block):
        for condition in CONDITIONS:
            burner = None
            if condition == "one_burner":
                burner = subprocess.Popen(  # at the default priority, whatever ours is
                    ["yes"], stdout=subprocess.DEVNULL, preexec_fn=_default_priority)
                if burner_cpu is not None:
                    os.sched_setaffinity(burner.pid, {burner_cpu})
                time.sleep(0.2)  # let it take its core
            try:
                loads[condition].append(os.getloadavg()[0])
                for samples in trials[first:first + block]:
                    start, start_cpu = time.perf_counter(), time.thread_time()
                    gate.decide(samples)
                    total[condition].append((time.perf_counter() - start) * 1000.0)
                    cpu[condition].append((time.thread_time() - start_cpu) * 1000.0)
                    parts = _stage_times(gate, samples)
                    for stage in STAGES:
                        stages[condition][stage].append(parts[stage])
                    if condition == "quiet":
                        frames.append(parts["frames"])
            finally:
                if burner is not None:
                    burner.terminate()
                    burner.wait(timeout=10)
    report = {"encoder": encoder.name, "utterances": len(trials),
              "network_frames_p50": float(np.percentile(frames, 50))}
    for condition in CONDITIONS:
        report[condition] = {
            "gate": _percentiles(total[condition]),
            "gate_cpu": _percentiles(cpu[condition]),
            "stages": {stage: _percentiles(stages[condition][stage]) for stage in STAGES},
            "load_average_1min_mean": round(float(np.mean(loads[condition])), 2),
            "within_budget": bool(np.percentile(total[condition], 95) <= BUDGET_P95_MS)}
    return report


def markdown(report: dict) -> str:
    """The tables of bench/results/speaker_gate_latency.md."""
    lines = [f"# Speaker gate latency (`{report['command']}`)", "",
             f"Whole gate (SpeakerGate.decide) per 1 s utterance, one torch thread, "
             f"{report['utterances']} clips; budget p95 <= {BUDGET_P95_MS:g} ms. "
             f"{report['machine']['processor']}, {report['machine']['cpu_count']} cores, "
             f"native bfloat16: {report['native_bfloat16']}; gate pinned to core "
             f"{report['gate_cpu']}, burner to {report['burner_cpu']}, gate "
             f"{'under SCHED_FIFO' if report['realtime'] else 'at normal priority'}.", "",
             "| encoder | quiet p50 / p95 | one burner p50 / p95 | its CPU time, burner: "
             "p50 / p95 | load (quiet, burner) |", "| --- | --- | --- | --- | --- |"]
    for row in report["settings"].values():
        quiet, busy = row["quiet"], row["one_burner"]
        lines.append(
            f"| {row['encoder']} | {quiet['gate']['p50_ms']} / {quiet['gate']['p95_ms']} ms | "
            f"{busy['gate']['p50_ms']} / {busy['gate']['p95_ms']} ms | "
            f"{busy['gate_cpu']['p50_ms']} / {busy['gate_cpu']['p95_ms']} ms | "
            f"{quiet['load_average_1min_mean']}, {busy['load_average_1min_mean']} |")
    lines += ["", "Where the time goes (quiet, p50 / p95 ms):", "",
              "| encoder | frames | " + " | ".join(STAGES) + " |",
              "| --- | --- |" + " --- |" * len(STAGES)]
    for row in report["settings"].values():
        parts = row["quiet"]["stages"]
        lines.append(f"| {row['encoder']} | {row['network_frames_p50']:.0f} | " + " | ".join(
            f"{parts[s]['p50_ms']} / {parts[s]['p95_ms']}" for s in STAGES) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Measure every setting and write the JSON and the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=pathlib.Path, required=True,
                        help="a Speech Commands-layout folder of real speakers")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="results JSON")
    parser.add_argument("--encoders", default=DEFAULT_ENCODERS,
                        help=f"comma-separated SCHEME/PRECISION (default {DEFAULT_ENCODERS})")
    parser.add_argument("--utterances", type=int, default=300)
    parser.add_argument("--block", type=int, default=50,
                        help="utterances per alternating quiet/burner block (default 50)")
    parser.add_argument("--realtime", action="store_true",
                        help="run the gate under SCHED_FIFO (needs root): on a shared "
                             "machine the others' jobs then leave the gate's core to it, "
                             "while the burner still loads the other core")
    parser.add_argument("--no-pin", action="store_true",
                        help="do not pin the gate and the burner to two different cores")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.realtime:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    # The gate on one core, the burner on another: "one core busy" means the other one.
    cores = sorted(os.sched_getaffinity(0))
    burner_cpu = None
    if len(cores) >= 2 and not args.no_pin:
        os.sched_setaffinity(0, {cores[0]})
        burner_cpu = cores[1]
    folder = SpeechCommandsFolder(args.data)
    members = set(speaker_split(folder)["B"])
    clips = sorted((c for c in folder.clips if c.speaker in members),
                   key=lambda clip: clip.relative_name)[:args.utterances + 5]
    waveforms = load_waveforms(clips)
    report = {"command": " ".join([pathlib.Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
              "protocol": " ".join(__doc__.split("\n\n")[1].split()),
              "budget_p95_ms": BUDGET_P95_MS, "default_window_scheme": DEFAULT_WINDOW_SCHEME,
              "utterances": len(waveforms) - 5, "torch_threads": torch.get_num_threads(),
              "native_bfloat16": native_bfloat16(),
              "gate_cpu": cores[0] if burner_cpu is not None else None,
              "burner_cpu": burner_cpu, "realtime": args.realtime,
              "machine": {"processor": platform.processor() or platform.machine(),
                          "cpu_count": os.cpu_count(), "python": platform.python_version(),
                          "torch": torch.__version__},
              "settings": {}}
    started = time.perf_counter()
    for setting in (item.strip() for item in args.encoders.split(",")):
        report["settings"][setting] = measure(setting, waveforms, args.block, burner_cpu)
        row = report["settings"][setting]
        print(f"{row['encoder']}: quiet {row['quiet']['gate']}, one burner "
              f"{row['one_burner']['gate']}", flush=True)
    report["wall_s"] = round(time.perf_counter() - started, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(markdown(report))
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
