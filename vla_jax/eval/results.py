"""Closed-loop results: per-episode outcomes, success rates with Wilson 95 % intervals, time to
success and the failure categories, and their flat column schema for experiment tables.

Column schema (``flat_metrics``), per task; ``all`` pools every collaborator's episodes:

    closed_loop/<task>/all/success_rate       successes / episodes
    closed_loop/<task>/all/success_ci_low     Wilson 95 % interval, lower end
    closed_loop/<task>/all/success_ci_high    Wilson 95 % interval, upper end
    closed_loop/<task>/all/episodes           number of episodes
    closed_loop/<task>/all/time_to_success_s  mean simulated seconds to success (NaN: none)
    closed_loop/<task>/all/<failure>_rate     fraction of episodes ending in that failure,
                                              <failure> in wrong_cube, dropped, never_grasped,
                                              timed_out (tasks.FAILURES without "none")

and, when more than one collaborator was evaluated, per collaborator C (e.g. trainer
overfitting's A vs B):

    closed_loop/<task>/<C>/success_rate, .../<C>/success_ci_low, .../<C>/success_ci_high

A prefix (the policy's name, for baselines) may stand before ``closed_loop``.

Per-episode outcomes are kept beside the metrics (``write_outcomes``, ``OUTCOMES_FILE``), one CSV
row per episode: ``task, collaborator, world, success, failure, end_time_s``, where ``world`` is
the episode's index among its collaborator's worlds. The rollout derives each episode from
(seed, collaborator, world) alone, so two policies evaluated with the same seed meet the same
episode in the same row: the pairing the paired tests of ``vla_jax.experiment.statistics`` use.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os

import numpy as np

from vla_jax.sim.tasks import FAILURES

Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile
FAILURE_NAMES = FAILURES[1:]  # FAILURES[0] is "none"
PER_COLLABORATOR = ("success_rate", "success_ci_low", "success_ci_high")
OUTCOMES_FILE = "closed_loop_outcomes.csv"  # beside closed_loop.json; not a metrics file
OUTCOME_COLUMNS = ("task", "collaborator", "world", "success", "failure", "end_time_s")


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927): the set of p whose normal
    test does not reject ``successes`` out of ``n``. Unlike the normal (Wald) interval it stays
    inside [0, 1] and is not degenerate at 0 or n successes, which small batches often give."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclasses.dataclass(frozen=True)
class Outcomes:
    """Per-episode outcomes of W worlds, frozen at the step each world finished.

    success: bool [W]; failure: int [W] index into tasks.FAILURES (0 after a success);
    end_time: float [W] simulated seconds at which the episode finished (the success time for a
    success); collaborator: [W] the collaborator's name per episode.
    """

    success: np.ndarray
    failure: np.ndarray
    end_time: np.ndarray
    collaborator: np.ndarray

    def __post_init__(self):
        n = self.success.shape[0]
        for field in ("failure", "end_time", "collaborator"):
            if getattr(self, field).shape != (n,):
                raise ValueError(f"Outcomes.{field}: expected shape ({n},), got {getattr(self, field).shape}")
        if np.any(self.success & (self.failure != 0)):
            raise ValueError("Outcomes: an episode cannot both succeed and fail")

    @staticmethod
    def concatenate(parts: list["Outcomes"]) -> "Outcomes":
        return Outcomes(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Outcomes)))

    def select(self, collaborator: str) -> "Outcomes":
        keep = self.collaborator == collaborator
        return Outcomes(self.success[keep], self.failure[keep], self.end_time[keep], self.collaborator[keep])


@dataclasses.dataclass(frozen=True)
class Summary:
    episodes: int
    successes: int
    success_rate: float
    ci_low: float
    ci_high: float
    time_to_success_s: float  # mean over the successes; NaN when there are none
    failures: dict[str, int]  # count per failure category (FAILURE_NAMES)

    def as_dict(self) -> dict[str, float]:
        out = {
            "success_rate": self.success_rate,
            "success_ci_low": self.ci_low,
            "success_ci_high": self.ci_high,
            "episodes": float(self.episodes),
            "time_to_success_s": self.time_to_success_s,
        }
        out.update({f"{name}_rate": count / self.episodes for name, count in self.failures.items()})
        return out


def summarize(outcomes: Outcomes) -> Summary:
    n = int(outcomes.success.shape[0])
    wins = int(outcomes.success.sum())
    low, high = wilson_interval(wins, n)
    counts = np.bincount(outcomes.failure.astype(np.int64), minlength=len(FAILURES))
    return Summary(
        episodes=n,
        successes=wins,
        success_rate=wins / n,
        ci_low=low,
        ci_high=high,
        time_to_success_s=float(outcomes.end_time[outcomes.success].mean()) if wins else math.nan,
        failures={name: int(counts[i + 1]) for i, name in enumerate(FAILURE_NAMES)},
    )


def summaries(outcomes: Outcomes) -> dict[str, Summary]:
    """{"all": pooled, <collaborator>: that collaborator's episodes} (collaborators sorted)."""
    scopes = {"all": summarize(outcomes)}
    for name in sorted(set(outcomes.collaborator.tolist())):
        scopes[name] = summarize(outcomes.select(name))
    return scopes


def flat_metrics(task: str, outcomes: Outcomes, prefix: str = "") -> dict[str, float]:
    """The column schema of the module docstring for one task's outcomes."""
    head = f"{prefix}/closed_loop" if prefix else "closed_loop"
    by_scope = summaries(outcomes)
    metrics = {f"{head}/{task}/all/{key}": value for key, value in by_scope.pop("all").as_dict().items()}
    if len(by_scope) > 1:
        for scope, summary in by_scope.items():
            metrics.update({f"{head}/{task}/{scope}/{key}": summary.as_dict()[key] for key in PER_COLLABORATOR})
    return metrics


def format_table(rows: dict[str, dict[str, Summary]]) -> str:
    """A markdown table of ``{row label: summaries(...)}``: success with its interval per scope."""
    scopes = sorted({scope for by_scope in rows.values() for scope in by_scope}, key=lambda s: (s != "all", s))
    lines = ["| policy | " + " | ".join(f"success ({s})" for s in scopes) + " | time to success (all) | failures (all) |",
             "| --- |" + " --- |" * (len(scopes) + 2)]
    for label, by_scope in rows.items():
        cells = []
        for scope in scopes:
            s = by_scope.get(scope)
            cells.append("" if s is None else f"{s.success_rate:.2f} [{s.ci_low:.2f}, {s.ci_high:.2f}] (n={s.episodes})")
        pooled = by_scope["all"]
        time = "" if math.isnan(pooled.time_to_success_s) else f"{pooled.time_to_success_s:.1f} s"
        failures = ", ".join(f"{k} {v}" for k, v in pooled.failures.items() if v) or "none"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {time} | {failures} |")
    return "\n".join(lines) + "\n"


def write_outcomes(path: str | os.PathLike, by_task: dict[str, Outcomes]) -> None:
    """Every episode's outcome of every task, one CSV row each (the module docstring's columns)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(OUTCOME_COLUMNS)
        for task, outcomes in by_task.items():
            worlds: dict[str, int] = {}
            for i, collaborator in enumerate(outcomes.collaborator.tolist()):
                world = worlds[collaborator] = worlds.get(collaborator, -1) + 1
                writer.writerow([task, collaborator, world, int(outcomes.success[i]), FAILURES[int(outcomes.failure[i])],
                                 repr(float(outcomes.end_time[i]))])


def read_outcomes(path: str | os.PathLike) -> dict[str, Outcomes]:
    """{task: Outcomes} from ``write_outcomes``' file; a bad row is named by line and field."""
    rows: dict[str, list[tuple]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != OUTCOME_COLUMNS:
            raise ValueError(f"{path}: header {reader.fieldnames}; expected {list(OUTCOME_COLUMNS)}")
        for line, row in enumerate(reader, 2):
            try:
                success = {"0": False, "1": True}[row["success"]]
                failure = FAILURES.index(row["failure"])
                rows.setdefault(row["task"], []).append((success, failure, float(row["end_time_s"]), row["collaborator"]))
            except (KeyError, ValueError) as err:
                raise ValueError(f"{path}: line {line}: expected success 0/1, failure one of {FAILURES} and a "
                                 f"numeric end_time_s ({err!r})") from None
    return {task: Outcomes(np.array([r[0] for r in episodes]), np.array([r[1] for r in episodes]),
                           np.array([r[2] for r in episodes]), np.array([r[3] for r in episodes]))
            for task, episodes in rows.items()}
