"""The fast inference path: observation -> decoded raw action chunk (`Predict`, three compiled programs).

Array letters: B batch, N images, R image side, L prompt length, H proprio history, K chunk,
A action dim.

What makes it fast (each measured with benchmarks/bench_infer.py, the version with and without the
change in one process; the figures of record are in docs/PERFORMANCE.md):
- LoRA is merged into the kernels once (`inference_params`), so a call runs the base matmuls only;
- each LLM layer's q/k/v and gate/up kernels are joined once into one product each
  (`llama.fuse_projections`): 3 fewer matrix products and argument buffers a layer; and each
  ViT's FiLM runs as one product for all its blocks (`film.fuse_film`), in the activation dtype
  (2 instead of 102 small float32 products at the `paper` size). Together: 351 argument buffers
  instead of 547, 22.28 ms against 22.71 ms at 2 images on an H100, same process;
- the last LLM layer runs on the action block only (`LlamaConfig.last_layer_queries`: nothing
  reads the other tokens' last states with the hand head off), each ViT's MLP is zero-widened to a
  multiple of 256 where cheap (`vit.pad_mlp`; SigLIP's 4304 made XLA pad fc2's operands on every
  call), the patch embeddings are products (no cuDNN convolution, so one CUDA graph), exact GELU
  goes through `erf`, and the ViTs' LayerNorms are cuDNN's (`GPU_COMPILER_OPTIONS`): together
  21.34 against 22.36 ms at 2 images on an H100, same process;
- the two ViTs are paired (`paired_vits`): DINOv2 zero-padded to SigLIP's width and tokens, so
  each block both run is one stacked block whose products are batched over the two encoders
  (~512-row products leave most of an H100 idle): 20.22 against 20.91 ms at 2 images on an H100,
  same process (the encoders alone 4.97 against 5.89 ms);
- the LLM's layers run unrolled whatever layout training used (`inference_config`; a scanned
  stack is unstacked once): at the `paper` size on an H200 the scanned stack's call took 28.4 ms
  against 21.9 ms unrolled, same process;
- the ViTs run cuDNN's attention at the `paper` size whatever training used: 22.9 ms against
  23.7 ms with XLA's in the ViTs at 2 images on an H100, same process; and the LLM runs the
  VLA-mask kernel (`pallas_attention`) where training used cuDNN's: the mask computed in the
  kernel instead of read as a [T, T] bias, and the prefix's upper triangle skipped: 40.7 us a
  layer against cuDNN's 46-48 in the profiles, 19.67 against 20.07 ms at 2 images on an H100,
  same process;
- every parameter is cast once to the activation dtype (bfloat16 at the `paper` size): no
  per-call casts of a 7B tree, half the bytes of float32 weights read per call;
- images travel to the device as uint8 (a quarter of the bytes of float32, and one copy instead
  of one per encoder) and are normalised on the device, fused into the patch embeddings;
- the hand head (a training-time auxiliary) is neither run nor passed, and the action codec's
  decode runs inside the decoder's program, so a call returns the raw 23-D chunk with no further
  device round trip;
- the tree's 0-/1-D leaves travel as one buffer per dtype (`vla_jax.inference.packing`), so the
  call's argument count does not grow with the number of small leaves;
- on GPUs XLA's dot merger is off for this program (`GPU_COMPILER_OPTIONS`): with weights as
  arguments it joins projections that share an input by concatenating their kernels on every call.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vla_jax.actions.codec import ActionCodec
# The training transforms' per-encoder normalisations, applied here on the device.
from vla_jax.data.transforms import IMAGENET_MEAN, IMAGENET_STD, SIGLIP_MEAN, SIGLIP_STD
from vla_jax.inference.packing import PackedTree, pack
from vla_jax.inference.paired_vits import TOWERS, Pairing, can_pair, pair_vit_params, paired_features
from vla_jax.models import vla
from vla_jax.models.film import FUSED_FILM, FusedFiLM, fuse_film
from vla_jax.models.llama import fuse_projections, to_layer_layout
from vla_jax.models.lora import merge_lora
from vla_jax.models.vit import ViTConfig, pad_mlp, padded_mlp_dim

# Threshold 0 MB: merge no dots. At the `paper` size on an H100 the merger's per-layer kernel
# concatenation cost 1.41 ms of a 27.4 ms call (docs/PERFORMANCE.md).
# cuDNN's LayerNorm kernels for the ViTs' norms (one kernel each instead of XLA's reduction and
# normalisation pair): at 2 images on an H100, same process, 21.34 against 21.52 ms.
GPU_COMPILER_OPTIONS = {"xla_gpu_dot_merger_threshold_mb": 0, "xla_gpu_enable_cudnn_layer_norm": True}


def inference_config(config: vla.VLAConfig) -> vla.VLAConfig:
    """The model config `predict` runs: unrolled LLM layers with fused q/k/v and gate/up products,
    no rematerialisation, the last layer computed for the action block only (nothing reads the
    other tokens' last states when the hand head is off), each ViT's FiLM in one product, its MLP
    widened to a multiple of `vit.MLP_MULTIPLE` where cheap, and the ViTs on the LLM's attention
    implementation (the `paper` preset trains them on XLA's only because cuDNN's flash backward
    rejects their 261 tokens; the forward takes them). Where the LLM trained on cuDNN's kernel (a
    GPU), it serves on the VLA-mask kernel (`pallas_attention`) and the ViTs on cuDNN's; an LLM
    trained on that kernel keeps it and its ViTs keep their own attention."""
    trained = config.llm.attention

    def serving_vit(vit: ViTConfig) -> ViTConfig:
        return dataclasses.replace(vit, attention=vit.attention if trained == "pallas" else trained, fused_film=True,
                                   mlp_dim=padded_mlp_dim(vit.mlp_dim))

    llm = dataclasses.replace(config.llm, scan_layers=False, remat_policy=None, fused_projections=True,
                              last_layer_queries=config.num_action_tokens,
                              attention="pallas" if trained == "cudnn" else trained)
    return dataclasses.replace(config, llm=llm, siglip=serving_vit(config.siglip), dino=serving_vit(config.dino))


def vit_pairing(serving: vla.VLAConfig) -> Pairing | None:
    """The paired layout (`paired_vits`) of a serving config's (`inference_config`'s) ViTs, or None
    where the two cannot be paired (different head counts, norms or attention): they then run one
    after the other."""
    return Pairing((serving.siglip, serving.dino)) if can_pair(serving.siglip, serving.dino) else None


# The serving programs, in call order; each gets its own parameter subtree (`inference_params`).
STAGES = ("condition", "encode", "decode")


def inference_params(params: dict, config: vla.VLAConfig) -> dict[str, PackedTree]:
    """The trees `Predict` runs on, one per program of `STAGES`: LoRA merged, no hand head,
    every floating leaf in the config's activation dtype, unrolled LLM layers with fused
    projections, fused FiLM, zero-widened ViT MLPs, vectors packed. "condition" (the token
    embedding and each ViT's fused FiLM) is absent for a model without FiLM. `params` in `config`'s
    layout."""
    dtype = jnp.dtype(config.dtype)
    merged = {name: tree for name, tree in merge_lora(params, config.lora).items() if name != "hand_head"}
    merged = jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, merged)
    llm = fuse_projections(to_layer_layout(merged["llm"], scan_layers=False))
    serving = inference_config(config)
    vits = {name: pad_mlp(fuse_film(merged[name]), getattr(serving, name).mlp_dim) for name in TOWERS}
    blocks = {name: {k: v for k, v in vit.items() if k != FUSED_FILM} for name, vit in vits.items()}
    pairing = vit_pairing(serving)
    if pairing is not None:
        blocks = {"vits": pair_vit_params(blocks, pairing)}
    stages = {
        "encode": pack({**blocks, "projector": merged["projector"]}),
        "decode": pack({"llm": llm, "proprio_projector": merged["proprio_projector"], "action_head": merged["action_head"]}),
    }
    if config.film:
        stages["condition"] = pack({"llm": {"embed_tokens": llm["embed_tokens"]},
                                    **{name: {FUSED_FILM: vit[FUSED_FILM]} for name, vit in vits.items()}})
    return {stage: stages[stage] for stage in STAGES if stage in stages}


def serving_param_count(trees: Mapping[str, PackedTree]) -> int:
    """The parameters `inference_params`' trees hold, each array counted once (the condition and
    decode programs share the token embedding)."""
    return int(sum(x.size for x in {id(x): x for x in jax.tree.leaves(trees)}.values()))


def normalize_pixels(images: jax.Array, mean, std) -> jax.Array:
    """uint8 [..., 3] -> float32 (x / 255 - mean) / std, per channel."""
    mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
    return images.astype(jnp.float32) * (1.0 / (255.0 * std)) - mean / std


def predict_condition(params: PackedTree, tokens: jax.Array, token_mask: jax.Array, *, config: vla.VLAConfig) -> dict:
    """The prompt -> each ViT's FiLM modulations {"siglip", "dino": [B, depth, 2, width]}."""
    tree = params.unpack()
    condition = vla.VLA(config).apply({"params": tree}, tokens, token_mask, method=vla.VLA.film_condition)
    dtype = jnp.dtype(config.dtype)
    return {name: FusedFiLM(vit.depth, vit.width, dtype).apply({"params": tree[name][FUSED_FILM]}, condition)
            for name, vit in (("siglip", config.siglip), ("dino", config.dino))}


