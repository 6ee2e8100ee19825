"""Unit quaternions: product, log/exp maps, matrices and geodesic angles.

Convention (shared by the whole project): quaternions are `(w, x, y, z)` on the last axis, Hamilton
product, unit norm. Every function takes any leading batch dimensions `[..., 4]` (or `[..., 3]`
for rotation vectors) and is safe under `jit`, `vmap` and `grad`: the log and exp maps switch to
Taylor expansions near the zero rotation and take square roots only of values kept away from zero
("double where", see `vla_jax.numerics`), so values and gradients are finite at the identity
quaternion, at a zero rotation vector and at 180 degrees.

Note that scipy's `Rotation.from_quat` uses `(x, y, z, w)`; we do not.
"""

import jax.numpy as jnp

from vla_jax.numerics import safe_norm

# Below this squared sine-of-half-angle (angle ~2e-3 rad) the log/exp maps use their Taylor series.
# The first dropped term is ~(1e-6)^2, far below float32 resolution, while the closed forms'
# gradients would suffer cancellation there.
_TAYLOR_SQUARED = 1e-6

IDENTITY = (1.0, 0.0, 0.0, 0.0)


def quat_mul(a, b):
    """Hamilton product `a * b` of quaternions `[..., 4]` (broadcasting leading dims).

    `a * b` applies `b` first, then `a` (as rotation matrices `R(a) @ R(b)`).
    """
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q):
    """`(w, -x, -y, -z)`: the inverse rotation of a unit quaternion."""
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_normalize(q):
    """Scale `q [..., 4]` to unit norm; a zero quaternion becomes the identity `(1, 0, 0, 0)`.

    Mapping the degenerate input to the identity (rather than NaN) keeps decoded actions valid
    rotations even if a network emits exactly zero; the gradient there is zero.
    """
    norm = safe_norm(q, keepdims=True)
    nonzero = norm > 0
    identity = jnp.asarray(IDENTITY, dtype=norm.dtype)
    return jnp.where(nonzero, q / jnp.where(nonzero, norm, 1.0), identity)


def _canonical_sign(q):
    """+1 or -1 per quaternion, so that `sign * q` has `w > 0`.

    `q` and `-q` are the same rotation. Where `w == 0` (exactly 180 degrees) the first non-zero of
    `x, y, z` is made positive instead, so `q` and `-q` still map to one representative.
    """
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    key = jnp.where(w != 0, w, jnp.where(x != 0, x, jnp.where(y != 0, y, z)))
    return jnp.where(key < 0, -1.0, 1.0)


def quat_to_rotvec(q):
    """Log map: unit quaternion `[..., 4]` -> rotation vector `axis * angle` `[..., 3]`.

    The input is normalised and its sign canonicalised (`w >= 0`), so the angle is in `[0, pi]`
    and `q`, `-q` give the same rotation vector. `angle = 2 * atan2(|v|, w)` for `q = (w, v)`,
    which is accurate over the whole range (unlike `2 * acos(w)` near 0 and pi).
    """
    q = quat_normalize(q)
    q = q * _canonical_sign(q)[..., None]
    w, v = q[..., 0], q[..., 1:]
    sin_half_sq = jnp.sum(jnp.square(v), axis=-1)
    small = sin_half_sq < _TAYLOR_SQUARED
    sin_half = jnp.sqrt(jnp.where(small, 1.0, sin_half_sq))
    closed_form = 2.0 * jnp.arctan2(sin_half, w) / sin_half
    # 2 atan(s / w) / s = (2 / w) (1 - s^2 / (3 w^2) + ...); w ~ 1 in this branch, kept off 0 in the other.
    w_small = jnp.where(small, w, 1.0)
    taylor = (2.0 / w_small) * (1.0 - sin_half_sq / (3.0 * jnp.square(w_small)))
    angle_over_sin_half = jnp.where(small, taylor, closed_form)
    return v * angle_over_sin_half[..., None]


def rotvec_to_quat(rotvec):
    """Exp map: rotation vector `axis * angle` `[..., 3]` -> unit quaternion `[..., 4]`.

    `q = (cos(angle / 2), sin(angle / 2) / angle * rotvec)`. For angles in `[0, pi]` the result has
    `w >= 0`, so `rotvec_to_quat(quat_to_rotvec(q)) == sign * q`.
    """
    angle_sq = jnp.sum(jnp.square(rotvec), axis=-1)
    small = angle_sq < _TAYLOR_SQUARED
    angle = jnp.sqrt(jnp.where(small, 1.0, angle_sq))
    # sin(t/2)/t = 1/2 - t^2/48 + ...; cos(t/2) = 1 - t^2/8 + ...
    half_sinc = jnp.where(small, 0.5 - angle_sq / 48.0, jnp.sin(0.5 * angle) / angle)
    w = jnp.where(small, 1.0 - angle_sq / 8.0, jnp.cos(0.5 * angle))
    return jnp.concatenate([w[..., None], rotvec * half_sinc[..., None]], axis=-1)


def quat_to_matrix(q):
    """Rotation matrix `[..., 3, 3]` of a quaternion `[..., 4]` (normalised first).

    The matrix acts on column vectors: `R @ p` rotates `p` by `q`.
    """
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def quat_angle_between(a, b):
    """Geodesic angle in `[0, pi]` between the rotations `a` and `b` `[..., 4]` (sign-invariant).

    The angle of the relative rotation `conj(a) * b`, computed as `2 * atan2(|v|, |w|)`. At `a == b`
    the angle is a cone point (like `|x|` at 0); its gradient there is 0.
    """
    relative = quat_mul(quat_conjugate(quat_normalize(a)), quat_normalize(b))
    return 2.0 * jnp.arctan2(safe_norm(relative[..., 1:]), jnp.abs(relative[..., 0]))
