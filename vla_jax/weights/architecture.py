"""The architecture a converted directory holds: read from the source, written beside the weights.

`model_config.json` in a converted directory names the parts it provides (`llm`, `siglip`,
`dino`) and, for each, the fields that fix its parameter shapes and its numerics (`LLAMA_FIELDS`,
`VIT_FIELDS`). A run with `model.weights=DIR` takes those fields from it
(`with_architecture`); how it runs (scanned layers, rematerialisation, the attention kernel,
LoRA, FiLM, the heads, dtypes) stays the run's own.

`llama_from_hf_config` reads a transformers `config.json` (hidden size, layers, heads, key/value
heads, vocabulary, MLP width, RMS epsilon, RoPE theta), so that `--from hf-llama` converts a
LLaMA-architecture checkpoint of any width, not only a preset's.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from vla_jax.atomic import read_json
from vla_jax.models.llama import LlamaConfig
from vla_jax.models.vla import VLAConfig

MODEL_CONFIG_FILE = "model_config.json"
HF_CONFIG_FILE = "config.json"
LLAMA_FIELDS = ("vocab_size", "width", "depth", "heads", "kv_heads", "mlp_dim", "rope_theta", "norm_eps")
VIT_FIELDS = ("width", "depth", "heads", "mlp_dim", "patch", "image_size", "class_token", "registers",
              "layer_scale", "activation", "feature_block", "norm_eps")
PART_FIELDS = {"llm": LLAMA_FIELDS, "siglip": VIT_FIELDS, "dino": VIT_FIELDS}
# The parts of our VLA each checkpoint kind provides.
KIND_PARTS = {"openvla": ("siglip", "dino", "llm"), "hf-llama": ("llm",), "timm-dinov2": ("dino",),
              "timm-siglip": ("siglip",)}


def _field(config: dict, path: Path, name: str):
    if name not in config:
        raise ValueError(f"{path}: field '{name}' missing; expected a transformers LlamaConfig")
    return config[name]


def llama_from_hf_config(source: str | Path, base: LlamaConfig) -> LlamaConfig:
    """The LlamaConfig of a transformers LLaMA checkpoint (`source`: its directory or a file in it),
    with `base`'s run-time fields. Refuses what our decoder does not implement."""
    source = Path(source)
    path = (source if source.is_dir() else source.parent) / HF_CONFIG_FILE
    config = read_json(path, "the checkpoint's transformers config.json (--from hf-llama without --size "
                             "reads the architecture from it)")
    rope = config.get("rope_parameters") or config.get("rope_scaling") or {}
    rope_type = rope.get("rope_type", rope.get("type", "default"))
    if rope_type != "default":
        raise ValueError(f"{path}: field 'rope_parameters.rope_type' is {rope_type!r}; expected 'default' "
                         "(plain RoPE, as LLaMA-2's)")
    if config.get("hidden_act", "silu") != "silu" or config.get("attention_bias") or config.get("mlp_bias"):
        raise ValueError(f"{path}: fields 'hidden_act', 'attention_bias', 'mlp_bias' must be 'silu', false, false "
                         "(LLaMA's SwiGLU without biases)")
    width, heads = int(_field(config, path, "hidden_size")), int(_field(config, path, "num_attention_heads"))
    head_dim = config.get("head_dim")
    if head_dim is not None and int(head_dim) * heads != width:
        raise ValueError(f"{path}: field 'head_dim' is {head_dim}; expected hidden_size / num_attention_heads = "
                         f"{width // heads}")
    return dataclasses.replace(
        base, vocab_size=int(_field(config, path, "vocab_size")), width=width,
        depth=int(_field(config, path, "num_hidden_layers")), heads=heads,
        kv_heads=int(config.get("num_key_value_heads") or heads),
        mlp_dim=int(_field(config, path, "intermediate_size")),
        rope_theta=float(rope.get("rope_theta", config.get("rope_theta", 10000.0))),
        norm_eps=float(config.get("rms_norm_eps", 1e-6)))


def write_model_config(out: Path, kind: str, config: VLAConfig) -> dict:
    """OUT/model_config.json: the architecture of the parts `kind` provides; returns what it wrote."""
    parts = {part: {name: getattr(getattr(config, part), name) for name in PART_FIELDS[part]}
             for part in KIND_PARTS[kind]}
    record = {"kind": kind, "parts": parts}
    (out / MODEL_CONFIG_FILE).write_text(json.dumps(record, indent=1))
    return record


def read_model_config(weights_dir: str | Path) -> dict:
    """{"kind", "parts": {part: {field: value}}} of a converted directory, checked field by field."""
    path = Path(weights_dir) / MODEL_CONFIG_FILE
    if not Path(weights_dir).is_dir():
        raise FileNotFoundError(f"model.weights={weights_dir}: no such directory; expected the output of "
                                "python -m vla_jax.weights.convert (or 'random')")
    record = read_json(path, "the model config python -m vla_jax.weights.convert writes beside "
                             "params.safetensors")
    if record.get("kind") not in KIND_PARTS or not isinstance(record.get("parts"), dict):
        raise ValueError(f"{path}: fields 'kind' (one of {list(KIND_PARTS)}) and 'parts' (a map) expected")
    for part, fields in record["parts"].items():
        if part not in PART_FIELDS or set(fields) != set(PART_FIELDS[part]):
            raise ValueError(f"{path}: field 'parts.{part}' must be one of {list(PART_FIELDS)} with exactly the "
                             f"fields {list(PART_FIELDS.get(part, ()))}")
    return record


def with_architecture(model: VLAConfig, weights_dir: str | Path) -> VLAConfig:
    """`model` with the architecture of the parts `weights_dir` provides (its model_config.json)."""
    record = read_model_config(weights_dir)
    try:
        parts = {part: dataclasses.replace(getattr(model, part), **fields) for part, fields in record["parts"].items()}
        return dataclasses.replace(model, **parts)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{Path(weights_dir) / MODEL_CONFIG_FILE}: {err}") from None
