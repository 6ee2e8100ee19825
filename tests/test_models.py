"""The VLA model: adapters start as no-ops, LoRA merges exactly, the attention pattern, shapes, retracing."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from vla_jax.actions import proprio
from vla_jax.config.overrides import ConfigError
from vla_jax.models import activations, film, llama, lora, sizes, vit, vla
from vla_jax.models.llama import Llama
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.trainable import cast_params, split_trainable, trainable_mask

# `tiny` itself trains from scratch without LoRA; these tests exercise the adapters.
TINY = sizes.get_config("tiny", lora=LoRAConfig(rank=8, alpha=16.0))


@pytest.fixture(scope="module")
def params():
    return vla.init(jax.random.key(0), TINY)


def random_batch(config, batch_size=2, num_images=2, prompt_length=6, seed=0):
    rng = np.random.default_rng(seed)
    batch = vla.example_batch(config, batch_size, num_images, prompt_length)
    batch["pixels_siglip"] = rng.normal(size=batch["pixels_siglip"].shape).astype(np.float32)
    batch["pixels_dino"] = rng.normal(size=batch["pixels_dino"].shape).astype(np.float32)
    batch["tokens"] = rng.integers(2, 300, size=batch["tokens"].shape).astype(np.int32)
    batch["token_mask"] = np.arange(prompt_length)[None] < np.array([prompt_length, prompt_length - 2])[:batch_size, None]
    batch["proprio"] = rng.uniform(-1, 1, size=batch["proprio"].shape).astype(np.float32)
    return batch


def randomise(tree, predicate, seed=1, scale=0.5):
    flat = traverse_util.flatten_dict(tree)
    keys = jax.random.split(jax.random.key(seed), len(flat))
    return traverse_util.unflatten_dict({
        k: scale * jax.random.normal(key, v.shape) if predicate(k) else v for key, (k, v) in zip(keys, flat.items())})


_apply = jax.jit(lambda p, b, c, hand_head=True: vla.apply(p, b, c, train=False, hand_head=hand_head),
                 static_argnums=(2, 3))


def actions(p, batch, config=TINY):
    return np.asarray(_apply(p, batch, config)[0]["actions"])


def test_lora_with_zero_b_equals_the_base_model(params):
    batch = random_batch(TINY)
    base, adapters = lora.split_lora(params)
    assert adapters and all(k[-1] in lora.LORA_LEAVES for k in traverse_util.flatten_dict(adapters))
    np.testing.assert_allclose(actions(params, batch), actions(base, batch), atol=1e-6, rtol=1e-6)
    assert lora.merge_trees(base, adapters).keys() == params.keys()


def test_merged_lora_equals_unmerged(params):
    batch = random_batch(TINY)
    trained = randomise(params, lambda k: k[-1] == "lora_b", scale=0.05)
    unmerged = actions(trained, batch)
    assert not np.allclose(unmerged, actions(params, batch), atol=1e-4)  # the adapters do act
    merged = lora.merge_lora(trained, TINY.lora)
    assert not any(lora.is_lora_path(k) for k in traverse_util.flatten_dict(merged))
    np.testing.assert_allclose(actions(merged, batch), unmerged, atol=1e-5, rtol=1e-5)


def test_fused_projections_equal_separate_ones(params):
    """q/k/v and gate/up joined into one kernel each compute the same actions; the fused tree has
    3 fewer kernels a layer, of the summed widths, in either layer layout; adapters are refused."""
    batch = random_batch(TINY)
    trained = lora.merge_lora(randomise(params, lambda k: k[-1] == "lora_b", scale=0.05), TINY.lora)
    fused_config = dataclasses.replace(TINY, llm=dataclasses.replace(TINY.llm, fused_projections=True))
    fused = {**trained, "llm": llama.fuse_projections(trained["llm"])}
    cfg, layer = TINY.llm, fused["llm"]["layers_0"]
    assert set(layer["attn"]) == {"qkv_proj", "o_proj"} and set(layer["mlp"]) == {"gate_up_proj", "down_proj"}
    assert layer["attn"]["qkv_proj"]["kernel"].shape == (cfg.width, (cfg.heads + 2 * cfg.kv_heads) * cfg.head_dim)
    np.testing.assert_array_equal(layer["mlp"]["gate_up_proj"]["kernel"][:, cfg.mlp_dim:],
                                  trained["llm"]["layers_0"]["mlp"]["up_proj"]["kernel"])
    np.testing.assert_allclose(actions(fused, batch, fused_config), actions(trained, batch), atol=1e-5, rtol=1e-5)
    stacked = llama.fuse_projections(llama.to_layer_layout(trained["llm"], scan_layers=True))
    np.testing.assert_array_equal(stacked["layers"]["attn"]["qkv_proj"]["kernel"][1],
                                  fused["llm"]["layers_1"]["attn"]["qkv_proj"]["kernel"])
    with pytest.raises(ValueError, match="LoRA adapters present.*merge them first"):
        llama.fuse_projections(params["llm"])


def test_fused_film_equals_per_block_film(params):
    """Every block's FiLM joined into one product per ViT computes the same actions; its kernel
    holds block i's gamma then beta in columns [2iD, (2i+2)D); a tree without FiLM is unchanged."""
    batch = random_batch(TINY)
    trained = randomise(params, lambda k: "film" in k, scale=0.05)
    assert not np.allclose(actions(trained, batch), actions(params, batch), atol=1e-4)  # FiLM acts
    fused = {**trained, "siglip": film.fuse_film(trained["siglip"]), "dino": film.fuse_film(trained["dino"])}
    d = TINY.siglip.width
    kernel = fused["siglip"]["film"]["kernel"]
    assert kernel.shape == (TINY.llm.width, TINY.siglip.depth * 2 * d)
    assert not any("film" in block for name, block in fused["siglip"].items() if name.startswith("blocks_"))
    np.testing.assert_array_equal(kernel[:, 3 * d:4 * d], trained["siglip"]["blocks_1"]["film"]["beta"]["kernel"])
    fused_config = dataclasses.replace(TINY, siglip=dataclasses.replace(TINY.siglip, fused_film=True),
                                       dino=dataclasses.replace(TINY.dino, fused_film=True))
    np.testing.assert_allclose(actions(fused, batch, fused_config), actions(trained, batch), atol=1e-5, rtol=1e-5)
    plain = traverse_util.unflatten_dict({k: v for k, v in traverse_util.flatten_dict(trained["dino"]).items()
                                          if "film" not in k})
    assert film.fuse_film(plain) is plain


