"""Named model sizes: `tiny` (every test), `small` (the default CPU experiments), `paper` (OpenVLA-7B).

`paper` is the real architecture: DINOv2 ViT-L/14-reg4 and SigLIP So400m/14 at 224 px (256
patches each), the 2176 -> 8704 -> 4096 -> 4096 projector, LLaMA-2-7B with OpenVLA's padded
vocabulary of 32064, LoRA r=32 / alpha=16, and a 1024-wide head.

`tiny` and `small` are trained from scratch (no pretrained weights exist for them), so they carry
no LoRA (train them with `trainable_mask(params, train_base=True)`; set `lora=LoRAConfig()` to
study adapters) and a vocabulary of 1024 ids, enough for a tokenizer fitted to the task prompts
(ids must be below `llm.vocab_size`: an embedding lookup cannot check). Both costs matter on the
CPU: at batch 16 with two cameras, LoRA r=32 made the `small` step ~3x slower and a 32064-row
embedding's gradient ~1.5x. `small` was sized so that step stays near 0.2 s on the 2-core machine
(benchmarks/model_step.py measures it).
"""

from __future__ import annotations

import dataclasses

from vla_jax.config.registry import Registry
from vla_jax.models.llama import LlamaConfig
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.vit import ViTConfig
from vla_jax.models.vla import VLAConfig

LLAMA_VOCAB = 32064
SCRATCH_VOCAB = 1024
SCRATCH = LoRAConfig(rank=0)


def _dino(width, depth, heads, mlp, patch, image):
    return ViTConfig(width=width, depth=depth, heads=heads, mlp_dim=mlp, patch=patch, image_size=image,
                     class_token=True, registers=4, layer_scale=True, activation="gelu")


def _siglip(width, depth, heads, mlp, patch, image):
    return ViTConfig(width=width, depth=depth, heads=heads, mlp_dim=mlp, patch=patch, image_size=image,
                     class_token=False, registers=0, layer_scale=False, activation="gelu_tanh")


# The architectures the size presets of configs/sizes.py (the one registry of `--size`) build.
ARCHITECTURES: Registry[VLAConfig] = Registry("model size")
ARCHITECTURES.register("tiny", VLAConfig(
        siglip=_siglip(32, 2, 2, 64, 8, 16),
        dino=_dino(32, 2, 2, 64, 8, 16),
        llm=LlamaConfig(vocab_size=SCRATCH_VOCAB, width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128),
        lora=SCRATCH, chunk=4, action_dim=10, head_hidden=32))
ARCHITECTURES.register("small", VLAConfig(
        siglip=_siglip(64, 3, 2, 128, 8, 32),
        dino=_dino(64, 3, 2, 128, 8, 32),
        llm=LlamaConfig(vocab_size=SCRATCH_VOCAB, width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128),
        lora=SCRATCH, chunk=16, action_dim=10, head_hidden=64))
ARCHITECTURES.register("paper", VLAConfig(
        siglip=_siglip(1152, 27, 16, 4304, 14, 224),
        dino=_dino(1024, 24, 16, 4096, 14, 224),
        llm=LlamaConfig(vocab_size=LLAMA_VOCAB, width=4096, depth=32, heads=32, kv_heads=32, mlp_dim=11008),
        chunk=16, action_dim=10, head_hidden=1024, dtype="bfloat16"))


def get_config(name: str, **changes) -> VLAConfig:
    """The named size, with top-level VLAConfig fields replaced (e.g. action_dim=23, chunk=8)."""
    return dataclasses.replace(ARCHITECTURES.get(name), **changes)
