"""The TFDS dataset: RLDS-style episodes of steps over post-processed trajectories.

Written in the `array_record` format with images yielded as already-encoded JPEG bytes, so that
building and reading need no TensorFlow (../shared/ENVIRONMENT.md). Reading goes through
`tfds.builder_from_directory(...).as_data_source()`, random access with no network; images are
read undecoded (`SkipDecoding`) and decoded by the loader's worker threads with OpenCV. TFDS
4.9.10 has no `as_dataset()` (tf.data) for `array_record`, which is how OpenVLA's and Octo's
loaders read RLDS; where TensorFlow is installed, `file_format="tfrecord"` writes a build they
read (and that `read_episodes` cannot: `as_data_source` needs `array_record`).

Layout of a dataset folder (docs/DATA.md):
    DIR/stats.json                       statistics and the train/val split
    DIR/tfds/vla_episodes/1.0.0/...      the TFDS dataset, splits "train" and "val"
"""

from __future__ import annotations

import dataclasses
import importlib.util
import tempfile
from pathlib import Path

import numpy as np
import tensorflow_datasets as tfds

from vla_jax.data.recording import decode_jpeg
from vla_jax.data.stats import STATS_FILE
from vla_jax.data.trajectory import Trajectory, read_trajectory
from vla_jax.rig import NUM_KEYPOINTS

DATASET_NAME = "vla_episodes"
SPLITS = ("train", "val")
FILE_FORMATS = ("array_record", "tfrecord")


def episode_rewards(timestamps: np.ndarray, extra: dict) -> np.ndarray:
    """RLDS reward per step, float32 [T]: 1 at the first tick at or after `extra["success_time"]`
    (seconds on the recording's clock, as `timestamps`) when `extra["success"]` is true, else 0.

    The simulator writes both into every recording's extra_json (vla_jax.sim.generate); a real
    rig's recording gets a reward only if its extra_json says the same, and 0 everywhere otherwise.
    """
    reward = np.zeros(len(timestamps), np.float32)
    if extra.get("success") and extra.get("success_time") is not None and len(timestamps):
        reward[min(int(np.searchsorted(timestamps, float(extra["success_time"]))), len(timestamps) - 1)] = 1.0
    return reward


