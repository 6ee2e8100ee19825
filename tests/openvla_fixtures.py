"""Tiny checkpoints in the public layouts, made here with random weights (torch, timm, transformers).

Reference models use the architecture families of OpenVLA's parts: a LLaMA with grouped-query
attention, a DINOv2-reg4-style ViT (class token, 4 registers, position embeddings on patches only,
LayerScale) and a SigLIP-style ViT (no class token, MAP pooling head, tanh GELU). Features are
OpenVLA's: the second-to-last block's patch tokens. The SentencePiece model is trained on the fly
with LLaMA's settings (byte fallback, identity normalisation, digits split).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import timm
import transformers
from safetensors.torch import save_file

from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT
from vla_jax.data.tokenizer import OPENVLA_PROMPT


def randomise_norms_and_scales(module):
    """Reference inits set norms to 1 and LayerScale to 1e-5, which would hide layout mistakes."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith(("norm.weight", "norm1.weight", "norm2.weight", "layernorm.weight", ".gamma")):
                p.uniform_(0.5, 1.5)
            elif name.endswith((".bias", "reg_token", "cls_token", "pos_embed")):
                p.normal_(0.0, 0.1)


def timm_vit(config):
    torch.manual_seed(0)
    kwargs = dict(img_size=config.image_size, patch_size=config.patch, embed_dim=config.width, depth=config.depth,
                  num_heads=config.heads, mlp_ratio=config.mlp_dim / config.width, num_classes=0)
    if config.registers:  # DINOv2-reg4 family
        model = timm.models.vision_transformer.VisionTransformer(
            **kwargs, class_token=True, reg_tokens=config.registers, no_embed_class=True, init_values=1e-5)
    else:  # SigLIP family
        model = timm.models.vision_transformer.VisionTransformer(
            **kwargs, class_token=False, global_pool="map", act_layer="gelu_tanh")
    randomise_norms_and_scales(model)
    return model.eval()


def timm_features(model, pixels_nhwc):
    x = torch.from_numpy(pixels_nhwc).permute(0, 3, 1, 2)
    with torch.no_grad():
        (features,) = model.get_intermediate_layers(x, n=[len(model.blocks) - 2])
    return features.numpy()


def hf_llama(config):
    torch.manual_seed(0)
    hf_config = transformers.LlamaConfig(
        vocab_size=config.vocab_size, hidden_size=config.width, intermediate_size=config.mlp_dim,
        num_hidden_layers=config.depth, num_attention_heads=config.heads, num_key_value_heads=config.kv_heads,
        rms_norm_eps=config.norm_eps, rope_theta=config.rope_theta, max_position_embeddings=256,
        tie_word_embeddings=False)
    model = transformers.LlamaForCausalLM(hf_config)
    randomise_norms_and_scales(model)
    return model.eval()


def train_tokenizer(directory: Path, vocab_size: int = 320) -> Path:
    """A LLaMA-style tokenizer.model in `directory`, fitted to OpenVLA's template around our prompts."""
    import sentencepiece as spm

    corpus = [OPENVLA_PROMPT.format(instruction=p) for p in (PICK_PROMPT, PASS_PROMPT)] * 30
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus), model_prefix=str(Path(directory) / "tokenizer"), vocab_size=vocab_size,
        model_type="bpe", bos_id=1, eos_id=2, unk_id=0, pad_id=-1, byte_fallback=True, split_digits=True,
        normalization_rule_name="identity", remove_extra_whitespaces=False, hard_vocab_limit=False, minloglevel=2)
    return Path(directory) / "tokenizer.model"


def write_openvla_checkpoint(src: Path, config) -> dict:
    """A checkpoint of `config`'s shapes in OpenVLA's on-disk layout (two safetensors shards with an
    index, LayerScale as `scale_factor`, tokenizer.model); returns the reference torch modules."""
    dino, siglip, llm = timm_vit(config.dino), timm_vit(config.siglip), hf_llama(config.llm)
    torch.manual_seed(1)
    fused = config.dino.width + config.siglip.width
    projector = torch.nn.ModuleDict({"fc1": torch.nn.Linear(fused, 4 * fused),
                                     "fc2": torch.nn.Linear(4 * fused, config.llm.width),
                                     "fc3": torch.nn.Linear(config.llm.width, config.llm.width)})
    state = {}
    for prefix, module in [("vision_backbone.featurizer.", dino), ("vision_backbone.fused_featurizer.", siglip),
                           ("projector.", projector), ("language_model.", llm)]:
        for k, v in module.state_dict().items():
            state[prefix + k.replace(".gamma", ".scale_factor")] = v.contiguous()
    src.mkdir(parents=True, exist_ok=True)
    names = sorted(state)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    for shard, keys in shards.items():
        save_file({k: state[k] for k in keys}, src / shard)
    weight_map = {k: shard for shard, keys in shards.items() for k in keys}
    (src / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    train_tokenizer(src)
    return {"dino": dino, "siglip": siglip, "llm": llm, "projector": projector}


def projector_reference(modules, pixels: np.ndarray) -> np.ndarray:
    """OpenVLA's fused-feature projector on the reference towers' features: [N, P, D]."""
    fused = torch.cat([torch.from_numpy(timm_features(modules["dino"], pixels)),
                       torch.from_numpy(timm_features(modules["siglip"], pixels))], -1)
    projector, gelu = modules["projector"], torch.nn.functional.gelu
    with torch.no_grad():
        return projector["fc3"](gelu(projector["fc2"](gelu(projector["fc1"](fused))))).numpy()
