"""The lead table of an experiment's results.md: one row per arm with the paper's metrics and
the closed-loop success, each with a 95 % interval, and every arm against `full` by a paired test.

- An offline metric is one value per run. Its cell is the mean ± sample std over seeds with the
  Student-t 95 % interval of the mean; an arm is compared with `full` by the paired t over the
  seeds both have (`vla_jax.experiment.statistics`).
- A task's closed-loop success is one outcome per episode (`closed_loop_outcomes.csv`, pooled
  over collaborators). Its cell is the success rate ± the std of the per-seed rates with the
  two-level bootstrap interval over seeds x worlds; the comparison is the paired bootstrap on
  the seeds both arms have and the same worlds, or with one common seed the exact McNemar test
  on its worlds (a bootstrap of one seed would treat it as the population of seeds). A run that
  stored no outcomes counts with its success rate alone, as an offline metric does.

p >= 0.05 reads "no detectable difference"; a test that cannot be made (one seed of a per-run
metric, arms evaluated on different worlds) is shown as such, never as a difference.
"""

from __future__ import annotations

import os
import re
from typing import Sequence

import numpy as np

from vla_jax.eval.results import OUTCOMES_FILE, read_outcomes
from vla_jax.experiment.results import EVALUATION_DIR, RunRecord, format_value, higher_is_better
from vla_jax.experiment.statistics import (
    bootstrap_interval, mcnemar, paired_bootstrap, paired_t, seed_summary, verdict,
)

# The paper's ablation metrics (its figure's action losses and the aux loss) and our raw-space errors.
PAPER_METRICS = ("compact_l1", "compact_l2", "compact_pca_l1", "position_m", "rotation_rad", "aux_loss")
REFERENCE_ARM = "full"
SUCCESS = re.compile(r"^closed_loop/([^/]+)/all/success_rate$")

Grid = dict[int, np.ndarray]  # {seed: values [W]}: W = 1 for a per-run metric, else one per world


def success_column(task: str) -> str:
    return f"closed_loop/{task}/all/success_rate"


def run_values(record: RunRecord) -> dict[str, np.ndarray]:
    """{column: values} of one run: the paper's metrics, and every task's per-world successes
    (or its success rate where no outcomes were stored)."""
    values = {m: np.array([record.metrics[m]]) for m in PAPER_METRICS if m in record.metrics}
    values |= {m: np.array([v]) for m, v in record.metrics.items() if SUCCESS.match(m)}
    path = os.path.join(record.run_dir, EVALUATION_DIR, OUTCOMES_FILE)
    if os.path.exists(path):
        values |= {success_column(task): o.success.astype(np.float64) for task, o in read_outcomes(path).items()}
    return values


def arm_grids(records: Sequence[RunRecord]) -> dict[str, dict[str, Grid]]:
    """{arm: {column: {seed: values}}}, arms in first-seen order."""
    grids: dict[str, dict[str, Grid]] = {}
    for record in records:
        for column, values in run_values(record).items():
            grids.setdefault(record.arm, {}).setdefault(column, {})[record.seed] = values
    return grids


def _stack(grid: Grid, seeds: Sequence[int]) -> np.ndarray | None:
    """`[S, W]` of the given seeds; None where the seeds' world counts differ."""
    rows = [grid[s] for s in seeds]
    return np.stack(rows) if len({len(r) for r in rows}) == 1 else None


def cell(grid: Grid) -> str:
    """mean ± std over seeds [95 % interval]; one seed of a per-run metric: its value alone."""
    values = _stack(grid, sorted(grid))
    if values is None:
        return "– (runs on different worlds)"
    per_seed = seed_summary(values.mean(axis=1))
    spread = "" if per_seed.n < 2 else f" ± {format_value(per_seed.std)}"
    if values.shape[1] > 1:
        low, high = bootstrap_interval(values)
    elif per_seed.n > 1:
        low, high = per_seed.low, per_seed.high
    else:
        return format_value(per_seed.mean)
    return f"{format_value(per_seed.mean)}{spread} [{format_value(low)}, {format_value(high)}]"


def comparison(arm: Grid, reference: Grid) -> str:
    """The arm's difference to the reference, its paired p-value and the verdict."""
    seeds = sorted(set(arm) & set(reference))
    a, b = (_stack(arm, seeds), _stack(reference, seeds)) if seeds else (None, None)
    if a is None or b is None or a.shape != b.shape:
        return "– (no common seeds and worlds)"
    if a.shape[1] == 1 and len(seeds) < 2:
        return "– (one seed: no test)"
    if a.shape[1] == 1:
        test = paired_t(a, b)
    else:
        test = paired_bootstrap(a, b) if len(seeds) > 1 else mcnemar(a, b)
    return f"{test.difference:+.4g} (p {test.p_value:.3g}): {verdict(test)}"


def lead_table(records: Sequence[RunRecord], arms: Sequence[str]) -> list[str]:
    """The lead table's markdown lines (empty without runs or columns)."""
    grids = arm_grids(records)
    present = {c for by_column in grids.values() for c in by_column}
    tasks = sorted({SUCCESS.match(c).group(1) for c in present if SUCCESS.match(c)})
    columns = [m for m in PAPER_METRICS if m in present] + [success_column(t) for t in tasks]
    rows = [arm for arm in arms if arm in grids]
    if not rows or not columns:
        return []
    names = [m if m in PAPER_METRICS else f"closed-loop success: {SUCCESS.match(m).group(1)}" for m in columns]
    arrows = ["↑" if higher_is_better(m) else "↓" for m in columns]
    lines = ["| arm | seeds | " + " | ".join(f"{n} {a}" for n, a in zip(names, arrows)) + " |",
             "|---|---|" + "---|" * len(columns)]
    for arm in rows:
        seeds = max(len(g) for g in grids[arm].values())
        lines.append(f"| {arm} | {seeds} | " + " | ".join(cell(grids[arm][c]) if c in grids[arm] else "–"
                                                         for c in columns) + " |")
    reference = REFERENCE_ARM if REFERENCE_ARM in rows else rows[0]
    lines += ["", "Mean ± sample std over seeds [95 % interval]: Student t over seeds for the offline metrics, "
              "the two-level bootstrap over seeds x worlds for closed-loop success.", ""]
    others = [arm for arm in rows if arm != reference]
    if others:
        lines += [f"Against `{reference}` (difference of means; paired t over seeds for the offline metrics, "
                  "paired bootstrap over the same seeds and worlds for closed-loop success, exact McNemar "
                  "on the worlds where one seed is common):", "",
                  "| arm | " + " | ".join(names) + " |", "|---|" + "---|" * len(columns)]
        for arm in others:
            cells = [comparison(grids[arm][c], grids[reference][c]) if c in grids[arm] and c in grids[reference]
                     else "–" for c in columns]
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    return lines
