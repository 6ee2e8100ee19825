"""Action post-processing: quaternion maths, the compact action codec and normalisers.

`rotation` (quaternion log/exp maps), `codec` (position/rotation deltas, hand-joint PCA,
`ActionCodec`), `normalize` (`NormStats`, mean/std and q01/q99-bounds normalisers).
"""

from vla_jax.actions.codec import PCA, ActionCodec, compact_actions, fit_pca
from vla_jax.actions.normalize import NormStats, normalize, unnormalize

__all__ = ["PCA", "ActionCodec", "NormStats", "compact_actions", "fit_pca", "normalize", "unnormalize"]