def predict_encode(params: PackedTree, images: jax.Array, modulations: dict | None, *, config: vla.VLAConfig,
                   pairing: Pairing | None) -> jax.Array:
    """uint8 images [B, N, R, R, 3] (+ the prompt's modulations) -> the projected patch tokens [B, N * P, D]."""
    if images.dtype != jnp.uint8 or images.shape[-3:] != (config.image_size, config.image_size, 3):
        raise ValueError(f"predict: images must be uint8 [B, N, {config.image_size}, {config.image_size}, 3], "
                         f"got {images.dtype} {images.shape}")
    tree = params.unpack()
    siglip, dino = normalize_pixels(images, SIGLIP_MEAN, SIGLIP_STD), normalize_pixels(images, IMAGENET_MEAN, IMAGENET_STD)
    model = vla.VLA(config)
    if pairing is None:
        return model.apply({"params": tree}, siglip, dino, modulations=modulations, method=vla.VLA.encode)["patches"]
    b, n = images.shape[:2]
    pixels = {name: x.reshape((b * n,) + x.shape[2:]) for name, x in zip(TOWERS, (siglip, dino))}
    per_image = None if modulations is None else {name: jnp.repeat(m, n, axis=0) for name, m in modulations.items()}
    features = paired_features(tree["vits"], pixels, per_image, pairing=pairing, dtype=jnp.dtype(config.dtype))
    return model.apply({"params": {"projector": tree["projector"]}}, features["siglip"], features["dino"], b,
                       method=vla.VLA.project)["patches"]


