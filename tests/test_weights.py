"""Converters: tiny random transformers/timm models saved in their real layouts, converted, compared.

The reference models (tests/openvla_fixtures.py) have the `tiny` size's dimensions, or for the
config.json path widths no preset has.
"""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
from safetensors.torch import save_file  # noqa: E402

from tests.openvla_fixtures import (hf_llama, projector_reference, timm_features, timm_vit,  # noqa: E402
                                    write_openvla_checkpoint)
from vla_jax.models import sizes, vla  # noqa: E402
from vla_jax.models.llama import Llama  # noqa: E402
from vla_jax.models.lora import LoRAConfig  # noqa: E402
from vla_jax.models.vit import ViT  # noqa: E402
from vla_jax.train.state import overlay_params  # noqa: E402
from vla_jax.weights import convert  # noqa: E402
from vla_jax.weights.architecture import read_model_config, with_architecture  # noqa: E402
from vla_jax.weights.pretrained import load_pretrained  # noqa: E402

# `tiny` itself trains from scratch without LoRA; these tests exercise the adapters.
TINY = sizes.get_config("tiny", lora=LoRAConfig(rank=8, alpha=16.0))
TOL = 1e-4


@pytest.fixture(scope="module")
def pixels():
    r = TINY.image_size
    return np.random.default_rng(0).normal(size=(2, r, r, 3)).astype(np.float32)


@pytest.mark.parametrize("kind, name", [("timm-dinov2", "dino"), ("timm-siglip", "siglip")])
def test_timm_vit_parity(tmp_path, pixels, kind, name):
    config = getattr(TINY, name)
    model = timm_vit(config)
    if name == "dino":  # one family as a PyTorch state dict, the other as safetensors
        torch.save(model.state_dict(), tmp_path / "pytorch_model.bin")
        src = tmp_path / "pytorch_model.bin"
    else:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, tmp_path / "model.safetensors")
        src = tmp_path
    report = convert.main(["--from", kind, str(src), "--out", str(tmp_path / "out"), "--architecture", "tiny"])
    assert report.missing == [] and report.unexpected == []
    assert "norm.weight" in report.unused and (name == "dino" or "attn_pool.latent" in report.unused)
    params = convert.load_params(tmp_path / "out")[name]
    ours = ViT(config, convert.NO_LORA).apply({"params": params}, jnp.asarray(pixels))
    np.testing.assert_allclose(np.asarray(ours), timm_features(model, pixels), atol=TOL, rtol=TOL)


def test_hf_llama_parity_with_gqa_and_padding(tmp_path):
    config = TINY.llm
    assert config.kv_heads < config.heads
    model = hf_llama(config)
    model.save_pretrained(tmp_path / "hf", max_shard_size="100KB")  # sharded, with an index
    assert (tmp_path / "hf" / "model.safetensors.index.json").exists()
    report = convert.convert("hf-llama", tmp_path / "hf", tmp_path / "out", TINY)
    assert report.missing == [] and report.unexpected == []
    tokens = np.random.default_rng(0).integers(0, config.vocab_size, size=(2, 9))
    mask = np.arange(9)[None] < np.array([[9], [6]])
    with torch.no_grad():
        reference = model(torch.from_numpy(tokens), attention_mask=torch.from_numpy(mask.astype(np.int64))).logits.numpy()
    params = convert.load_params(tmp_path / "out")["llm"]
    ours = Llama(config, convert.NO_LORA).apply({"params": params}, jnp.asarray(tokens), jnp.asarray(mask),
                                                method=Llama.causal_lm)
    np.testing.assert_allclose(np.asarray(ours)[mask], reference[mask], atol=TOL, rtol=TOL)


