"""Checkpoints verified on load: a flipped byte, a truncated, deleted or unreadable file is refused
naming the file (issue 38, cases 1 and 6); incomplete step folders are ignored, never in the way."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from tests.train_fixtures import make_batches, mlp_task
from vla_jax.train.checkpoint import MANIFEST, CheckpointError, Checkpointer
from vla_jax.train.config import TrainConfig
from vla_jax.train.trainer import train

CONFIG = TrainConfig(steps=4, batch_size=8, log_every=1, checkpoint_every=2, keep_checkpoints=3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("trained")
    result = train(mlp_task(make_batches(3, 8)), CONFIG, run, seed=0)
    return run, result


@pytest.fixture
def run(trained, tmp_path):
    shutil.copytree(trained[0], tmp_path / "run")
    return tmp_path / "run"


def _like(trained):
    return jax.eval_shape(lambda: trained[1].state)


def _largest_file(step_dir):
    files = [os.path.join(root, name) for root, _, names in os.walk(step_dir) for name in names if name != MANIFEST]
    return max(files, key=os.path.getsize)


def test_manifest_lists_every_file_and_restore_is_exact(trained):
    run, result = trained
    checkpoints = Checkpointer(run / "checkpoints")
    assert checkpoints.all_steps() == [2, 4]
    step_dir = run / "checkpoints" / "4"
    manifest = json.loads((step_dir / MANIFEST).read_text())["files"]
    on_disk = sorted(os.path.relpath(os.path.join(r, n), step_dir) for r, _, ns in os.walk(step_dir) for n in ns)
    assert sorted([*manifest, MANIFEST]) == sorted(on_disk)
    assert all(entry["size"] == os.path.getsize(step_dir / name) for name, entry in manifest.items())
    state, _ = checkpoints.restore(_like(trained))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(result.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_flipped_bytes_in_the_largest_file_are_refused_naming_it(trained, run):
    target = _largest_file(run / "checkpoints" / "4")
    data = bytearray(open(target, "rb").read())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    open(target, "wb").write(bytes(data))
    with pytest.raises(CheckpointError, match=f"{target} is corrupted"):
        Checkpointer(run / "checkpoints").restore(_like(trained))
    with pytest.raises(CheckpointError, match="is corrupted"):
        train(mlp_task(make_batches(3, 8)), CONFIG, run, seed=0, resume=True)


def test_unreadable_meta_is_refused_naming_the_path(run):
    meta = run / "checkpoints" / "4" / "meta" / "metadata"
    size = os.path.getsize(meta)
    meta.write_bytes(b"{" + b"\0" * (size - 1))  # same size, not JSON
    with pytest.raises(CheckpointError, match=f"{meta} is corrupted"):
        Checkpointer(run / "checkpoints").restore_meta()


def test_truncated_and_deleted_files_are_reported_as_such(trained, run):
    step_dir = run / "checkpoints" / "4"
    target = _largest_file(step_dir)
    size = os.path.getsize(target)
    with open(target, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(CheckpointError, match=f"{target} is truncated or extended: {size // 2} bytes, the save wrote {size}"):
        Checkpointer(run / "checkpoints").restore(_like(trained))
    os.remove(target)
    with pytest.raises(CheckpointError, match=f"{target} is missing"):
        Checkpointer(run / "checkpoints").restore(_like(trained))


def test_incomplete_step_folders_are_ignored_and_replaced(trained, run):
    checkpoints_dir = run / "checkpoints"
    (checkpoints_dir / "6").mkdir()  # an empty step folder above the good ones
    shutil.copytree(checkpoints_dir / "4", checkpoints_dir / "8")
    os.remove(checkpoints_dir / "8" / MANIFEST)  # orbax's rename done, the manifest never written
    checkpoints = Checkpointer(checkpoints_dir)
    assert (checkpoints.all_steps(), checkpoints.latest_step(), checkpoints.step_folders()) == ([2, 4], 4, [2, 4, 6, 8])
    _, meta = checkpoints.restore(_like(trained))
    assert meta["step"] == 4
    # Resumed to 8: the steps take the folders 6 and 8 over, each now complete and verified.
    longer = TrainConfig(steps=8, batch_size=8, log_every=1, checkpoint_every=2, keep_checkpoints=3)
    resumed = train(mlp_task(make_batches(3, 8)), longer, run, seed=0, resume=True)
    fresh = train(mlp_task(make_batches(3, 8)), longer, run.parent / "fresh", seed=0)
    checkpoints = Checkpointer(checkpoints_dir)
    assert checkpoints.all_steps() == [4, 6, 8]
    assert checkpoints.restore_meta(6)["step"] == 6
    for a, b in zip(jax.tree.leaves(resumed.state), jax.tree.leaves(fresh.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_run_with_only_incomplete_folders_is_not_overwritten_silently(tmp_path):
    (tmp_path / "checkpoints" / "2").mkdir(parents=True)
    with pytest.raises(FileExistsError, match=r"step folders \[2\].*--resume"):
        train(mlp_task(make_batches(3, 8)), CONFIG, tmp_path, seed=0)
    with pytest.raises(FileNotFoundError, match=r"step folders \[2\] have no checksums.json"):
        Checkpointer(tmp_path / "checkpoints").restore_meta()