def test_last_layer_on_the_action_block_only_computes_the_same_actions(params):
    """llm.last_layer_queries = the action block: the last layer's attention, o_proj and MLP run on
    those tokens only and the actions are unchanged (prompt padding in the batch); the hand head,
    which reads the camera tokens' last states, is refused; scanned layers are refused."""
    batch = random_batch(TINY)
    trained = randomise(params, lambda k: k[-1] == "lora_b", scale=0.05)
    config = dataclasses.replace(TINY, llm=dataclasses.replace(TINY.llm, last_layer_queries=TINY.num_action_tokens))
    outputs, aux = _apply(trained, batch, config, False)
    assert aux["llm/hidden"].shape == (2, TINY.num_action_tokens, TINY.llm.width)
    np.testing.assert_allclose(np.asarray(outputs["actions"]), actions(trained, batch), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="hand head"):
        _apply(trained, batch, config, True)
    with pytest.raises(ValueError, match="serving layout"):
        dataclasses.replace(TINY.llm, last_layer_queries=4, scan_layers=True)


def test_zero_widened_vit_mlp_computes_the_same_features(params):
    """pad_mlp widens every block's fc1 (columns, bias) and fc2 (rows) with zeros to mlp_dim: the
    actions are unchanged (GELU(0) = 0, for SigLIP's tanh form and DINOv2's exact one)."""
    batch = random_batch(TINY)
    trained = randomise(lora.merge_lora(params, TINY.lora), lambda k: k[-2:-1] in (("fc1",), ("fc2",)), scale=0.3)
    widths = {name: getattr(TINY, name).mlp_dim + 24 for name in ("siglip", "dino")}
    padded = {**trained, **{name: vit.pad_mlp(trained[name], w) for name, w in widths.items()}}
    block = padded["siglip"]["blocks_0"]
    assert block["fc1"]["kernel"].shape[1] == block["fc1"]["bias"].shape[0] == block["fc2"]["kernel"].shape[0] == widths["siglip"]
    assert not np.any(block["fc1"]["bias"][-24:]) and not np.any(block["fc2"]["kernel"][-24:])
    np.testing.assert_array_equal(block["fc2"]["bias"], trained["siglip"]["blocks_0"]["fc2"]["bias"])
    config = dataclasses.replace(TINY, **{name: dataclasses.replace(getattr(TINY, name), mlp_dim=w) for name, w in widths.items()})
    np.testing.assert_allclose(actions(padded, batch, config), actions(trained, batch), atol=1e-5, rtol=1e-5)
    assert (vit.padded_mlp_dim(4304), vit.padded_mlp_dim(4096), vit.padded_mlp_dim(128)) == (4352, 4096, 128)
    with pytest.raises(ValueError, match="merge them first"):
        vit.pad_mlp(params["siglip"], widths["siglip"])
    with pytest.raises(ValueError, match="more than mlp_dim"):
        vit.pad_mlp(trained["siglip"], TINY.siglip.mlp_dim - 1)


