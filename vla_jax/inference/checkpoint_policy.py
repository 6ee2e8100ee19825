"""A trained VLA checkpoint as a StagedPolicy: the training transforms and the fast inference path.

The three stages do what training did, in order (docs/ARCHITECTURE.md, Policy):
  preprocess  the shared ``vla_jax.data.transforms.ObservationTransform``'s resize (uint8, the
              model's resolution) and tokenisation (the training prompt length), padded along W
              to a power of two so a handful of compiled shapes serve any number of worlds;
  model       ``vla_jax.inference.predict.Predict``: compiled programs from uint8 images to raw
              23-D chunks - the prompt's FiLM modulations computed once per prompt, the
              per-encoder normalisation on the device, LoRA merged once at
              load time (exact up to rounding), no hand head, unrolled LLM layers, and the
              checkpoint's ``ActionCodec`` (dataset statistics, PCA) decoding relative to the
              current state ``proprio[:, -1]`` inside the decoder's program;
  decode      drops the padding worlds and returns host float32.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np

from vla_jax.actions.codec import ActionCodec, ActionSpaceConfig
from vla_jax.config.overrides import from_dict
from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT
from vla_jax.data.transforms import ObservationTransform, processor_transform
from vla_jax.inference.policy import ObservationError, PolicySpec
from vla_jax.inference.predict import Predict, inference_params, serving_param_count
from vla_jax.models import vla
from vla_jax.train.checkpoint import Checkpointer

META_KEYS = ("model", "stats", "serving")  # the checkpoint's self-description


@dataclasses.dataclass(frozen=True)
class Serving:
    """What a checkpoint says about serving it, beside its model config and dataset statistics
    (the ``serving`` entry of its ``meta``, written by the experiment that trained it)."""

    name: str  # the arm it was trained as
    size: str  # the size preset
    cameras: tuple[str, ...]  # the model's cameras, in the order of its image axis N
    max_prompt_len: int  # the training prompt length, in tokens
    actions: ActionSpaceConfig
    # The run's data.processor and, for "openvla", the SHA-256 of the tokenizer.model it copied
    # into its run directory (the folder above checkpoints/), which loading checks.
    processor: str = "bytes"
    tokenizer_sha256: str = ""


def checkpoints_directory(checkpoint_dir: str | os.PathLike) -> str:
    """The ``checkpoints/`` folder of a training run: ``checkpoint_dir`` is the run directory or
    that folder itself."""
    directory = os.path.abspath(os.fspath(checkpoint_dir))
    if os.path.isdir(os.path.join(directory, "checkpoints")):
        directory = os.path.join(directory, "checkpoints")
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"checkpoint {checkpoint_dir}: no such directory")
    return directory


def read_meta(checkpoint_dir: str | os.PathLike, step: int | None = None) -> dict:
    """A trainer checkpoint's ``meta`` item (``step`` None: the latest), every key of `META_KEYS` present."""
    checkpoints = Checkpointer(checkpoints_directory(checkpoint_dir))
    if checkpoints.latest_step() is None:
        raise FileNotFoundError(f"checkpoint {checkpoints.directory}: no step folder written by the trainer")
    meta = checkpoints.restore_meta(step)
    missing = [key for key in META_KEYS if key not in meta]
    if missing:
        raise ValueError(f"checkpoint {checkpoints.directory}: meta lacks {missing}; expected {list(META_KEYS)} "
                         "(the trainer writes them)")
    return meta


def _check_params(directory: str, params: dict, model: vla.VLAConfig) -> None:
    """The restored parameters have exactly the model's leaves and shapes; names any difference."""
    expected = {jax.tree_util.keystr(k): v.shape for k, v in
                jax.tree_util.tree_leaves_with_path(jax.eval_shape(lambda: vla.init(jax.random.PRNGKey(0), model)))}
    found = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(params)}
    missing, extra = sorted(set(expected) - set(found)), sorted(set(found) - set(expected))
    reshaped = sorted(k for k in set(expected) & set(found) if expected[k] != found[k])
    if missing or extra or reshaped:
        raise ValueError(f"checkpoint {directory}: its parameters do not match the model code (written by another "
                         f"version?): missing {missing[:3]}, unexpected {extra[:3]}, other shapes {reshaped[:3]}")


def _padded_size(n: int) -> int:
    return 1 << (n - 1).bit_length()


