"""Converters: tiny random transformers/timm models saved in their real layouts, converted, compared.

Reference models use the same architecture families as the public checkpoints at the `tiny`
size's dimensions: a LLaMA with grouped-query attention, a DINOv2-reg4-style ViT (class token, 4
registers, position embeddings on patches only, LayerScale) and a SigLIP-style ViT (no class token,
MAP pooling head, tanh GELU). Features are OpenVLA's: the second-to-last block's patch tokens.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
from safetensors.torch import save_file  # noqa: E402

from vla_jax.models import sizes, vla  # noqa: E402
from vla_jax.models.llama import Llama  # noqa: E402
from vla_jax.models.lora import LoRAConfig  # noqa: E402
from vla_jax.models.vit import ViT  # noqa: E402
from vla_jax.weights import convert  # noqa: E402

# `tiny` itself trains from scratch without LoRA; these tests exercise the adapters.
TINY = sizes.get_config("tiny", lora=LoRAConfig(rank=8, alpha=16.0))
TOL = 1e-4


def _randomise_norms_and_scales(module):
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
    _randomise_norms_and_scales(model)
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
    _randomise_norms_and_scales(model)
    return model.eval()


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
    report = convert.main(["--from", kind, str(src), "--out", str(tmp_path / "out"), "--size", "tiny"])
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


def _tiny_tokenizer(directory):
    import sentencepiece as spm

    text = directory / "corpus.txt"
    text.write_text("point at the red cube\nhold out a palm\nhand over the blue cube\n" * 20)
    spm.SentencePieceTrainer.train(input=str(text), model_prefix=str(directory / "tokenizer"), vocab_size=40,
                                   model_type="bpe", minloglevel=2)
    return directory / "tokenizer.model"


def test_openvla_checkpoint_round_trips_and_runs(tmp_path, pixels):
    dino, siglip, llm = timm_vit(TINY.dino), timm_vit(TINY.siglip), hf_llama(TINY.llm)
    torch.manual_seed(1)
    fused = TINY.dino.width + TINY.siglip.width
    projector = torch.nn.ModuleDict({"fc1": torch.nn.Linear(fused, 4 * fused), "fc2": torch.nn.Linear(4 * fused, TINY.llm.width),
                                     "fc3": torch.nn.Linear(TINY.llm.width, TINY.llm.width)})
    state = {}
    for prefix, module in [("vision_backbone.featurizer.", dino), ("vision_backbone.fused_featurizer.", siglip),
                           ("projector.", projector), ("language_model.", llm)]:
        for k, v in module.state_dict().items():
            state[prefix + k.replace(".gamma", ".scale_factor")] = v.contiguous()
    src = tmp_path / "openvla"
    src.mkdir()
    names = sorted(state)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    for shard, keys in shards.items():
        save_file({k: state[k] for k in keys}, src / shard)
    weight_map = {k: shard for shard, keys in shards.items() for k in keys}
    (src / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    _tiny_tokenizer(src)

    report = convert.convert("openvla", src, tmp_path / "out", TINY)
    assert report.missing == [] and report.unexpected == []
    assert "language_model.lm_head.weight" in report.unused
    assert "tokenizer.model" in report.tokenizer and (tmp_path / "out" / "tokenizer.model").exists()

    params, merge_report = convert.merge_into(vla.init(jax.random.key(0), TINY), convert.load_params(tmp_path / "out"))
    assert merge_report["unused"] == []
    assert all(("lora_" in k or "film" in k or k.startswith(("action_head", "hand_head", "proprio_projector")))
               for k in merge_report["kept"])
    batch = vla.example_batch(TINY, batch_size=1, num_images=2, prompt_length=3)
    batch |= {"pixels_dino": pixels[None], "pixels_siglip": pixels[None], "tokens": np.array([[5, 9, 2]], np.int32)}
    outputs, aux = jax.jit(lambda p, b: vla.apply(p, b, TINY, train=False))(params, batch)
    assert np.all(np.isfinite(outputs["actions"]))
    # LoRA and FiLM start as no-ops, so the converted towers reproduce the references inside the VLA.
    np.testing.assert_allclose(aux["dino/patches"][0], timm_features(dino, pixels), atol=TOL, rtol=TOL)
    np.testing.assert_allclose(aux["siglip/patches"][0], timm_features(siglip, pixels), atol=TOL, rtol=TOL)
    fused_reference = torch.cat([torch.from_numpy(timm_features(dino, pixels)), torch.from_numpy(timm_features(siglip, pixels))], -1)
    with torch.no_grad():
        gelu = torch.nn.functional.gelu
        projected = projector["fc3"](gelu(projector["fc2"](gelu(projector["fc1"](fused_reference))))).numpy()
    np.testing.assert_allclose(aux["projector/patches"][0], projected.reshape(-1, TINY.llm.width), atol=TOL, rtol=TOL)


def test_a_shape_mismatch_is_refused_by_name(tmp_path):
    model = timm_vit(TINY.siglip)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    state["blocks.1.mlp.fc1.weight"] = torch.zeros(7, TINY.siglip.width)
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(ValueError, match=r"blocks\.1\.mlp\.fc1\.weight.*siglip/blocks_1/fc1/kernel"):
        convert.convert("timm-siglip", tmp_path, tmp_path / "out", TINY)
