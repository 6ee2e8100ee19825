"""The training loader: random frames across trajectories -> fixed-shape numpy batches.

As in the paper's pipeline, frames are sampled at random from all trajectories of a split; each
frame is turned into model inputs by the processor (`ObservationTransform` plus the history,
chunk and label logic here), and samples are stacked into a batch by the collator. Batch keys
and shapes are the contract in docs/ARCHITECTURE.md. B batch, N cameras, R resolution,
L prompt length, H proprio history, K action chunk.

Determinism and resumption: the stream of frames is the concatenation of per-epoch
permutations, epoch e shuffled by `default_rng([seed, e])`, so batch number b is a pure function
of (dataset, config, b) and the loader's whole position is `LoaderState(epoch, index, seed)`.
Worker threads build upcoming batches ahead of time (JPEG decoding and OpenCV resizing release
the GIL); the order of batches does not depend on the number of workers.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from vla_jax.data.dataset import Episode, dataset_cameras, read_episodes
from vla_jax.data.prompts import PROMPT_WORDINGS, worded_prompt
from vla_jax.data.recording import decode_jpeg
from vla_jax.data.stats import collaborators, read_stats
from vla_jax.data.tokenizer import MAX_PROMPT_LEN
from vla_jax.data.transforms import processor_transform
from vla_jax.rig import CAMERAS, NUM_KEYPOINTS, RAW_DIM


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    batch_size: int = 8
    history: int = 2
    chunk: int = 16
    image_size: int = 224
    cameras: tuple[str, ...] = CAMERAS
    seed: int = 0
    max_prompt_len: int = MAX_PROMPT_LEN
    workers: int = 2
    prefetch: int = 4  # batches built ahead of the consumer
    split: str = "train"
    shuffle: bool = True  # False: frames in dataset order (evaluation)
    processor: str = "bytes"  # vla_jax.data.transforms.processor_transform: "bytes" or "openvla"
    tokenizer_dir: str | None = None  # the folder holding tokenizer.model ("openvla")
    tokenizer_sha256: str = ""  # "openvla": the tokenizer.model's recorded hash, checked
    prompt: str = "tacit"  # the recorded prompt, or "explicit": one naming the cube (vla_jax.data.prompts)

    def __post_init__(self):
        for name in ("batch_size", "history", "chunk", "image_size", "max_prompt_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"LoaderConfig.{name}: got {getattr(self, name)}; expected a positive integer")
        if self.split not in ("train", "val"):
            raise ValueError(f"LoaderConfig.split: got {self.split!r}; expected 'train' or 'val'")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"LoaderConfig.cameras: got {self.cameras}; expected distinct names from {CAMERAS}")
        if self.prompt not in PROMPT_WORDINGS:
            raise ValueError(f"LoaderConfig.prompt: got {self.prompt!r}; expected one of {PROMPT_WORDINGS}")


@dataclasses.dataclass(frozen=True)
class LoaderState:
    """The loader's position, part of the training state: next frame = permutation(epoch)[index]."""

    epoch: int = 0
    index: int = 0
    seed: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "LoaderState":
        return cls(**{k: int(data[k]) for k in ("epoch", "index", "seed")})


def history_indices(t: int, history: int) -> np.ndarray:
    """Frames t-H+1 .. t (oldest first), clamped at the episode start (the first frame repeated:
    a valid state with zero motion, so the model needs no padding flag)."""
    return np.maximum(np.arange(t - history + 1, t + 1), 0)


