"""PNG figures of an experiment, drawn headlessly (matplotlib's Agg backend).

Every function takes plain data (metrics records, summaries, arrays) and a path, and writes one
PNG, so the notebooks draw the same figures from the same files.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from vla_jax.experiment.results import Summary, higher_is_better  # noqa: E402


def _save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _curve(records: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
    points = [(r["step"], r[key]) for r in records if key in r and np.isfinite(r[key])]
    if not points:
        return np.zeros(0), np.zeros(0)
    steps, values = zip(*points)
    return np.asarray(steps), np.asarray(values)


def _mean_band(curves: Sequence[tuple[np.ndarray, np.ndarray]]):
    """Mean and std over seeds on the steps every seed logged."""
    common = sorted(set.intersection(*[set(s.tolist()) for s, _ in curves])) if curves else []
    if not common:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    stacked = np.stack([np.interp(common, s, v) for s, v in curves])
    return np.asarray(common), stacked.mean(0), stacked.std(0)


def plot_curves(
    runs: Mapping[str, Sequence[Sequence[Mapping]]],
    keys: Sequence[str],
    path: str,
    title: str,
    log_scale: bool = True,
) -> str:
    """One panel per metric key: each arm's curve (mean over seeds, band = ± std).

    `runs` maps an arm (or split) label to one list of metrics records per seed.
    """
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for label, seeds in runs.items():
            steps, mean, std = _mean_band([_curve(records, key) for records in seeds])
            if not len(steps):
                continue
            (line,) = ax.plot(steps, mean, label=label)
            if len(seeds) > 1:
                ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("step")
        ax.set_title(key)
        if log_scale:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


# One line style per baseline, in the order the baselines come (offline ones first, then the
# closed-loop ceiling and floors).
_BASELINE_STYLES = ("--", ":", "-.", (0, (1, 3)), (0, (6, 2, 1, 2, 1, 2)), (0, (8, 3)))
SUCCESS_SUFFIX = "success_rate"


def error_bars(summaries: Mapping[str, Mapping[str, Summary]], arms: Sequence[str], metric: str) -> np.ndarray:
    """[2, arms] (below, above) bar extents: ± the sample std over seeds; for a success rate of a
    single seed its Wilson 95 % interval (the `..._ci_low` / `..._ci_high` columns beside it);
    else none (one seed's spread is unknown)."""
    bars = np.zeros((2, len(arms)))
    for i, arm in enumerate(arms):
        summary = summaries[arm].get(metric)
        if summary is None:
            continue
        if summary.spread is not None:
            bars[:, i] = summary.spread
        elif metric.endswith(SUCCESS_SUFFIX):
            stem = metric[: -len(SUCCESS_SUFFIX)]
            low, high = summaries[arm].get(stem + "success_ci_low"), summaries[arm].get(stem + "success_ci_high")
            if low is not None and high is not None:
                bars[:, i] = (summary.mean - low.mean, high.mean - summary.mean)
    return bars


def plot_ablation_bars(
    summaries: Mapping[str, Mapping[str, Summary]],
    baselines: Mapping[str, Mapping[str, float]],
    metrics: Sequence[str],
    path: str,
    title: str,
) -> str:
    """The paper's ablation figure: per metric, one bar per arm (`error_bars`), each baseline that
    has the metric a black line of its own style."""
    metrics = [m for m in metrics if any(m in s for s in summaries.values())]
    cols = min(4, len(metrics))
    rows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    arms = list(summaries)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, metric in zip(axes.flat, metrics):
        means = [summaries[a][metric].mean if metric in summaries[a] else np.nan for a in arms]
        bars = error_bars(summaries, arms, metric)
        ax.bar(range(len(arms)), means, yerr=np.where(bars > 0, bars, np.nan),  # NaN: no whisker at all
               color=[colors[i % len(colors)] for i in range(len(arms))], capsize=3)
        for i, (name, values) in enumerate(baselines.items()):
            if metric in values:
                ax.axhline(values[metric], color="k", linestyle=_BASELINE_STYLES[i % len(_BASELINE_STYLES)],
                           linewidth=1, label=name)
        if metric.endswith(SUCCESS_SUFFIX):
            ax.set_ylim(0, 1.05)
        ax.set_xticks(range(len(arms)), arms, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{metric} {'↑' if higher_is_better(metric) else '↓'}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    spare = list(axes.flat)[len(metrics):]
    for ax in spare:
        ax.axis("off")
    legend = {}
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    if legend and spare:
        spare[0].legend(list(legend.values()), list(legend), loc="center", title="baselines", fontsize=8)
    elif legend:
        fig.legend(list(legend.values()), list(legend), loc="upper right", fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_pca_curve(explained_variance_ratio: Sequence[float], path: str, threshold: float = 0.96) -> str:
    """Cumulative explained variance of the hand-joint PCA, with the paper's 96 % line."""
    ratio = np.asarray(explained_variance_ratio, np.float64)
    cumulative = np.cumsum(ratio)
    needed = int(np.searchsorted(cumulative, threshold) + 1)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    components = np.arange(1, len(ratio) + 1)
    ax.bar(components, ratio, alpha=0.5, label="per component")
    ax.plot(components, cumulative, "o-", label="cumulative")
    ax.axhline(threshold, color="k", linestyle="--", linewidth=1, label=f"{threshold:.0%}")
    ax.axvline(needed, color="r", linestyle=":", linewidth=1, label=f"{needed} components")
    ax.set_xlabel("principal components of the 16 hand joints")
    ax.set_ylabel("explained variance ratio")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_position_distributions(raw_positions: np.ndarray, delta_positions: np.ndarray, path: str) -> str:
    """The paper's action-space figure: raw xyz targets (non-convex) vs per-step deltas (near-Gaussian)."""
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5))
    for row, (name, values) in enumerate((("raw position", raw_positions), ("delta position", delta_positions))):
        for col, axis in enumerate("xyz"):
            ax = axes[row][col]
            v = np.asarray(values)[:, col]
            # A (nearly) constant coordinate gets one bin: 60 bins of a zero-width range do not exist.
            ax.hist(v, bins=60 if np.ptp(v) > 1e-6 else 1, density=True, alpha=0.7)
            mu, sigma = float(v.mean()), float(v.std()) or 1.0
            grid = np.linspace(v.min(), v.max(), 200)
            ax.plot(grid, np.exp(-0.5 * ((grid - mu) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)), "k--", linewidth=1)
            ax.set_title(f"{name} {axis} (m)", fontsize=9)
    fig.suptitle("action position distributions (dashed: Gaussian of the same mean and std)")
    return _save(fig, path)
