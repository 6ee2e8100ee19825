"""Analytic FLOPs of one VLA forward (and LoRA backward) pass, counted from the model config.

Array letters: B batch, N images, P patches per image, T tokens, D width, K chunk, A action dim.

Only matrix products are counted (2 m k n each): they are what the tensor cores do and more than
99 % of the arithmetic at the `paper` size; norms, activations, softmax and rotary are left out.
The count follows vla.py exactly:

- each ViT runs its blocks up to `feature_block` only (later blocks are removed under `jit`);
- attention is counted over the full T x T score matrix, which is what a kernel executes for
  the VLA's prefix-causal + bidirectional-action mask (a causal-skipping kernel could do less);
- the LLM's LM head is not run by the VLA and is not counted;
- a serving config (`inference.inference_config`) is counted as it runs: the last LLM layer on
  the action block only (`last_layer_queries`) and the ViT MLPs at their zero-widened width;
- LoRA adds the two thin products `x @ a` and `(x a) @ b` per adapted linear layer unless the
  adapters are merged (inference), in which case they cost nothing per call.

The backward pass of the paper's recipe (frozen base, trainable LoRA / FiLM / new modules) is
counted product by product: an input gradient (one product of the forward's size) wherever
something trainable lies upstream of the product, and a weight gradient only for trainable
weights. Products of two activations (attention) need both gradients. Recomputation under remat
is not counted: these are *model* FLOPs, the numerator of model FLOPs utilisation (MFU).
"""

from __future__ import annotations

import dataclasses
from vla_jax.actions.proprio import PROPRIO_FEATURES
from vla_jax.models.vit import ViTConfig
from vla_jax.models.vla import VLAConfig
from vla_jax.rig import NUM_KEYPOINTS, NUM_TARGETS


@dataclasses.dataclass(frozen=True)
class Matmul:
    """`count` products of [m, k] x [k, n].

    weight: "frozen", "trainable" or "activation" (the right operand is computed, as in attention);
    input_grad: whether the left operand needs its gradient in the backward pass.
    """

    name: str
    m: int
    k: int
    n: int
    count: int = 1
    weight: str = "frozen"
    input_grad: bool = True

    @property
    def forward(self) -> int:
        return 2 * self.m * self.k * self.n * self.count

    @property
    def backward(self) -> int:
        grads = int(self.input_grad) + int(self.weight in ("trainable", "activation"))
        return grads * self.forward


@dataclasses.dataclass(frozen=True)
class FlopCount:
    forward: int
    backward: int

    @property
    def train_step(self) -> int:
        return self.forward + self.backward


def _linear(name, m, k, n, *, lora_rank, weight="frozen", input_grad=True) -> list[Matmul]:
    """A Dense layer, plus its LoRA branch when `lora_rank` > 0 (frozen kernel, trainable a and b)."""
    out = [Matmul(name, m, k, n, weight=weight, input_grad=input_grad)]
    if lora_rank:
        out += [Matmul(f"{name}/lora_a", m, k, lora_rank, weight="trainable", input_grad=input_grad),
                Matmul(f"{name}/lora_b", m, lora_rank, n, weight="trainable", input_grad=True)]
    return out


def _vit(prefix: str, cfg: ViTConfig, images: int, condition_width: int | None, lora_rank: int) -> list[Matmul]:
    p, d, e = cfg.num_patches, cfg.width, cfg.width // cfg.heads
    t = p + cfg.num_prefix_tokens
    rows = images * t
    ops = [Matmul(f"{prefix}/patch_embed", images * p, cfg.patch * cfg.patch * 3, d, input_grad=False)]
    for i in range((cfg.feature_block % cfg.depth) + 1):
        name = f"{prefix}/blocks_{i}"
        # Nothing trainable lies upstream of the first block's qkv (patch embedding, positions and
        # prefix tokens are frozen), so its input gradient is never formed.
        ops += _linear(f"{name}/qkv", rows, d, 3 * d, lora_rank=lora_rank, input_grad=i > 0)
        ops += [Matmul(f"{name}/scores", t, e, t, count=images * cfg.heads, weight="activation"),
                Matmul(f"{name}/values", t, t, e, count=images * cfg.heads, weight="activation")]
        ops += _linear(f"{name}/proj", rows, d, d, lora_rank=lora_rank)
        if condition_width is not None:
            # The prompt condition comes from the frozen embedding table: no input gradient.
            ops += [Matmul(f"{name}/film/{g}", images, condition_width, d, weight="trainable", input_grad=False)
                    for g in ("gamma", "beta")]
        ops += _linear(f"{name}/fc1", rows, d, cfg.mlp_dim, lora_rank=lora_rank)
        ops += _linear(f"{name}/fc2", rows, cfg.mlp_dim, d, lora_rank=lora_rank)
    return ops