def _pad_worlds(array: np.ndarray, size: int) -> np.ndarray:
    """Repeat the last world to ``size`` worlds (padding rows are computed and dropped)."""
    if array.shape[0] == size:
        return array
    return np.concatenate([array, np.repeat(array[-1:], size - array.shape[0], axis=0)])


class CheckpointPolicy:
    """Serves ``params`` of ``model_config`` with the run's transform and codec.

    cameras: the model's cameras, in the order of its image axis N (the run's data.cameras).
    """

    def __init__(
        self,
        model_config: vla.VLAConfig,
        params: dict,
        codec: ActionCodec,
        transform: ObservationTransform,
        cameras: tuple[str, ...],
        model_size: str,
        prompts: tuple[str, ...] = (PICK_PROMPT, PASS_PROMPT),
    ):
        if codec.dim != model_config.action_dim:
            raise ValueError(f"CheckpointPolicy: codec dimension {codec.dim} != model action_dim {model_config.action_dim}")
        if transform.image_size != model_config.image_size:
            raise ValueError(f"CheckpointPolicy: transform image size {transform.image_size} != model {model_config.image_size}")
        self.params = jax.device_put(inference_params(params, model_config))
        self.transform = transform
        self.cameras = tuple(cameras)
        self._predict = Predict(model_config, codec)
        self.spec = PolicySpec(
            cameras=self.cameras,
            image_size=model_config.image_size,
            proprio_history=model_config.proprio_history,
            action_chunk=model_config.chunk,
            action_dim=23,
            prompts=tuple(prompts),
            model_size=model_size,
            n_params=serving_param_count(self.params),
        )

    @classmethod
    def load(cls, checkpoint_dir: str | os.PathLike, step: int | None = None) -> "CheckpointPolicy":
        """A training run's checkpoint: ``checkpoint_dir`` is the run directory or its
        ``checkpoints/`` folder; ``step`` None takes the latest. The parameters and the
        checkpoint's self-description (model config, dataset statistics, `Serving`) are all it
        reads, so the policy preprocesses and decodes exactly as its training did: the run's
        processor, for "openvla" with the tokenizer.model the run copied into its directory,
        refused unless it hashes to the recorded SHA-256. The frozen base is part of the
        checkpoint, so a run started from converted weights serves without their directory."""
        directory = checkpoints_directory(checkpoint_dir)
        meta = read_meta(directory, step)
        serving = from_dict(Serving, meta["serving"], "checkpoint meta 'serving'")
        model = from_dict(vla.VLAConfig, meta["model"], "checkpoint meta 'model'")
        params = Checkpointer(directory).restore_params(step)
        _check_params(directory, params, model)
        params = jax.device_put(params)  # device arrays, so leaves that serving shares stay one array
        codec = ActionCodec.from_stats(meta["stats"], serving.actions.kind, serving.actions.n_components,
                                       serving.actions.normalization)
        transform = processor_transform(serving.processor, model.image_size, serving.max_prompt_len,
                                        os.path.dirname(directory), serving.tokenizer_sha256)
        return cls(model, params, codec, transform, serving.cameras, serving.size)

    def preprocess(self, observations: dict) -> dict:
        """Validated observations [W] -> the model batch, padded to a power of two worlds."""
        prompts = observations["prompt"]
        for prompt in prompts:
            n_tokens = len(self.transform.tokenizer.encode(prompt))
            if n_tokens > self.transform.max_prompt_len:
                raise ObservationError(
                    f"'prompt' {prompt!r} has {n_tokens} tokens; the model takes at most {self.transform.max_prompt_len}")
        n_worlds = len(prompts)
        images = [[observations["images"][c][w] for c in self.cameras] for w in range(n_worlds)]
        batch = self.transform.model_inputs(images, prompts, observations["proprio"])
        size = _padded_size(n_worlds)
        return {k: _pad_worlds(v, size) for k, v in batch.items()}

    def model(self, inputs: dict) -> jax.Array:
        """Raw actions [W_padded, K, 23], decoded on the device (blocks until the device is done)."""
        return self._predict(self.params, inputs).block_until_ready()

    def decode(self, outputs: jax.Array, observations: dict) -> np.ndarray:
        """Raw actions float32 [W, K, 23] relative to each world's current state (padding dropped)."""
        return np.asarray(outputs, np.float32)[: len(observations["prompt"])]
