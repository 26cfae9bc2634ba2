"""Evaluate the speaker gate on Speech Commands speakers it has never met.

    .venv/bin/python bench/speaker_gate_eval.py \
        --data ../shared/data/speech_commands_real --out bench/results/speaker_gate.json

Protocol (speaker-grouped; speaker hash = identity). bench/speaker_gate_data.py splits
the folder's speakers into three disjoint sets: the cohort (the normalisation's impostor
voices, shipped in the package by bench/speaker_cohort.py), set A and set B. In a set,
every speaker with more than k clips is enrolled from k of their clips drawn at random
(--repeats times, independent draws); their other clips are the genuine trials, and every
clip of every other speaker of the set is an impostor trial. A threshold is chosen on
one set and false accept (FA) / false reject (FR) are reported at it on the other, so
neither the cohort nor the threshold has met the reported speakers; both folds (A->B,
B->A) are given, A->B is the headline and its threshold ships as the default. Rule for
choosing a threshold: min max(FA / 3 %, FR / 10 %) on the tuning set (the same share of
both goal budgets). Scores: raw cosine, and AS-norm against the shipped cohort
(traj_cnn.speaker.speaker_cohort); z-, t- and plain s-norm are the levers compared.

Same room: the headline is also scored with every clip (enrollment, genuine, impostor)
passed through one simulated room, microphone and noise (speaker_gate_data.simulate_room)
at the threshold chosen on clean set A.

Enrollment quality: per profile, the mean of the enrollment clips' mutual cosines; its
effect on each profile's FR is tabulated on set A, which sets the enroll command's warn
and refuse levels, and reported on B.

Cohort variants: the clean cohort (as shipped before) against cohorts that also hold
the cohort clips through other simulated rooms (speaker_gate_data.COHORT_ROOMS, never
the test room), each with its threshold tuned on clean set A; the shipped cohort is the
clean clips plus one room copy each (bench/speaker_cohort.py). Latency is
bench/speaker_gate_latency.py's.

Writes the JSON to --out, its tables (.md) and the DET plot (.png) beside it.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import torch  # noqa: E402
from speaker_gate_data import (  # noqa: E402
    COHORT_ROOMS,
    DEFAULT_CACHE,
    cached_embeddings,
    cohort_matrix,
    cohort_room_embeddings,
    cohort_rows,
    speaker_split,
)
from traj_cnn.datasets.speech_commands import SpeechCommandsFolder  # noqa: E402
from traj_cnn.speaker.speaker_cohort import (  # noqa: E402
    DEFAULT_TOP_K,
    Cohort,
    as_norm,
    cohort_speakers,
    default_cohort_path,
    top_k_stats,
)
from traj_cnn.speaker.speaker_gate import (  # noqa: E402
    mean_embedding,
    mutual_scores,
)

DEFAULT_ENCODERS = "utterance/bfloat16,utterance/float32,partials/bfloat16,partials/float32"
GOAL_FA = 0.03
GOAL_FR = 0.10
TOP_KS = (25, 50, 100, 200, 400)
K_COLORS = {3: "tab:red", 5: "tab:blue", 10: "tab:green"}
LEVERS = ("raw", "z_norm", "t_norm", "s_norm", "as_norm")
QUALITY_BINS = (0.0, 0.65, 0.70, 0.75, 0.80, 0.85, 1.01)


def rates_at(threshold: float, genuine: np.ndarray, impostor: np.ndarray) -> tuple[float, float]:
    """(false accept, false reject) when scores >= threshold are accepted."""
    return float(np.mean(impostor >= threshold)), float(np.mean(genuine < threshold))


def det_points(genuine: np.ndarray, impostor: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, false accept, false reject) over every distinct score."""
    thresholds = np.unique(np.concatenate([genuine, impostor]))
    fr = np.searchsorted(np.sort(genuine), thresholds, side="left") / genuine.size
    fa = 1.0 - np.searchsorted(np.sort(impostor), thresholds, side="left") / impostor.size
    return thresholds, fa, fr


