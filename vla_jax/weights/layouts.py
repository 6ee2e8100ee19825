"""Where each of our parameters lives in the public checkpoint layouts, and how it is transformed.

A layout is a dict `our/param/path -> Rule(source name, transform)`. PyTorch `nn.Linear` stores
weights [out, in] (ours: [in, out]); convolutions store [out, in, h, w] (ours: [h, w, in, out]).

- timm ViT (`vit_large_patch14_reg4_dinov2`, `vit_so400m_patch14_siglip_224`): `patch_embed.proj`,
  `pos_embed`, `cls_token`, `reg_token`, `blocks.i.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2,
  mlp.fc1, mlp.fc2, ls2.gamma}`. The final `norm`, SigLIP's `attn_pool` (MAP head) and `head` are
  not used: OpenVLA reads the second-to-last block's patch tokens.
- transformers `LlamaForCausalLM`: `model.embed_tokens`, `model.layers.i.{input_layernorm,
  self_attn.{q,k,v,o}_proj, post_attention_layernorm, mlp.{gate,up,down}_proj}`, `model.norm`, `lm_head`.
- OpenVLA (HF `OpenVLAForActionPrediction`): `vision_backbone.featurizer.` (DINOv2, timm names,
  LayerScale `gamma` renamed `scale_factor` so that HF loading does not rename it),
  `vision_backbone.fused_featurizer.` (SigLIP), `projector.fc1..fc3`, `language_model.` (LLaMA).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import numpy as np

from vla_jax.models.llama import LlamaConfig
from vla_jax.models.vit import ViTConfig


@dataclasses.dataclass(frozen=True)
class Rule:
    source: str
    transform: Callable[[np.ndarray], np.ndarray] = lambda x: x


def linear(x: np.ndarray) -> np.ndarray:
    return x.T


def conv(x: np.ndarray) -> np.ndarray:
    return x.transpose(2, 3, 1, 0)


def resample_pos_embed(grid: int) -> Callable[[np.ndarray], np.ndarray]:
    """Patch position embeddings [1, g*g, D] -> [1, grid*grid, D], bicubic with antialiasing, as
    timm does when a model is built at another image size (DINOv2 ships at 518 px; OpenVLA uses 224).
    Close to, not bit-identical with, torch's bicubic; an already matching grid is returned as is."""
    def transform(x: np.ndarray) -> np.ndarray:
        side = int(round(np.sqrt(x.shape[1])))
        if x.ndim != 3 or side * side != x.shape[1]:
            raise ValueError(f"pos_embed of shape {x.shape} is not a square grid of patch embeddings")
        if side == grid:
            return x
        square = np.asarray(x, np.float32).reshape(side, side, x.shape[2])
        resized = jax.image.resize(square, (grid, grid, x.shape[2]), method="bicubic", antialias=True)
        return np.asarray(resized).reshape(1, grid * grid, x.shape[2]).astype(x.dtype)
    return transform


VIT_UNUSED = ("norm.", "fc_norm.", "attn_pool.", "head.")
LLAMA_UNUSED = ("model.rotary_emb.", "rotary_emb.")


def timm_vit(src: str, dst: str, config: ViTConfig, layer_scale_name: str = "gamma") -> dict[str, Rule]:
    rules = {
        f"{dst}/patch_embed/kernel": Rule(f"{src}patch_embed.proj.weight", conv),
        f"{dst}/patch_embed/bias": Rule(f"{src}patch_embed.proj.bias"),
        f"{dst}/pos_embed": Rule(f"{src}pos_embed", resample_pos_embed(config.image_size // config.patch)),
    }
    if config.class_token:
        rules[f"{dst}/cls_token"] = Rule(f"{src}cls_token")
    if config.registers:
        rules[f"{dst}/reg_token"] = Rule(f"{src}reg_token")
    for i in range(config.depth):
        s, d = f"{src}blocks.{i}.", f"{dst}/blocks_{i}/"
        for ours, theirs in [("norm1", "norm1"), ("norm2", "norm2")]:
            rules[d + ours + "/scale"] = Rule(s + theirs + ".weight")
            rules[d + ours + "/bias"] = Rule(s + theirs + ".bias")
        for ours, theirs in [("qkv", "attn.qkv"), ("proj", "attn.proj"), ("fc1", "mlp.fc1"), ("fc2", "mlp.fc2")]:
            rules[d + ours + "/kernel"] = Rule(s + theirs + ".weight", linear)
            rules[d + ours + "/bias"] = Rule(s + theirs + ".bias")
        if config.layer_scale:
            rules[d + "ls1/gamma"] = Rule(f"{s}ls1.{layer_scale_name}")
            rules[d + "ls2/gamma"] = Rule(f"{s}ls2.{layer_scale_name}")
    return rules


def hf_llama(src: str, dst: str, config: LlamaConfig, lm_head: bool) -> dict[str, Rule]:
    rules = {f"{dst}/embed_tokens/embedding": Rule(f"{src}model.embed_tokens.weight"),
             f"{dst}/norm/weight": Rule(f"{src}model.norm.weight")}
    if lm_head:
        rules[f"{dst}/lm_head/kernel"] = Rule(f"{src}lm_head.weight", linear)
    for i in range(config.depth):
        s, d = f"{src}model.layers.{i}.", f"{dst}/layers_{i}/"
        rules[d + "attn_norm/weight"] = Rule(s + "input_layernorm.weight")
        rules[d + "mlp_norm/weight"] = Rule(s + "post_attention_layernorm.weight")
        for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
            rules[d + f"attn/{name}/kernel"] = Rule(s + f"self_attn.{name}.weight", linear)
        for name in ("gate_proj", "up_proj", "down_proj"):
            rules[d + f"mlp/{name}/kernel"] = Rule(s + f"mlp.{name}.weight", linear)
    return rules


def openvla(dino: ViTConfig, siglip: ViTConfig, llm: LlamaConfig) -> dict[str, Rule]:
    rules = timm_vit("vision_backbone.featurizer.", "dino", dino, layer_scale_name="scale_factor")
    rules |= timm_vit("vision_backbone.fused_featurizer.", "siglip", siglip, layer_scale_name="scale_factor")
    for fc in ("fc1", "fc2", "fc3"):
        rules[f"projector/{fc}/kernel"] = Rule(f"projector.{fc}.weight", linear)
        rules[f"projector/{fc}/bias"] = Rule(f"projector.{fc}.bias")
    # OFT regresses actions from hidden states; the LM head (token logits) is not part of our VLA.
    return rules | hf_llama("language_model.", "llm", llm, lm_head=False)


def openvla_unused() -> tuple[str, ...]:
    prefixes = ["language_model.lm_head.", "language_model.model.rotary_emb."]
    for tower in ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer."):
        prefixes += [tower + p for p in VIT_UNUSED]
    return tuple(prefixes)
