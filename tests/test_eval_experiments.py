"""Closed-loop evaluation inside an experiment run: the arm's closed_loop.json follows the column
schema, the baselines gain the scripted ceiling and the floors, and results.md shows them."""

import csv
import json

import pytest

from experiments.run import main
from tests.experiment_fixtures import tiny_data_root
from vla_jax.eval.results import FAILURE_NAMES, OUTCOMES_FILE, read_outcomes

pytestmark = pytest.mark.slow  # ~4 min on 2 shared cores: a tiny training run, then rollouts per collaborator


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_data_root(tmp_path_factory.mktemp("data"))


def test_ablation_run_writes_closed_loop_columns_beside_baselines(data_root, tmp_path):
    argv = ["--exp", "trainer_overfitting", "--size", "tiny", "--workdir", str(tmp_path), "--set", f"data.root={data_root}",
            "--set", "eval.closed_loop.n_worlds=2", "--set", "eval.closed_loop.rollout.max_steps=3"]
    assert main(argv) == 0
    exp_dir = tmp_path / "trainer_overfitting"
    metrics = json.load(open(exp_dir / "full" / "seed_0" / "evaluation" / "closed_loop.json"))
    pooled = {"success_rate", "success_ci_low", "success_ci_high", "episodes", "time_to_success_s"} | {f"{f}_rate" for f in FAILURE_NAMES}
    # trained on A, B held out: pooled columns plus A vs B
    expected = {f"closed_loop/pick/all/{k}" for k in pooled} | {
        f"closed_loop/pick/{c}/{k}" for c in "AB" for k in ("success_rate", "success_ci_low", "success_ci_high")}
    assert set(metrics) == expected
    assert metrics["closed_loop/pick/all/episodes"] == 4.0  # 2 worlds x 2 collaborators
    # 3 control steps cannot finish a pick: every episode counts as timed out
    assert metrics["closed_loop/pick/all/timed_out_rate"] == 1.0
    baselines = json.load(open(exp_dir / "baselines.json"))
    assert {"zero delta", "mean action", "scripted", "hold still"} <= set(baselines)
    assert set(baselines["scripted"]) == expected and "compact_l1" in baselines["mean action"]
    rows = list(csv.DictReader(open(exp_dir / "results.csv")))
    assert any("closed_loop/pick/B/success_rate" in key for key in rows[0])
    # Every episode's outcome beside the metrics, in the rows the paired tests pair on.
    outcomes = read_outcomes(exp_dir / "full" / "seed_0" / "evaluation" / OUTCOMES_FILE)["pick"]
    assert outcomes.collaborator.tolist() == ["A", "A", "B", "B"] and not outcomes.success.any()


def test_command_line_evaluates_a_run_directory(data_root, tmp_path):
    from vla_jax.eval.__main__ import main as evaluate_main

    assert main(["--exp", "ablation_aux", "--size", "tiny", "--workdir", str(tmp_path), "--set", f"data.root={data_root}"]) == 0
    run = tmp_path / "ablation_aux" / "full" / "seed_0"
    out = tmp_path / "cli"
    assert evaluate_main(["--checkpoint", str(run), "--out", str(out), "--set", "n_worlds=2", "--set", "rollout.max_steps=2",
                          "--set", "rollout.videos=1"]) == 0
    metrics = json.load(open(out / "closed_loop.json"))
    assert metrics["closed_loop/pick/all/episodes"] == 2.0  # the run's own task and collaborator
    assert "| full | 0.00 [0.00, 0.66] (n=2)" in (out / "closed_loop.md").read_text()
    assert [p.name for p in (out / "videos").iterdir()] == ["full_pick_A_world0_timed_out.mp4"]