def split_trajectories(ids: list[str], val_fraction: float, seed: int) -> dict[str, list[str]]:
    """Deterministic split by trajectory: a seeded permutation of the sorted ids.

    At least one validation trajectory whenever val_fraction > 0 and there are two or more.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: got {val_fraction}; expected a number in [0, 1)")
    ids = sorted(ids)
    order = np.random.default_rng(seed).permutation(len(ids))
    n_val = int(round(val_fraction * len(ids)))
    if val_fraction > 0 and len(ids) >= 2:
        n_val = min(max(n_val, 1), len(ids) - 1)
    val = sorted(ids[i] for i in order[:n_val])
    return {"train": sorted(set(ids) - set(val)), "val": val}


class VlaEpisodes(tfds.core.GeneratorBasedBuilder):
    """One episode per trajectory; one step per tick."""

    VERSION = tfds.core.Version("1.1.0")
    RELEASE_NOTES = {"1.0.0": "Raw 23-D state/action, 4 cameras (JPEG), hand keypoint labels.",
                     "1.1.0": "RLDS reward and discount; source is the recording's file name."}

    def __init__(self, *, trajectories: dict[str, list[Path]] | None = None,
                 cameras: tuple[str, ...] = (), **kwargs):
        self._trajectories, self._cameras = trajectories or {}, tuple(cameras)
        super().__init__(**kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        n = len(self._cameras)
        step = {
            "observation": {
                **{f"image_{c}": tfds.features.Image(shape=(None, None, 3), encoding_format="jpeg")
                   for c in self._cameras},
                "state": tfds.features.Tensor(shape=(23,), dtype=np.float32),
            },
            "action": tfds.features.Tensor(shape=(23,), dtype=np.float32),
            "keypoints": tfds.features.Tensor(shape=(n, NUM_KEYPOINTS, 2), dtype=np.float32),
            "keypoints_visible": tfds.features.Tensor(shape=(n,), dtype=np.bool_),
            "timestamp": tfds.features.Scalar(dtype=np.float64),
            "reward": tfds.features.Scalar(dtype=np.float32),
            "discount": tfds.features.Scalar(dtype=np.float32),
            "language_instruction": tfds.features.Text(),
            "is_first": tfds.features.Scalar(dtype=np.bool_),
            "is_last": tfds.features.Scalar(dtype=np.bool_),
            "is_terminal": tfds.features.Scalar(dtype=np.bool_),
        }
        metadata = {key: tfds.features.Text() for key in ("trajectory_id", "task", "prompt", "collaborator", "source")}
        metadata["target_cube"] = tfds.features.Scalar(dtype=np.int32)
        return tfds.core.DatasetInfo(
            builder=self,
            description="Post-processed collaborative manipulation trajectories (vla_jax docs/DATA.md).",
            features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step),
                                                 "episode_metadata": metadata}),
            metadata=tfds.core.MetadataDict(cameras=list(self._cameras)))

    def _split_generators(self, dl_manager):
        return {split: self._generate_examples(paths) for split, paths in self._trajectories.items() if paths}

    def _generate_examples(self, paths):
        for path in paths:
            trajectory = read_trajectory(path)
            check_images(path, trajectory)
            yield path.stem, episode_example(trajectory, self._cameras)


def check_images(path: Path, traj: Trajectory) -> None:
    """Decode every image once at build time: a bad JPEG fails the build naming the file, camera
    and frame, instead of surfacing at whatever training step draws it."""
    for camera in traj.cameras:
        for t, data in enumerate(traj.images[camera]):
            try:
                decode_jpeg(data)
            except ValueError as e:
                raise ValueError(f"{path}: field 'images/{camera}/jpeg': frame {t}: {e}; expected JPEG images "
                                 f"as written by vla_jax.data.postprocess") from None


def episode_example(traj: Trajectory, cameras: tuple[str, ...]) -> dict:
    if tuple(traj.cameras) != cameras:
        raise ValueError(f"{traj.source}: field 'cameras': got {traj.cameras}; expected {cameras} like the other trajectories")
    last, reward = len(traj) - 1, episode_rewards(traj.timestamps, traj.extra)
    steps = [{
        "observation": {**{f"image_{c}": traj.images[c][t] for c in cameras}, "state": traj.state[t]},
        "action": traj.action[t],
        "keypoints": traj.keypoints[t],
        "keypoints_visible": traj.keypoints_visible[t],
        "timestamp": traj.timestamps[t],
        "reward": reward[t],
        "discount": np.float32(1.0),  # no discounting inside a demonstration (RLDS convention)
        "language_instruction": traj.prompt,
        "is_first": t == 0, "is_last": t == last, "is_terminal": t == last,
    } for t in range(len(traj))]
    return {"steps": steps, "episode_metadata": {
        "trajectory_id": traj.trajectory_id, "task": traj.task, "prompt": traj.prompt,
        "collaborator": traj.collaborator, "source": traj.source, "target_cube": traj.target_cube}}


def build_tfds(trajectory_paths: dict[str, list[Path]], cameras: tuple[str, ...], data_dir: Path,
               file_format: str = "array_record") -> Path:
    """Write the TFDS dataset under data_dir in one of FILE_FORMATS; returns the version folder."""
    check_file_format(file_format)
    builder = VlaEpisodes(trajectories=trajectory_paths, cameras=cameras, data_dir=str(data_dir),
                          file_format=file_format)
    with tempfile.TemporaryDirectory() as downloads:  # tfds insists on one; nothing is downloaded
        builder.download_and_prepare(download_dir=downloads,
                                     download_config=tfds.download.DownloadConfig(try_download_gcs=False))
    return Path(builder.data_dir)


def check_file_format(file_format: str) -> None:
    if file_format not in FILE_FORMATS:
        raise ValueError(f"field '--file-format': got {file_format!r}; expected one of {FILE_FORMATS}")
    if file_format == "tfrecord" and importlib.util.find_spec("tensorflow") is None:
        raise ValueError("field '--file-format': tfrecord needs TensorFlow, which is not installed; expected "
                         "array_record (read without TensorFlow) or an environment with tensorflow")


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode in memory: numbers decoded, images still JPEG bytes. T steps, N cameras."""

    trajectory_id: str
    task: str
    prompt: str
    collaborator: str
    target_cube: int
    timestamps: np.ndarray  # float64 [T], seconds of the source recording
    state: np.ndarray  # float32 [T, 23]
    action: np.ndarray  # float32 [T, 23]
    keypoints: np.ndarray  # float32 [T, N, 21, 2]
    keypoints_visible: np.ndarray  # bool [T, N]
    images: dict[str, list[bytes]]  # camera -> T JPEG images

    def __len__(self) -> int:
        return len(self.state)


