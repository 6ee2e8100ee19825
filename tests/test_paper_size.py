"""The `paper` size is the real OpenVLA-7B architecture: built abstractly, its parameter counts
match the published sizes and, exactly, timm's ViTs built on PyTorch's meta device."""

import math

import jax
import jax.numpy as jnp
import pytest
from flax import traverse_util

from vla_jax.models import sizes
from vla_jax.models.llama import Llama
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.vit import ViT

PAPER = sizes.get_config("paper")
BASE = LoRAConfig(rank=0)


def count(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


def abstract_vit(config):
    pixels = jnp.zeros((1, config.image_size, config.image_size, 3))
    return jax.eval_shape(lambda: ViT(config, BASE).init(jax.random.key(0), pixels))["params"]


@pytest.fixture(scope="module")
def llama_params():
    tokens, mask = jnp.zeros((1, 2), jnp.int32), jnp.ones((1, 2), bool)
    return jax.eval_shape(lambda: Llama(PAPER.llm, BASE).init(jax.random.key(0), tokens, mask, method=Llama.causal_lm))["params"]


def test_llama_2_7b_count(llama_params):
    # LLaMA-2-7B has 6,738,415,616 parameters; OpenVLA's vocabulary of 32064 adds 64 rows to the
    # embedding and to the LM head.
    assert count(llama_params) == 6_738_415_616 + 2 * 64 * 4096
    assert abs(count(llama_params) - 6.74e9) / 6.74e9 < 0.01
    assert llama_params["layers_0"]["attn"]["q_proj"]["kernel"].shape == (4096, 4096)


def test_vit_counts_match_published_sizes():
    dino, siglip = count(abstract_vit(PAPER.dino)), count(abstract_vit(PAPER.siglip))
    # DINOv2 ViT-L/14: 0.30 B (304 M at 518 px; 1.1 M fewer position embeddings at 224 px).
    assert abs(dino - 0.30e9) / 0.30e9 < 0.015
    # SigLIP So400m/14 tower without its MAP pooling head, which OpenVLA does not use.
    assert abs(siglip - 0.4124e9) / 0.4124e9 < 0.01
    assert PAPER.siglip.num_patches == PAPER.dino.num_patches == 256
    assert PAPER.dino.width + PAPER.siglip.width == 2176


def test_vit_counts_equal_timm():
    torch = pytest.importorskip("torch")
    timm = pytest.importorskip("timm")
    unused = ("norm.", "attn_pool.", "head.")  # the parts OpenVLA's featurisers never run
    with torch.device("meta"):
        for name, config in [("vit_large_patch14_reg4_dinov2", PAPER.dino), ("vit_so400m_patch14_siglip_224", PAPER.siglip)]:
            reference = timm.create_model(name, pretrained=False, img_size=224, num_classes=0)
            expected = sum(p.numel() for n, p in reference.named_parameters() if not n.startswith(unused))
            assert count(abstract_vit(config)) == expected, name


def test_paper_vla_builds_abstractly():
    from vla_jax.models import vla

    shapes = jax.eval_shape(lambda: vla.init(jax.random.key(0), PAPER))
    flat = traverse_util.flatten_dict(shapes)
    assert flat[("projector", "fc1", "kernel")].shape == (2176, 8704)
    assert flat[("projector", "fc3", "kernel")].shape == (4096, 4096)
    assert flat[("llm", "layers_31", "attn", "q_proj", "lora_a")].shape == (4096, 32)
    assert flat[("action_head", "mlp", "fc_in", "kernel")].shape == (PAPER.action_dim * 4096, 1024)