def test_exact_gelu_is_x_times_the_normal_cdf():
    """activations.gelu: closed-form values (Phi(1) = 0.841344746..., Phi(-2) = 0.022750131...) and
    jax.nn.gelu's exact (erfc) form to float32 rounding over [-8, 8]; the tanh form is jax's."""
    x = jnp.linspace(-8.0, 8.0, 1601, dtype=jnp.float32)
    np.testing.assert_allclose(activations.gelu(x), jax.nn.gelu(x, approximate=False), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(activations.gelu(jnp.array([0.0, 1.0, -2.0])),
                               [0.0, 0.8413447460685429, -2 * 0.022750131948179195], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(activations.gelu(x, approximate=True), jax.nn.gelu(x, approximate=True))
    assert activations.gelu(x.astype(jnp.bfloat16)).dtype == jnp.bfloat16


def test_patch_embedding_product_equals_the_strided_convolution():
    """PatchEmbed (one product over flattened patches) == a stride-p VALID convolution with the same
    [p, p, 3, D] kernel, nn.Conv's layout (so checkpoints map unchanged)."""
    rng = np.random.default_rng(0)
    pixels = jnp.asarray(rng.normal(size=(2, 12, 12, 3)), jnp.float32)
    embed = vit.PatchEmbed(width=5, patch=4, dtype=jnp.float32)
    variables = embed.init(jax.random.key(0), pixels)
    kernel = jnp.asarray(rng.normal(size=(4, 4, 3, 5)), jnp.float32)
    bias = jnp.asarray(rng.normal(size=(5,)), jnp.float32)
    assert variables["params"]["kernel"].shape == kernel.shape and variables["params"]["bias"].shape == bias.shape
    out = embed.apply({"params": {"kernel": kernel, "bias": bias}}, pixels)
    conv = jax.lax.conv_general_dilated(pixels, kernel, (4, 4), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        precision=jax.lax.Precision.HIGHEST) + bias
    assert out.shape == (2, 9, 5)
    np.testing.assert_allclose(out, conv.reshape(2, 9, 5), rtol=1e-5, atol=1e-5)


def test_film_at_init_equals_no_film(params):
    batch = random_batch(TINY)
    no_film = dataclasses.replace(TINY, film=False)
    without = traverse_util.unflatten_dict(
        {k: v for k, v in traverse_util.flatten_dict(params).items() if "film" not in k})
    # Equal up to float reassociation: the two configs compile to differently fused programs.
    np.testing.assert_allclose(actions(params, batch), actions(without, batch, no_film), atol=1e-5, rtol=1e-5)
    modulated = randomise(params, lambda k: "film" in k and k[-1] == "kernel", scale=0.2)
    assert not np.allclose(actions(modulated, batch), actions(params, batch), atol=1e-4)


def test_action_tokens_see_the_prefix_and_the_prefix_never_sees_them():
    """Perturb one sequence position at a time through the decoder with the VLA's mask."""
    llm = Llama(TINY.llm, TINY.lora)
    token_mask = jnp.array([[True, True, True, False]])
    prefix, actions_n = 3, 5
    positions, mask = vla.attention_layout(token_mask, prefix, actions_n)
    t = prefix + 4 + actions_n
    x = jax.random.normal(jax.random.key(0), (1, t, TINY.llm.width))
    p = llm.init(jax.random.key(1), x, positions, mask)
    run = jax.jit(lambda x: llm.apply(p, x, positions, mask))
    base = run(x)
    first_action = t - actions_n
    # An action token changed: every prefix output stays, every action output may move.
    moved = run(x.at[0, first_action + 2].add(1.0))
    np.testing.assert_array_equal(moved[0, :first_action], base[0, :first_action])
    assert np.all(np.abs(moved[0, first_action:] - base[0, first_action:]).max(-1) > 1e-6)
    # A prompt token changed: earlier prefix outputs stay, later prefix and all action outputs move.
    moved = run(x.at[0, prefix + 1].add(1.0))
    np.testing.assert_array_equal(moved[0, :prefix + 1], base[0, :prefix + 1])
    assert np.all(np.abs(moved[0, first_action:] - base[0, first_action:]).max(-1) > 1e-6)
    # The padded prompt slot is no key: changing it changes no other output.
    moved = run(x.at[0, prefix + 3].add(1.0))
    others = np.arange(t) != prefix + 3
    np.testing.assert_array_equal(moved[0, others], base[0, others])


def test_prompt_padding_does_not_change_the_actions(params):
    batch = random_batch(TINY, batch_size=1, prompt_length=5)
    longer = dict(batch, tokens=np.pad(batch["tokens"], ((0, 0), (0, 3)), constant_values=7),
                  token_mask=np.pad(batch["token_mask"], ((0, 0), (0, 3))))
    np.testing.assert_allclose(actions(params, longer), actions(params, batch), atol=1e-5)


@pytest.mark.parametrize("num_images", [1, 2, 4])
def test_shapes(params, num_images):
    batch = random_batch(TINY, num_images=num_images)
    outputs, aux = _apply(params, batch, TINY)
    assert outputs["actions"].shape == (2, TINY.chunk, TINY.action_dim)
    assert outputs["hand_keypoints"].shape == (2, num_images, 21, 2)
    assert outputs["target_logits"].shape == (2, 2)
    p = TINY.siglip.num_patches
    assert aux["siglip/patches"].shape == (2, num_images, p, TINY.siglip.width)
    assert aux["llm/hidden"].shape == (2, TINY.sequence_length(num_images, 6), TINY.llm.width)
    if num_images == 1:  # one compile of the inference variant is enough
        inference, _ = _apply(params, batch, TINY, False)
        assert set(inference) == {"actions"}
        np.testing.assert_allclose(inference["actions"], outputs["actions"], atol=1e-5, rtol=1e-5)


def test_no_retrace_across_steps(params):
    traces = []

    @jax.jit
    def step(p, batch):
        traces.append(1)
        return vla.apply(p, batch, TINY, train=True)[0]["actions"].sum()

    for seed in range(3):
        step(params, random_batch(TINY, seed=seed))
    assert len(traces) == 1


def test_trainable_mask_selects_adapters_and_new_modules(params):
    mask = traverse_util.flatten_dict(trainable_mask(params))
    assert mask[("llm", "layers_0", "attn", "q_proj", "lora_b")]
    assert mask[("dino", "blocks_1", "film", "gamma", "kernel")]
    assert mask[("action_head", "mlp", "fc_out", "kernel")] and mask[("proprio_projector", "fc1", "kernel")]
    assert not mask[("llm", "layers_0", "attn", "q_proj", "kernel")]
    assert not mask[("siglip", "patch_embed", "kernel")] and not mask[("llm", "embed_tokens", "embedding")]
    trainable, frozen = split_trainable(params)
    assert lora.merge_trees(trainable, frozen).keys() == params.keys()
    cast = traverse_util.flatten_dict(cast_params(params))
    assert cast[("llm", "layers_0", "attn", "q_proj", "kernel")].dtype == jnp.bfloat16
    assert cast[("llm", "layers_0", "attn", "q_proj", "lora_a")].dtype == jnp.float32


def test_bf16_base_runs_close_to_f32(params):
    batch = random_batch(TINY)
    config = dataclasses.replace(TINY, dtype="bfloat16")
    low = actions(cast_params(params), batch, config)
    np.testing.assert_allclose(low, actions(params, batch), atol=0.1)


def test_scanned_layers_equal_unrolled(params):
    from vla_jax.models.llama import to_layer_layout
    scanned_cfg = dataclasses.replace(TINY, llm=dataclasses.replace(TINY.llm, scan_layers=True,
                                                                     remat_policy="nothing_saveable"))
    scanned = dict(params, llm=to_layer_layout(params["llm"], scan_layers=True))
    assert scanned["llm"]["layers"]["attn"]["q_proj"]["kernel"].shape[0] == TINY.llm.depth
    batch = random_batch(TINY)
    np.testing.assert_allclose(actions(scanned, batch, scanned_cfg), actions(params, batch), atol=1e-5)
    assert to_layer_layout(scanned["llm"], scan_layers=False).keys() == params["llm"].keys()


def _proprio_stats(q01, q99, frame=(0.0, 1.0), step=(0.0, 1.0)):
    f = proprio.PROPRIO_FEATURES
    return {"proprio": {"q01": q01, "q99": q99},
            "proprio_features": {"frame_mean": np.full(f, frame[0]), "frame_std": np.full(f, frame[1]),
                                 "step_mean": np.full(f, step[0]), "step_std": np.full(f, step[1])}}


def test_proprio_bounds_map_q01_q99_to_minus_one_one():
    q01, q99 = np.linspace(-1, 1, 23), np.linspace(1, 3, 23)
    norm = proprio.ProprioNorm.from_stats(_proprio_stats(q01, q99))
    x = np.stack([q01, q99, (q01 + q99) / 2, q99 + 5])
    np.testing.assert_allclose(norm.bounds(x), [[-1] * 23, [1] * 23, [0] * 23, [1] * 23], atol=1e-6)
    with pytest.raises(ValueError, match=r"stats\['proprio'\]\['q01'\]: has shape \(3,\), expected \(23,\)"):
        proprio.ProprioNorm.from_stats(_proprio_stats(np.zeros(3), np.ones(3)))
    bad = _proprio_stats(q01, q99)
    bad["proprio_features"]["step_std"] = np.ones(24)
    with pytest.raises(ValueError, match="step_std"):
        proprio.ProprioNorm.from_stats(bad)


def test_unknown_size_names_the_closest():
    with pytest.raises(ConfigError, match="unknown model size 'smal'; did you mean 'small'"):
        sizes.get_config("smal")


def test_frame_features_are_sign_invariant_and_read_yaw():
    """The orientation features are two rotation-matrix columns: equal for q and -q (the recorded
    tool quaternion flips sign near w = 0), and cos/sin of the yaw for a downward tool."""
    norm = proprio.ProprioNorm.from_stats(_proprio_stats(-np.ones(23), np.ones(23)))
    yaw = 0.3
    down = np.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x: the tool points down
    turned = np.array([0.0, np.cos(yaw / 2), np.sin(yaw / 2), 0.0])  # yaw about z, then down
    state = np.zeros((2, 23), np.float32)
    state[:, :3] = [0.2, -0.4, 0.6]
    state[0, 3:7], state[1, 3:7] = turned, -turned
    state[:, 7:] = 0.5
    features = np.asarray(proprio.frame_features(state, norm))
    assert features.shape == (2, proprio.PROPRIO_FEATURES)
    np.testing.assert_allclose(features[0], features[1], atol=1e-6)
    np.testing.assert_allclose(features[0, :3], [0.2, -0.4, 0.6], atol=1e-6)
    # R = Rz(yaw) Rx(pi): first column (cos, sin, 0), second (sin, -cos, 0).
    c, s = np.cos(yaw), np.sin(yaw)
    np.testing.assert_allclose(features[0, 3:9], [c, s, 0, s, -c, 0], atol=1e-6)
    np.testing.assert_allclose(features[0, 9:], 0.5, atol=1e-6)
    plain = np.asarray(proprio.frame_features(np.concatenate([state[:1, :3], down[None], state[:1, 7:]], -1), norm))
    np.testing.assert_allclose(plain[0, 3:9], [1, 0, 0, 0, -1, 0], atol=1e-6)


def test_proprio_features_are_the_standardised_current_frame_and_increments():
    """Rows 0..H-2: (f[i+1] - f[i] - step_mean) / step_std; row H-1: (f[H-1] - frame_mean) / frame_std.
    The map is invertible: the frames come back from the features and the statistics."""
    rng = np.random.default_rng(0)
    history = rng.normal(scale=0.3, size=(5, 3, 23)).astype(np.float32)
    history[..., 3:7] /= np.linalg.norm(history[..., 3:7], axis=-1, keepdims=True)
    norm = proprio.ProprioNorm.from_stats(_proprio_stats(-np.ones(23), np.ones(23), frame=(0.1, 2.0), step=(-0.05, 0.01)))
    frames = np.asarray(proprio.frame_features(history, norm))
    features = np.asarray(proprio.proprio_features(history, norm))
    assert features.shape == (5, 3, proprio.PROPRIO_FEATURES)
    np.testing.assert_allclose(features[:, 2], (frames[:, 2] - 0.1) / 2.0, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(features[:, :2], (np.diff(frames, axis=1) + 0.05) / 0.01, rtol=1e-4, atol=1e-3)
    current = features[:, 2] * 2.0 + 0.1
    steps = features[:, :2] * 0.01 - 0.05
    recovered = np.stack([current - steps[:, 1] - steps[:, 0], current - steps[:, 1], current], axis=1)
    np.testing.assert_allclose(recovered, frames, atol=1e-5)
    # A padded history (the first frame repeated) reads as "not moving": zero raw increments.
    still = np.asarray(proprio.proprio_features(np.repeat(history[:, :1], 3, axis=1), norm))
    np.testing.assert_allclose(still[:, :2], 0.05 / 0.01, atol=1e-3)
