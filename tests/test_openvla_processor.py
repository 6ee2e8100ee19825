"""OpenVLA's processor: prompt ids equal transformers' LLaMA tokenizer's on OpenVLA's template, and
images equal what OpenVLA's PrismaticImageProcessor computes (torchvision on PIL images: bicubic
antialiased resize, to_tensor, each tower's normalisation from timm's pretrained configs)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
TVF = pytest.importorskip("torchvision.transforms.functional")
from PIL import Image  # noqa: E402

from tests.openvla_fixtures import train_tokenizer  # noqa: E402
from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT  # noqa: E402
from vla_jax.data.tokenizer import OPENVLA_PROMPT, file_sha256, load_tokenizer  # noqa: E402
from vla_jax.data.transforms import processor_transform  # noqa: E402

# OpenVLA's towers (its config.json's timm_model_ids).
DINO, SIGLIP = "vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224.webli"


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    directory = tmp_path_factory.mktemp("tokenizer")
    train_tokenizer(directory)
    return directory


def test_prompt_ids_equal_transformers_llama_tokenizer_on_openvla_template(tokenizer_dir):
    reference = transformers.LlamaTokenizer.from_pretrained(str(tokenizer_dir))
    ours = load_tokenizer("openvla", tokenizer_dir, file_sha256(tokenizer_dir / "tokenizer.model"))
    for instruction in (PICK_PROMPT, PASS_PROMPT, "Pick up the RED cube 12"):
        prompt = OPENVLA_PROMPT.format(instruction=instruction.lower())
        expected = reference(prompt, add_special_tokens=False).input_ids
        assert ours.encode(instruction) == expected and len(expected) > 0
    # The template's line break survives (LLaMA's identity normalisation keeps it, not a space).
    assert ours.decode(ours.encode(PICK_PROMPT)) == OPENVLA_PROMPT.format(instruction=PICK_PROMPT)
    assert reference.bos_token_id not in ours.encode(PICK_PROMPT)  # the model puts BOS before the patches


def test_a_tokenizer_with_another_hash_is_refused(tokenizer_dir):
    with pytest.raises(ValueError, match=r"wrong tokenizer: its sha256 is [0-9a-f]{16}\.\.\., the run was trained with 0{16}"):
        load_tokenizer("openvla", tokenizer_dir, "0" * 64)


@pytest.mark.parametrize("shape", [(40, 56), (9, 12), (16, 16)])
def test_images_equal_openvla_processor_arithmetic(tokenizer_dir, shape):
    image = np.random.default_rng(sum(shape)).integers(0, 256, size=(*shape, 3), dtype=np.uint8)
    transform = processor_transform("openvla", 16, 64, tokenizer_dir)
    ours = transform.images([image])
    resized = TVF.resize(Image.fromarray(image), [16, 16], interpolation=TVF.InterpolationMode.BICUBIC, antialias=True)
    np.testing.assert_array_equal(transform.resized([image])[0], np.asarray(resized))
    for key, name in (("pixels_dino", DINO), ("pixels_siglip", SIGLIP)):
        config = timm.get_pretrained_cfg(name)
        assert config.interpolation == "bicubic"
        expected = TVF.normalize(TVF.to_tensor(resized), list(config.mean), list(config.std)).permute(1, 2, 0).numpy()
        np.testing.assert_allclose(ours[key][0], expected, atol=2e-6, rtol=0)
    np.testing.assert_allclose(ours["pixels_siglip"][0], np.asarray(resized) / 127.5 - 1.0, atol=2e-6)  # SigLIP: 0.5, 0.5
