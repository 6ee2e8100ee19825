"""Auxiliary labels: the collaborator's 2-D hand keypoints in each camera.

Where a recording has the 3-D keypoints (the simulator always, a rig with hand tracking) they
are projected with the camera's pinhole model. Otherwise an optional MediaPipe hand-landmark
model labels the images; MediaPipe is not a dependency of this project (see
../shared/ENVIRONMENT.md: it cannot share a venv with our JAX in the versions that bundle hand
models), so the labeller imports it only when a user points it at a `hand_landmarker.task` file.

Image coordinates follow the continuous convention: pixel column i covers u in [i, i + 1), so
the image spans u in [0, W] and a centred principal point is cx = W / 2. Normalised coordinates
are (u / W, v / H): [0, 1] covers the image, x right, y down.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vla_jax.data.recording import CameraSpec
from vla_jax.rig import NUM_KEYPOINTS


def project_points(points_world: np.ndarray, world_from_camera: np.ndarray,
                   camera: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
    """World points [P, 3] -> (normalised image coordinates [P, 2], depth z [P]) in one camera."""
    camera_from_world = np.linalg.inv(world_from_camera)
    p = points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    z = p[:, 2]
    safe_z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = camera.fx * p[:, 0] / safe_z + camera.cx
    v = camera.fy * p[:, 1] / safe_z + camera.cy
    return np.stack([u / camera.width, v / camera.height], axis=-1), z


def hand_keypoints_2d(points_world: np.ndarray, known: bool, world_from_camera: np.ndarray,
                      camera: CameraSpec) -> tuple[np.ndarray, bool]:
    """The 21 keypoints [21, 3] in one camera -> ([21, 2] in [0, 1], visible).

    Visible means the hand is labelled at this tick, every keypoint is in front of the camera and
    inside the image. Coordinates of an invisible hand are zeros, so that a batch never carries
    NaN and the masked loss ignores them.
    """
    if not known:
        return np.zeros((NUM_KEYPOINTS, 2), np.float32), False
    uv, z = project_points(points_world, world_from_camera, camera)
    visible = bool(np.all(z > 0) and np.all((uv >= 0.0) & (uv <= 1.0)))
    return (uv.astype(np.float32) if visible else np.zeros((NUM_KEYPOINTS, 2), np.float32)), visible


class MediaPipeHandLabeller:
    """2-D hand landmarks from images with a user-supplied MediaPipe `hand_landmarker.task` file."""

    def __init__(self, model_path):
        model_path = Path(model_path)
        if not model_path.is_file():
            raise FileNotFoundError(
                f"{model_path}: hand-landmark model not found; expected a MediaPipe "
                f"'hand_landmarker.task' file (MediaPipe cannot download one on this machine)")
        try:
            from mediapipe.tasks.python import vision
            from mediapipe.tasks.python.core.base_options import BaseOptions
            import mediapipe
        except ImportError as e:
            raise ImportError(
                f"{model_path}: labelling with MediaPipe needs the 'mediapipe' package, which is "
                f"not installed here (see docs/DATA.md, 'Keypoints without 3-D tracking')") from e
        self._mp = mediapipe
        options = vision.HandLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(model_path)),
                                               num_hands=1)
        self._landmarker = vision.HandLandmarker.create_from_options(options)

    def __call__(self, image_rgb: np.ndarray) -> tuple[np.ndarray, bool]:
        """RGB uint8 [H, W, 3] -> ([21, 2] normalised coordinates, visible)."""
        result = self._landmarker.detect(self._mp.Image(image_format=self._mp.ImageFormat.SRGB,
                                                        data=np.ascontiguousarray(image_rgb)))
        if not result.hand_landmarks:
            return np.zeros((NUM_KEYPOINTS, 2), np.float32), False
        uv = np.array([[p.x, p.y] for p in result.hand_landmarks[0]], np.float32)
        inside = bool(np.all((uv >= 0.0) & (uv <= 1.0)))
        return (uv if inside else np.zeros_like(uv)), inside
