"""Resampling streams recorded at their own rates onto one fixed-rate grid (paper: 10 Hz).

Images take the latest frame at or before a tick (a frame from the future would leak
information the robot did not have); positions and joints are interpolated linearly;
quaternions (w, x, y, z) by slerp along the shorter arc.
"""

from __future__ import annotations

import numpy as np


def tick_grid(stream_times: list[np.ndarray], hz: float) -> np.ndarray:
    """Ticks t0 + k / hz covering the span where every stream has data.

    t0 is the latest first sample of all streams (so every image stream has a frame at or before
    it and every interpolated stream brackets it); the grid ends at the earliest last sample.
    Ticks are computed as t0 + k / hz, not by accumulation, so they do not drift.
    """
    start = max(float(t[0]) for t in stream_times)
    end = min(float(t[-1]) for t in stream_times)
    if end < start:
        return np.zeros(0)
    count = int(np.floor((end - start) * hz + 1e-9)) + 1
    return start + np.arange(count) / hz


def bracket(t_src: np.ndarray, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices i of the samples with t_src[i] <= t < t_src[i + 1] and the fraction alpha in [0, 1].

    Queries outside [t_src[0], t_src[-1]] are clamped to the ends.
    """
    if len(t_src) == 1:
        return np.zeros(len(t_query), int), np.zeros(len(t_query))
    i = np.clip(np.searchsorted(t_src, t_query, side="right") - 1, 0, len(t_src) - 2)
    alpha = np.clip((t_query - t_src[i]) / (t_src[i + 1] - t_src[i]), 0.0, 1.0)
    return i, alpha


def interp_linear(t_src: np.ndarray, x_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """[S, ...] samples at t_src -> [Q, ...] at t_query, linear in time."""
    i, alpha = bracket(t_src, t_query)
    alpha = alpha.reshape(-1, *([1] * (x_src.ndim - 1)))
    upper = np.minimum(i + 1, len(t_src) - 1)
    return (1.0 - alpha) * x_src[i] + alpha * x_src[upper]


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions [..., 4] along the shorter arc."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)  # q and -q are one rotation; take the short way round
    dot = np.abs(dot)
    alpha = np.asarray(alpha)[..., None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-8  # (almost) equal rotations: the lerp limit avoids 0/0
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interp_quat(t_src: np.ndarray, q_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """[S, 4] unit quaternions at t_src -> [Q, 4] at t_query by slerp."""
    i, alpha = bracket(t_src, t_query)
    upper = np.minimum(i + 1, len(t_src) - 1)
    return slerp(q_src[i], q_src[upper], alpha)


def interp_pose23(t_src: np.ndarray, x_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """[S, 23] states or actions [pos3, quat4, joints16] -> [Q, 23]: lerp, slerp, lerp."""
    out = interp_linear(t_src, x_src, t_query)
    out[:, 3:7] = interp_quat(t_src, x_src[:, 3:7], t_query)
    return out


def latest_at_or_before(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the last sample with t_src <= t for each query (queries must not precede t_src[0])."""
    i = np.searchsorted(t_src, t_query + 1e-9, side="right") - 1
    if np.any(i < 0):
        raise ValueError("a query precedes the first sample; build the grid with tick_grid")
    return i


def interp_within(t_src: np.ndarray, x_src: np.ndarray, t_query: np.ndarray,
                  max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation where samples bracket the query no more than max_gap_s apart.

    Returns (values [Q, ...], known [Q]); used for streams such as the collaborator's hand that
    are only sometimes observed (a gap longer than max_gap_s means the hand was not tracked).
    """
    shape = (len(t_query), *x_src.shape[1:])
    if len(t_src) == 0:
        return np.zeros(shape), np.zeros(len(t_query), bool)
    inside = (t_query >= t_src[0] - 1e-9) & (t_query <= t_src[-1] + 1e-9)
    i, _ = bracket(t_src, t_query)
    upper = np.minimum(i + 1, len(t_src) - 1)
    exact = np.isclose(t_src[i], t_query, atol=1e-9) | np.isclose(t_src[upper], t_query, atol=1e-9)
    known = inside & (exact | (t_src[upper] - t_src[i] <= max_gap_s))
    return interp_linear(t_src, x_src, t_query), known
