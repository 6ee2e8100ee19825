"""A trained VLA checkpoint as a StagedPolicy: the training transforms and the fast inference path.

The three stages do what training did, in order (docs/ARCHITECTURE.md, Policy):
  preprocess  the shared ``vla_jax.data.transforms.ObservationTransform``'s resize (uint8, the
              model's resolution) and tokenisation (the training prompt length), padded along W
              to a power of two so a handful of compiled shapes serve any number of worlds;
  model       ``vla_jax.models.inference.Predict``: compiled programs from uint8 images to raw
              23-D chunks - the prompt's FiLM modulations computed once per prompt, the
              per-encoder normalisation on the device, LoRA merged once at
              load time (exact up to rounding), no hand head, unrolled LLM layers, and the
              checkpoint's ``ActionCodec`` (dataset statistics, PCA) decoding relative to the
              current state ``proprio[:, -1]`` inside the decoder's program;
  decode      drops the padding worlds and returns host float32.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from vla_jax.actions.codec import ActionCodec
from vla_jax.config.overrides import from_dict
from vla_jax.control.planner import PASS_PROMPT, PICK_PROMPT
from vla_jax.data.tokenizer import load_tokenizer
from vla_jax.data.transforms import ObservationTransform
from vla_jax.experiment.config import RunConfig
from vla_jax.models import vla
from vla_jax.models.inference import Predict, inference_params, serving_param_count
from vla_jax.models.trainable import trainable_mask
from vla_jax.serve import protocol
from vla_jax.train.checkpoint import Checkpointer
from vla_jax.train.optimizer import build_optimizer
from vla_jax.train.state import TrainState, create_train_state

META_KEYS = ("config", "model", "stats")


def checkpoints_directory(checkpoint_dir: str | os.PathLike) -> str:
    """The ``checkpoints/`` folder of a training run: ``checkpoint_dir`` is the run directory or
    that folder itself."""
    directory = os.path.abspath(os.fspath(checkpoint_dir))
    if os.path.isdir(os.path.join(directory, "checkpoints")):
        directory = os.path.join(directory, "checkpoints")
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"checkpoint {checkpoint_dir}: no such directory")
    return directory


def _restore_meta(checkpoints: Checkpointer, step: int | None) -> dict:
    """A trainer checkpoint's ``meta`` item (``step`` None: the latest), every key of `META_KEYS` present."""
    if checkpoints.latest_step() is None:
        raise FileNotFoundError(f"checkpoint {checkpoints.directory}: no step folder written by the trainer")
    meta = checkpoints.restore_meta(step)
    missing = [key for key in META_KEYS if key not in meta]
    if missing:
        raise ValueError(f"checkpoint {checkpoints.directory}: meta lacks {missing}; expected {list(META_KEYS)} "
                         "(the trainer writes them)")
    return meta


def _run(meta: dict) -> RunConfig:
    return from_dict(RunConfig, meta["config"], "checkpoint meta 'config'")


def run_config(checkpoint_dir: str | os.PathLike, step: int | None = None) -> RunConfig:
    """The run config a checkpoint was trained with (``step`` None: the latest)."""
    return _run(_restore_meta(Checkpointer(checkpoints_directory(checkpoint_dir)), step))


def _fresh_state(run: RunConfig, model: vla.VLAConfig) -> TrainState:
    """The trainer's step-0 state for this run (only its shapes and dtypes are used, via eval_shape)."""
    params = vla.init(jax.random.PRNGKey(0), model)
    optimizer = build_optimizer(run.train.optimizer, run.train.steps)
    mask = trainable_mask(params, train_base=run.train.train_base)
    return create_train_state(params, mask, optimizer, jax.random.PRNGKey(0), run.train.frozen_dtype)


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
        self.spec = protocol.PolicySpec(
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
        ``checkpoints/`` folder; ``step`` None takes the latest. The run config, model config and
        dataset statistics come from the checkpoint's ``meta`` item, so the policy preprocesses
        and decodes exactly as its training did (byte tokenizer, as the trainer's loader uses)."""
        directory = checkpoints_directory(checkpoint_dir)
        checkpoints = Checkpointer(directory)
        meta = _restore_meta(checkpoints, step)
        run = _run(meta)
        model = from_dict(vla.VLAConfig, meta["model"], "checkpoint meta 'model'")
        try:
            state, _ = checkpoints.restore(jax.eval_shape(lambda: _fresh_state(run, model)), step)
        except ValueError as exc:  # orbax lists every key of a mismatched tree; keep the gist
            raise ValueError(f"checkpoint {directory}: its parameters do not match the model code "
                             f"(written by another version?): {str(exc)[:300]}") from None
        codec = ActionCodec.from_stats(meta["stats"], run.actions.kind, run.actions.n_components, run.actions.normalization)
        transform = ObservationTransform(model.image_size, run.data.max_prompt_len, load_tokenizer(None))
        return cls(model, state.params, codec, transform, run.data.cameras, run.size)

    def preprocess(self, observations: dict) -> dict:
        """Validated observations [W] -> the model batch, padded to a power of two worlds."""
        prompts = observations["prompt"]
        for prompt in prompts:
            n_tokens = len(self.transform.tokenizer.encode(prompt))
            if n_tokens > self.transform.max_prompt_len:
                raise protocol.ProtocolError(
                    protocol.ERROR_BAD_OBSERVATION,
                    f"'prompt' {prompt!r} has {n_tokens} tokens; the model takes at most {self.transform.max_prompt_len}",
                )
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
