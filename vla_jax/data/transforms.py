"""Observation transforms shared by training, evaluation and serving.

Small frozen dataclasses, so that a rollout or the model server applies exactly the training
preprocessing: resize each camera image to the model's resolution R, normalise it once per vision
encoder, tokenise the prompt to a fixed length. N cameras, R resolution, L prompt length, H history.

`processor_transform` builds the transform of a run's `data.processor`: "bytes" for the sizes
trained from scratch; "openvla" for converted OpenVLA towers, prepared as OpenVLA's
`PrismaticImageProcessor` does ("resize-naive": PIL's antialiased bicubic resize to the towers'
224 px, then each tower's own mean and std, SigLIP's 0.5 and DINOv2's ImageNet values) and
tokenised with OpenVLA's prompt template.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import cv2
import numpy as np
from PIL import Image

from vla_jax.data.tokenizer import Tokenizer, load_tokenizer, tokenize
from vla_jax.rig import RAW_DIM

SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)  # DINOv2's


@dataclasses.dataclass(frozen=True)
class ResizeImage:
    """uint8 [H, W, 3] -> uint8 [R, R, 3]. "area": area averaging when shrinking (no aliasing),
    bilinear when enlarging. "bicubic": PIL's antialiased bicubic, what torchvision's resize does
    to the PIL images OpenVLA's processor receives."""

    size: int
    method: Literal["area", "bicubic"] = "area"

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if image.shape[:2] == (self.size, self.size):
            return image
        if self.method == "bicubic":
            return np.asarray(Image.fromarray(image).resize((self.size, self.size), Image.Resampling.BICUBIC))
        shrinking = image.shape[0] > self.size or image.shape[1] > self.size
        return cv2.resize(image, (self.size, self.size), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


@dataclasses.dataclass(frozen=True)
class NormalizeImage:
    """uint8 [..., 3] -> float32 [..., 3]: (x / 255 - mean) / std per channel.

    `out` (float32, the image's shape) receives the result in place: the loader writes straight
    into its batch arrays, which is several times faster than building temporaries.
    """

    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def __call__(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        scale = np.float32(1.0 / 255.0) / np.asarray(self.std, np.float32)
        offset = np.asarray(self.mean, np.float32) / np.asarray(self.std, np.float32)
        out = np.empty(image.shape, np.float32) if out is None else out
        np.multiply(image, scale, out=out)
        np.subtract(out, offset, out=out)
        return out


SIGLIP_NORMALIZE = NormalizeImage(SIGLIP_MEAN, SIGLIP_STD)
DINO_NORMALIZE = NormalizeImage(IMAGENET_MEAN, IMAGENET_STD)


@dataclasses.dataclass(frozen=True)
class ObservationTransform:
    """Camera images and prompts -> model inputs: the training batch's pixels and tokens (`images`,
    `prompt`, which the loader writes into its batches) or the served model's inputs
    (`model_inputs`, the same resize and tokens, pixels left uint8).

    images: N uint8 [H, W, 3] in the order of the model's cameras; proprio: raw states [H, 23],
    oldest first (not normalised: the model and the codec do that inside the compiled program).
    """

    image_size: int
    max_prompt_len: int
    tokenizer: Tokenizer
    resize: Literal["area", "bicubic"] = "area"

    def resized(self, images) -> np.ndarray:
        """N uint8 images [H, W, 3] -> uint8 [N, R, R, 3] (what the fast inference path normalises on the device)."""
        resize = ResizeImage(self.image_size, self.resize)
        return np.stack([resize(image) for image in images])

    def images(self, images, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """N uint8 images -> {"pixels_siglip", "pixels_dino"}: float32 [N, R, R, 3] (into `out` if given)."""
        resized = self.resized(images)
        out = out or {}
        return {"pixels_siglip": SIGLIP_NORMALIZE(resized, out.get("pixels_siglip")),
                "pixels_dino": DINO_NORMALIZE(resized, out.get("pixels_dino"))}

    def prompt(self, prompt: str) -> dict[str, np.ndarray]:
        tokens, mask = tokenize(self.tokenizer, prompt, self.max_prompt_len)  # int32 [L], bool [L]
        return {"tokens": tokens, "token_mask": mask}

    def model_inputs(self, images, prompts, proprio) -> dict[str, np.ndarray]:
        """W observations -> the fast inference path's inputs (`vla_jax.inference.predict.Predict`):
        "images" uint8 [W, N, R, R, 3] (normalised per encoder on the device), "tokens" int32 and
        "token_mask" bool [W, L], "proprio" float32 [W, H, 23]. images: W lists of N uint8 images,
        prompts: W strings, proprio: raw states [W, H, 23]."""
        proprio = np.asarray(proprio, np.float32)
        if proprio.ndim != 3 or proprio.shape[-1] != RAW_DIM:
            raise ValueError(f"proprio: expected raw states [W, H, {RAW_DIM}], got shape {proprio.shape}")
        tokens = [self.prompt(prompt) for prompt in prompts]
        return {"images": np.stack([self.resized(views) for views in images]),
                "tokens": np.stack([t["tokens"] for t in tokens]),
                "token_mask": np.stack([t["token_mask"] for t in tokens]), "proprio": proprio}


RESIZE = {"bytes": "area", "openvla": "bicubic"}


def processor_transform(processor: str, image_size: int, max_prompt_len: int, tokenizer_dir=None,
                        tokenizer_sha256: str = "") -> ObservationTransform:
    """The transform of a run's `data.processor` (see the module docstring); "openvla" reads
    `tokenizer_dir`/tokenizer.model, refused unless it hashes to `tokenizer_sha256` (when given)."""
    tokenizer = load_tokenizer(processor, tokenizer_dir, tokenizer_sha256)
    return ObservationTransform(image_size, max_prompt_len, tokenizer, RESIZE[processor])
