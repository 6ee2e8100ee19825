"""The VLA: SigLIP + DINOv2 (with FiLM) -> projector -> LLaMA with OFT parallel decoding -> heads.

Array letters: B batch, N images, R image side, P patches per image, L prompt length, H proprio
history, K action chunk, A action dim, T sequence length, D LLM width.

The LLM sequence (OFT parallel decoding, one forward pass):
    [BOS] [P patches of image 1] ... [P patches of image N] [proprio] [L prompt] [K * A action]
The action tokens' input embeddings are zero. The prefix is causal; the action block attends to
the whole prefix and to itself; nothing in the prefix sees an action token; prompt padding is
masked out as a key. Positions count only real tokens, so padding never shifts a rotary phase
and a prompt means the same whatever the batch's padded length. The prompt `tokens` carry no BOS:
the model adds `config.bos_id` itself.

The proprio history enters through `vla_jax.actions.proprio` (the current frame and its increments,
standardised with the dataset's statistics). Those statistics live in the config
(`proprio_norm`, built by `ProprioNorm.from_stats`): the batch carries raw proprio, as
docs/ARCHITECTURE.md says, and a checkpoint's config then holds exactly the statistics the model
was trained with.

`train` and `rng` are part of the model contract; no layer of this model is stochastic (OFT
trains LoRA without dropout), so neither changes the output.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.proprio import IDENTITY_PROPRIO_NORM, ProprioNorm, proprio_features
from vla_jax.models.film import prompt_condition
from vla_jax.models.heads import ActionHead, HandHead
from vla_jax.models.llama import Llama, LlamaConfig
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.masking import AttentionMask
from vla_jax.models.projector import ProprioProjector, VisionProjector
from vla_jax.models.vit import ViT, ViTConfig
from vla_jax.rig import RAW_DIM


@dataclasses.dataclass(frozen=True)
class VLAConfig:
    siglip: ViTConfig
    dino: ViTConfig
    llm: LlamaConfig
    lora: LoRAConfig = LoRAConfig()
    film: bool = True
    chunk: int = 16  # K
    action_dim: int = 10  # A: 6 + k compact, or 23 raw
    proprio_history: int = 2  # H
    proprio_norm: ProprioNorm = IDENTITY_PROPRIO_NORM
    head_hidden: int = 1024
    bos_id: int = 1
    dtype: str = "float32"  # activation dtype; norms and softmax run in float32 regardless
    # Where a run's base parameters come from (the model never reads it): "" initialised (the
    # sizes trained from scratch), "random" initialised on purpose (benchmarks at the paper size),
    # or a converted directory (`python -m vla_jax.weights.convert`, `vla_jax.weights.pretrained`),
    # which then also fixes the architecture (`vla_jax.weights.architecture`).
    weights: str = ""

    def __post_init__(self):
        if self.siglip.image_size != self.dino.image_size or self.siglip.num_patches != self.dino.num_patches:
            raise ValueError("VLAConfig: siglip and dino must see the same image size and patch grid, got "
                             f"{self.siglip.image_size}/{self.siglip.patch} and {self.dino.image_size}/{self.dino.patch}")

    @property
    def image_size(self) -> int:
        return self.siglip.image_size

    @property
    def num_action_tokens(self) -> int:
        return self.chunk * self.action_dim

    def camera_tokens(self, num_images: int) -> slice:
        """Where the cameras' patch tokens sit in the sequence: right after BOS."""
        return slice(1, 1 + num_images * self.siglip.num_patches)

    def prefix_length(self, num_images: int) -> int:
        """The tokens before the prompt: BOS, the cameras' patches, the proprio token."""
        return self.camera_tokens(num_images).stop + 1

    def sequence_length(self, num_images: int, prompt_length: int) -> int:
        return self.prefix_length(num_images) + prompt_length + self.num_action_tokens


