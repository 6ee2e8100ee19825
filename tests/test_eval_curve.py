"""The learning curve: one row per (step, task, scope) with the Wilson interval of its outcomes."""

import csv

import numpy as np
import pytest

from vla_jax.eval.curve import CURVE_COLUMNS, curve_rows, write_curve
from vla_jax.eval.results import Outcomes, wilson_interval
from vla_jax.eval.rollout import EvalResult
from vla_jax.sim.tasks import NEVER_GRASPED


def _result(successes_a, successes_b, n=4):
    success = np.array([True] * successes_a + [False] * (n - successes_a) + [True] * successes_b + [False] * (n - successes_b))
    failure = np.where(success, 0, NEVER_GRASPED)
    outcomes = Outcomes(success, failure, np.full(2 * n, 5.0), np.array(["A"] * n + ["B"] * n))
    return EvalResult("pick", "full", outcomes, np.full(2 * n, np.nan), {}, ())


def test_rows_count_every_scope_of_every_step_with_its_interval():
    rows = curve_rows({2400: [_result(3, 2)], 1200: [_result(1, 0)]})
    assert [(r["step"], r["scope"]) for r in rows] == [(1200, "all"), (1200, "A"), (1200, "B"), (2400, "all"), (2400, "A"), (2400, "B")]
    pooled = rows[3]
    assert (pooled["successes"], pooled["episodes"], pooled["success_rate"]) == (5, 8, 5 / 8)
    assert (pooled["success_ci_low"], pooled["success_ci_high"]) == pytest.approx(wilson_interval(5, 8))


def test_one_collaborator_is_not_repeated_as_all():
    one = EvalResult("pick", "full", Outcomes(np.array([True, False]), np.array([0, NEVER_GRASPED]), np.full(2, 5.0),
                                               np.array(["A", "A"])), np.full(2, np.nan), {}, ())
    assert [r["scope"] for r in curve_rows({400: [one]})] == ["A"]


def test_the_curve_is_written_as_a_table_and_a_figure(tmp_path):
    table, figure = write_curve(tmp_path, {400: [_result(0, 1)], 800: [_result(4, 4)]}, "run")
    with open(table) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CURVE_COLUMNS and len(rows) == 6
    assert rows[-3]["success_rate"] == "1.0" and rows[-3]["step"] == "800"
    assert open(figure, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
