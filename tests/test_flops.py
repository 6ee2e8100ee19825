"""The analytic FLOP counter against hand counts and against the model's own parameter tree."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest
from flax import traverse_util

from vla_jax.models import flops, vla
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.sizes import get_config

LORA_TINY = get_config("tiny", lora=LoRAConfig())  # tiny trains from scratch; here with the paper's r=32 adapters


def test_tiny_forward_matches_hand_count():
    # tiny: ViTs 32 wide, 2 heads (E=16), MLP 64, 8-px patches of 16-px images -> P=4; SigLIP has no
    # prefix (t=4), DINOv2 a class token + 4 registers (t=9); only block 0 feeds the features.
    # LLM 64 wide, 4 heads, 2 KV heads (KV width 32), MLP 128, 2 layers; K=4, A=10, head 32.
    siglip = (2 * 4 * 192 * 32          # patch embedding, 8*8*3 -> 32
              + 2 * 4 * 32 * 96         # qkv
              + 2 * (2 * 4 * 16 * 4) * 2  # scores and values, 2 heads
              + 2 * 4 * 32 * 32         # proj
              + 2 * (2 * 1 * 64 * 32)   # FiLM gamma and beta from the 64-wide prompt mean
              + 2 * (2 * 4 * 32 * 64))  # fc1, fc2
    dino = (2 * 4 * 192 * 32 + 2 * 9 * 32 * 96 + 2 * (2 * 9 * 16 * 9) * 2 + 2 * 9 * 32 * 32
            + 2 * (2 * 1 * 64 * 32) + 2 * (2 * 9 * 32 * 64))
    projector = 2 * 4 * 64 * 256 + 2 * 4 * 256 * 64 + 2 * 4 * 64 * 64  # 64 -> 256 -> 64 -> 64
    proprio = 2 * 50 * 64 + 2 * 64 * 64  # history 2 x 25 features (vla_jax.actions.proprio)
    t = 1 + 4 + 1 + 4 + 40  # BOS, patches, proprio, prompt, K*A action tokens
    layer = (2 * t * 64 * 64 * 2          # q, o
             + 2 * t * 64 * 32 * 2        # k, v
             + 2 * (2 * t * 16 * t) * 4   # scores and values, 4 heads
             + 2 * t * 64 * 128 * 3)      # gate, up, down
    head = 2 * 4 * 640 * 32 + 2 * (2 * 4 * 32 * 32) + 2 * 4 * 32 * 10
    expected = siglip + dino + projector + proprio + 2 * layer + head
    assert expected == 9_485_184
    count = flops.count_flops(get_config("tiny"), batch_size=1, num_images=1, prompt_length=4,
                              lora=False, hand_head=False)
    assert count.forward == expected


def _rows_of(path, config, b, n, t):
    """How many rows each kernel of the VLA multiplies in one call (None: not run)."""
    top = path[0]
    if top in ("siglip", "dino"):
        vit = getattr(config, top)
        if path[1].startswith("blocks_") and int(path[1].split("_")[1]) > vit.feature_block % vit.depth:
            return None
        if path[1] == "patch_embed":
            return b * n * vit.num_patches
        if "film" in path:
            return b * n
        return b * n * (vit.num_patches + vit.num_prefix_tokens)
    if top == "projector":
        return b * n * config.siglip.num_patches
    if top == "proprio_projector":
        return b
    if top == "llm":
        return None if path[1] in ("lm_head", "embed_tokens") else b * t
    if top == "action_head":
        return b * config.chunk
    if top == "hand_head":
        return b * n if path[1] == "keypoints" else b
    raise AssertionError(f"unexpected module {path}")


@pytest.mark.parametrize("b,n,prompt", [(1, 1, 4), (3, 2, 7)])
def test_every_kernel_of_the_model_is_counted(b, n, prompt):
    """Linear FLOPs are 2 * rows * kernel size for every kernel (LoRA a and b included) in the real
    parameter tree; attention adds 4 * t^2 * width per layer and image."""
    config = LORA_TINY
    shapes = jax.eval_shape(lambda: vla.init(jax.random.key(0), config))
    t = config.sequence_length(n, prompt)
    linear = 0
    for path, leaf in traverse_util.flatten_dict(shapes).items():
        if path[-1] not in ("kernel", "lora_a", "lora_b"):
            continue
        rows = _rows_of(path, config, b, n, t)
        if rows is not None:
            linear += 2 * rows * leaf.size
    attention = 4 * t * t * config.llm.width * b * config.llm.depth
    for vit in (config.siglip, config.dino):
        tokens = vit.num_patches + vit.num_prefix_tokens
        attention += 4 * tokens * tokens * vit.width * b * n * (vit.feature_block % vit.depth + 1)
    count = flops.count_flops(config, batch_size=b, num_images=n, prompt_length=prompt, lora=True, hand_head=True)
    assert count.forward == linear + attention


def test_backward_counts_only_the_gradients_the_recipe_needs():
    ops = {op.name: op for op in flops.matmuls(LORA_TINY, batch_size=1, num_images=1, prompt_length=4)}
    # A trainable head layer: input and weight gradients.
    assert ops["action_head/fc_in"].backward == 2 * (2 * 4 * 640 * 32)
    # A frozen LLM kernel: only the input gradient; its LoRA factors: both.
    q = ops["llm/layers_0/q_proj"]
    assert q.backward == q.forward == 2 * 50 * 64 * 64
    assert ops["llm/layers_0/q_proj/lora_a"].backward == 2 * ops["llm/layers_0/q_proj/lora_a"].forward
    # Attention: gradients for both operands.
    assert ops["llm/layers_0/scores"].backward == 2 * ops["llm/layers_0/scores"].forward
    # Nothing trainable is upstream of the first ViT block's qkv or of the patch embedding.
    assert ops["dino/blocks_0/qkv"].backward == 0
    assert ops["dino/blocks_0/qkv/lora_a"].backward == ops["dino/blocks_0/qkv/lora_a"].forward
    assert ops["siglip/patch_embed"].backward == 0
    # FiLM reads the frozen prompt embedding: weight gradient only.
    film = ops["siglip/blocks_0/film/gamma"]
    assert film.backward == film.forward


def test_merged_lora_removes_only_the_adapter_products():
    config = LORA_TINY
    kwargs = dict(batch_size=2, num_images=2, prompt_length=5, hand_head=False)
    with_lora = flops.matmuls(config, lora=True, **kwargs)
    adapters = sum(op.forward for op in with_lora if "/lora_" in op.name)
    assert adapters > 0
    assert flops.count_flops(config, lora=False, **kwargs).forward == flops.count_flops(config, lora=True, **kwargs).forward - adapters


def test_last_layer_on_the_action_block_counts_only_its_rows():
    """Under last_layer_queries the last layer's attention, o_proj and MLP count tq rows, not T."""
    config = get_config("tiny")
    llm = config.llm
    kwargs = dict(batch_size=2, num_images=2, prompt_length=5, lora=False, hand_head=False)
    tq = config.num_action_tokens
    serving = dataclasses.replace(config, llm=dataclasses.replace(llm, last_layer_queries=tq))
    t, e = config.sequence_length(2, 5), llm.head_dim
    per_row = 2 * (llm.width * llm.width + 3 * llm.width * llm.mlp_dim) + 2 * 2 * llm.heads * e * t
    saved = 2 * (t - tq) * per_row  # batch 2
    assert flops.count_flops(config, **kwargs).forward - flops.count_flops(serving, **kwargs).forward == saved


def test_paper_size_is_about_seven_billion_parameters_of_work():
    """A sanity anchor: a dense 7B decoder does ~2 * 6.5e9 FLOPs per token; the VLA's LLM dominates."""
    config = get_config("paper")
    count = flops.count_flops(config, batch_size=1, num_images=2, prompt_length=32, lora=False, hand_head=False)
    t = config.sequence_length(2, 32)
    llm_linear = 2 * t * 32 * (4 * 4096 * 4096 + 3 * 4096 * 11008)
    assert llm_linear / count.forward == pytest.approx(0.85, abs=0.08)
    assert 9e12 < count.forward < 1.3e13
