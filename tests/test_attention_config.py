"""The attention implementation is a config choice of the LLaMA and ViT configs."""

import dataclasses

import jax
import numpy as np
import pytest

from vla_jax.models import vla
from vla_jax.models.llama import LlamaConfig
from vla_jax.models.sizes import get_config
from vla_jax.models.vit import ViTConfig


def test_unknown_attention_implementation_is_named_in_the_error():
    with pytest.raises(ValueError, match="attention 'flash'"):
        LlamaConfig(vocab_size=8, width=8, depth=1, heads=2, kv_heads=2, mlp_dim=8, attention="flash")
    with pytest.raises(ValueError, match="attention 'flash'"):
        dataclasses.replace(get_config("tiny").siglip, attention="flash")
    assert isinstance(get_config("tiny").dino, ViTConfig)


def test_explicit_xla_attention_is_the_default_computation():
    config = get_config("tiny")
    xla = dataclasses.replace(config, llm=dataclasses.replace(config.llm, attention="xla"),
                              siglip=dataclasses.replace(config.siglip, attention="xla"),
                              dino=dataclasses.replace(config.dino, attention="xla"))
    params = vla.init(jax.random.key(0), config)
    batch = vla.example_batch(config, batch_size=2, num_images=2, prompt_length=3)
    batch["pixels_siglip"] = np.random.default_rng(0).normal(size=batch["pixels_siglip"].shape).astype(np.float32)
    run = lambda c: jax.jit(lambda p, b: vla.apply(p, b, c, train=False, hand_head=False)[0]["actions"])(params, batch)
    np.testing.assert_array_equal(np.asarray(run(config)), np.asarray(run(xla)))
