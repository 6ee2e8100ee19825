"""A built dataset (docs/DATA.md section 3) -> a LeRobot v3.0 dataset folder.

Every episode of both splits (train first, then val; `info.json` `splits` says which), one
parquet file of frames, one H.264 video per camera with the episodes one after another, LeRobot's
statistics (`stats.json` and per episode), and this project's episode metadata (trajectory id,
task, collaborator, target cube, split) as `vla_jax/*` columns of meta/episodes. State and action
are the raw 23-D vectors; the hand keypoint labels travel as `observation.hand_keypoints`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from vla_jax.data import mp4
from vla_jax.data.dataset import SPLITS, Episode, dataset_cameras, read_episodes
from vla_jax.data.lerobot import layout as L
from vla_jax.data.recording import decode_jpeg

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's stats keys
STATS_PIXELS_PER_SIDE = 32  # image statistics from frames subsampled to about this size


def feature_stats(values: np.ndarray) -> dict:
    """LeRobot's statistics of a feature over its frames: values [F, D] -> each of min, max, mean,
    std, the quantiles [D]; count [1] (= F)."""
    values = np.asarray(values, np.float64)
    stats = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0)}
    stats |= {key: np.quantile(values, q, axis=0) for key, q in QUANTILES.items()}
    return {key: value.tolist() for key, value in stats.items()} | {"count": [len(values)]}


def image_stats(pixels: np.ndarray) -> dict:
    """Per-channel statistics of uint8 pixels [P, 3] scaled to [0, 1], each shaped [3, 1, 1] as
    LeRobot stores them for images (count stays [1])."""
    stats = feature_stats(pixels / 255.0)
    return {key: (value if key == "count" else [[[v]] for v in value]) for key, value in stats.items()}


def _data_column(key: str, values: np.ndarray) -> pa.Array:
    """[F, D] -> a scalar column for LeRobot's index features, else fixed-size lists (the type
    `datasets.Sequence(length=D)`, as LeRobot reads vector features, gives)."""
    if key in L.INDEX_COLUMNS:
        return pa.array(values[:, 0].astype(L.INDEX_COLUMNS[key]))
    flat = pa.array(np.ascontiguousarray(values).reshape(-1), pa.bool_() if values.dtype == bool else pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _frame_rate(dataset_dir: Path, episodes: list[Episode]) -> int:
    steps = np.concatenate([np.diff(e.timestamps) for e in episodes])
    fps = 1.0 / float(np.median(steps)) if len(steps) else 0.0
    if not (fps > 0 and abs(fps - round(fps)) < 1e-3 * fps):
        raise ValueError(f"{dataset_dir}: field 'timestamp': ticks {1 / fps if fps else 'unknown'} s apart; expected "
                         f"an integer rate in Hz (LeRobot's fps), as `postprocess --hz` gives")
    return int(round(fps))


def _write_videos(dataset_dir: Path, root: Path, episodes: list[Episode], cameras: tuple[str, ...],
                  fps: int) -> tuple[dict, list, dict]:
    """One mp4 per camera; returns the video features, per-episode columns and per-episode pixel stats."""
    features, columns, pixel_stats = {}, [{} for _ in episodes], [{} for _ in episodes]
    for camera in cameras:
        key = L.IMAGE_PREFIX + camera
        height, width = decode_jpeg(episodes[0].images[camera][0]).shape[:2]
        stride = max(1, max(height, width) // STATS_PIXELS_PER_SIDE)
        path = root / L.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        with mp4.Mp4Writer(path, fps, width, height) as video:
            for e, episode in enumerate(tqdm(episodes, desc=f"encoding {key}", unit="episode")):
                start = video.frames
                pixels = []
                for t, jpeg in enumerate(episode.images[camera]):
                    frame = decode_jpeg(jpeg)
                    if frame.shape[:2] != (height, width):
                        raise ValueError(f"{dataset_dir}: field 'observation/image_{camera}': {episode.trajectory_id} "
                                         f"frame {t} is {frame.shape[1]}x{frame.shape[0]}; expected {width}x{height} "
                                         f"like the first episode's (a LeRobot video has one frame size)")
                    video.write(frame)
                    pixels.append(frame[::stride, ::stride].reshape(-1, 3))
                columns[e] |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                               f"videos/{key}/from_timestamp": start / fps, f"videos/{key}/to_timestamp": video.frames / fps}
                pixel_stats[e][key] = np.concatenate(pixels)
        features[key] = {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
                         "info": {"video.height": height, "video.width": width, "video.codec": "h264",
                                  "video.pix_fmt": mp4.PIXEL_FORMAT, "video.is_depth_map": False,
                                  "video.fps": fps, "video.channels": 3, "has_audio": False}}
    return features, columns, pixel_stats


def _frame_values(episode: Episode, index: int, task_index: int, start: int, fps: int) -> dict[str, np.ndarray]:
    """Every numeric feature of one episode's frames, [T, D] each."""
    n = len(episode)
    return {L.STATE_KEY: episode.state, L.ACTION_KEY: episode.action,
            L.KEYPOINTS_KEY: episode.keypoints.reshape(n, -1), L.KEYPOINTS_VISIBLE_KEY: episode.keypoints_visible,
            "timestamp": (np.arange(n) / fps)[:, None].astype(np.float32),  # frame k of the episode's video
            "frame_index": np.arange(n)[:, None], "episode_index": np.full((n, 1), index),
            "index": start + np.arange(n)[:, None], "task_index": np.full((n, 1), task_index)}


