"""Results tables (mean ± std over seeds, baselines, extra metric columns) and the figures."""

import csv
import json
import os

import numpy as np
import pytest

from vla_jax.experiment import figures, results
from vla_jax.experiment.results import (
    collect_runs, run_dir, save_baselines, summarize, write_evaluation, write_results,
)
from vla_jax.train.logging import RunLogger, read_metrics


def _fake_experiment(tmp_path):
    exp = str(tmp_path / "exp")
    values = {"full": [0.010, 0.014], "+film": [0.020, 0.024]}
    for arm, errors in values.items():
        for seed, err in enumerate(errors):
            write_evaluation(run_dir(exp, arm, seed), "offline",
                             {"position_m": err, "target_accuracy": 0.5 + seed * 0.1})
    save_baselines(exp, {"zero delta": {"position_m": 0.05}, "mean action": {"position_m": 0.04}})
    return exp


def test_mean_and_sample_std_over_seeds(tmp_path):
    exp = _fake_experiment(tmp_path)
    summary = summarize(collect_runs(exp, ["full", "+film"]))
    assert summary["full"]["position_m"].mean == pytest.approx(0.012)
    assert summary["full"]["position_m"].std == pytest.approx(np.std([0.010, 0.014], ddof=1))
    assert summary["+film"]["target_accuracy"].n == 2


def test_results_md_and_csv(tmp_path):
    exp = _fake_experiment(tmp_path)
    write_results(exp, "exp", "a test", ["full", "+film"])
    md = open(os.path.join(exp, "results.md")).read()
    assert "| full | 2 | 0.0120 ± 0.0028 |" in md
    assert "| baseline: zero delta | – | 0.0500 |" in md
    assert "target_accuracy ↑" in md and "position_m ↓" in md
    # Against the better baseline (0.04): 0.012 / 0.04 = 30 %, 0.022 / 0.04 = 55 %.
    assert "| full | 30 % |" in md and "| +film | 55 % |" in md
    rows = list(csv.DictReader(open(os.path.join(exp, "results.csv"))))
    assert [r["run"] for r in rows] == ["full", "+film", "zero delta", "mean action"]
    assert float(rows[0]["position_m_mean"]) == pytest.approx(0.012)


def test_a_later_evaluation_adds_columns(tmp_path):
    """The closed-loop evaluation drops one more JSON per run; the table grows a column."""
    exp = _fake_experiment(tmp_path)
    for arm in ("full", "+film"):
        for seed in (0, 1):
            write_evaluation(run_dir(exp, arm, seed), "closed_loop", {"success_rate": 0.25 * (seed + 1)})
    write_results(exp, "exp", "a test", ["full", "+film"])
    md = open(os.path.join(exp, "results.md")).read()
    assert "success_rate ↑" in md and "0.3750 ± 0.1768" in md


def test_one_seed_shows_its_value_without_a_spread(tmp_path):
    """One seed's spread is unknown, not zero: the table gives the value alone, the CSV no std."""
    exp = str(tmp_path / "exp")
    write_evaluation(run_dir(exp, "full", 0), "offline", {"position_m": 0.0125})
    write_evaluation(run_dir(exp, "+film", 0), "offline", {"position_m": 0.02})
    write_evaluation(run_dir(exp, "+film", 1), "offline", {"position_m": 0.03})
    write_results(exp, "exp", "a test", ["full", "+film"])
    md = open(os.path.join(exp, "results.md")).read()
    assert "| full | 1 | 0.0125 |" in md and "| +film | 2 | 0.0250 ± 0.0071 |" in md
    rows = {r["run"]: r for r in csv.DictReader(open(os.path.join(exp, "results.csv")))}
    assert float(rows["full"]["position_m_mean"]) == pytest.approx(0.0125) and rows["full"]["position_m_std"] == ""
    assert float(rows["+film"]["position_m_std"]) == pytest.approx(np.std([0.02, 0.03], ddof=1))


def test_bad_evaluation_file_is_named(tmp_path):
    exp = str(tmp_path / "exp")
    path = write_evaluation(run_dir(exp, "full", 0), "offline", {"x": 1.0})
    open(path, "w").write("[1, 2]")
    with pytest.raises(ValueError, match="offline.json: expected a JSON object"):
        collect_runs(exp, ["full"])


