"""results.md's lead table: cells with intervals and the paired test of each arm against `full`,
on a fake experiment whose numbers are worked by hand."""

import math

import numpy as np

from vla_jax.eval.results import OUTCOMES_FILE, Outcomes, write_outcomes
from vla_jax.experiment.comparison import lead_table
from vla_jax.experiment.results import EVALUATION_DIR, collect_runs, run_dir, write_evaluation, write_results
from vla_jax.experiment.statistics import bootstrap_interval

POSITION = {"full": [0.010, 0.012, 0.014], "+film": [0.020, 0.024, 0.022]}
WORLDS = np.array([[1, 1, 0, 0, 1, 0, 1, 0], [1, 0, 0, 0, 1, 1, 1, 1], [0, 0, 0, 1, 1, 0, 1, 0]], bool)


def _experiment(tmp_path, arms=POSITION):
    exp = str(tmp_path / "exp")
    for arm, errors in arms.items():
        for seed, error in enumerate(errors):
            directory = run_dir(exp, arm, seed)
            write_evaluation(directory, "offline", {"position_m": error, "compact_l1": 0.5})
            n = WORLDS.shape[1]
            outcomes = Outcomes(WORLDS[seed], np.where(WORLDS[seed], 0, 4), np.full(n, 3.0), np.array(["A"] * n))
            write_evaluation(directory, "closed_loop", {"closed_loop/pick/all/success_rate": WORLDS[seed].mean()})
            write_outcomes(f"{directory}/{EVALUATION_DIR}/{OUTCOMES_FILE}", {"pick": outcomes})
    return exp


def _row(lines, arm, start=0):
    return next(line for line in lines[start:] if line.startswith(f"| {arm} |")).strip("| ").split(" | ")


def test_cells_are_mean_std_and_the_95_percent_interval(tmp_path):
    exp = _experiment(tmp_path)
    lines = lead_table(collect_runs(exp, ["full", "+film"]), ["full", "+film"])
    assert lines[0] == "| arm | seeds | compact_l1 ↓ | position_m ↓ | closed-loop success: pick ↑ |"
    arm, seeds, _, position, success = _row(lines, "full")
    # 0.010, 0.012, 0.014: mean 0.012, std 0.002, t(0.975, 2) = 0.95 / sqrt(2 * 0.975 * 0.025).
    half = 0.95 / math.sqrt(2 * 0.975 * 0.025) * 0.002 / math.sqrt(3)
    assert (arm, seeds) == ("full", "3")
    assert position == f"0.0120 ± 0.0020 [{0.012 - half:.4f}, {0.012 + half:.4f}]"
    low, high = bootstrap_interval(WORLDS.astype(float))
    rates = WORLDS.mean(axis=1)  # 0.5, 0.625, 0.375
    assert success == f"{rates.mean():.4f} ± {rates.std(ddof=1):.4f} [{low:.4f}, {high:.4f}]"


def test_each_arm_against_full_by_a_paired_test(tmp_path):
    exp = _experiment(tmp_path)
    lines = lead_table(collect_runs(exp, ["full", "+film"]), ["full", "+film"])
    header = next(i for i, line in enumerate(lines) if line.startswith("Against `full`"))
    _, compact, position, success = _row(lines, "+film", header)
    # Differences 0.010, 0.012, 0.008: t = 0.01 / (0.002 / sqrt 3) = sqrt 75, 2 degrees of
    # freedom, so p = 1 - t / sqrt(2 + t^2) = 1 - sqrt(75 / 77).
    assert position == f"+0.01 (p {1 - math.sqrt(75 / 77):.3g}): higher"
    assert compact == "+0 (p 1): no detectable difference"
    assert success == "+0 (p 1): no detectable difference"  # the same outcomes on the same worlds


def test_one_seed_gives_no_test_of_a_per_run_metric(tmp_path):
    exp = _experiment(tmp_path, {"full": [0.010], "-aux": [0.030]})
    lines = lead_table(collect_runs(exp, ["full", "-aux"]), ["full", "-aux"])
    assert _row(lines, "full")[3] == "0.0100"  # its value alone: one seed's spread is unknown
    header = next(i for i, line in enumerate(lines) if line.startswith("Against `full`"))
    assert _row(lines, "-aux", header)[2] == "– (one seed: no test)"
    assert _row(lines, "-aux", header)[3] == "+0 (p 1): no detectable difference"  # McNemar, no discordant world


def test_one_seed_of_closed_loop_is_compared_by_mcnemar_on_its_worlds(tmp_path):
    exp = _experiment(tmp_path, {"full": [0.010], "+film": [0.010]})
    # +film wins 4 worlds full lost and loses none: exact McNemar p = 2 * (1/2)^4.
    lost = np.flatnonzero(~WORLDS[0])
    outcomes = Outcomes(np.ones(8, bool), np.zeros(8, int), np.full(8, 3.0), np.array(["A"] * 8))
    write_outcomes(f"{run_dir(exp, '+film', 0)}/{EVALUATION_DIR}/{OUTCOMES_FILE}", {"pick": outcomes})
    lines = lead_table(collect_runs(exp, ["full", "+film"]), ["full", "+film"])
    header = next(i for i, line in enumerate(lines) if line.startswith("Against `full`"))
    assert len(lost) == 4 and _row(lines, "+film", header)[3] == f"+{4 / 8:.4g} (p {2 * 0.5 ** 4:.3g}): no detectable difference"


def test_results_md_leads_with_the_table_and_keeps_every_metric(tmp_path):
    exp = _experiment(tmp_path)
    arms = ["full", "+film"]
    write_results(exp, "exp", "what it tests", arms, lead=lead_table(collect_runs(exp, arms), arms))
    text = open(f"{exp}/results.md").read()
    assert text.index("| arm | seeds | compact_l1") < text.index("## Every metric") < text.index("| run | seeds |")
