"""Hypothesis strategies for quaternions, rotation vectors and raw 23-D actions (float32)."""

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

# Modest example counts: the whole project's suite has to run in minutes on 2 cores.
SETTINGS = dict(max_examples=40, deadline=None)

_finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@st.composite
def unit_quaternions(draw, batch=(8,)):
    """Unit quaternions `[*batch, 4]` (w, x, y, z); rows with tiny norm are replaced by an axis quaternion."""
    q = draw(hnp.arrays(np.float64, (*batch, 4), elements=_finite))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    fallback = np.zeros_like(q)
    fallback[..., draw(st.integers(0, 3))] = 1.0
    q = np.where(norm > 1e-3, q / np.maximum(norm, 1e-3), fallback)
    return q.astype(np.float32)


def rotation_vectors(batch=(8,), max_angle=np.pi - 1e-2):
    """Rotation vectors `[*batch, 3]` of norm at most `max_angle` (away from the +-pi ambiguity)."""
    return hnp.arrays(np.float64, (*batch, 3), elements=_finite).map(
        lambda v: (v * (max_angle / np.sqrt(3.0))).astype(np.float32)
    )


@st.composite
def raw_vectors(draw, batch=(8,)):
    """Raw 23-D vectors `[*batch, 23]`: position (m), unit quaternion, 16 joint angles (rad)."""
    position = draw(hnp.arrays(np.float32, (*batch, 3), elements=_finite))
    joints = draw(hnp.arrays(np.float32, (*batch, 16), elements=_finite))
    return np.concatenate([position, draw(unit_quaternions(batch)), 1.5 * joints], axis=-1)
