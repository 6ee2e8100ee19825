"""Closed-loop success against training steps: one evaluation per checkpoint of a run, on the
same episodes (seed, collaborators, worlds), as a table and a figure.

    python -m vla_jax.eval --checkpoint RUN_DIR --step 1200,2400,4000 --out DIR

writes ``DIR/step_<N>/`` (each step's closed-loop files), ``DIR/learning_curve.csv`` (one row per
step, task and scope: ``all`` pools the collaborators) and ``DIR/learning_curve.png``.
"""

from __future__ import annotations

import csv
import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vla_jax.eval.rollout import EvalResult  # noqa: E402

CURVE_COLUMNS = ("step", "task", "scope", "successes", "episodes", "success_rate", "success_ci_low", "success_ci_high")


def curve_rows(by_step: Mapping[int, Sequence[EvalResult]]) -> list[dict]:
    """Rows of CURVE_COLUMNS, steps ascending, every task and scope of each step's results."""
    rows = []
    for step in sorted(by_step):
        for result in by_step[step]:
            scopes = result.summaries()
            if len(scopes) == 2:  # one collaborator: "all" repeats it
                del scopes["all"]
            for scope, summary in scopes.items():
                rows.append({"step": step, "task": result.task, "scope": scope, "successes": summary.successes,
                             "episodes": summary.episodes, "success_rate": summary.success_rate,
                             "success_ci_low": summary.ci_low, "success_ci_high": summary.ci_high})
    return rows


def write_curve(directory: str | os.PathLike, by_step: Mapping[int, Sequence[EvalResult]], title: str) -> list[str]:
    """Writes learning_curve.csv and learning_curve.png into ``directory``; returns their paths."""
    rows = curve_rows(by_step)
    os.makedirs(directory, exist_ok=True)
    table = os.path.join(directory, "learning_curve.csv")
    with open(table, "w", encoding="utf-8", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    figure = plot_curve(rows, os.path.join(directory, "learning_curve.png"), title)
    return [table, figure]


def plot_curve(rows: Sequence[Mapping], path: str, title: str) -> str:
    """The rows of ``curve_rows`` (or of learning_curve.csv) as success against step; returns ``path``."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for key in dict.fromkeys((r["task"], r["scope"]) for r in rows):
        points = [r for r in rows if (r["task"], r["scope"]) == key]
        steps = [int(r["step"]) for r in points]
        rates = [float(r["success_rate"]) for r in points]
        errors = [[float(r["success_rate"]) - float(r["success_ci_low"]) for r in points],
                  [float(r["success_ci_high"]) - float(r["success_rate"]) for r in points]]
        ax.errorbar(steps, rates, yerr=errors, marker="o", capsize=3, label=f"{key[0]} ({key[1]})")
    ax.set_xlabel("training step")
    ax.set_ylabel("closed-loop success (Wilson 95 %)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
