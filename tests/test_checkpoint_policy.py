"""The trained-checkpoint policy: the same numbers as the training-time pipeline, through the socket.

A `tiny` VLA with LoRA adapters made non-zero (so merging them is not a no-op), statistics from
random data, and the shared observation transform.
"""

import dataclasses

import jax
import numpy as np
import optax
import pytest

from vla_jax.actions.codec import ActionCodec, ActionSpaceConfig, compact_actions, fit_pca
from vla_jax.actions.normalize import NormStats
from vla_jax.actions.proprio import ProprioNorm, fit_feature_stats
from vla_jax.config.overrides import to_dict
from vla_jax.control.planner import PICK_PROMPT
from vla_jax.data.tokenizer import ByteTokenizer
from vla_jax.data.transforms import ObservationTransform
from vla_jax.inference.checkpoint_policy import CheckpointPolicy, Serving, read_meta
from vla_jax.inference.policy import ObservationError, run_policy
from vla_jax.models import vla
from vla_jax.models.lora import LoRAConfig, is_lora_path
from vla_jax.models.sizes import get_config
from vla_jax.models.trainable import trainable_mask
from vla_jax.serve.client import PolicyClient
from vla_jax.serve.server import PolicyServer, ServerLimits, ServerThread
from vla_jax.train.checkpoint import CheckpointError, Checkpointer
from vla_jax.train.state import create_train_state

CAMERAS = ("hand_left", "front")
MAX_PROMPT = 48


def make_stats(n_frames=200, seed=0):
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n_frames, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    joints = rng.normal(size=(n_frames, 3)) @ rng.normal(size=(3, 16))
    states = np.concatenate([rng.normal(size=(n_frames, 3)), quats, joints], -1)
    actions = states + np.concatenate([rng.normal(scale=0.05, size=(n_frames, 3)), np.zeros((n_frames, 4)),
                                       rng.normal(scale=0.05, size=(n_frames, 16))], -1)
    pca = fit_pca(actions[:, 7:])
    compact = np.asarray(jax.jit(compact_actions)(actions, states, pca))
    proprio = NormStats.compute(states)
    return {"proprio": proprio.to_json(), "proprio_features": fit_feature_stats([states], proprio.q01, proprio.q99),
            "raw_action": NormStats.compute(actions).to_json(),
            "compact_action": NormStats.compute(compact).to_json(), "hand_pca": pca.to_json()}


