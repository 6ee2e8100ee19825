"""The paired serving layout of the two ViTs (vla_jax.inference.paired_vits) computes what they compute apart."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vla_jax.inference.paired_vits import TOWERS, Pairing, can_pair, pair_vit_params, paired_features
from vla_jax.models.film import FUSED_FILM, FusedFiLM
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.vit import ViT, ViTConfig

NO_LORA = LoRAConfig(rank=0)
# Different widths (and so head dims), MLP widths, depths, token counts, GELUs and LayerScale: every
# kind of padding the layout does. SigLIP-like runs 4 blocks to its features, DINOv2-like 2.
SIGLIP = ViTConfig(width=48, depth=5, heads=2, mlp_dim=80, patch=8, image_size=16, class_token=False, registers=0,
                   layer_scale=False, activation="gelu_tanh", fused_film=True)
DINO = ViTConfig(width=32, depth=3, heads=2, mlp_dim=96, patch=8, image_size=16, class_token=True, registers=4,
                 layer_scale=True, activation="gelu", fused_film=True)


def _randomised(tree, key):
    """Every leaf random (LayerScale and FiLM are initialised near zero, which would hide errors)."""
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(treedef, [jax.random.normal(k, x.shape, x.dtype) * (0.5 if x.ndim == 1 else x.shape[0] ** -0.5)
                                        for k, x in zip(keys, leaves)])


def _towers(configs, film: bool):
    pixels = jax.random.normal(jax.random.key(0), (3, 16, 16, 3), jnp.float32)
    condition = jax.random.normal(jax.random.key(1), (3, 8), jnp.float32)
    out = {}
    for i, (name, config) in enumerate(zip(TOWERS, configs)):
        vit = ViT(config, NO_LORA, use_film=film)
        params = _randomised(vit.init(jax.random.key(2 + i), pixels, condition if film else None)["params"],
                             jax.random.key(10 + i))
        modulations = (FusedFiLM(config.depth, config.width).apply({"params": params[FUSED_FILM]}, condition)
                       if film else None)
        expected = vit.apply({"params": params}, pixels, modulations=modulations)
        out[name] = (params, modulations, expected)
    return pixels, out


@pytest.mark.parametrize("configs, film", [((SIGLIP, DINO), True), ((SIGLIP, DINO), False),
                                           ((dataclasses.replace(SIGLIP, depth=3), DINO), True),
                                           ((dataclasses.replace(DINO, fused_film=True), SIGLIP), True)])
def test_paired_features_equal_the_vits_run_apart(configs, film):
    pixels, towers = _towers(configs, film)
    pairing = Pairing(configs)
    trees = {name: {k: v for k, v in towers[name][0].items() if k != FUSED_FILM} for name in TOWERS}
    paired = pair_vit_params(trees, pairing)
    modulations = {name: towers[name][1] for name in TOWERS} if film else None
    got = jax.jit(lambda t, p, m: paired_features(t, p, m, pairing=pairing, dtype=jnp.float32))(
        paired, {name: pixels for name in TOWERS}, modulations)
    for name in TOWERS:
        expected = towers[name][2]
        assert got[name].shape == expected.shape
        np.testing.assert_allclose(np.asarray(got[name]), np.asarray(expected), rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(expected))))


def test_pairing_shapes_and_refusals():
    pairing = Pairing((SIGLIP, DINO))
    assert (pairing.width, pairing.mlp_dim, pairing.tokens) == (48, 96, (4, 9))
    assert (pairing.blocks, pairing.shared, pairing.deeper) == ((4, 2), 2, 0)
    assert not can_pair(SIGLIP, dataclasses.replace(DINO, heads=4))
    with pytest.raises(ValueError, match="heads"):
        Pairing((SIGLIP, dataclasses.replace(DINO, heads=4)))


def test_the_paper_size_vits_pair_at_siglips_shapes():
    """Abstractly at the `paper` size: DINOv2 padded to SigLIP's width, heads and MLP, 23 shared
    blocks and SigLIP's last 3 alone, features of each ViT's own shape."""
    from vla_jax.inference import predict as inference
    from vla_jax.models import sizes

    paper = sizes.get_config("paper")
    serving = inference.inference_config(paper)
    pairing = inference.vit_pairing(serving)
    assert (pairing.width, pairing.mlp_dim, pairing.tokens) == (1152, 4352, (256, 261))
    assert (pairing.blocks, pairing.shared, pairing.deeper) == ((26, 23), 23, 0)
    pixels = jax.ShapeDtypeStruct((2, 224, 224, 3), jnp.float32)
    trees = {name: jax.eval_shape(lambda x, c=getattr(serving, name): ViT(c, NO_LORA).init(jax.random.key(0), x),
                                  pixels)["params"] for name in TOWERS}
    paired = jax.eval_shape(lambda t: pair_vit_params(t, pairing), trees)
    assert paired["pairs"]["blocks_22"]["qkv/kernel"].shape == (2, 1152, 3456)
    assert paired["pairs"]["blocks_0"]["fc1/bias"].shape == (2 * 4352,)
    assert sorted(paired["tail"]) == ["blocks_23", "blocks_24", "blocks_25"]
    modulations = {name: jax.ShapeDtypeStruct((2, c.depth, 2, c.width), jnp.bfloat16)
                   for name, c in zip(TOWERS, pairing.configs)}
    features = jax.eval_shape(lambda t, p, m: paired_features(t, p, m, pairing=pairing, dtype=jnp.bfloat16),
                              paired, {name: pixels for name in TOWERS}, modulations)
    assert {name: f.shape for name, f in features.items()} == {"siglip": (2, 256, 1152), "dino": (2, 256, 1024)}