def equal_error_rate(genuine: np.ndarray, impostor: np.ndarray) -> float:
    """Where false accepts and false rejects cross."""
    _, fa, fr = det_points(genuine, impostor)
    best = int(np.argmin(np.abs(fa - fr)))
    return float((fa[best] + fr[best]) / 2.0)


def fa_at_fr(genuine: np.ndarray, impostor: np.ndarray, max_fr: float = GOAL_FR) -> float:
    """FA at the strictest threshold with FR <= max_fr on these same trials (an oracle)."""
    threshold = float(np.sort(genuine)[int(np.floor(max_fr * genuine.size))])
    return rates_at(threshold, genuine, impostor)[0]


def threshold_within_goal(genuine: np.ndarray, impostor: np.ndarray) -> float:
    """The threshold minimising max(FA / GOAL_FA, FR / GOAL_FR) on these trials."""
    thresholds, fa, fr = det_points(genuine, impostor)
    return float(thresholds[int(np.argmin(np.maximum(fa / GOAL_FA, fr / GOAL_FR)))])


class Trials:
    """The profiles of one set for one k: enrollment rows, genuine rows, impostor rows."""

    def __init__(self, speakers: np.ndarray, members: list[str], k: int, repeats: int,
                 rng: np.random.Generator) -> None:
        rows = {member: np.flatnonzero(speakers == member) for member in members}
        everyone = np.concatenate(list(rows.values()))
        self.profiles: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for _ in range(repeats):
            for member in members:
                own = rows[member]
                if own.size <= k:
                    continue
                chosen = rng.permutation(own)
                self.profiles.append((chosen[:k], chosen[k:],
                                      everyone[speakers[everyone] != member]))
        self.n_speakers = len({speakers[p[0][0]] for p in self.profiles})


class Scorer:
    """Raw and normalised scores of Trials, for one encoder's embeddings and cohort."""

    def __init__(self, embeddings: np.ndarray, cohort: Cohort) -> None:
        self.embeddings = embeddings.astype(np.float64)
        self.cohort = cohort.embeddings.astype(np.float64)
        self._clip_scores = self.embeddings @ self.cohort.T
        self._clip_stats: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def clip_stats(self, top_k: int) -> tuple[np.ndarray, np.ndarray]:
        """Test-side cohort statistics of every clip (they do not depend on the profile)."""
        if top_k not in self._clip_stats:
            self._clip_stats[top_k] = top_k_stats(self._clip_scores, top_k)
        return self._clip_stats[top_k]

    def score(self, trials: Trials, method: str = "as_norm", top_k: int = DEFAULT_TOP_K
              ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """(genuine scores, impostor scores, per-profile genuine score arrays)."""
        if method == "s_norm":
            method, top_k = "as_norm", self.cohort.shape[0]
        test_mean, test_std = self.clip_stats(top_k)
        genuine, impostor = [], []
        for enrolled, held_out, others in trials.profiles:
            centroid = mean_embedding(self.embeddings[enrolled]).astype(np.float64)
            enrol_mean, enrol_std = top_k_stats(self.cohort @ centroid, top_k)
            for rows, into in ((held_out, genuine), (others, impostor)):
                raw = self.embeddings[rows] @ centroid
                if method == "raw":
                    into.append(raw)
                elif method == "z_norm":
                    into.append((raw - enrol_mean) / enrol_std)
                elif method == "t_norm":
                    into.append((raw - test_mean[rows]) / test_std[rows])
                else:
                    into.append(as_norm(raw, enrol_mean, enrol_std, test_mean[rows],
                                        test_std[rows]))
        return np.concatenate(genuine), np.concatenate(impostor), genuine


def fold_report(tune: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray],
                threshold: float | None = None) -> dict:
    """Threshold chosen on ``tune`` (unless given), rates at it on both, test-set EER."""
    if threshold is None:
        threshold = threshold_within_goal(*tune)
    tune_fa, tune_fr = rates_at(threshold, *tune)
    fa, fr = rates_at(threshold, *test)
    return {"threshold": round(threshold, 4),
            "tune_false_accept": round(tune_fa, 4), "tune_false_reject": round(tune_fr, 4),
            "test_false_accept": round(fa, 4), "test_false_reject": round(fr, 4),
            "test_eer": round(equal_error_rate(*test), 4),
            "test_false_accept_at_10pct_false_reject_if_tuned_on_test": round(
                fa_at_fr(*test), 4),
            "test_genuine_trials": int(test[0].size),
            "test_impostor_trials": int(test[1].size),
            "goal_met": bool(fa <= GOAL_FA and fr <= GOAL_FR)}