@jax.jit
def _perturb_lora(params, key):
    """LoRA B starts at zero; give every adapter leaf random values so merging changes kernels."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    keys = iter(jax.random.split(key, len(flat)))
    def perturb(path, leaf):
        names = tuple(getattr(p, "key", "") for p in path)
        return 0.05 * jax.random.normal(next(keys), leaf.shape, leaf.dtype) if is_lora_path(names) else leaf
    return jax.tree_util.tree_map_with_path(perturb, params)


@pytest.fixture(scope="module")
def setup():
    stats = make_stats()
    model = dataclasses.replace(get_config("tiny", lora=LoRAConfig(rank=4, alpha=8.0)),
                                proprio_norm=ProprioNorm.from_stats(stats))
    params = _perturb_lora(vla.init(jax.random.key(0), model), jax.random.key(1))
    codec = ActionCodec.from_stats(stats, "compact", 4)
    transform = ObservationTransform(model.image_size, MAX_PROMPT, ByteTokenizer())
    policy = CheckpointPolicy(model, params, codec, transform, CAMERAS, "tiny")
    return policy, model, params, codec, transform


def observation(n_worlds, seed, side=24):
    rng = np.random.default_rng(seed)
    proprio = rng.normal(scale=0.3, size=(n_worlds, 2, 23)).astype(np.float32)
    proprio[..., 3:7] /= np.linalg.norm(proprio[..., 3:7], axis=-1, keepdims=True)
    return {"images": {c: rng.integers(0, 256, (n_worlds, side, side, 3), dtype=np.uint8) for c in CAMERAS},
            "proprio": proprio, "prompt": [PICK_PROMPT[: 20 + 5 * w] for w in range(n_worlds)]}


def test_policy_equals_the_training_pipeline_with_unmerged_lora(setup):
    policy, model, params, codec, transform = setup
    obs = observation(3, seed=0)
    # The training pipeline: the loader's host normalisation per encoder, the unmerged model, the codec.
    pixels = [transform.images([obs["images"][c][w] for c in CAMERAS]) for w in range(3)]
    tokens = [transform.prompt(prompt) for prompt in obs["prompt"]]
    batch = {key: np.stack([p[key] for p in pixels]) for key in ("pixels_siglip", "pixels_dino")}
    batch |= {key: np.stack([t[key] for t in tokens]) for key in ("tokens", "token_mask")}
    batch["proprio"] = obs["proprio"]
    forward = jax.jit(lambda p, b: vla.apply(p, b, model, train=False, hand_head=False)[0]["actions"])
    normalised = forward(params, batch)
    reference = np.asarray(jax.jit(lambda c, a, s: c.decode(a, s))(codec, normalised, obs["proprio"][:, -1]))
    actions = run_policy(policy, obs)
    assert actions.shape == (3, model.chunk, 23) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, reference, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(actions[..., 3:7], axis=-1), 1.0, atol=1e-5)
    assert policy.spec.n_params < sum(x.size for x in jax.tree.leaves(params))  # adapters folded away


def test_padding_worlds_to_a_power_of_two_changes_no_world(setup):
    policy = setup[0]
    obs = observation(3, seed=1)
    together = run_policy(policy, obs)
    for w in range(3):
        alone = {"images": {c: obs["images"][c][w : w + 1] for c in CAMERAS}, "proprio": obs["proprio"][w : w + 1],
                 "prompt": obs["prompt"][w : w + 1]}
        # float32 rounding differs between batch shapes (joint angles of a few radians: ~1e-5)
        np.testing.assert_allclose(together[w : w + 1], run_policy(policy, alone), rtol=1e-4, atol=5e-5)


def test_a_prompt_longer_than_the_token_budget_is_bad_input(setup):
    policy = setup[0]
    obs = observation(1, seed=2)
    obs["prompt"] = ["x" * MAX_PROMPT]  # + BOS = one token too many
    with pytest.raises(ObservationError, match=f"has {MAX_PROMPT + 1} tokens; the model takes at most {MAX_PROMPT}"):
        policy.preprocess(obs)


def test_served_chunks_equal_the_local_policy(setup):
    policy = setup[0]
    obs = observation(2, seed=3)
    with ServerThread(PolicyServer(policy, ServerLimits(max_worlds=2), port=0)) as server, \
            PolicyClient(server.uri, timeout_s=30) as client:
        assert client.metadata() == policy.spec
        result = client.infer(**obs)
    np.testing.assert_array_equal(result.actions, run_policy(policy, obs))


def test_load_restores_a_trainer_checkpoint_and_serves_the_same_chunks(setup, tmp_path):
    policy, model, params, codec, transform = setup
    serving = Serving(name="base", size="tiny", cameras=CAMERAS, max_prompt_len=MAX_PROMPT, actions=ActionSpaceConfig())
    stats = make_stats()
    # the trainer's layout: a TrainState (trainable/frozen split, optimizer state) plus JSON meta
    mask = trainable_mask(params, train_base=False)
    state = create_train_state(params, mask, optax.adam(1e-3), jax.random.PRNGKey(0), "float32")
    checkpoints = Checkpointer(tmp_path / "run" / "checkpoints")
    meta = {"model": to_dict(model), "stats": stats, "serving": to_dict(serving)}
    checkpoints.save(7, state, meta)
    checkpoints.wait()
    loaded = CheckpointPolicy.load(tmp_path / "run")
    assert read_meta(tmp_path / "run") == {**meta, "step": 7} == read_meta(tmp_path / "run" / "checkpoints", step=7)
    assert loaded.spec == dataclasses.replace(policy.spec, model_size="tiny")
    obs = observation(2, seed=4)
    np.testing.assert_allclose(run_policy(loaded, obs), run_policy(policy, obs), rtol=1e-6, atol=1e-6)
    # 64 flipped bytes inside the largest parameter file: refused by name, never served (issue 38, case 1).
    files = [p for p in (tmp_path / "run" / "checkpoints" / "7" / "state").rglob("*") if p.is_file()]
    largest = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 64])
    largest.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=f"{largest} is corrupted"):
        CheckpointPolicy.load(tmp_path / "run")


def test_load_names_what_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory"):
        CheckpointPolicy.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no step folder"):
        CheckpointPolicy.load(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="no step folder"):
        read_meta(tmp_path / "empty")


def test_load_names_parameters_that_do_not_fit_the_model(setup, tmp_path):
    _, model, params, _, _ = setup
    state = create_train_state(params, trainable_mask(params, train_base=False), optax.adam(1e-3),
                               jax.random.PRNGKey(0), "float32")
    other = dataclasses.replace(model, head_hidden=2 * model.head_hidden)
    serving = Serving(name="base", size="tiny", cameras=CAMERAS, max_prompt_len=MAX_PROMPT, actions=ActionSpaceConfig())
    checkpoints = Checkpointer(tmp_path / "checkpoints")
    checkpoints.save(1, state, {"model": to_dict(other), "stats": make_stats(), "serving": to_dict(serving)})
    checkpoints.wait()
    with pytest.raises(ValueError, match=r"do not match the model code.*other shapes.*action_head"):
        CheckpointPolicy.load(tmp_path)
