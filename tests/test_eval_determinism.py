"""A world's closed-loop outcome depends only on (policy, task, seed, collaborator, world index):
not on how many worlds run beside it, and not on which command evaluated the checkpoint.

The policy is a `tiny` VLA with random weights served through `CheckpointPolicy`, as trained runs
are; what it is shown at every query (the proprio history, i.e. the whole closed-loop state the
robot measured) is recorded and compared bit for bit.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments.run import main
from tests.experiment_fixtures import tiny_data_root
from tests.test_checkpoint_policy import MAX_PROMPT, make_stats
from vla_jax.actions.codec import ActionCodec
from vla_jax.actions.proprio import ProprioNorm
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.data.tokenizer import ByteTokenizer
from vla_jax.data.transforms import ObservationTransform
from vla_jax.eval.config import RolloutConfig
from vla_jax.eval.policies import TrainedPolicy
from vla_jax.eval.results import OUTCOMES_FILE
from vla_jax.eval.rollout import evaluate
from vla_jax.models import vla
from vla_jax.models.sizes import get_config
from vla_jax.inference.checkpoint_policy import CheckpointPolicy

CAMERAS = ("hand_left", "front")


class _Watched:
    """A served policy that records the proprio history of every world at every query."""

    def __init__(self, staged):
        self.staged, self.spec, self.seen = staged, staged.spec, []

    def preprocess(self, observations):
        self.seen.append(np.array(observations["proprio"]))
        return self.staged.preprocess(observations)

    def model(self, inputs):
        return self.staged.model(inputs)

    def decode(self, outputs, observations):
        return self.staged.decode(outputs, observations)


@pytest.fixture(scope="module")
def staged():
    stats = make_stats()
    model = dataclasses.replace(get_config("tiny"), proprio_norm=ProprioNorm.from_stats(stats))
    params = vla.init(jax.random.key(0), model)
    codec = ActionCodec.from_stats(stats, "compact", 4)
    return CheckpointPolicy(model, params, codec, ObservationTransform(model.image_size, MAX_PROMPT, ByteTokenizer()),
                            CAMERAS, "tiny")


def _rollout(staged, n_worlds, world_batch):
    watched = _Watched(staged)
    config = RolloutConfig(engine="mujoco", chunking=ChunkingConfig(mode="ensemble"), max_steps=8, render_size=32,
                           world_batch=world_batch)
    result = evaluate(TrainedPolicy(watched), "pick", n_worlds, ("A",), seed=0, config=config)
    return result, watched.seen  # one [world_batch, H, 23] per query, the groups one after another


def test_n_and_2n_worlds_agree_bit_for_bit_on_the_first_n(staged):
    small, seen_small = _rollout(staged, 3, world_batch=4)  # one group, padded by a fourth world
    large, seen_large = _rollout(staged, 6, world_batch=4)  # worlds 0-3, then 4-5 padded
    assert len(seen_large) == 2 * len(seen_small) == 16  # a query per control step, per group
    first_group = np.stack(seen_large[: len(seen_small)])[:, :3]
    seen_small = np.stack(seen_small)[:, :3]
    # The random policy moves the arm: the trajectories are not trivially equal.
    assert np.abs(seen_small[-1, :, -1] - seen_small[0, :, -1]).max() > 1e-3
    np.testing.assert_array_equal(seen_small, first_group)
    for field in ("success", "failure", "end_time"):
        np.testing.assert_array_equal(getattr(small.outcomes, field), getattr(large.outcomes, field)[:3])


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_data_root(tmp_path_factory.mktemp("data"))


def test_the_run_and_the_command_line_write_the_same_closed_loop_files(data_root, tmp_path):
    from vla_jax.eval.__main__ import main as evaluate_main

    closed_loop = ["--set", "eval.closed_loop.n_worlds=3", "--set", "eval.closed_loop.rollout.max_steps=4",
                   "--set", "eval.closed_loop.rollout.world_batch=2"]
    assert main(["--exp", "paper", "--size", "tiny", "--workdir", str(tmp_path), "--set",
                 f"data.root={data_root}", *closed_loop]) == 0
    evaluation = tmp_path / "paper" / "full" / "seed_0" / "evaluation"
    out = tmp_path / "cli"
    assert evaluate_main(["--checkpoint", str(evaluation.parent), "--out", str(out)]) == 0
    for name in ("closed_loop.json", OUTCOMES_FILE):
        assert (out / name).read_bytes() == (evaluation / name).read_bytes(), name
    metrics = json.loads((out / "closed_loop.json").read_text())
    assert metrics["closed_loop/pick/all/episodes"] == 3.0
    rows = (out / OUTCOMES_FILE).read_text().splitlines()
    assert rows[0] == "task,collaborator,world,success,failure,end_time_s"
    assert [r.split(",")[:3] for r in rows[1:]] == [["pick", "A", str(w)] for w in range(3)]
