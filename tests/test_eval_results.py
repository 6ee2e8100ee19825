"""Closed-loop results: Wilson intervals against closed forms, outcome summaries and the column schema."""

import math

import numpy as np
import pytest

from vla_jax.eval.results import (
    Z_95, Outcomes, flat_metrics, format_table, read_outcomes, summaries, summarize, wilson_interval, write_outcomes,
)
from vla_jax.sim.tasks import DROPPED, NEVER_GRASPED, TIMED_OUT, WRONG_CUBE


def test_wilson_interval_closed_forms():
    z2 = Z_95**2
    # 0 of n: [0, z^2 / (n + z^2)]; n of n: [n / (n + z^2), 1].
    assert wilson_interval(0, 10) == pytest.approx((0.0, z2 / (10 + z2)), abs=1e-12)
    assert wilson_interval(10, 10) == pytest.approx((10 / (10 + z2), 1.0), abs=1e-12)
    # p = 1/2: centred on 1/2, half width z / (1 + z^2/n) * sqrt(1/(4n) + z^2/(4n^2)).
    half = Z_95 / (1 + z2 / 10) * math.sqrt(1 / 40 + z2 / 400)
    assert wilson_interval(5, 10) == pytest.approx((0.5 - half, 0.5 + half), abs=1e-12)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)  # the textbook value
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    # symmetry: k of n mirrors n - k of n.
    low, high = wilson_interval(3, 17)
    assert wilson_interval(14, 17) == pytest.approx((1 - high, 1 - low), abs=1e-12)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def _outcomes():
    success = np.array([True, True, False, False, False, True, False, False])
    failure = np.array([0, 0, WRONG_CUBE, DROPPED, NEVER_GRASPED, 0, TIMED_OUT, NEVER_GRASPED])
    end_time = np.array([4.0, 5.0, 6.0, 7.0, 9.0, 6.0, 9.0, 9.0])
    collaborator = np.array(["A", "A", "A", "A", "B", "B", "B", "B"])
    return Outcomes(success, failure, end_time, collaborator)


def test_summaries_count_successes_times_and_failures_per_collaborator():
    by_scope = summaries(_outcomes())
    assert list(by_scope) == ["all", "A", "B"]
    pooled = by_scope["all"]
    assert (pooled.episodes, pooled.successes, pooled.success_rate) == (8, 3, 3 / 8)
    assert (pooled.ci_low, pooled.ci_high) == wilson_interval(3, 8)
    assert pooled.time_to_success_s == pytest.approx(5.0)  # mean of 4, 5, 6
    assert pooled.failures == {"wrong_cube": 1, "dropped": 1, "never_grasped": 2, "timed_out": 1}
    assert by_scope["A"].success_rate == 0.5 and by_scope["A"].time_to_success_s == pytest.approx(4.5)
    assert by_scope["B"].failures == {"wrong_cube": 0, "dropped": 0, "never_grasped": 2, "timed_out": 1}
    nothing = summarize(Outcomes(np.zeros(2, bool), np.full(2, TIMED_OUT), np.full(2, 9.0), np.array(["A", "A"])))
    assert math.isnan(nothing.time_to_success_s) and nothing.ci_low == 0.0


def test_flat_metrics_follow_the_column_schema():
    metrics = flat_metrics("pick", _outcomes(), prefix="hold_still")
    keys = {"success_rate", "success_ci_low", "success_ci_high", "episodes", "time_to_success_s",
            "wrong_cube_rate", "dropped_rate", "never_grasped_rate", "timed_out_rate"}
    per_collaborator = {"success_rate", "success_ci_low", "success_ci_high"}
    assert set(metrics) == ({f"hold_still/closed_loop/pick/all/{k}" for k in keys}
                            | {f"hold_still/closed_loop/pick/{c}/{k}" for c in "AB" for k in per_collaborator})
    assert metrics["hold_still/closed_loop/pick/all/never_grasped_rate"] == 0.25
    assert metrics["hold_still/closed_loop/pick/B/success_rate"] == 0.25
    assert metrics["hold_still/closed_loop/pick/all/episodes"] == 8.0
    # one collaborator: its scope would repeat "all"
    only_a = flat_metrics("pick", _outcomes().select("A"))
    assert set(only_a) == {f"closed_loop/pick/all/{k}" for k in keys}
    table = format_table({"hold_still": summaries(_outcomes())})
    assert "| hold_still | 0.38 [0.14, 0.69] (n=8) | 0.50 [0.15, 0.85] (n=4) | 0.25 [0.05, 0.70] (n=4) | 5.0 s |" in table


def test_outcomes_reject_inconsistent_episodes():
    with pytest.raises(ValueError, match="both succeed and fail"):
        Outcomes(np.array([True]), np.array([DROPPED]), np.array([1.0]), np.array(["A"]))
    with pytest.raises(ValueError, match="end_time"):
        Outcomes(np.array([True]), np.array([0]), np.array([1.0, 2.0]), np.array(["A"]))


def test_outcomes_round_trip_through_their_csv(tmp_path):
    pick = Outcomes(np.array([True, False, False, True]), np.array([0, WRONG_CUBE, TIMED_OUT, 0]),
                    np.array([3.25, 1.0 / 3.0, 9.0, 4.5]), np.array(["A", "A", "B", "B"]))
    passing = Outcomes(np.array([False]), np.array([DROPPED]), np.array([2.0]), np.array(["C"]))
    path = tmp_path / "outcomes.csv"
    write_outcomes(path, {"pick": pick, "pass": passing})
    back = read_outcomes(path)
    assert list(back) == ["pick", "pass"]
    for original, read in ((pick, back["pick"]), (passing, back["pass"])):
        for field in ("success", "failure", "end_time", "collaborator"):
            np.testing.assert_array_equal(getattr(read, field), getattr(original, field))
    lines = path.read_text().splitlines()
    assert lines[0] == "task,collaborator,world,success,failure,end_time_s"
    assert [line.split(",")[2] for line in lines[1:]] == ["0", "1", "0", "1", "0"]  # index among its collaborator's worlds
    path.write_text(lines[0] + "\npick,A,0,yes,none,1.0\n")
    with pytest.raises(ValueError, match="line 2: expected success 0/1"):
        read_outcomes(path)
