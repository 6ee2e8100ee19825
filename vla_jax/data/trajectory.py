"""Post-processed trajectories: one HDF5 file per trajectory on the fixed-rate grid (docs/DATA.md).

This is the hand-off from post-processing to the dataset builder: every stream sampled at the
same ticks, the prompt, and the auxiliary labels. T ticks, N cameras (in vla_jax.rig.CAMERAS order).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np

TRAJECTORY_FORMAT = "vla_jax.trajectory"
TRAJECTORY_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Trajectory:
    trajectory_id: str
    task: str
    prompt: str
    target_cube: int
    collaborator: str
    hz: float
    cameras: tuple[str, ...]
    timestamps: np.ndarray  # float64 [T], seconds of the source recording
    state: np.ndarray  # float32 [T, 23] raw state at each tick
    action: np.ndarray  # float32 [T, 23] raw action command at each tick
    images: dict[str, list[bytes]]  # camera -> T JPEG images (RGB content)
    keypoints: np.ndarray  # float32 [T, N, 21, 2] normalised image coordinates
    keypoints_visible: np.ndarray  # bool [T, N]
    source: str = ""
    extra: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.timestamps)


def write_trajectory(trajectory: Trajectory, path) -> None:
    with h5py.File(path, "w") as f:
        f.attrs.update(format=TRAJECTORY_FORMAT, version=TRAJECTORY_VERSION,
                       trajectory_id=trajectory.trajectory_id, task=trajectory.task,
                       prompt=trajectory.prompt, target_cube=trajectory.target_cube,
                       collaborator=trajectory.collaborator, hz=trajectory.hz,
                       cameras=json.dumps(list(trajectory.cameras)), source=trajectory.source,
                       extra_json=json.dumps(trajectory.extra))
        f["timestamps"] = trajectory.timestamps.astype(np.float64)
        f["state"] = trajectory.state.astype(np.float32)
        f["action"] = trajectory.action.astype(np.float32)
        f["keypoints"] = trajectory.keypoints.astype(np.float32)
        f["keypoints_visible"] = trajectory.keypoints_visible.astype(bool)
        for camera in trajectory.cameras:
            frames = trajectory.images[camera]
            f[f"images/{camera}/jpeg"] = np.frombuffer(b"".join(frames), np.uint8)
            f[f"images/{camera}/jpeg_end"] = np.cumsum([len(b) for b in frames]).astype(np.int64)


def read_trajectory(path) -> Trajectory:
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: field '<file>': not a readable HDF5 trajectory file: {e}") from e
    with f:
        if f.attrs.get("format") != TRAJECTORY_FORMAT or int(f.attrs.get("version", -1)) != TRAJECTORY_VERSION:
            raise ValueError(f"{path}: field 'format': expected a {TRAJECTORY_FORMAT} file, version "
                             f"{TRAJECTORY_VERSION}, as written by vla_jax.data.postprocess")
        cameras = tuple(json.loads(f.attrs["cameras"]))
        images = {}
        for camera in cameras:
            pool = f[f"images/{camera}/jpeg"][()]
            ends = f[f"images/{camera}/jpeg_end"][()]
            starts = np.concatenate([[0], ends[:-1]])
            images[camera] = [pool[s:e].tobytes() for s, e in zip(starts, ends)]
        a = f.attrs
        return Trajectory(trajectory_id=str(a["trajectory_id"]), task=str(a["task"]),
                          prompt=str(a["prompt"]), target_cube=int(a["target_cube"]),
                          collaborator=str(a["collaborator"]), hz=float(a["hz"]), cameras=cameras,
                          timestamps=f["timestamps"][()], state=f["state"][()],
                          action=f["action"][()], images=images, keypoints=f["keypoints"][()],
                          keypoints_visible=f["keypoints_visible"][()], source=str(a["source"]),
                          extra=json.loads(a["extra_json"]))
