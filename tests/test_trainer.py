"""The training loop: exact resume, checkpoints kept and atomic, logs, and the NaN stop."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tensorboardX.proto import event_pb2

from tests.train_fixtures import make_batches, mlp_task, mse_loss
from vla_jax.train import trainer as trainer_module
from vla_jax.train.checkpoint import Checkpointer
from vla_jax.train.config import TrainConfig
from vla_jax.train.logging import read_metrics
from vla_jax.train.trainer import DeviceMemoryError, NonFiniteLossError, train


def _config(steps, **kw):
    return TrainConfig(steps=steps, batch_size=8, log_every=1, checkpoint_every=2, keep_checkpoints=2, **kw)


def _losses(run_dir):
    return [r["loss"] for r in read_metrics(run_dir, "train")]


def test_resume_continues_exactly(tmp_path):
    batches = make_batches(5, 8)
    full = train(mlp_task(batches), _config(4), tmp_path / "full", seed=3)
    # The same run stopped after 2 steps (a checkpoint at step 2), then resumed to 4.
    train(mlp_task(batches), _config(2), tmp_path / "split", seed=3)
    resumed = train(mlp_task(batches), _config(4), tmp_path / "split", seed=3, resume=True)
    assert _losses(tmp_path / "full") == _losses(tmp_path / "split")  # identical, step by step
    assert len(_losses(tmp_path / "full")) == 4
    for a, b in zip(np.asarray(full.state.trainable["params"]["out"]["kernel"]),
                    np.asarray(resumed.state.trainable["params"]["out"]["kernel"])):
        np.testing.assert_array_equal(a, b)


def test_checkpoints_keep_last_k_and_hold_metadata(tmp_path):
    train(mlp_task(make_batches(3, 8)), _config(7), tmp_path, seed=0)
    ckpt = Checkpointer(tmp_path / "checkpoints")
    assert ckpt.all_steps() == [6, 7]  # every 2 steps plus the end, the last 2 kept
    meta = ckpt.restore_meta()
    assert meta["step"] == 7 and meta["loader"] == {"index": 7} and meta["config"] == {"name": "mlp"}


def test_interrupted_save_leaves_previous_checkpoint(tmp_path):
    train(mlp_task(make_batches(3, 8)), _config(2), tmp_path, seed=0)
    # What a run killed while writing step 4 leaves behind: an unfinished temporary directory.
    stale = tmp_path / "checkpoints" / "4.orbax-checkpoint-tmp-1234"
    (stale / "state").mkdir(parents=True)
    (stale / "state" / "partial").write_bytes(b"\0" * 10)
    ckpt = Checkpointer(tmp_path / "checkpoints")
    assert ckpt.latest_step() == 2
    resumed = train(mlp_task(make_batches(3, 8)), _config(4), tmp_path, seed=0, resume=True)
    assert resumed.final_step == 4


def test_existing_run_without_resume_is_refused(tmp_path):
    train(mlp_task(make_batches(2, 8)), _config(2), tmp_path, seed=0)
    with pytest.raises(FileExistsError, match="--resume"):
        train(mlp_task(make_batches(2, 8)), _config(2), tmp_path, seed=0)


def test_metrics_jsonl_and_tensorboard_events(tmp_path):
    def evaluate(params, step):
        return {"val": {"score": float(step)}}

    train(mlp_task(make_batches(2, 8), evaluate=evaluate), _config(3, eval_every=2), tmp_path)
    train_records = read_metrics(tmp_path, "train")
    assert [r["step"] for r in train_records] == [1, 2, 3]
    assert {"loss", "mse", "grad_norm", "lr"} <= set(train_records[0])
    assert [(r["step"], r["score"]) for r in read_metrics(tmp_path, "val")] == [(2, 2.0), (3, 3.0)]
    event_files = os.listdir(tmp_path / "tensorboard")
    assert event_files and event_files[0].startswith("events.out.tfevents")
    tags = set()
    with open(tmp_path / "tensorboard" / event_files[0], "rb") as f:
        data = f.read()
    offset = 0
    while offset < len(data):  # TFRecord framing: u64 length, u32 crc, payload, u32 crc
        length = int.from_bytes(data[offset:offset + 8], "little")
        event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
        tags |= {v.tag for v in event.summary.value}
        offset += 16 + length
    assert {"train/loss", "val/score"} <= tags


def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(tmp_path):
    def exploding(params, batch, rng):
        loss, terms = mse_loss(params, batch, rng)
        return jnp.where(batch["x"][0, 0] > 100.0, jnp.nan, loss), terms

    batches = make_batches(4, 8)
    batches[3] = {"x": batches[3]["x"] + 1000.0, "y": batches[3]["y"]}  # step 4 blows up
    with pytest.raises(NonFiniteLossError, match=r"non-finite loss nan at step 4.*last good checkpoint is step 2"):
        train(mlp_task(batches, loss_fn=exploding), _config(6), tmp_path)
    assert Checkpointer(tmp_path / "checkpoints").all_steps() == [2]


def _failing_from(step, message, monkeypatch):
    """The real train step, which raises `message` as XLA's runtime error from `step` on."""
    real = trainer_module.make_train_step

    def make(*args, **kwargs):
        step_fn, calls = real(*args, **kwargs), [0]

        def failing(state, batch):
            calls[0] += 1
            if calls[0] >= step:
                raise jax.errors.JaxRuntimeError(message)
            return step_fn(state, batch)
        return failing
    monkeypatch.setattr(trainer_module, "make_train_step", make)


def test_out_of_memory_names_the_batch_settings_and_keeps_checkpoints(tmp_path, monkeypatch):
    _failing_from(3, "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 9.10GiB.\ndetails", monkeypatch)
    with pytest.raises(DeviceMemoryError) as caught:
        train(mlp_task(make_batches(4, 8)), _config(6, accum_steps=2), tmp_path)
    devices = jax.device_count()
    message = str(caught.value)
    assert f"training step 3 ran out of device memory (the last good checkpoint is step 2 in {tmp_path}" in message
    assert (f"train.batch_size=8 over {devices} device(s) with train.accum_steps=2 is a micro-batch of "
            f"{8 // devices // 2} a device") in message
    assert message.endswith("XLA said: RESOURCE_EXHAUSTED: Out of memory while trying to allocate 9.10GiB.")
    assert Checkpointer(tmp_path / "checkpoints").all_steps() == [2]


def test_other_runtime_errors_pass_through(tmp_path, monkeypatch):
    _failing_from(1, "INTERNAL: something else", monkeypatch)
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL: something else"):
        train(mlp_task(make_batches(2, 8)), _config(2), tmp_path)