def tfds_folder(dataset_dir) -> Path:
    """The TFDS version folder of a finished dataset (one whose completion marker stats.json exists)."""
    if not (Path(dataset_dir) / STATS_FILE).is_file():
        raise FileNotFoundError(f"{dataset_dir}: field '{STATS_FILE}': missing, so this is not a finished dataset (an "
                                f"interrupted build?); expected the output of `python -m vla_jax.data.build`, "
                                f"which writes {STATS_FILE} last")
    folders = sorted((Path(dataset_dir) / "tfds" / DATASET_NAME).glob("*.*.*"))
    if not folders:
        raise FileNotFoundError(f"{dataset_dir}: field 'tfds/{DATASET_NAME}': no TFDS dataset; expected the "
                                f"output of `python -m vla_jax.data.build`")
    return folders[-1]


def read_episodes(dataset_dir, split: str) -> list[Episode]:
    """All episodes of one split, ordered by trajectory id (TFDS stores them shuffled)."""
    builder = tfds.builder_from_directory(str(tfds_folder(dataset_dir)))
    if split not in builder.info.splits:
        return []
    if builder.info.file_format != tfds.core.FileFormat.ARRAY_RECORD:
        raise ValueError(f"{tfds_folder(dataset_dir)}: field 'file_format': got {builder.info.file_format.value}; "
                         f"expected array_record (a tfrecord build is for tf.data readers; rebuild without "
                         f"--file-format tfrecord to train here)")
    cameras = list(builder.info.metadata["cameras"])
    skip = {"steps": {"observation": {f"image_{c}": tfds.decode.SkipDecoding() for c in cameras}}}
    source = builder.as_data_source(split=split, decoders=skip)
    episodes = []
    for i in range(len(source)):
        record = source[i]
        meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in record["episode_metadata"].items()}
        steps = [record["steps"][t] for t in range(len(record["steps"]))]
        episodes.append(Episode(
            trajectory_id=meta["trajectory_id"], task=meta["task"], prompt=meta["prompt"],
            collaborator=meta["collaborator"], target_cube=int(meta["target_cube"]),
            timestamps=np.array([s["timestamp"] for s in steps], np.float64),
            state=np.stack([s["observation"]["state"] for s in steps]),
            action=np.stack([s["action"] for s in steps]),
            keypoints=np.stack([s["keypoints"] for s in steps]),
            keypoints_visible=np.stack([s["keypoints_visible"] for s in steps]),
            images={c: [s["observation"][f"image_{c}"] for s in steps] for c in cameras}))
    return sorted(episodes, key=lambda e: e.trajectory_id)


def dataset_cameras(dataset_dir) -> tuple[str, ...]:
    return tuple(tfds.builder_from_directory(str(tfds_folder(dataset_dir))).info.metadata["cameras"])