def test_figures_are_pngs(tmp_path):
    runs = {}
    for arm in ("full", "+film"):
        runs[arm] = []
        for seed in range(2):
            logger = RunLogger(tmp_path / arm / str(seed), total_steps=5)
            for step in range(1, 6):
                logger.log(step, "train", {"loss": 1.0 / step + seed, "aux_loss": 0.5 / step})
            logger.close()
            runs[arm].append(read_metrics(tmp_path / arm / str(seed), "train"))
    exp = _fake_experiment(tmp_path)
    summary = summarize(collect_runs(exp, ["full", "+film"]))
    paths = [
        figures.plot_curves(runs, ["loss", "aux_loss"], str(tmp_path / "f" / "curves.png"), "t"),
        figures.plot_ablation_bars(summary, json.load(open(os.path.join(exp, "baselines.json"))),
                                   ["position_m", "target_accuracy"], str(tmp_path / "f" / "bars.png"), "t"),
        figures.plot_pca_curve([0.6, 0.3, 0.07, 0.03], str(tmp_path / "f" / "pca.png")),
        figures.plot_position_distributions(np.random.default_rng(0).normal(size=(100, 3)),
                                            np.random.default_rng(1).normal(size=(100, 3)),
                                            str(tmp_path / "f" / "dist.png")),
    ]
    for path in paths:
        assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_ablation_error_bars_are_the_spread_over_seeds_or_one_seeds_wilson_interval():
    S = results.Summary
    summaries = {
        "two_seeds": {"position_m": S(0.02, 0.005, 2), "closed_loop/pick/all/success_rate": S(0.5, 0.1, 2)},
        "one_seed": {"position_m": S(0.03, 0.0, 1), "closed_loop/pick/all/success_rate": S(0.25, 0.0, 1),
                     "closed_loop/pick/all/success_ci_low": S(0.1, 0.0, 1),
                     "closed_loop/pick/all/success_ci_high": S(0.5, 0.0, 1)},
        "no_interval": {"closed_loop/pick/all/success_rate": S(0.25, 0.0, 1)},
    }
    arms = list(summaries)
    np.testing.assert_allclose(figures.error_bars(summaries, arms, "position_m"), [[0.005, 0, 0], [0.005, 0, 0]])
    np.testing.assert_allclose(figures.error_bars(summaries, arms, "closed_loop/pick/all/success_rate"),
                               [[0.1, 0.15, 0], [0.1, 0.25, 0]])


def test_directions_of_closed_loop_columns_and_what_is_compared_with_the_baselines():
    assert results._header("closed_loop/pick/all/time_to_success_s").endswith("↓")  # sooner is better
    assert results._header("closed_loop/pick/all/success_rate").endswith("↑")
    assert results._header("closed_loop/pick/all/episodes") == "closed_loop/pick/all/episodes"  # a count
    summaries = {"full": {"rotation_rad": results.Summary(0.5, 0.0, 1),
                          "closed_loop/pick/all/dropped_rate": results.Summary(0.5, 0.0, 1)}}
    baselines = {"zero delta": {"rotation_rad": 2.0}, "mean action": {"rotation_rad": 1.0},
                 "scripted": {"closed_loop/pick/all/dropped_rate": 0.25}}
    lines = results._baseline_comparison(summaries, baselines, list(summaries["full"]))
    assert lines[-3:] == ["| run | rotation_rad |", "|---|---|", "| full | 50 % |"]  # 0.5 / min(2, 1)


def test_the_overfitting_report_says_how_held_out_collaborators_differ():
    from vla_jax.experiment.reports import collaborator_differences

    b = collaborator_differences(("A",), "B")
    assert b.startswith("Collaborator B differs from A by construction in: hand_scale 0.86 (trained: 1.0);")
    assert "point_style hand (trained: index)" in b and "approach_side -1.0 (trained: 1.0)" in b
    c = collaborator_differences(("A", "B"), "C")
    # C points with the index finger as A does: that is no difference from the trained pair.
    assert "point_style" not in c and "approach_side 0.0 (trained: 1.0, -1.0)" in c