def quality_table(embeddings: np.ndarray, trials: Trials, per_profile: list[np.ndarray],
                  threshold: float) -> list[dict]:
    """Profiles binned by the mean mutual score of their enrollment clips, FR per bin."""
    spread = np.array([float(np.mean(mutual_scores(embeddings[enrolled])))
                       for enrolled, _, _ in trials.profiles])
    rows = []
    for low, high in zip(QUALITY_BINS[:-1], QUALITY_BINS[1:], strict=True):
        members = [i for i, value in enumerate(spread) if low <= value < high]
        if not members:
            continue
        genuine = np.concatenate([per_profile[i] for i in members])
        rows.append({"mutual_mean_from": low, "mutual_mean_below": high,
                     "profiles": len(members), "share_of_profiles": round(
                         len(members) / len(spread), 3),
                     "false_reject": round(float(np.mean(genuine < threshold)), 4)})
    return rows


def cohort_variants(folder: SpeechCommandsFolder, split: dict, scheme: str,
                    embeddings: np.ndarray, room_embeddings: np.ndarray, trials: dict,
                    k: int, cache: pathlib.Path) -> dict:
    """AS-norm with cohorts holding copies of the cohort clips through other rooms.

    Cohorts: the cohort clips clean (what shipped before), plus each clip through every
    one of speaker_gate_data.COHORT_ROOMS, or plus each clip through one of them in turn.
    Per cohort (and top_k): the threshold tuned on clean set A, the rates on clean B (and
    B->A) and in the test room (set B) at that threshold and retuned on the room's set A.
    """
    clips, clean, info = cached_embeddings(folder, f"{scheme}/float32", "clean", cache)
    rows = cohort_rows(clips, set(split["cohort"]))
    rooms = cohort_room_embeddings(folder, [clips[r] for r in rows], f"{scheme}/float32",
                                   cache)
    base = clean[rows]
    variants = {"clean only (before)": (base, (DEFAULT_TOP_K,)),
                "clean + 1 room per clip (shipped)": (cohort_matrix(base, rooms),
                                                      (DEFAULT_TOP_K, 200)),
                f"clean + all {len(COHORT_ROOMS)} rooms": (np.concatenate([base, *rooms]),
                                                           (DEFAULT_TOP_K, 400))}
    out = {}
    for name, (matrix, top_ks) in variants.items():
        cohort = Cohort(matrix, scheme, info["version"], "float32", len(split["cohort"]))
        clean_scorer, room_scorer = Scorer(embeddings, cohort), Scorer(room_embeddings, cohort)
        for top_k in top_ks:
            tuned = {s: clean_scorer.score(trials[(s, k)], "as_norm", top_k) for s in "AB"}
            room = {s: room_scorer.score(trials[(s, k)], "as_norm", top_k) for s in "AB"}
            forward = fold_report(tuned["A"][:2], tuned["B"][:2])
            out[f"{name}, top_k {top_k}"] = {
                "embeddings": len(matrix), "top_k": top_k, "clean_A->B": forward,
                "clean_B->A": fold_report(tuned["B"][:2], tuned["A"][:2]),
                "room_at_clean_threshold_A->B": fold_report(room["A"][:2], room["B"][:2],
                                                             forward["threshold"]),
                "room_retuned_on_room_A->B": fold_report(room["A"][:2], room["B"][:2])}
    return out


