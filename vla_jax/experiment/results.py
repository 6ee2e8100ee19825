"""An experiment's results table: every arm's metrics, mean ± std over seeds, beside baselines.

Where the numbers come from: each run directory `<exp>/<arm>/seed_<k>/evaluation/` holds one or
more JSON files of `{metric: value}` (the trainer's offline evaluation writes `offline.json`).
Every file there is merged into the run's row, so a later evaluation (e.g. closed-loop success
rates written as `evaluation/closed_loop.json`) becomes extra columns of `results.md` and
`results.csv` by writing its file and calling `write_results` again; nothing else changes.
Baselines (trivial predictors scored on the same validation frames) live in
`<exp>/baselines.json` as `{baseline name: {metric: value}}`.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import json
import math
import os
import re
from typing import Any, Mapping, Sequence

import numpy as np

from vla_jax.atomic import write_json

EVALUATION_DIR = "evaluation"
BASELINES_FILE = "baselines.json"

# Display order of the offline metrics; any other metric follows alphabetically.
METRIC_ORDER = (
    "position_m", "rotation_rad", "joints_rad",
    "compact_l1", "compact_l2", "compact_pca_l1",
    "aux_loss", "aux_keypoints", "aux_target", "keypoint_error_px", "target_accuracy",
)


# Columns that are counts, not scores: shown without a direction and never compared.
COUNT_SUFFIXES = ("/episodes",)


def higher_is_better(metric: str) -> bool:
    if "time_to_success" in metric:
        return False
    return any(word in metric for word in ("accuracy", "success"))


def is_count(metric: str) -> bool:
    return metric.endswith(COUNT_SUFFIXES)


@dataclasses.dataclass(frozen=True)
class RunRecord:
    arm: str
    seed: int
    run_dir: str
    metrics: dict[str, float]


@dataclasses.dataclass(frozen=True)
class Summary:
    mean: float
    std: float  # sample standard deviation over seeds (0 with one seed)
    n: int

    @property
    def spread(self) -> float | None:
        """The sample std, or None with one seed (its spread is unknown, not zero)."""
        return self.std if self.n > 1 else None


def run_dir(exp_dir: str, arm: str, seed: int) -> str:
    return os.path.join(exp_dir, arm, f"seed_{seed}")


def write_evaluation(run_directory: str, name: str, metrics: Mapping[str, float]) -> str:
    """Writes `<run>/evaluation/<name>.json`; returns its path."""
    directory = os.path.join(run_directory, EVALUATION_DIR)
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, f"{name}.json")
    write_json(path, {k: float(v) for k, v in metrics.items()}, indent=1, sort_keys=True)
    return path


def collect_runs(exp_dir: str, arms: Sequence[str]) -> list[RunRecord]:
    """Every evaluated run of the given arms under `exp_dir`, seeds in order."""
    records = []
    for arm in arms:
        for seed_dir in sorted(glob.glob(os.path.join(exp_dir, glob.escape(arm), "seed_*"))):
            match = re.fullmatch(r"seed_(\d+)", os.path.basename(seed_dir))
            files = sorted(glob.glob(os.path.join(seed_dir, EVALUATION_DIR, "*.json")))
            if not match or not files:
                continue
            metrics: dict[str, float] = {}
            for path in files:
                with open(path, encoding="utf-8") as f:
                    try:
                        metrics.update({k: float(v) for k, v in json.load(f).items()})
                    except (json.JSONDecodeError, AttributeError, TypeError, ValueError) as err:
                        raise ValueError(f"{path}: expected a JSON object of metric: number ({err})") from None
            records.append(RunRecord(arm, int(match.group(1)), seed_dir, metrics))
    return records


def summarize(records: Sequence[RunRecord]) -> dict[str, dict[str, Summary]]:
    """{arm: {metric: mean ± std over that arm's seeds}}, arms in first-seen order."""
    by_arm: dict[str, list[RunRecord]] = {}
    for record in records:
        by_arm.setdefault(record.arm, []).append(record)
    out = {}
    for arm, runs in by_arm.items():
        metrics = sorted({m for r in runs for m in r.metrics})
        out[arm] = {}
        for metric in metrics:
            values = np.array([r.metrics[metric] for r in runs if metric in r.metrics], np.float64)
            std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
            out[arm][metric] = Summary(float(values.mean()), std, len(values))
    return out


def metric_columns(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
    present = {m for metrics in rows.values() for m in metrics}
    ordered = [m for m in METRIC_ORDER if m in present]
    return ordered + sorted(present - set(ordered))


def format_value(value: float) -> str:
    """Four decimals in [1e-3, 1e4) and for 0, else scientific; NaN and inf as Python writes them."""
    if not math.isfinite(value):
        return str(value)
    if value == 0 or 1e-3 <= abs(value) < 1e4:
        return f"{value:.4f}"
    return f"{value:.3e}"


def summary_cell(summary: Summary) -> str:
    """Mean ± sample std; a single seed's value alone (`Summary.spread`)."""
    if summary.spread is None:
        return format_value(summary.mean)
    return f"{format_value(summary.mean)} ± {format_value(summary.spread)}"


def _header(metric: str) -> str:
    if is_count(metric):
        return metric
    return f"{metric} {'↑' if higher_is_better(metric) else '↓'}"


def load_baselines(exp_dir: str) -> dict[str, dict[str, float]]:
    path = os.path.join(exp_dir, BASELINES_FILE)
    if not os.path.exists(path):
        return {}
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def save_baselines(exp_dir: str, baselines: Mapping[str, Mapping[str, float]]) -> None:
    os.makedirs(exp_dir, exist_ok=True)
    write_json(os.path.join(exp_dir, BASELINES_FILE),
               {k: {m: float(v) for m, v in d.items()} for k, d in baselines.items()}, indent=1)


def write_results(
    exp_dir: str,
    title: str,
    description: str,
    arms: Sequence[str],
    notes: Sequence[str] = (),
    figures: Sequence[str] = (),
    lead: Sequence[str] = (),
) -> dict[str, dict[str, Summary]]:
    """Writes `results.md` and `results.csv` for the arms' evaluated runs and the baselines;
    `lead` (markdown lines, `vla_jax.experiment.comparison.lead_table`) opens results.md, above
    the table of every metric."""
    summaries = summarize(collect_runs(exp_dir, arms))
    if not summaries:
        raise FileNotFoundError(f"{exp_dir}: no evaluated runs of arms {list(arms)}")
    baselines = load_baselines(exp_dir)
    columns = metric_columns({**summaries, **baselines})
    seeds = sorted({s.n for metrics in summaries.values() for s in metrics.values()})

    lines = [f"# {title}", "", description, ""]
    if lead:
        lines += list(lead) + ["", "## Every metric", "", "The same runs' every column (also in results.csv):", ""]
    lines.append("| run | seeds | " + " | ".join(_header(m) for m in columns) + " |")
    lines.append("|---|---|" + "---|" * len(columns))
    for arm, metrics in summaries.items():
        n = max(s.n for s in metrics.values())
        cells = [summary_cell(metrics[m]) if m in metrics else "–" for m in columns]
        lines.append(f"| {arm} | {n} | " + " | ".join(cells) + " |")
    for name, metrics in baselines.items():
        cells = [format_value(metrics[m]) if m in metrics else "–" for m in columns]
        lines.append(f"| baseline: {name} | – | " + " | ".join(cells) + " |")
    lines += ["", f"Mean ± sample std over seeds ({', '.join(map(str, seeds))} per arm; one seed: its value "
              "alone); ↓ lower is better, ↑ higher is better. Baselines are deterministic predictors "
              "scored on the same validation frames."]
    lines += _baseline_comparison(summaries, baselines, columns)
    if notes:
        lines += [""] + list(notes)
    if figures:
        lines += ["", "## Figures", ""] + [f"![{os.path.basename(p)}]({p})" for p in figures]
    with open(os.path.join(exp_dir, "results.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")

    with open(os.path.join(exp_dir, "results.csv"), "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["run", "kind", "seeds"] + [f"{m}_{s}" for m in columns for s in ("mean", "std")])
        for arm, metrics in summaries.items():
            n = max(s.n for s in metrics.values())
            row = [arm, "arm", n]
            for m in columns:
                summary = metrics.get(m)
                row += [summary.mean, "" if summary.spread is None else summary.spread] if summary else ["", ""]
            writer.writerow(row)
        for name, metrics in baselines.items():
            row = [name, "baseline", ""]
            for m in columns:
                row += [metrics[m], ""] if m in metrics else ["", ""]
            writer.writerow(row)
    return summaries


def _baseline_comparison(summaries, baselines, columns) -> list[str]:
    """One line per arm: each offline error as a fraction of the better trivial baseline's value.

    Closed-loop columns ("closed_loop/...") are left to their own rows: their baselines include the
    scripted teleoperator, the ceiling, which is no trivial predictor to beat."""
    compared = [m for m in columns if "/" not in m and not higher_is_better(m)
                and any(m in b for b in baselines.values())]
    if not baselines or not compared:
        return []
    lines = ["", "## Against the baselines", "",
             "Each arm's error as a percentage of the better baseline's (below 100 % beats both):", ""]
    lines.append("| run | " + " | ".join(compared) + " |")
    lines.append("|---|" + "---|" * len(compared))
    for arm, metrics in summaries.items():
        cells = []
        for m in compared:
            best = min(b[m] for b in baselines.values() if m in b)
            cells.append(f"{100 * metrics[m].mean / best:.0f} %" if m in metrics and best > 0 else "–")
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    return lines
