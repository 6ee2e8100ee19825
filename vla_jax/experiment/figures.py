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


def plot_ablation_bars(
    summaries: Mapping[str, Mapping[str, Summary]],
    baselines: Mapping[str, Mapping[str, float]],
    metrics: Sequence[str],
    path: str,
    title: str,
) -> str:
    """The paper's ablation figure: per metric, one bar per arm (± std), baselines as dashed lines."""
    metrics = [m for m in metrics if any(m in s for s in summaries.values())]
    cols = min(4, len(metrics))
    rows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    arms = list(summaries)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, metric in zip(axes.flat, metrics):
        means = [summaries[a][metric].mean if metric in summaries[a] else np.nan for a in arms]
        stds = [summaries[a][metric].std if metric in summaries[a] else 0.0 for a in arms]
        ax.bar(range(len(arms)), means, yerr=stds, color=[colors[i % len(colors)] for i in range(len(arms))], capsize=3)
        for style, (name, values) in zip(("--", ":", "-."), baselines.items()):
            if metric in values:
                ax.axhline(values[metric], color="k", linestyle=style, linewidth=1, label=name)
        ax.set_xticks(range(len(arms)), arms, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{metric} {'↑' if higher_is_better(metric) else '↓'}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right", fontsize=8)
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
