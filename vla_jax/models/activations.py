"""GELU, exact (the error-function form) or tanh-approximated, as one function for every layer.

`jax.nn.gelu(approximate=False)` computes the exact form through `erfc`, which XLA expands into a
two-branch rational approximation with an exponential; on an H100 that split DINOv2's activation
into two kernels (11 us a block at 2 images). The textbook form through `erf` (what PyTorch's and
timm's exact GELU compute) is one cheap polynomial; the two agree to float32 rounding except deep
in the negative tail, where both outputs are below 1e-7 in magnitude.
"""

from __future__ import annotations

import jax
import numpy as np


def gelu(x: jax.Array, approximate: bool = False) -> jax.Array:
    """x * Phi(x): exactly through erf, or with the tanh approximation (`approximate=True`)."""
    if approximate:
        return jax.nn.gelu(x, approximate=True)
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.asarray(np.sqrt(0.5), x.dtype)))
