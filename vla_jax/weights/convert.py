"""Convert a public checkpoint to a vla_jax parameter file, streaming one tensor at a time.

    python -m vla_jax.weights.convert --from {openvla,hf-llama,timm-dinov2,timm-siglip} SRC --out DST [--architecture paper]

DST is a directory: `params.safetensors` (our parameter paths, e.g. `llm/layers_3/attn/q_proj/kernel`,
in the checkpoint's dtype), `model_config.json` (the architecture of the parts it holds,
`vla_jax.weights.architecture`), `report.json` (converted, missing, unexpected and knowingly
unused keys), and the LLaMA tokenizer files when SRC has them. The shapes converted to are those
of a named architecture (`--architecture`, `vla_jax.models.sizes.ARCHITECTURES`: the one a `--size`
preset builds); without it, `--from hf-llama` reads them from SRC's config.json and the other kinds
take the `paper` architecture's (OpenVLA's own). A shape mismatch stops the conversion
with both names and shapes, before anything is written. `load_params` reads DST back; a run lays
it over its initialised model with `vla_jax.weights.pretrained`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from tqdm import tqdm

from vla_jax.models import sizes
from vla_jax.models.llama import Llama
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.trainable import is_trainable_path
from vla_jax.models.vit import ViT
from vla_jax.models.vla import VLA, VLAConfig, example_batch
from vla_jax.weights import layouts
from vla_jax.weights.architecture import llama_from_hf_config, write_model_config
from vla_jax.weights.safetensors_io import SafetensorsFile, write_streaming
from vla_jax.weights.source import TensorSource

KINDS = ("openvla", "hf-llama", "timm-dinov2", "timm-siglip")
TOKENIZER_FILES = ("tokenizer.model", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json",
                   "added_tokens.json")
PARAMS_FILE = "params.safetensors"
NO_LORA = LoRAConfig(rank=0)


@dataclasses.dataclass
class Report:
    converted: list[str]
    missing: list[str]  # our parameters the checkpoint does not provide
    unexpected: list[str]  # checkpoint tensors no rule reads and no known-unused prefix covers
    unused: list[str]  # checkpoint tensors our model knowingly does not use (final norms, MAP head, LM head)
    tokenizer: list[str]

    def summary(self) -> str:
        return (f"converted {len(self.converted)}, missing {len(self.missing)}, unexpected {len(self.unexpected)}, "
                f"unused {len(self.unused)}, tokenizer files {self.tokenizer or 'none'}")


def _shapes(module, *args, prefix: str = "", method=None) -> dict[str, tuple[int, ...]]:
    tree = jax.eval_shape(lambda: module.init(jax.random.key(0), *args, method=method))["params"]
    return {prefix + "/".join(k): v.shape for k, v in traverse_util.flatten_dict(tree).items()}


def layout_for(kind: str, config: VLAConfig) -> tuple[dict[str, layouts.Rule], dict[str, tuple[int, ...]], tuple[str, ...]]:
    """(rules, target shapes, known-unused source prefixes) for a checkpoint kind and our config."""
    base = dataclasses.replace(config, lora=NO_LORA, film=False)
    if kind in ("timm-dinov2", "timm-siglip"):
        name = "dino" if kind == "timm-dinov2" else "siglip"
        vit_config = getattr(config, name)
        pixels = jnp.zeros((1, vit_config.image_size, vit_config.image_size, 3))
        shapes = _shapes(ViT(vit_config, NO_LORA), pixels, prefix=f"{name}/")
        return layouts.timm_vit("", name, vit_config), shapes, layouts.VIT_UNUSED
    if kind == "hf-llama":
        tokens = jnp.zeros((1, 2), jnp.int32)
        shapes = _shapes(Llama(config.llm, NO_LORA), tokens, jnp.ones((1, 2), bool), prefix="llm/", method=Llama.causal_lm)
        return layouts.hf_llama("", "llm", config.llm, lm_head=True), shapes, layouts.LLAMA_UNUSED
    if kind == "openvla":
        shapes = _shapes(VLA(base), example_batch(base), False)
        shapes = {k: v for k, v in shapes.items() if not is_trainable_path(tuple(k.split("/")))}
        return layouts.openvla(config.dino, config.siglip, config.llm), shapes, layouts.openvla_unused()
    raise ValueError(f"unknown checkpoint kind {kind!r}; expected one of {', '.join(KINDS)}")


def convert(kind: str, src: str | Path, out: str | Path, config: VLAConfig) -> Report:
    """Stream SRC (layout `kind`) into OUT/params.safetensors; write OUT/report.json; copy the tokenizer."""
    src, out = Path(src), Path(out)
    rules, shapes, unused_prefixes = layout_for(kind, config)
    source = TensorSource(src)
    present = [path for path in shapes if path in rules and rules[path].source in source]
    missing = sorted(path for path in shapes if path not in present)
    read = {rules[path].source for path in present}
    leftover = [k for k in source.keys() if k not in read]
    unused = sorted(k for k in leftover if k.startswith(unused_prefixes))
    unexpected = sorted(k for k in leftover if not k.startswith(unused_prefixes))
    for path in present:  # refuse a mismatch before writing anything
        got = source.shape(rules[path].source)
        # A zero-strided view costs no memory and goes through the same transpose/resample.
        after = rules[path].transform(np.broadcast_to(np.zeros((), np.float32), got)).shape
        if after != shapes[path]:
            raise ValueError(f"{src}: tensor {rules[path].source} has shape {got}, but our parameter {path} "
                             f"needs {shapes[path]} (got {after} after the layout's transform)")
    out.mkdir(parents=True, exist_ok=True)
    specs = [(path, shapes[path], source.dtype(rules[path].source)) for path in present]
    progress = tqdm(total=len(specs), desc=f"convert {kind}", unit="tensor")

    def produce(path: str) -> np.ndarray:
        progress.update()
        return rules[path].transform(source.read(rules[path].source))

    write_streaming(out / PARAMS_FILE, specs, produce, metadata={"kind": kind, "source": str(src)})
    progress.close()
    write_model_config(out, kind, config)
    tokenizer = copy_tokenizer(src if src.is_dir() else src.parent, out)
    report = Report(converted=present, missing=missing, unexpected=unexpected, unused=unused, tokenizer=tokenizer)
    (out / "report.json").write_text(json.dumps(dataclasses.asdict(report), indent=1))
    return report


def copy_tokenizer(src_dir: Path, out: Path) -> list[str]:
    """Copy the LLaMA tokenizer files found beside the checkpoint; returns their names."""
    found = [name for name in TOKENIZER_FILES if (src_dir / name).exists()]
    for name in found:
        shutil.copyfile(src_dir / name, out / name)
    return found


def load_params(path: str | Path) -> dict:
    """A converted directory (or its params.safetensors) -> nested dict of jnp arrays."""
    path = Path(path)
    file = SafetensorsFile(path / PARAMS_FILE if path.is_dir() else path)
    return traverse_util.unflatten_dict({tuple(k.split("/")): jnp.asarray(file.read(k)) for k in file.keys()})


def source_config(kind: str, src: str | Path, architecture: str | None) -> VLAConfig:
    """The model config to convert into: the named architecture, or without one (see the module
    docstring) `paper` with, for hf-llama, the LLM read from SRC's config.json."""
    config = sizes.get_config(architecture or "paper")
    if architecture is None and kind == "hf-llama":
        config = dataclasses.replace(config, llm=llama_from_hf_config(src, config.llm))
    return config


def main(argv: list[str] | None = None) -> Report:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.weights.convert", description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="kind", required=True, choices=KINDS)
    parser.add_argument("src", help="checkpoint directory or file")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--architecture", default=None, choices=sizes.ARCHITECTURES.names(),
                        help="architecture whose shapes to convert to (default: hf-llama's own config.json, "
                             "otherwise paper)")
    args = parser.parse_args(argv)
    try:
        report = convert(args.kind, args.src, args.out, source_config(args.kind, args.src, args.architecture))
    except (ValueError, OSError) as err:  # a source that does not fit, a missing file: one line, no traceback
        raise SystemExit(f"error: {err}") from None
    print(report.summary())
    for label, keys in (("missing", report.missing), ("unexpected", report.unexpected)):
        if keys:
            print(f"{label}: " + ", ".join(keys[:20]) + (" ..." if len(keys) > 20 else ""))
    return report


if __name__ == "__main__":
    main()