def attention_layout(token_mask: jax.Array, prefix_length: int, num_action_tokens: int) -> tuple[jax.Array, AttentionMask]:
    """Positions [B, T] and the attention mask of the VLA sequence (the action block its tail).

    `prefix_length` counts the tokens before the prompt (BOS, patches, proprio), all real.
    """
    b = token_mask.shape[0]
    valid = jnp.concatenate([jnp.ones((b, prefix_length), bool), token_mask.astype(bool),
                             jnp.ones((b, num_action_tokens), bool)], axis=1)
    return jnp.cumsum(valid, axis=1) - 1, AttentionMask(valid, num_action_tokens)


class VLA(nn.Module):
    """The model. `__call__` runs it whole; its stages are methods of their own, so serving can
    compile them apart (`vla_jax.inference.predict`): `film_condition` (the prompt -> FiLM's
    condition), `encode` (images -> the projected patch tokens) and `decode` (patch tokens, prompt
    and proprio -> the heads' outputs)."""

    config: VLAConfig

    def setup(self):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        self.llm = Llama(cfg.llm, cfg.lora, dtype=dtype)
        self.siglip = ViT(cfg.siglip, cfg.lora, use_film=cfg.film, dtype=dtype)
        self.dino = ViT(cfg.dino, cfg.lora, use_film=cfg.film, dtype=dtype)
        self.projector = VisionProjector(cfg.llm.width, cfg.lora, dtype=dtype)
        self.proprio_projector = ProprioProjector(cfg.llm.width, dtype=dtype)
        self.action_head = ActionHead(cfg.chunk, cfg.action_dim, cfg.head_hidden, dtype=dtype)
        self.hand_head = HandHead(cfg.head_hidden, dtype=dtype)

    def film_condition(self, tokens: jax.Array, token_mask: jax.Array) -> jax.Array:
        """[B, L] prompt -> [B, C] FiLM's condition: the mean of its real tokens' input embeddings."""
        return prompt_condition(self.llm.embed(tokens), token_mask)

    def encode(self, pixels_siglip: jax.Array, pixels_dino: jax.Array, condition: jax.Array | None = None,
               modulations: Mapping[str, jax.Array] | None = None) -> dict:
        """[B, N, R, R, 3] normalised pixels per encoder -> "patches" [B, N * P, D] (the projected
        tokens), "siglip" / "dino" [B, N, P, width] (the encoders' features). FiLM reads the [B, C]
        `condition`, or under `fused_film` each ViT's precomputed `modulations` [B, depth, 2, width]."""
        cfg = self.config
        b, n = pixels_siglip.shape[:2]
        per_image = functools.partial(jnp.repeat, repeats=n, axis=0)  # [B, ...] -> [B * N, ...]

        def run(vit, pixels, name):
            flat = pixels.reshape((b * n,) + pixels.shape[2:])
            if modulations is not None:
                return vit(flat, modulations=per_image(modulations[name]))
            return vit(flat, None if condition is None else per_image(condition))

        return self.project(run(self.siglip, pixels_siglip, "siglip"), run(self.dino, pixels_dino, "dino"), b)

    def project(self, siglip: jax.Array, dino: jax.Array, batch: int) -> dict:
        """The encoders' features [B * N, P, width] -> `encode`'s outputs."""
        # OpenVLA fuses DINOv2 first, then SigLIP, along channels.
        p = self.config.siglip.num_patches
        n = siglip.shape[0] // batch
        patches = self.projector(jnp.concatenate([dino, siglip], axis=-1)).reshape(batch, n * p, -1)
        return {"patches": patches, "siglip": siglip.reshape(batch, n, p, -1), "dino": dino.reshape(batch, n, p, -1)}

    def decode(self, patches: jax.Array, tokens: jax.Array, token_mask: jax.Array, proprio: jax.Array,
               hand_head: bool) -> tuple[dict, dict]:
        """[B, N * P, D] patch tokens, the [B, L] prompt and [B, H, 23] raw proprio -> (outputs, aux)
        of the LLM's one pass (module docstring), without the encoders' entries."""
        cfg = self.config
        if hand_head and cfg.llm.last_layer_queries is not None:
            raise ValueError("VLA: the hand head reads the camera tokens' last hidden states, which "
                             f"llm.last_layer_queries={cfg.llm.last_layer_queries} leaves out; run it with hand_head=False")
        dtype = jnp.dtype(cfg.dtype)
        b, p = patches.shape[0], cfg.siglip.num_patches
        n = patches.shape[1] // p
        proprio_tokens = self.proprio_projector(proprio_features(proprio, cfg.proprio_norm))
        bos = self.llm.embed(jnp.full((b, 1), cfg.bos_id, jnp.int32))
        actions_in = jnp.zeros((b, cfg.num_action_tokens, cfg.llm.width), dtype)
        sequence = jnp.concatenate([bos, patches, proprio_tokens.astype(dtype), self.llm.embed(tokens), actions_in], axis=1)
        positions, mask = attention_layout(token_mask, cfg.prefix_length(n), cfg.num_action_tokens)
        hidden = self.llm(sequence, positions, mask)
        action_hidden = hidden[:, -cfg.num_action_tokens:]
        outputs = {"actions": self.action_head(action_hidden)}
        aux = {
            "llm/hidden": hidden,  # [B, T, D]; the action block's only under llm.last_layer_queries
            "llm/action_hidden": action_hidden,
        }
        if hand_head:
            camera_hidden = jnp.mean(hidden[:, cfg.camera_tokens(n)].reshape(b, n, p, -1).astype(jnp.float32), axis=2)
            keypoints, target_logits = self.hand_head(camera_hidden.astype(dtype), action_hidden)
            outputs |= {"hand_keypoints": keypoints, "target_logits": target_logits}
        return outputs, aux

    def __call__(self, batch: Mapping[str, jax.Array], hand_head: bool):
        condition = self.film_condition(batch["tokens"], batch["token_mask"]) if self.config.film else None
        encoded = self.encode(batch["pixels_siglip"], batch["pixels_dino"], condition)
        outputs, aux = self.decode(encoded["patches"], batch["tokens"], batch["token_mask"], batch["proprio"], hand_head)
        aux = {"siglip/patches": encoded["siglip"], "dino/patches": encoded["dino"],
               "projector/patches": encoded["patches"], **aux}
        return outputs, aux


