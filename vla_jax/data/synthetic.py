"""Synthetic raw recordings with closed-form streams, for tests and the loader benchmark.

Every stream is a known function of time, sampled at rig-like rates with jitter (cameras 30 Hz,
state 100 Hz, commands 50 Hz, hand keypoints 30 Hz), so resampled values can be checked against
the formula. The images are small noise-free patterns whose brightness encodes the frame index.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vla_jax.data.recording import CameraSpec, Recorder, RecordingMeta
from vla_jax.rig import CAMERAS

RATES_HZ = {"camera": 30.0, "state": 100.0, "action": 50.0, "keypoints": 30.0}


@dataclasses.dataclass(frozen=True)
class SyntheticMotion:
    """pos = p0 + v t; rotation about z by omega t; joint j = 0.5 sin(t + j)."""

    p0: tuple = (0.4, -0.1, 0.3)
    velocity: tuple = (0.05, 0.02, -0.01)
    omega: float = 0.3
    action_lead_s: float = 0.1  # commands run ahead of the state they produce

    def position(self, t):
        return np.asarray(self.p0) + np.outer(t, self.velocity)

    def quaternion(self, t):
        half = 0.5 * self.omega * np.asarray(t)
        return np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], axis=-1)

    def joints(self, t):
        return 0.5 * np.sin(np.asarray(t)[:, None] + np.arange(16))

    def state(self, t):
        return np.concatenate([self.position(t), self.quaternion(t), self.joints(t)], axis=1)

    def action(self, t):
        return self.state(np.asarray(t) + self.action_lead_s)

    def hand(self, t):
        """21 keypoints in a 5 cm grid around a point drifting over the table, world frame."""
        centre = np.stack([0.5 + 0.02 * np.asarray(t), 0.1 + 0 * np.asarray(t), 0.1 + 0 * np.asarray(t)], -1)
        offsets = np.stack([np.arange(21) % 5 * 0.0125 - 0.025, np.arange(21) // 5 * 0.0125 - 0.025, np.zeros(21)], -1)
        return centre[:, None, :] + offsets


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_camera for an OpenCV camera at `eye` looking at `target` (z forward, y down)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def camera_specs(size: int) -> tuple[CameraSpec, ...]:
    f = float(size)  # ~53 degree field of view
    fixed = {"front": look_at((1.3, 0.1, 0.4), (0.5, 0.1, 0.1)), "top": look_at((0.55, 0.1, 1.2), (0.5, 0.1, 0.1), up=(1, 0, 0))}
    return tuple(CameraSpec(name, size, size, f, f, size / 2, size / 2, fixed.get(name)) for name in CAMERAS)


def hand_camera_pose(t: float, side: float) -> np.ndarray:
    return look_at((0.4 + 0.05 * t, side * 0.15, 0.5), (0.5, 0.1, 0.1))


def frame_image(size: int, index: int, camera_index: int) -> np.ndarray:
    ramp = np.linspace(0, 255, size, dtype=np.float64)
    image = np.empty((size, size, 3), np.uint8)
    image[..., 0] = ramp[None, :]
    image[..., 1] = ramp[:, None]
    image[..., 2] = (17 * index + 60 * camera_index) % 256
    return image


def sample_times(rate_hz: float, duration_s: float, rng: np.random.Generator, start_s: float = 0.0) -> np.ndarray:
    """Samples at rate_hz with +-20 % period jitter (strictly increasing)."""
    n = int(duration_s * rate_hz) + 1
    t = start_s + np.arange(n) / rate_hz + rng.uniform(-0.2, 0.2, n) / rate_hz
    t[0] = start_s
    return t


def write_synthetic_recording(path, *, seed: int = 0, duration_s: float = 3.0, image_size: int = 32,
                              task: str = "pick", target_cube: int = 0, collaborator: str = "A",
                              motion: SyntheticMotion = SyntheticMotion(), with_keypoints: bool = True,
                              outcome: dict | None = None) -> None:
    """`outcome` goes into extra_json as the simulator's does (e.g. success, success_time)."""
    rng = np.random.default_rng(seed)
    prompt = {"pick": "pick up the {} cube", "pass": "pass the {} cube"}.get(task, task + " {}").format(
        {0: "red", 1: "blue", -1: "indicated"}[target_cube])
    specs = camera_specs(image_size)
    meta = RecordingMeta(task=task, prompt=prompt, target_cube=target_cube, collaborator=collaborator,
                         cameras=specs, extra={"seed": seed, "synthetic": True, **(outcome or {})})
    events = []
    for c, spec in enumerate(specs):
        events += [(t, "frame", (spec.name, c, i)) for i, t in enumerate(sample_times(RATES_HZ["camera"], duration_s, rng))]
    events += [(t, "state", None) for t in sample_times(RATES_HZ["state"], duration_s, rng)]
    events += [(t, "action", None) for t in sample_times(RATES_HZ["action"], duration_s, rng)]
    if with_keypoints:
        events += [(t, "keypoints", None) for t in sample_times(RATES_HZ["keypoints"], duration_s, rng)]
    events.sort(key=lambda e: e[0])  # a rig writes samples in arrival order
    with Recorder(path, meta, flush_every_s=0.05) as rec:
        for t, kind, arg in events:
            if kind == "frame":
                name, c, i = arg
                pose = hand_camera_pose(t, -1.0 if name == "hand_left" else 1.0) if name.startswith("hand") else None
                rec.add_frame(name, t, frame_image(image_size, i, c), world_from_camera=pose)
            elif kind == "state":
                s = motion.state(np.array([t]))[0]
                rec.add_state(t, s[:3], s[3:7], s[7:])
            elif kind == "action":
                rec.add_action(t, motion.action(np.array([t]))[0])
            else:
                rec.add_hand_keypoints(t, motion.hand(np.array([t]))[0])