def _episode_row(episode: Episode, index: int, split: str, start: int, values: dict, pixels: dict) -> dict:
    """The episode's row of meta/episodes, less its video columns."""
    stats = {key: feature_stats(v) for key, v in values.items()} | {key: image_stats(p) for key, p in pixels.items()}
    meta = {"trajectory_id": episode.trajectory_id, "task": episode.task, "collaborator": episode.collaborator,
            "target_cube": episode.target_cube, "split": split}
    return {"episode_index": index, "tasks": [episode.prompt], "length": len(episode),
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": start, "dataset_to_index": start + len(episode),
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            **{f"stats/{key}/{name}": value for key, s in stats.items() for name, value in s.items()},
            **{L.META_PREFIX + key: value for key, value in meta.items()}}


def _numeric_features(cameras: tuple[str, ...]) -> dict:
    vector = {L.STATE_KEY: ("float32", list(L.RAW_NAMES)), L.ACTION_KEY: ("float32", list(L.RAW_NAMES)),
              L.KEYPOINTS_KEY: ("float32", L.keypoint_names(cameras)), L.KEYPOINTS_VISIBLE_KEY: ("bool", list(cameras))}
    features = {key: {"dtype": dtype, "shape": [len(names)], "names": names} for key, (dtype, names) in vector.items()}
    return features | {key: {"dtype": dtype, "shape": [1], "names": None} for key, dtype in L.INDEX_COLUMNS.items()}


def export_lerobot(dataset_dir, out_dir) -> dict:
    """Write the LeRobot folder `out_dir` (which must not exist yet); returns its info.json."""
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    L.check_new_folder(out_dir)  # before reading the dataset; staged_folder checks again before writing
    cameras = dataset_cameras(dataset_dir)
    by_split = {split: read_episodes(dataset_dir, split) for split in SPLITS}
    episodes = [e for split in SPLITS for e in by_split[split]]
    if not episodes:
        raise ValueError(f"{dataset_dir}: field 'episodes': none; expected a dataset built by `python -m vla_jax.data.build`")
    fps = _frame_rate(dataset_dir, episodes)
    tasks = sorted({e.prompt for e in episodes})

    with L.staged_folder(out_dir, "export") as tmp:
        video_features, video_columns, pixels = _write_videos(dataset_dir, tmp, episodes, cameras, fps)
        features = _numeric_features(cameras) | video_features
        frames, rows, start = [], [], 0
        splits = [split for split in SPLITS for _ in by_split[split]]
        for i, (episode, split) in enumerate(zip(episodes, splits)):
            values = _frame_values(episode, i, tasks.index(episode.prompt), start, fps)
            rows.append(_episode_row(episode, i, split, start, values, pixels[i]) | video_columns[i])
            frames.append(values)
            start += len(episode)
        data = {key: np.concatenate([f[key] for f in frames]) for key in frames[0]}
        _write_parquet(tmp / L.DATA_PATH.format(chunk_index=0, file_index=0),
                       pa.table({key: _data_column(key, v) for key, v in data.items()}))
        _write_parquet(tmp / L.EPISODES_PATH.format(chunk_index=0, file_index=0), pa.Table.from_pylist(rows))
        L.write_tasks(tmp, tasks)
        stats = {key: feature_stats(v) for key, v in data.items()}
        stats |= {key: image_stats(np.concatenate([p[key] for p in pixels])) for key in video_features}
        _write_json(tmp / L.STATS_PATH, stats)
        n_train = len(by_split["train"])
        info = {"codebase_version": L.CODEBASE_VERSION, "robot_type": L.ROBOT_TYPE,
                "total_episodes": len(episodes), "total_frames": start, "total_tasks": len(tasks),
                "chunks_size": L.CHUNKS_SIZE, "data_files_size_in_mb": L.DATA_FILES_SIZE_MB,
                "video_files_size_in_mb": L.VIDEO_FILES_SIZE_MB, "fps": fps,
                "splits": {"train": f"0:{n_train}"} | ({"val": f"{n_train}:{len(episodes)}"} if by_split["val"] else {}),
                "data_path": L.DATA_PATH, "video_path": L.VIDEO_PATH, "features": features}
        _write_json(tmp / L.INFO_PATH, info)
    return info


def _write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _write_json(path: Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=4))