def example_batch(config: VLAConfig, batch_size: int = 1, num_images: int = 1, prompt_length: int = 4) -> dict:
    """A zero-valued model batch of the given shapes (for init, shape checks and benchmarks)."""
    r, h = config.image_size, config.proprio_history
    pixels = np.zeros((batch_size, num_images, r, r, 3), np.float32)
    return {
        "pixels_siglip": pixels, "pixels_dino": pixels,
        "tokens": np.zeros((batch_size, prompt_length), np.int32),
        "token_mask": np.ones((batch_size, prompt_length), bool),
        "proprio": np.zeros((batch_size, h, RAW_DIM), np.float32),
    }


@functools.partial(jax.jit, static_argnums=1)
def init(rng: jax.Array, config: VLAConfig) -> dict:
    """Parameters (float32) of a fresh model; LoRA B and FiLM projections start at zero."""
    return VLA(config).init(rng, example_batch(config), hand_head=True)["params"]


def apply(params: dict, batch: Mapping[str, jax.Array], config: VLAConfig, *, train: bool,
          rng: jax.Array | None = None, hand_head: bool = True) -> tuple[dict, dict]:
    """(outputs, aux): outputs "actions" [B, K, A], and unless hand_head=False "hand_keypoints"
    [B, N, 21, 2] and "target_logits" [B, 2]; aux the named intermediates (module docstring)."""
    del train, rng  # no stochastic layer; see the module docstring
    return VLA(config).apply({"params": params}, batch, hand_head=hand_head)
