"""The data-parallel step: N devices == 1 device, accumulation == big batch, masking, no retrace."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tests.train_fixtures import init_mlp, make_batches, mse_loss
from vla_jax.train.config import OptimizerConfig
from vla_jax.train.optimizer import build_optimizer, learning_rate_schedule
from vla_jax.train.state import cast_floating, create_train_state, merge_params, split_params
from vla_jax.train.step import DataParallel, make_train_step


def _run(devices, batches, accum_steps=1, loss_fn=mse_loss, opt=None):
    params, mask = init_mlp()
    optimizer = opt or build_optimizer(OptimizerConfig(lr=1e-2), total_steps=10)
    parallel = DataParallel(devices)
    state = parallel.replicate(create_train_state(params, mask, optimizer, jax.random.PRNGKey(0)))
    step = make_train_step(loss_fn, optimizer, parallel, accum_steps)
    history = []
    for batch in batches:
        state, metrics = step(state, parallel.shard_batch(batch))
        history.append(parallel.fetch(metrics))
    return parallel.fetch(state), history


def test_four_devices_match_one_device():
    assert jax.device_count() == 4, "conftest should give four fake CPU devices"
    batches = make_batches(3, 16)
    one, hist_one = _run(jax.devices()[:1], batches)
    four, hist_four = _run(jax.devices(), batches)
    for a, b in zip(jax.tree.leaves(one.trainable), jax.tree.leaves(four.trainable)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        [h["loss"] for h in hist_one], [h["loss"] for h in hist_four], rtol=1e-5
    )
    # The loss terms are logged and averaged like the loss.
    np.testing.assert_allclose(hist_four[0]["loss"], hist_four[0]["mse"] + 0.5 * hist_four[0]["l1"], rtol=1e-6)


def test_gradient_accumulation_matches_big_batch():
    batches = make_batches(3, 16)
    big, hist_big = _run(jax.devices()[:2], batches, accum_steps=1)
    accum, hist_accum = _run(jax.devices()[:2], batches, accum_steps=2)
    for a, b in zip(jax.tree.leaves(big.trainable), jax.tree.leaves(accum.trainable)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([h["loss"] for h in hist_big], [h["loss"] for h in hist_accum], rtol=1e-5)


def test_one_sgd_step_is_closed_form():
    """With plain SGD the step must equal params - lr * grad of the global-batch loss."""
    params, mask = init_mlp()
    batch = make_batches(1, 8)[0]
    opt = optax.sgd(0.1)
    state, _ = _run(jax.devices(), [batch], opt=opt)
    trainable, frozen = split_params(params, mask)
    frozen = cast_floating(frozen, jnp.bfloat16)  # as the state keeps it
    grads = jax.grad(lambda t: mse_loss(merge_params(t, frozen), batch, None)[0])(trainable)
    expected = jax.tree.map(lambda p, g: p - 0.1 * g, trainable, grads)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(state.trainable)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_only_trainable_leaves_change_and_frozen_stay_bf16():
    batches = make_batches(2, 8)
    params, mask = init_mlp()
    state, _ = _run(jax.devices(), batches)
    assert set(state.trainable["params"]) == {"out"}
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(state.frozen))
    np.testing.assert_array_equal(
        state.frozen["params"]["hidden"]["kernel"],
        np.asarray(params["params"]["hidden"]["kernel"].astype(jnp.bfloat16)),
    )
    assert not np.allclose(state.trainable["params"]["out"]["kernel"], params["params"]["out"]["kernel"])


def test_step_compiles_once():
    traces = []

    def counting_loss(params, batch, rng):
        traces.append(1)
        return mse_loss(params, batch, rng)

    _run(jax.devices(), make_batches(3, 8), loss_fn=counting_loss)
    assert len(traces) == 1  # one trace, however many steps


def test_batch_not_divisible_by_devices_is_a_clear_error():
    with pytest.raises(ValueError, match="not divisible by its 4 devices"):
        DataParallel().shard_batch({"x": np.zeros((6, 3))})


def test_warmup_then_cosine_schedule():
    sched = learning_rate_schedule(
        OptimizerConfig(lr=1.0, schedule="cosine", warmup_steps=10, end_lr_fraction=0.1), 110
    )
    assert float(sched(0)) == 0.0
    np.testing.assert_allclose(float(sched(5)), 0.5)
    np.testing.assert_allclose(float(sched(10)), 1.0)
    np.testing.assert_allclose(float(sched(60)), 0.1 + 0.9 * 0.5, rtol=1e-5)  # half-way cosine
    np.testing.assert_allclose(float(sched(110)), 0.1, rtol=1e-5)
