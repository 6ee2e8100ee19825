"""A LeRobot v3.x dataset folder -> this project's dataset folder (trajectories/, tfds/, stats.json).

Each LeRobot episode becomes one post-processed trajectory (docs/DATA.md section 2) on LeRobot's
own frame grid (`fps`): state and action assembled into the raw 23-D layout by the mapping
(vla_jax.data.lerobot.mapping), the episode's one instruction as the prompt, and each mapped
camera's frame at `from_timestamp + timestamp` of its video (any codec FFmpeg decodes: LeRobot's
AV1 or H.264), stored as JPEG like a recording's frames. Then `vla_jax.data.build` makes the TFDS
episodes and statistics, so the output trains like a simulated dataset. Episodes exported by
`vla_jax.data.lerobot.export` keep their trajectory id, task, collaborator and target cube
(`vla_jax/*` episode columns); others get `episode_<index>`, task "lerobot", collaborator
"unknown", target cube -1 and no hand labels unless mapped. Everything is written into a
temporary folder beside `--out` and moved there at the end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from vla_jax.data import mp4
from vla_jax.data.build import build_dataset
from vla_jax.data.lerobot import layout as L
from vla_jax.data.lerobot.mapping import Mapping, read_mapping
from vla_jax.data.recording import encode_jpeg
from vla_jax.data.trajectory import Trajectory, write_trajectory
from vla_jax.rig import NUM_KEYPOINTS, QUATERNION

DEFAULT_METADATA = {"task": "lerobot", "collaborator": "unknown", "target_cube": -1}
QUATERNION_NORM_TOLERANCE = 1e-3


def _episode_rows(data: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
    """episode_index -> the data rows of that episode in frame order."""
    order = np.lexsort((data["frame_index"], data["episode_index"]))
    episodes, starts = np.unique(data["episode_index"][order], return_index=True)
    return {int(e): rows for e, rows in zip(episodes, np.split(order, starts[1:]))}


def _video_frames(root: Path, info: dict, key: str, episodes: dict[int, dict], rows: dict[int, np.ndarray],
                  timestamps: np.ndarray) -> dict[int, list[bytes]]:
    """episode_index -> JPEG frames of video feature `key`, one per data row: the frame shown at
    the episode's from_timestamp + the row's timestamp, within half a frame period."""
    tolerance = 0.5 / float(info["fps"])
    files: dict[tuple[int, int], list[int]] = {}
    for e, meta in episodes.items():
        files.setdefault((int(meta[f"videos/{key}/chunk_index"]), int(meta[f"videos/{key}/file_index"])), []).append(e)
    frames = {e: [b""] * len(rows[e]) for e in episodes}
    for (chunk, file), members in sorted(files.items()):
        path = root / (info.get("video_path") or L.VIDEO_PATH).format(video_key=key, chunk_index=chunk, file_index=file)
        wanted = sorted((float(episodes[e][f"videos/{key}/from_timestamp"]) + float(timestamps[r]), e, i)
                        for e in members for i, r in enumerate(rows[e]))
        next_wanted = 0
        for time, image in mp4.read_frames(path):
            if wanted[next_wanted][0] < time - tolerance:
                _no_frame(path, key, wanted[next_wanted], tolerance)
            while next_wanted < len(wanted) and abs(wanted[next_wanted][0] - time) <= tolerance:
                _, e, i = wanted[next_wanted]
                frames[e][i] = encode_jpeg(image)
                next_wanted += 1
            if next_wanted == len(wanted):
                break
        else:
            _no_frame(path, key, wanted[next_wanted], tolerance)
    return frames


def _no_frame(path: Path, key: str, wanted: tuple[float, int, int], tolerance: float):
    target, episode, index = wanted
    raise ValueError(f"{path}: field '{key}': no frame at {target:.4f} s (episode {episode}, frame {index}); expected "
                     f"a video frame within {tolerance:.4f} s of each frame's from_timestamp + timestamp")


def _prompt(mapping: Mapping, data: dict, rows: np.ndarray, tasks: dict[int, str], where: str) -> str:
    if mapping.prompt == L.TASK:
        unknown = sorted({int(i) for i in data["task_index"][rows]} - set(tasks))
        if unknown:
            raise ValueError(f"{where}: field 'task_index': got {unknown[0]}; expected an index of meta/tasks.parquet")
        prompts = sorted({tasks[int(i)] for i in data["task_index"][rows]})
    else:
        prompts = sorted({str(p) for p in data[mapping.prompt][rows]})
    if len(prompts) != 1:
        raise ValueError(f"{where}: field '{mapping.prompt}': got {prompts[:3]}; expected one instruction per "
                         f"episode (a trajectory here has one prompt)")
    return prompts[0]


def _checked(values: np.ndarray, field: str, where: str) -> np.ndarray:
    """Raw 23-D vectors [T, 23], finite, with unit quaternions."""
    if not np.isfinite(values).all():
        raise ValueError(f"{where}: field '{field}': NaN or inf; expected finite values")
    norm = np.linalg.norm(values[:, QUATERNION], axis=1)
    if np.abs(norm - 1).max() > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"{where}: field '{field}.quat': norm {norm.min():.4f}..{norm.max():.4f}; expected unit "
                         f"quaternions (w, x, y, z) at the mapped indices")
    return values


def _episode_numbers(root: Path, mapping: Mapping, meta: dict, data: dict, rows: np.ndarray,
                     tasks: dict[int, str]) -> dict:
    """The Trajectory fields of one episode other than its images, checked."""
    e = int(meta["episode_index"])
    where = f"{root} episode {e}"
    found = {key: meta.get(L.META_PREFIX + key, default) for key, default in DEFAULT_METADATA.items()}
    trajectory_id = meta.get(L.META_PREFIX + "trajectory_id") or f"episode_{e:06d}"
    if "/" in trajectory_id or trajectory_id.startswith("."):
        raise ValueError(f"{where}: field '{L.META_PREFIX}trajectory_id': got {trajectory_id!r}; expected a file name "
                         f"without '/' or a leading '.'")
    n, n_cams = len(rows), len(mapping.cameras)
    if mapping.keypoints:
        keypoints = np.asarray(data[mapping.keypoints][rows], np.float32).reshape(n, n_cams, NUM_KEYPOINTS, 2)
        visible = np.asarray(data[mapping.keypoints_visible][rows], bool)
    else:
        keypoints, visible = np.zeros((n, n_cams, NUM_KEYPOINTS, 2), np.float32), np.zeros((n, n_cams), bool)
    return {"trajectory_id": trajectory_id, "task": found["task"], "collaborator": found["collaborator"],
            "target_cube": int(found["target_cube"]), "prompt": _prompt(mapping, data, rows, tasks, where),
            "timestamps": data["timestamp"][rows].astype(np.float64),
            "state": _checked(mapping.state.select(data[mapping.state.column][rows]), "state", where),
            "action": _checked(mapping.action.select(data[mapping.action.column][rows]), "action", where),
            "keypoints": keypoints, "keypoints_visible": visible}


def read_lerobot(lerobot_dir, mapping_path=None) -> list[Trajectory]:
    """Every episode of the LeRobot folder as a trajectory (images JPEG-encoded)."""
    root = Path(lerobot_dir)
    info = L.read_info(root)
    mapping = read_mapping(mapping_path, info)
    tasks = L.read_tasks(root) if mapping.prompt == L.TASK else {}
    table = L.read_parquet_folder(root, L.DATA_DIR, mapping.columns())
    data = {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}
    data = {name: (np.stack(v) if v.dtype == object and name != mapping.prompt else v) for name, v in data.items()}
    rows = _episode_rows(data)
    meta_table = L.read_parquet_folder(root, L.EPISODES_DIR)
    for _, key in mapping.cameras:
        for column in (f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"):
            if column not in meta_table.column_names:
                raise ValueError(f"{root / L.EPISODES_DIR}: field '{column}': missing; expected LeRobot's video "
                                 f"index of every mapped camera")
    episodes = {int(row["episode_index"]): row for row in meta_table.to_pylist() if int(row["episode_index"]) in rows}
    missing = sorted(set(rows) - set(episodes))
    if missing:
        raise ValueError(f"{root / L.EPISODES_DIR}: field 'episode_index': no row for episode {missing[0]}; expected "
                         f"one row per episode of data/")
    numbers = {e: _episode_numbers(root, mapping, episodes[e], data, r, tasks) for e, r in rows.items()}
    ids = [n["trajectory_id"] for n in numbers.values()]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{root / L.EPISODES_DIR}: field '{L.META_PREFIX}trajectory_id': repeated ids; expected one per episode")
    frames = {camera: _video_frames(root, info, key, episodes, rows, data["timestamp"])
              for camera, key in tqdm(mapping.cameras, desc="decoding videos", unit="camera")}
    trajectories = [Trajectory(**numbers[e], hz=float(info["fps"]), cameras=tuple(c for c, _ in mapping.cameras),
                               images={camera: frames[camera][e] for camera, _ in mapping.cameras},
                               source=f"{root.name}/episode_{e:06d}", extra={"lerobot_episode_index": e})
                    for e in rows]
    return trajectories


def import_lerobot(lerobot_dir, out_dir, mapping_path=None, *, val_fraction: float = 0.1, seed: int = 0,
                   chunk: int = 16) -> dict:
    """Write this project's dataset folder `out_dir` (which must not exist yet); returns its statistics."""
    out_dir = Path(out_dir)
    L.check_new_folder(out_dir)  # before decoding every video; staged_folder checks again before writing
    trajectories = read_lerobot(lerobot_dir, mapping_path)
    with L.staged_folder(out_dir, "import") as tmp:
        (tmp / "trajectories").mkdir()
        for trajectory in trajectories:
            write_trajectory(trajectory, tmp / "trajectories" / f"{trajectory.trajectory_id}.h5")
        stats = build_dataset(tmp, tmp, val_fraction=val_fraction, seed=seed, chunk=chunk)
    return stats
