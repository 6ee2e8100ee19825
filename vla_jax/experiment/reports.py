"""An experiment's report: results.md / results.csv and the figures a researcher looks at first."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from typing import Sequence

import numpy as np

from vla_jax.experiment import figures
from vla_jax.experiment.comparison import lead_table
from vla_jax.experiment.config import RunConfig
from vla_jax.experiment.results import (
    METRIC_ORDER, collect_runs, load_baselines, metric_columns, summarize, write_results,
)
from vla_jax.experiment.spec import Experiment
from vla_jax.train.logging import read_metrics

PCA_THRESHOLD = 0.96  # the paper: four components explain 96 % of the hand-joint variance


def _seed_records(exp_dir: str, labels: Sequence[str], split: str) -> dict[str, list[list[dict]]]:
    """{arm label: [metrics records of one seed, ...]} of one split."""
    out = {}
    for record in collect_runs(exp_dir, labels):
        out.setdefault(record.arm, []).append(read_metrics(record.run_dir, split))
    return out


def _curve_keys(records: dict[str, list[list[dict]]], preferred: Sequence[str]) -> list[str]:
    present = {k for seeds in records.values() for run in seeds for r in run for k in r}
    return [k for k in preferred if k in present]


def training_report(experiment: Experiment, labels: Sequence[str], exp_dir: str) -> str:
    """Results table of every arm against the baselines, loss curves and the ablation bars."""
    fig_dir = os.path.join(exp_dir, "figures")
    paths = []
    train = _seed_records(exp_dir, labels, "train")
    keys = _curve_keys(train, ("loss", "action_loss", "aux_loss"))
    if keys:
        paths.append(figures.plot_curves(train, keys, os.path.join(fig_dir, "loss_curves.png"),
                                         f"{experiment.name}: training losses (mean ± std over seeds)"))
    summaries = summarize(collect_runs(exp_dir, labels))
    baselines = load_baselines(exp_dir)
    offline = [m for m in metric_columns(summaries) if m in METRIC_ORDER]
    closed_loop = [m for m in metric_columns(summaries) if m.endswith("/all/" + figures.SUCCESS_SUFFIX)]
    if summaries and offline + closed_loop:
        paths.append(figures.plot_ablation_bars(
            summaries, baselines, offline + closed_loop, os.path.join(fig_dir, "ablation.png"),
            f"{experiment.name}: validation metrics" + (" and closed-loop success" if closed_loop else "")))
    if experiment.kind == "overfitting":
        paths.append(_overfitting_figure(experiment, labels, exp_dir, fig_dir))
    notes = [
        "Baselines: *zero delta* repeats the current state (no motion, hands still); *mean action* "
        "applies the training set's mean compact action (mean delta pose and mean PCA hand "
        "coefficients) to the current state. Errors are measured in the raw action space after "
        "decoding (`position_m` end-effector distance in metres, `rotation_rad` geodesic angle, "
        "`joints_rad` mean absolute hand-joint error) and in the normalised compact space of the "
        "dataset's codec (`compact_*`; `compact_pca_l1` on the PCA hand coordinates), so arms with "
        "and without post-processing compare on the same footing. `aux_loss` is the hand-pose "
        "auxiliary loss, the sum of its two terms `aux_keypoints` (keypoint MSE, normalised image "
        "coordinates) and `aux_target` (the target-cube term); `keypoint_error_px` is the mean 2-D "
        "keypoint distance in pixels of the recorded images (`keypoint_error_px_<camera>` per "
        "camera, in results.csv) and `target_accuracy` the target-cube accuracy of the hand head.",
    ]
    if experiment.kind == "overfitting":
        notes += _collaborator_notes(collect_runs(exp_dir, labels))
    write_results(exp_dir, experiment.name, experiment.description, labels, notes,
                  [os.path.relpath(p, exp_dir) for p in paths], lead_table(collect_runs(exp_dir, labels), labels))
    return os.path.join(exp_dir, "results.md")


def collaborator_differences(trained: Sequence[str], heldout: str) -> str:
    """How a held-out simulated collaborator differs from the trained ones by construction
    (`vla_jax.sim.collaborator.IDENTITIES`): every field whose value is not one of theirs."""
    from vla_jax.sim.collaborator import IDENTITIES  # imported here: the simulator pulls in JAX

    other, seen = IDENTITIES[heldout], [IDENTITIES[name] for name in trained]
    fields = [f.name for f in dataclasses.fields(other) if f.name != "name"]
    changed = [f"{field} {getattr(other, field)} (trained: {', '.join(str(getattr(i, field)) for i in seen)})"
               for field in fields if all(getattr(other, field) != getattr(i, field) for i in seen)]
    return (f"Collaborator {heldout} differs from {' + '.join(trained)} by construction in: "
            + ("; ".join(changed) if changed else "nothing") + ".")


def _collaborator_notes(records) -> list[str]:
    """One line per (training collaborators, held-out collaborator) of the runs, from their configs."""
    pairs = {}
    for record in records:
        with open(os.path.join(record.run_dir, "config.json"), encoding="utf-8") as f:
            data = json.load(f)["data"]
        for heldout in data["heldout_collaborators"]:
            pairs[(tuple(data["collaborators"]), heldout)] = None
    return ["The held-out collaborators are unlike the trained ones by design, so a gap on them "
            "measures generalisation across these differences:"] + [
        f"- {collaborator_differences(trained, heldout)}" for trained, heldout in pairs]


def _overfitting_figure(experiment, labels, exp_dir, fig_dir) -> str:
    """The paper's two curves: aux loss on the training collaborator's held-out frames vs on others."""
    curves: dict[str, list[list[dict]]] = {}
    for record in collect_runs(exp_dir, labels):
        records = read_metrics(record.run_dir)
        for split in sorted({r["split"] for r in records if r["split"] != "train"}):
            curves.setdefault(split, []).append([r for r in records if r["split"] == split])
    keys = _curve_keys(curves, ("aux_loss", "aux_keypoints", "aux_target", "keypoint_error_px", "target_accuracy",
                                "position_m"))
    return figures.plot_curves(curves, keys, os.path.join(fig_dir, "trainer_overfitting.png"),
                               f"{experiment.name}: evaluation during training, per collaborator",
                               log_scale=False)


def action_space_report(experiment: Experiment, config: RunConfig, exp_dir: str) -> str:
    """The paper's action-space analysis on the training split of the run's dataset."""
    from vla_jax.actions.codec import encode_position
    from vla_jax.data.dataset import read_episodes
    from vla_jax.data.stats import read_stats
    from vla_jax.experiment.datasets import training_dataset

    dataset_dir = training_dataset(config.data)
    stats = read_stats(dataset_dir)
    ratio = np.asarray(stats["hand_pca"]["explained_variance_ratio"], np.float64)
    cumulative = np.cumsum(ratio)
    needed = int(np.searchsorted(cumulative, PCA_THRESHOLD) + 1)
    episodes = read_episodes(dataset_dir, "train")
    raw = np.concatenate([e.action[:, :3] for e in episodes])
    delta = np.concatenate([np.asarray(encode_position(e.action[:, :3], e.state[:, :3])) for e in episodes])
    os.makedirs(exp_dir, exist_ok=True)
    fig_dir = os.path.join(exp_dir, "figures")
    paths = [
        figures.plot_pca_curve(ratio, os.path.join(fig_dir, "hand_pca.png"), PCA_THRESHOLD),
        figures.plot_position_distributions(raw, delta, os.path.join(fig_dir, "position_distributions.png")),
    ]

    def excess_kurtosis(x):
        z = (x - x.mean(0)) / np.maximum(x.std(0), 1e-12)
        return (z**4).mean(0) - 3.0

    lines = [f"# {experiment.name}", "", experiment.description, "",
             f"Dataset: `{dataset_dir}` (training split: {len(episodes)} trajectories, {len(raw)} frames).", "",
             f"**{needed} principal components explain {cumulative[needed - 1]:.1%} of the hand-joint "
             f"variance** (threshold {PCA_THRESHOLD:.0%}; the paper reports 4 components for 96 %).", "",
             "| components | explained variance | cumulative |", "|---|---|---|"]
    lines += [f"| {i + 1} | {ratio[i]:.4f} | {cumulative[i]:.4f} |" for i in range(len(ratio))]
    lines += ["", "Position actions: raw targets vs deltas from the current state (excess kurtosis 0 "
              "and small |skew| for a Gaussian).", "", "| quantity | axis | mean | std | excess kurtosis |",
              "|---|---|---|---|---|"]
    for name, values in (("raw position (m)", raw), ("delta position (m)", delta)):
        kurt = excess_kurtosis(values)
        for axis, label in enumerate("xyz"):
            lines.append(f"| {name} | {label} | {values[:, axis].mean():.4f} | {values[:, axis].std():.4f} "
                         f"| {kurt[axis]:.2f} |")
    lines += ["", "## Figures", ""] + [f"![{os.path.basename(p)}]({os.path.relpath(p, exp_dir)})" for p in paths]
    with open(os.path.join(exp_dir, "results.md"), "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(exp_dir, "results.csv"), "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["components", "explained_variance_ratio", "cumulative"])
        writer.writerows([[i + 1, ratio[i], cumulative[i]] for i in range(len(ratio))])
    return os.path.join(exp_dir, "results.md")
