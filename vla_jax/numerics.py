"""Norms whose gradients stay finite where the textbook formula is singular.

`sqrt` has an infinite derivative at 0, so `jnp.linalg.norm(x)` gives NaN gradients at `x = 0`
(the zero rotation, a zero target in the directional loss, two equal quaternions). The fix is the
"double where": take the square root only of a value that is never zero in *either* branch, then
select. A single `where` is not enough, because the gradient of the unselected branch is still
computed and `0 * inf = NaN` leaks through.
"""

import jax.numpy as jnp


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm over `axis`, with gradient 0 (a valid subgradient) at `x = 0`."""
    squared = jnp.sum(jnp.square(x), axis=axis, keepdims=keepdims)
    nonzero = squared > 0
    root = jnp.sqrt(jnp.where(nonzero, squared, 1.0))
    return jnp.where(nonzero, root, 0.0)


def safe_normalize(x, axis=-1):
    """Return `(x / |x|, |x|)`, with the unit vector defined as 0 where `x = 0`."""
    norm = safe_norm(x, axis=axis, keepdims=True)
    nonzero = norm > 0
    unit = jnp.where(nonzero, x / jnp.where(nonzero, norm, 1.0), 0.0)
    return unit, jnp.squeeze(norm, axis)