def _mlp_resnet(prefix: str, rows: int, width_in: int, hidden: int, width_out: int, blocks: int = 2) -> list[Matmul]:
    ops = [Matmul(f"{prefix}/fc_in", rows, width_in, hidden, weight="trainable")]
    ops += [Matmul(f"{prefix}/block_{i}", rows, hidden, hidden, weight="trainable") for i in range(blocks)]
    return ops + [Matmul(f"{prefix}/fc_out", rows, hidden, width_out, weight="trainable")]


def matmuls(config: VLAConfig, *, batch_size: int, num_images: int, prompt_length: int,
            lora: bool = True, hand_head: bool = True) -> list[Matmul]:
    """Every matrix product of one VLA call. `lora=False`: adapters merged (or rank 0)."""
    b, n, llm = batch_size, num_images, config.llm
    rank = config.lora.rank if lora else 0
    images = b * n
    condition = llm.width if config.film else None
    ops = _vit("siglip", config.siglip, images, condition, rank) + _vit("dino", config.dino, images, condition, rank)

    patch_rows = images * config.siglip.num_patches
    fused = config.siglip.width + config.dino.width
    ops += _linear("projector/fc1", patch_rows, fused, 4 * fused, lora_rank=rank)
    ops += _linear("projector/fc2", patch_rows, 4 * fused, llm.width, lora_rank=rank)
    ops += _linear("projector/fc3", patch_rows, llm.width, llm.width, lora_rank=rank)
    ops += [Matmul("proprio_projector/fc1", b, config.proprio_history * PROPRIO_FEATURES, llm.width,
                   weight="trainable", input_grad=False),
            Matmul("proprio_projector/fc2", b, llm.width, llm.width, weight="trainable")]

    t = config.sequence_length(n, prompt_length)
    rows, e = b * t, llm.head_dim
    for i in range(llm.depth):
        name = f"llm/layers_{i}"
        # Under `last_layer_queries` the last layer attends from, and runs o_proj and the MLP on,
        # its last tq tokens only; its q/k/v products still span every token.
        tq = llm.last_layer_queries if i == llm.depth - 1 and llm.last_layer_queries else t
        ops += _linear(f"{name}/q_proj", rows, llm.width, llm.heads * e, lora_rank=rank)
        ops += _linear(f"{name}/k_proj", rows, llm.width, llm.kv_heads * e, lora_rank=rank)
        ops += _linear(f"{name}/v_proj", rows, llm.width, llm.kv_heads * e, lora_rank=rank)
        ops += [Matmul(f"{name}/scores", tq, e, t, count=b * llm.heads, weight="activation"),
                Matmul(f"{name}/values", tq, t, e, count=b * llm.heads, weight="activation")]
        ops += _linear(f"{name}/o_proj", b * tq, llm.heads * e, llm.width, lora_rank=rank)
        ops += _linear(f"{name}/gate_proj", b * tq, llm.width, llm.mlp_dim, lora_rank=rank)
        ops += _linear(f"{name}/up_proj", b * tq, llm.width, llm.mlp_dim, lora_rank=rank)
        ops += _linear(f"{name}/down_proj", b * tq, llm.mlp_dim, llm.width, lora_rank=rank)

    w = config.head_hidden
    ops += _mlp_resnet("action_head", b * config.chunk, config.action_dim * llm.width, w, config.action_dim)
    if hand_head:
        ops += _mlp_resnet("hand_head/keypoints", b * n, 2 * llm.width, w, 2 * NUM_KEYPOINTS)
        ops += _mlp_resnet("hand_head/target", b, llm.width, w, NUM_TARGETS)
    return ops


def count_flops(config: VLAConfig, *, batch_size: int, num_images: int, prompt_length: int,
                lora: bool = True, hand_head: bool = True) -> FlopCount:
    """Forward and (frozen-base, trainable-adapter) backward FLOPs of one call."""
    ops = matmuls(config, batch_size=batch_size, num_images=num_images, prompt_length=prompt_length,
                  lora=lora, hand_head=hand_head)
    return FlopCount(sum(op.forward for op in ops), sum(op.backward for op in ops))