def markdown(report: dict) -> str:
    """The results as the tables bench/results/speaker_gate.md holds."""
    def pct(value: float) -> str:
        return f"{value * 100:.1f} %"

    lines = [f"# Speaker gate on unseen speakers (`{report['command']}`)", "",
             "Threshold chosen on set A, rates on set B (B->A in brackets); cohort, A and B "
             "are disjoint speakers. Goal: FA <= 3 % at FR <= 10 %.", "",
             "| encoder | k | raw FA / FR | AS-norm FA / FR | (B->A) | AS-norm EER |",
             "| --- | --- | --- | --- | --- | --- |"]
    for setting, by_k in report["results"].items():
        for k, entry in sorted(by_k.items(), key=lambda item: int(item[0])):
            raw, norm, back = entry["raw"]["A->B"], entry["as_norm"]["A->B"], entry[
                "as_norm"]["B->A"]
            lines.append(
                f"| {setting} | {k} | {pct(raw['test_false_accept'])} / "
                f"{pct(raw['test_false_reject'])} | {pct(norm['test_false_accept'])} / "
                f"{pct(norm['test_false_reject'])} | {pct(back['test_false_accept'])} / "
                f"{pct(back['test_false_reject'])} | {pct(norm['test_eer'])} |")
    lines += ["", "Same room, microphone and noise for every clip (k = "
              f"{report['headline']['k']}, {report['headline']['encoder']}, set B):", "",
              "| score | threshold | FA / FR | EER |", "| --- | --- | --- | --- |"]
    for method, entry in report["same_room"].items():
        for when, row in entry.items():
            if isinstance(row, dict) and "test_false_accept" in row:
                lines.append(f"| {method} | {when} | {pct(row['test_false_accept'])} / "
                             f"{pct(row['test_false_reject'])} | {pct(row['test_eer'])} |")
    lines += ["", "Cohorts with room copies (k = "
              f"{report['headline']['k']}, {report['headline']['encoder']}; threshold tuned "
              "on clean set A; room: set B at that threshold):", "",
              "| cohort | embeddings | clean FA / FR | (B->A) | room FA / FR | room EER |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name, row in report["cohort_variants"].items():
        clean, back, room = (row["clean_A->B"], row["clean_B->A"],
                             row["room_at_clean_threshold_A->B"])
        lines.append(f"| {name} | {row['embeddings']} | {pct(clean['test_false_accept'])} / "
                     f"{pct(clean['test_false_reject'])} | {pct(back['test_false_accept'])} / "
                     f"{pct(back['test_false_reject'])} | {pct(room['test_false_accept'])} / "
                     f"{pct(room['test_false_reject'])} | {pct(room['test_eer'])} |")
    lines += ["", f"Load average at start and end: {report['load_average_start_end']}.", ""]
    return "\n".join(lines)


def plot_det(panels: list[tuple[str, list]], path: pathlib.Path, title: str) -> None:
    """DET panels on normal-deviate axes, with the goal region and operating points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    ticks = np.array([0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4])
    low, high = norm.ppf(0.001), norm.ppf(0.5)
    figure, all_axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 6.0))
    for axes, (panel_title, curves) in zip(np.atleast_1d(all_axes), panels, strict=True):
        axes.fill_between([low, norm.ppf(GOAL_FA)], low, norm.ppf(GOAL_FR), color="green",
                          alpha=0.12, label=f"goal: FA <= {GOAL_FA:.0%}, FR <= {GOAL_FR:.0%}")
        for label, style, color, (genuine, impostor), point in curves:
            _, fa, fr = det_points(genuine, impostor)
            eps = 1e-4
            axes.plot(norm.ppf(np.clip(fa, eps, 1 - eps)), norm.ppf(np.clip(fr, eps, 1 - eps)),
                      style, color=color, label=label)
            if point is not None:
                axes.plot(norm.ppf(max(point[0], eps)), norm.ppf(max(point[1], eps)), "o",
                          color=color)
        axes.plot([low, high], [low, high], ":", color="grey", linewidth=0.8)
        labels = [f"{t * 100:g}%" for t in ticks]
        axes.set_xticks(norm.ppf(ticks), labels)
        axes.set_yticks(norm.ppf(ticks), labels)
        axes.set_xlim(low, high)
        axes.set_ylim(low, high)
        axes.set_xlabel("false accept (impostor passes)")
        axes.set_ylabel("false reject (enrolled user blocked)")
        axes.set_title(panel_title, fontsize=9)
        axes.grid(True, linewidth=0.4)
        axes.legend(fontsize=7, loc="upper right")
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    """Run the evaluation and write the JSON and the plot."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=pathlib.Path, required=True,
                        help="a Speech Commands-layout folder of real speakers")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="results JSON")
    parser.add_argument("--enroll-clips", default="5,3,10",
                        help="comma-separated k; the first is the headline (default 5,3,10)")
    parser.add_argument("--encoders", default=DEFAULT_ENCODERS,
                        help="comma-separated SCHEME/PRECISION settings; the first is the "
                             f"headline (default {DEFAULT_ENCODERS})")
    parser.add_argument("--repeats", type=int, default=3,
                        help="independent enrollment draws per speaker (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", type=pathlib.Path, default=DEFAULT_CACHE,
                        help=f"embedding cache folder (default {DEFAULT_CACHE})")
    args = parser.parse_args(argv)
    ks = [int(k) for k in args.enroll_clips.split(",")]
    settings = [item.strip() for item in args.encoders.split(",")]
    torch.set_num_threads(1)
    started = time.perf_counter()
    load_at_start = list(os.getloadavg())

    folder = SpeechCommandsFolder(args.data)
    split = speaker_split(folder)
    counts = collections.Counter(clip.speaker for clip in folder.clips)
    report: dict = {
        "command": " ".join([pathlib.Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "data": str(args.data),
        "protocol": " ".join(__doc__.split("\n\n")[1].split()),
        "goal": {"max_false_accept": GOAL_FA, "max_false_reject": GOAL_FR},
        "speakers_in_data": len(counts), "clips_in_data": sum(counts.values()),
        "sets": {name: {"speakers": len(members), "clips": sum(counts[m] for m in members),
                        "speakers_with_more_than_k_clips": {
                            str(k): sum(1 for m in members if counts[m] > k) for k in ks}}
                 for name, members in split.items()},
        "repeats": args.repeats, "seed": args.seed, "torch_threads": torch.get_num_threads(),
        "machine": {"processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version(),
                    "torch": torch.__version__},
        "normalisation": {"method": "as_norm", "top_k": DEFAULT_TOP_K},
        "encoders": {}, "shipped": {},
        "results": {}, "levers": {}, "as_norm_top_k_on_set_A": {},
    }
    headline_setting, headline_k = settings[0], ks[0]
    curves, room_curves = [], []
    shipped_threshold = None
    for setting in settings:
        scheme = setting.partition("/")[0]
        clips, embeddings, encoder = cached_embeddings(folder, setting, "clean", args.cache)
        cohort_path = default_cohort_path(scheme)
        cohort = Cohort.load(cohort_path)
        overlap = set(cohort_speakers(cohort_path)) & (set(split["A"]) | set(split["B"]))
        if overlap:
            raise SystemExit(f"cohort {cohort_path} holds evaluation speakers {sorted(overlap)}"
                             "; rebuild it with bench/speaker_cohort.py")
        report["encoders"][setting] = {**encoder, "cohort": {
            "file": cohort_path.name, "embeddings": len(cohort.embeddings),
            "speakers": cohort.n_speakers, "precision": cohort.precision,
            "digest": cohort.digest}}
        speakers = np.array([clip.speaker for clip in clips])
        scorer = Scorer(embeddings, cohort)
        trials = {(name, k): Trials(speakers, split[name], k, args.repeats,
                                    np.random.default_rng([args.seed, k, ord(name)]))
                  for name in ("A", "B") for k in ks}
        report["results"][setting] = {}
        for k in ks:
            entry: dict = {"speakers_enrolled": {name: trials[(name, k)].n_speakers
                                                 for name in ("A", "B")}}
            for method in ("raw", "as_norm"):
                scores = {name: scorer.score(trials[(name, k)], method) for name in ("A", "B")}
                entry[method] = {
                    f"{tune}->{test}": fold_report(scores[tune][:2], scores[test][:2])
                    for tune, test in (("A", "B"), ("B", "A"))}
                if setting == headline_setting and method == "as_norm" and k == headline_k:
                    shipped_threshold = entry[method]["A->B"]["threshold"]
            report["results"][setting][str(k)] = entry
        # What traj_cnn.speaker.speaker_gate ships: per k, the as-norm threshold tuned on A and the
        # rates it gave on B (DEFAULT_THRESHOLDS, EXPECTED_RATES; a test keeps them equal).
        report["shipped"][setting] = {
            str(k): {key: report["results"][setting][str(k)]["as_norm"]["A->B"][key]
                     for key in ("threshold", "test_false_accept", "test_false_reject")}
            for k in ks}
        if setting != headline_setting:
            continue
        # The shipped thresholds: per k, as-norm, tuned on A (the gate interpolates
        # between them for other clip counts); and the k=5 one used for every k.
        shipped = {str(k): report["results"][setting][str(k)]["as_norm"]["A->B"]["threshold"]
                   for k in ks}
        report["shipped_thresholds"] = shipped
        report["one_threshold_for_every_k"] = {"threshold": shipped_threshold}
        for k in ks:
            for name in ("A", "B"):
                genuine, impostor, _ = scorer.score(trials[(name, k)])
                fa, fr = rates_at(shipped_threshold, genuine, impostor)
                report["one_threshold_for_every_k"][f"k={k}, set {name}"] = {
                    "false_accept": round(fa, 4), "false_reject": round(fr, 4)}
            raw_threshold = report["results"][setting][str(headline_k)]["raw"]["A->B"][
                "threshold"]
            color = K_COLORS.get(k, "black")
            test = scorer.score(trials[("B", k)], "raw")
            curves.append((f"raw cosine, k={k}", "--", color, test[:2],
                           rates_at(raw_threshold, *test[:2]) if k == headline_k else None))
            test = scorer.score(trials[("B", k)])
            curves.append((f"AS-norm, k={k}", "-", color, test[:2],
                           rates_at(shipped[str(k)], *test[:2])))
        # Levers and the choice of top_k, on set A only (set B only reports).
        for top_k in TOP_KS:
            genuine, impostor, _ = scorer.score(trials[("A", headline_k)], "as_norm", top_k)
            report["as_norm_top_k_on_set_A"][str(top_k)] = {
                "eer": round(equal_error_rate(genuine, impostor), 4),
                "false_accept_at_10pct_false_reject": round(fa_at_fr(genuine, impostor), 4)}
        for method in LEVERS:
            scores = {name: scorer.score(trials[(name, headline_k)], method)
                      for name in ("A", "B")}
            report["levers"][method] = fold_report(scores["A"][:2], scores["B"][:2])
        # Enrollment quality: FR per bin of the enrollment clips' mean mutual score.
        report["enrollment_quality"] = {}
        for k in ks:
            for name in ("A", "B"):
                genuine, _, per_profile = scorer.score(trials[(name, k)])
                report["enrollment_quality"][f"k={k}, set {name}"] = quality_table(
                    scorer.embeddings, trials[(name, k)], per_profile, shipped[str(k)])
        # The same room for everyone: clips re-embedded after simulate_room.
        room_clips, room_embeddings, _ = cached_embeddings(folder, setting, "room", args.cache)
        if [c.relative_name for c in room_clips] != [c.relative_name for c in clips]:
            raise SystemExit("room and clean embeddings list different clips")
        room = Scorer(room_embeddings, cohort)
        report["same_room"] = {}
        for method, threshold in (("raw", raw_threshold), ("as_norm", shipped_threshold)):
            scores = {name: room.score(trials[(name, headline_k)], method)
                      for name in ("A", "B")}
            report["same_room"][method] = {
                "at_clean_threshold_A->B": fold_report(scores["A"][:2], scores["B"][:2],
                                                       threshold),
                "retuned_on_room_A->B": fold_report(scores["A"][:2], scores["B"][:2])}
            clean = (scorer.score(trials[("B", headline_k)], method) if method == "raw"
                     else scorer.score(trials[("B", headline_k)]))
            label, style = ("raw cosine", "--") if method == "raw" else ("AS-norm", "-")
            room_curves.append((f"{label}, own microphones", style, "tab:blue", clean[:2],
                                rates_at(threshold, *clean[:2])))
            room_curves.append((f"{label}, same room + mic + noise", style, "tab:red",
                                scores["B"][:2], rates_at(threshold, *scores["B"][:2])))
        # Not shippable (the room is the user's), but it shows what a matched cohort does:
        # the cohort speakers' clips through the same room.
        cohort_rows = [row for row, clip in enumerate(clips)
                       if clip.speaker in set(cohort_speakers(cohort_path))]
        matched = Scorer(room_embeddings, Cohort(room_embeddings[cohort_rows], scheme,
                                                 cohort.encoder_version, "room", 0))
        scores = {name: matched.score(trials[(name, headline_k)]) for name in ("A", "B")}
        report["same_room"]["as_norm_with_cohort_through_the_room"] = {
            "at_clean_threshold_A->B": fold_report(scores["A"][:2], scores["B"][:2],
                                                   shipped_threshold),
            "retuned_on_room_A->B": fold_report(scores["A"][:2], scores["B"][:2])}
        # Lever: accept only when the raw cosine also clears its own (set A) threshold.
        report["same_room"]["as_norm_and_raw_floor"] = {"raw_threshold": raw_threshold,
                                                         "threshold": shipped_threshold}
        for condition, source in (("clean", scorer), ("room", room)):
            raw_b = source.score(trials[("B", headline_k)], "raw")
            norm_b = source.score(trials[("B", headline_k)])
            passed = [(raw_b[i] >= raw_threshold) & (norm_b[i] >= shipped_threshold)
                      for i in (0, 1)]
            report["same_room"]["as_norm_and_raw_floor"][f"{condition}_set_B"] = {
                "false_accept": round(float(np.mean(passed[1])), 4),
                "false_reject": round(float(1.0 - np.mean(passed[0])), 4)}
        report["cohort_variants"] = cohort_variants(
            folder, split, scheme, embeddings, room_embeddings, trials, headline_k, args.cache)
        room_curves.append(("AS-norm, same room, cohort through the room too", ":",
                            "tab:purple", scores["B"][:2], None))
    headline = report["results"][headline_setting][str(headline_k)]["as_norm"]["A->B"]
    report["headline"] = {"encoder": headline_setting, "k": headline_k,
                          "score": "as_norm", "fold": "A->B", **headline}
    report["load_average_start_end"] = [load_at_start, list(os.getloadavg())]
    report["wall_s"] = round(time.perf_counter() - started, 1)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(markdown(report))
    plot_path = args.out.with_suffix(".png")
    plot_det([(f"{headline_setting}: raw vs AS-norm, k = enrollment clips", curves),
              (f"k={headline_k}: own microphones vs one simulated room", room_curves)],
             plot_path,
             f"speaker gate on Speech Commands set B ({len(split['B'])} speakers, never in "
             "the cohort or the threshold choice); dots: at the threshold chosen on set A")
    print(json.dumps({"headline": report["headline"], "wall_s": report["wall_s"]}, indent=1))
    print(f"wrote {args.out}, {args.out.with_suffix('.md')} and {plot_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