def predict_decode(params: PackedTree, patches: jax.Array, tokens: jax.Array, token_mask: jax.Array,
                   proprio: jax.Array, *, config: vla.VLAConfig, codec: ActionCodec) -> jax.Array:
    """Patch tokens, the prompt and raw proprio [B, H, 23] -> the decoded raw chunk [B, K, 23]."""
    outputs, _ = vla.VLA(config).apply({"params": params.unpack()}, patches, tokens, token_mask, proprio,
                                       hand_head=False, method=vla.VLA.decode)
    return codec.decode(outputs["actions"], proprio[:, -1].astype(jnp.float32))


class Predict:
    """predict(params, observation) -> float32 [B, K, 23] raw actions, from `inference_params`' trees.

    observation: "images" uint8 [B, N, R, R, 3] (already at the model's resolution R, cameras in
    the model's order), "tokens" int32 [B, L] and "token_mask" bool [B, L] (the tokenised prompt),
    "proprio" float32 [B, H, 23] raw states, oldest first.

    Three compiled programs (`STAGES`), dispatched back to back with no host synchronisation:
    "condition" (the prompt -> every ViT block's FiLM modulation; run only when the prompt or the
    parameters differ from the previous call's: a collaborator's instruction holds for a whole
    episode), "encode" (pixels -> projected patch tokens) and "decode" (LLM, action head, codec
    decode). While the GPU runs the encoders the host prepares the decoder's launch, which a single
    program makes the GPU wait for.

    `compiler_options`: further XLA debug options for these programs (on GPUs on top of
    `GPU_COMPILER_OPTIONS`), e.g. {"xla_gpu_graph_enable_concurrent_region": True}.
    """

    def __init__(self, config: vla.VLAConfig, codec: ActionCodec, compiler_options: Mapping[str, Any] | None = None):
        if codec.dim != config.action_dim:
            raise ValueError(f"Predict: the codec decodes {codec.dim}-D actions, the model predicts {config.action_dim}")
        self.config = inference_config(config)
        options = {**(GPU_COMPILER_OPTIONS if jax.default_backend() == "gpu" else {}), **(compiler_options or {})}
        jit = functools.partial(jax.jit, compiler_options=options or None)
        self.programs = {
            "condition": jit(functools.partial(predict_condition, config=self.config)),
            "encode": jit(functools.partial(predict_encode, config=self.config, pairing=vit_pairing(self.config))),
            "decode": jit(functools.partial(predict_decode, config=self.config, codec=codec)),
        }
        self._prompt = None  # (the condition tree, host tokens, host mask, their modulations)

    def modulations(self, params: Mapping[str, PackedTree], tokens, token_mask) -> dict | None:
        """The prompt's FiLM modulations, computed again only for a new prompt or new parameters."""
        if "condition" not in params:
            return None
        # Copies: a caller refilling its own arrays in place must not leave a stale entry behind.
        host_tokens, host_mask = np.array(tokens, copy=True), np.array(token_mask, copy=True)
        cached = self._prompt
        if (cached is None or cached[0] is not params["condition"] or not np.array_equal(cached[1], host_tokens)
                or not np.array_equal(cached[2], host_mask)):
            cached = (params["condition"], host_tokens, host_mask,
                      self.programs["condition"](params["condition"], tokens, token_mask))
            self._prompt = cached
        return cached[3]

    def __call__(self, params: Mapping[str, PackedTree], observation: Mapping[str, jax.Array]) -> jax.Array:
        tokens, token_mask = observation["tokens"], observation["token_mask"]
        modulations = self.modulations(params, tokens, token_mask)
        patches = self.programs["encode"](params["encode"], observation["images"], modulations)
        return self.programs["decode"](params["decode"], patches, tokens, token_mask, observation["proprio"])

    def compile(self, params: Mapping[str, PackedTree], observation: Mapping[str, jax.Array]) -> "Predict":
        """A Predict whose programs are compiled ahead of time for these parameters' and this
        observation's shapes (jax.stages.Compiled, which refuse other shapes)."""
        tokens, token_mask = observation["tokens"], observation["token_mask"]
        args = {"condition": (params.get("condition"), tokens, token_mask)}
        modulations = (jax.eval_shape(self.programs["condition"], *args["condition"]) if "condition" in params else None)
        args["encode"] = (params["encode"], observation["images"], modulations)
        patches = jax.eval_shape(self.programs["encode"], *args["encode"])
        args["decode"] = (params["decode"], patches, tokens, token_mask, observation["proprio"])
        compiled = copy.copy(self)
        compiled._prompt = None
        compiled.programs = {stage: self.programs[stage].lower(*args[stage]).compile()
                             for stage in STAGES if stage in params}
        return compiled