def test_openvla_checkpoint_round_trips_and_runs(tmp_path, pixels):
    modules = write_openvla_checkpoint(tmp_path / "openvla", TINY)
    report = convert.convert("openvla", tmp_path / "openvla", tmp_path / "out", TINY)
    assert report.missing == [] and report.unexpected == []
    assert "language_model.lm_head.weight" in report.unused
    assert "tokenizer.model" in report.tokenizer and (tmp_path / "out" / "tokenizer.model").exists()
    assert set(read_model_config(tmp_path / "out")["parts"]) == {"siglip", "dino", "llm"}

    initial = vla.init(jax.random.key(0), TINY)
    tensors, weights_report = load_pretrained(tmp_path / "out", jax.eval_shape(lambda: initial))
    params = overlay_params(initial, tensors)
    # What the conversion left (the LM head, the towers' final norms and MAP head) is all that goes
    # unused; only the new modules keep their initialisation.
    assert weights_report.unused == sorted(report.unused)
    assert all(("lora_" in k or "film" in k or k.startswith(("action_head", "hand_head", "proprio_projector")))
               for k in weights_report.initialised)
    assert weights_report.loaded == sorted(report.converted)
    batch = vla.example_batch(TINY, batch_size=1, num_images=2, prompt_length=3)
    batch |= {"pixels_dino": pixels[None], "pixels_siglip": pixels[None], "tokens": np.array([[5, 9, 2]], np.int32)}
    outputs, aux = jax.jit(lambda p, b: vla.apply(p, b, TINY, train=False))(params, batch)
    assert np.all(np.isfinite(outputs["actions"]))
    # LoRA and FiLM start as no-ops, so the converted towers reproduce the references inside the VLA.
    np.testing.assert_allclose(aux["dino/patches"][0], timm_features(modules["dino"], pixels), atol=TOL, rtol=TOL)
    np.testing.assert_allclose(aux["siglip/patches"][0], timm_features(modules["siglip"], pixels), atol=TOL, rtol=TOL)
    np.testing.assert_allclose(aux["projector/patches"][0], projector_reference(modules, pixels).reshape(-1, TINY.llm.width),
                               atol=TOL, rtol=TOL)


def test_hf_llama_of_unpreset_widths_converts_from_its_config_json(tmp_path):
    # hidden 48, 6 heads of 8, 2 key/value heads, vocabulary 131: no preset has these.
    config = dataclasses.replace(TINY.llm, vocab_size=131, width=48, heads=6, kv_heads=2, mlp_dim=80, depth=3,
                                 rope_theta=5000.0, norm_eps=1e-6)
    model = hf_llama(config)
    model.save_pretrained(tmp_path / "hf")
    convert.main(["--from", "hf-llama", str(tmp_path / "hf"), "--out", str(tmp_path / "out")])
    ours = with_architecture(sizes.get_config("tiny"), tmp_path / "out").llm
    assert dataclasses.replace(ours, scan_layers=False) == dataclasses.replace(config, scan_layers=False)
    tokens = np.random.default_rng(1).integers(0, 131, size=(2, 7))
    mask = np.arange(7)[None] < np.array([[7], [4]])
    with torch.no_grad():
        reference = model(torch.from_numpy(tokens), attention_mask=torch.from_numpy(mask.astype(np.int64))).logits.numpy()
    params = convert.load_params(tmp_path / "out")["llm"]
    logits = Llama(ours, convert.NO_LORA).apply({"params": params}, jnp.asarray(tokens), jnp.asarray(mask),
                                                method=Llama.causal_lm)
    np.testing.assert_allclose(np.asarray(logits)[mask], reference[mask], atol=TOL, rtol=TOL)


def test_an_explicit_size_the_source_does_not_have_is_one_line_naming_the_tensor(tmp_path):
    model = hf_llama(dataclasses.replace(TINY.llm, width=48, heads=6, kv_heads=2))
    model.save_pretrained(tmp_path / "hf")
    command = [sys.executable, "-m", "vla_jax.weights.convert", "--from", "hf-llama", str(tmp_path / "hf"),
               "--out", str(tmp_path / "out"), "--architecture", "tiny"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert "model.embed_tokens.weight has shape (1024, 48)" in line and "llm/embed_tokens/embedding needs (1024, 64)" in line
    assert not (tmp_path / "out" / "params.safetensors").exists()


def test_a_shape_mismatch_is_refused_by_name(tmp_path):
    model = timm_vit(TINY.siglip)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    state["blocks.1.mlp.fc1.weight"] = torch.zeros(7, TINY.siglip.width)
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(ValueError, match=r"blocks\.1\.mlp\.fc1\.weight.*siglip/blocks_1/fc1/kernel"):
        convert.convert("timm-siglip", tmp_path, tmp_path / "out", TINY)