def chunk_indices(t: int, chunk: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames t .. t+K-1, clamped at the episode end (repeating the last action); mask marks the real ones."""
    wanted = np.arange(t, t + chunk)
    return np.minimum(wanted, length - 1), wanted < length


class Loader:
    """Iterate with `for batch in loader`; `loader.state` is the position after the last batch yielded."""

    def __init__(self, dataset_dir, config: LoaderConfig = LoaderConfig(), *, stats: dict | None = None):
        self.dataset_dir, self.config = Path(dataset_dir), config
        self.stats = stats if stats is not None else read_stats(self.dataset_dir)
        available = dataset_cameras(self.dataset_dir)
        missing = [c for c in config.cameras if c not in available]
        if missing:
            raise ValueError(f"{self.dataset_dir}: field 'cameras': dataset has {available}; "
                             f"LoaderConfig.cameras asks also for {missing}")
        self._camera_axis = [available.index(c) for c in config.cameras]
        self.episodes: list[Episode] = read_episodes(self.dataset_dir, config.split)
        if not self.episodes:
            raise ValueError(f"{self.dataset_dir}: split '{config.split}' has no episodes")
        self.transform = processor_transform(config.processor, config.image_size, config.max_prompt_len,
                                             config.tokenizer_dir, config.tokenizer_sha256)
        self._episode_prompts = [worded_prompt(config.prompt, e.prompt, e.task, e.target_cube,
                                               f"{self.dataset_dir}: trajectory {e.trajectory_id}")
                                 for e in self.episodes]
        self._prompts = {p: self.transform.prompt(p) for p in set(self._episode_prompts)}
        names = collaborators(self.stats)
        self._collaborator = [names.index(e.collaborator) if e.collaborator in names else -1 for e in self.episodes]
        lengths = np.array([len(e) for e in self.episodes])
        self._frame_episode = np.repeat(np.arange(len(lengths)), lengths)
        self._frame_step = np.concatenate([np.arange(n) for n in lengths])
        self.state = LoaderState(seed=config.seed)
        self._permutations: dict[int, np.ndarray] = {}
        self._permutations_lock = threading.Lock()  # worker threads share the cache

    @property
    def num_frames(self) -> int:
        return len(self._frame_episode)

    @property
    def steps_per_epoch(self) -> int:
        return -(-self.num_frames // self.config.batch_size)

    def _permutation(self, epoch: int) -> np.ndarray:
        with self._permutations_lock:
            if epoch not in self._permutations:
                if len(self._permutations) > 4:
                    self._permutations.pop(min(self._permutations))
                self._permutations[epoch] = (np.random.default_rng([self.config.seed, epoch]).permutation(self.num_frames)
                                             if self.config.shuffle else np.arange(self.num_frames))
            return self._permutations[epoch]

    def _empty_batch(self, size: int) -> dict[str, np.ndarray]:
        cfg, n, r = self.config, len(self.config.cameras), self.config.image_size
        shapes = {"pixels_siglip": ((n, r, r, 3), np.float32), "pixels_dino": ((n, r, r, 3), np.float32),
                  "tokens": ((cfg.max_prompt_len,), np.int32), "token_mask": ((cfg.max_prompt_len,), np.bool_),
                  "proprio": ((cfg.history, RAW_DIM), np.float32),
                  "state": ((RAW_DIM,), np.float32), "raw_actions": ((cfg.chunk, RAW_DIM), np.float32),
                  "action_mask": ((cfg.chunk,), np.bool_), "keypoints": ((n, NUM_KEYPOINTS, 2), np.float32),
                  "keypoints_visible": ((n,), np.bool_), "target_cube": ((), np.int32), "collaborator": ((), np.int32)}
        return {k: np.empty((size, *shape), dtype) for k, (shape, dtype) in shapes.items()}

    def _fill(self, batch: dict[str, np.ndarray], row: int, episode_index: int, t: int) -> None:
        """Write one frame's model inputs and labels into row `row` of the batch (the processor)."""
        cfg, ep = self.config, self.episodes[episode_index]
        past = history_indices(t, cfg.history)
        future, batch["action_mask"][row] = chunk_indices(t, cfg.chunk, len(ep))
        images = [decode_jpeg(ep.images[c][t]) for c in cfg.cameras]
        self.transform.images(images, out={k: batch[k][row] for k in ("pixels_siglip", "pixels_dino")})
        prompt = self._prompts[self._episode_prompts[episode_index]]
        batch["tokens"][row], batch["token_mask"][row] = prompt["tokens"], prompt["token_mask"]
        batch["proprio"][row] = ep.state[past]
        batch["state"][row] = ep.state[t]
        batch["raw_actions"][row] = ep.action[future]
        batch["keypoints"][row] = ep.keypoints[t, self._camera_axis]
        batch["keypoints_visible"][row] = ep.keypoints_visible[t, self._camera_axis]
        batch["target_cube"][row] = ep.target_cube
        batch["collaborator"][row] = self._collaborator[episode_index]

    def sample(self, episode_index: int, t: int) -> dict[str, np.ndarray]:
        """One frame's model inputs and labels, without a batch axis."""
        batch = self._empty_batch(1)
        self._fill(batch, 0, episode_index, t)
        return {k: v[0] for k, v in batch.items()}

    def batch_at(self, position: int) -> dict[str, np.ndarray]:
        """The batch of the B frames starting at flat stream position `position` (the collator)."""
        batch = self._empty_batch(self.config.batch_size)
        for row, p in enumerate(range(position, position + self.config.batch_size)):
            frame = self._permutation(p // self.num_frames)[p % self.num_frames]
            self._fill(batch, row, int(self._frame_episode[frame]), int(self._frame_step[frame]))
        return batch

    def restore(self, state: LoaderState) -> None:
        if state.seed != self.config.seed:
            raise ValueError(f"LoaderState.seed {state.seed} does not match LoaderConfig.seed {self.config.seed}")
        self.state = state

    def __iter__(self):
        cfg = self.config
        position = self.state.epoch * self.num_frames + self.state.index
        with ThreadPoolExecutor(max(1, cfg.workers), thread_name_prefix="vla-loader") as pool:
            pending = collections.deque()
            try:
                while True:
                    while len(pending) < max(1, cfg.prefetch):
                        start = position + len(pending) * cfg.batch_size
                        pending.append(pool.submit(self.batch_at, start))
                    batch = pending.popleft().result()
                    position += cfg.batch_size
                    self.state = LoaderState(position // self.num_frames, position % self.num_frames, cfg.seed)
                    yield batch
            finally:
                for future in pending:
                    future.cancel()
