"""Normalisers: statistics, the q01/q99 and mean/std maps, their inverses, JSON, degenerate dims."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tests.action_fixtures import SETTINGS
from vla_jax.actions.normalize import NormStats, normalize, unnormalize

# Column 0: 0..4; column 1: constant 10 (no spread).
DATA = np.array([[0.0, 10.0], [1.0, 10.0], [2.0, 10.0], [3.0, 10.0], [4.0, 10.0]])


def test_compute_closed_form():
    stats = NormStats.compute(DATA)
    np.testing.assert_allclose(stats.mean, [2.0, 10.0])
    np.testing.assert_allclose(stats.std, [np.sqrt(2.0), 0.0], rtol=1e-6)
    np.testing.assert_allclose(stats.min, [0.0, 10.0])
    np.testing.assert_allclose(stats.max, [4.0, 10.0])
    # Linear interpolation between order statistics: position 0.01 * (5 - 1) = 0.04.
    np.testing.assert_allclose(stats.q01, [0.04, 10.0], rtol=1e-6)
    np.testing.assert_allclose(stats.q99, [3.96, 10.0], rtol=1e-6)


def test_bounds_maps_percentiles_to_unit_interval_and_centres_constant_dims():
    stats = NormStats.compute(DATA)
    x = jnp.array([[0.04, 10.0], [3.96, 10.0], [2.0, 10.5], [5.92, 9.0]])
    expected = [[-1.0, 0.0], [1.0, 0.0], [0.0, 0.5], [2.0, -1.0]]  # OpenVLA: 2 (x - q01) / (q99 - q01) - 1
    np.testing.assert_allclose(normalize(x, stats, "bounds"), expected, atol=1e-6)
    np.testing.assert_allclose(normalize(x, stats, "bounds", clip=True), np.clip(expected, -1, 1), atol=1e-6)
    np.testing.assert_allclose(unnormalize(jnp.asarray(expected), stats, "bounds"), x, atol=1e-5)


def test_gaussian_standardises_the_data():
    stats = NormStats.compute(DATA)
    y = np.asarray(normalize(jnp.asarray(DATA, jnp.float32), stats, "gaussian"))
    np.testing.assert_allclose(y[:, 0], (DATA[:, 0] - 2.0) / np.sqrt(2.0), atol=1e-6)
    np.testing.assert_allclose(y[:, 1], 0.0)  # constant dim: centred, not divided by std = 0
    np.testing.assert_allclose(unnormalize(y, stats, "gaussian"), DATA, atol=1e-5)


_round_trip = jax.jit(lambda x, stats, kind: unnormalize(normalize(x, stats, kind), stats, kind), static_argnums=2)


@settings(**SETTINGS)
@given(
    hnp.arrays(np.float64, (24, 3), elements=st.floats(-100, 100)),  # one shape: one compilation
    st.sampled_from(["bounds", "gaussian"]),
)
def test_round_trip_on_random_data(data, kind):
    stats = NormStats.compute(data)
    x = jnp.asarray(data, jnp.float32)
    np.testing.assert_allclose(_round_trip(x, stats, kind), x, rtol=1e-5, atol=2e-4)


def test_json_round_trip_and_slice():
    stats = NormStats.compute(np.random.default_rng(0).normal(size=(100, 6)))
    restored = NormStats.from_json(json.loads(json.dumps(stats.to_json())))
    for field in ("mean", "std", "q01", "q99", "min", "max"):
        np.testing.assert_array_equal(getattr(restored, field), getattr(stats, field))
    part = stats.slice(1, 4)
    assert part.dim == 3
    np.testing.assert_array_equal(part.q99, stats.q99[1:4])
    with pytest.raises(ValueError, match="start < stop"):
        stats.slice(4, 9)


def test_from_json_errors_name_the_source_and_field():
    good = NormStats.compute(DATA).to_json()
    with pytest.raises(ValueError, match=r"stats.json\['raw_action'\]: missing fields \['q99'\]"):
        NormStats.from_json({k: v for k, v in good.items() if k != "q99"}, "stats.json['raw_action']")
    with pytest.raises(ValueError, match="different lengths"):
        NormStats.from_json({**good, "std": [1.0]})
    with pytest.raises(ValueError, match="field 'mean' must be a flat list"):
        NormStats.from_json({**good, "mean": [[1.0, 2.0]]})


def test_compute_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        NormStats.compute(np.zeros(5))
    with pytest.raises(ValueError, match=r"non-finite values in dimensions \[1\]"):
        NormStats.compute(np.array([[0.0, np.nan], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="kind must be one of"):
        normalize(jnp.zeros(2), NormStats.compute(DATA), "minmax")


def test_stats_are_a_pytree_usable_under_jit_vmap_and_grad():
    stats = NormStats.compute(DATA)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(3, 4, 2)), jnp.float32)
    jitted = jax.jit(normalize, static_argnames="kind")
    np.testing.assert_allclose(jitted(x, stats, kind="gaussian"), normalize(x, stats, "gaussian"), atol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda r: normalize(r, stats))(x), normalize(x, stats), atol=1e-6)
    grad = jax.grad(lambda s: jnp.sum(unnormalize(normalize(x, s), s)))(stats)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(grad))
