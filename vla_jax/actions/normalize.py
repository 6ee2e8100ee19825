"""Per-dimension normalisers for actions: mean/std ("gaussian") and q01/q99 bounds ("bounds").

`NormStats` holds the statistics of one `[N, D]` array (computed with numpy in float64, stored as
float32 JAX arrays, saved as JSON lists). `normalize` / `unnormalize` are pure JAX and exact
inverses of each other (unless clipping is on):

- `"bounds"` (OpenVLA's `BOUNDS_Q99`): `y = 2 (x - q01) / (q99 - q01) - 1`, so the 1st..99th
  percentile maps to `[-1, 1]`. OpenVLA always clips to `[-1, 1]`; here clipping is optional and
  off by default, since regression targets beyond the percentiles carry information.
- `"gaussian"`: `y = (x - mean) / std`.

A dimension with no spread (`q99 - q01` or `std` below `_MIN_SPREAD`, e.g. a constant joint) is
only centred (`y = x - q01` or `y = x - mean`), which keeps the map finite and invertible.
OpenVLA passes such dimensions through unnormalised; centring differs from that only by a shift.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

_FIELDS = ("mean", "std", "q01", "q99", "min", "max")
_MIN_SPREAD = 1e-8
KINDS = ("bounds", "gaussian")


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Statistics of an `[N, D]` array, each field a float32 array `[D]`.

    JSON form (`to_json` / `from_json`): `{"mean": [D], "std": [D], "q01": [D], "q99": [D],
    "min": [D], "max": [D]}` as lists of floats. A registered pytree, so it can be passed into
    `jit`-compiled functions.
    """

    mean: jax.Array
    std: jax.Array
    q01: jax.Array
    q99: jax.Array
    min: jax.Array
    max: jax.Array

    @classmethod
    def compute(cls, x) -> "NormStats":
        """Statistics of `x [N, D]` over its first axis (numpy, float64 internally)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"NormStats.compute: expected a non-empty [N, D] array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            bad = sorted(set(np.nonzero(~np.isfinite(x))[1].tolist()))
            raise ValueError(f"NormStats.compute: non-finite values in dimensions {bad}")
        values = {
            "mean": x.mean(axis=0),
            "std": x.std(axis=0),
            "q01": np.quantile(x, 0.01, axis=0),
            "q99": np.quantile(x, 0.99, axis=0),
            "min": x.min(axis=0),
            "max": x.max(axis=0),
        }
        return cls(**{k: jnp.asarray(v, dtype=jnp.float32) for k, v in values.items()})

    @property
    def dim(self) -> int:
        return int(self.mean.shape[-1])

    def to_json(self) -> dict:
        """`{field: list of D floats}` for every field."""
        return {k: np.asarray(getattr(self, k), dtype=np.float64).tolist() for k in _FIELDS}

    @classmethod
    def from_json(cls, data: dict, source: str = "normaliser statistics") -> "NormStats":
        """Inverse of `to_json`; `source` names the place in error messages (e.g. "stats.json['raw_action']")."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a dict with keys {list(_FIELDS)}, got {type(data).__name__}")
        missing = [k for k in _FIELDS if k not in data]
        if missing:
            raise ValueError(f"{source}: missing fields {missing}; expected {list(_FIELDS)}, each a list of D floats")
        arrays = {}
        for k in _FIELDS:
            try:
                value = np.asarray(data[k], dtype=np.float64)
            except (TypeError, ValueError) as error:
                raise ValueError(f"{source}: field '{k}' is not a list of numbers ({error})") from None
            if value.ndim != 1:
                raise ValueError(f"{source}: field '{k}' must be a flat list of D floats, got shape {value.shape}")
            arrays[k] = value
        dims = {k: v.shape[0] for k, v in arrays.items()}
        if len(set(dims.values())) != 1:
            raise ValueError(f"{source}: fields have different lengths {dims}; all must have length D")
        return cls(**{k: jnp.asarray(v, dtype=jnp.float32) for k, v in arrays.items()})

    def slice(self, start: int, stop: int) -> "NormStats":
        """Statistics of dimensions `start:stop` (e.g. the first `6 + k` compact-action dims)."""
        if not 0 <= start < stop <= self.dim:
            raise ValueError(f"NormStats.slice: need 0 <= start < stop <= {self.dim}, got {start}:{stop}")
        return NormStats(**{k: getattr(self, k)[start:stop] for k in _FIELDS})


jax.tree_util.register_dataclass(NormStats, data_fields=list(_FIELDS), meta_fields=[])


def _location_and_scale(stats: NormStats, kind: str):
    """`(loc, scale)` with `y = (x - loc) / scale`; scale 1 and loc = lower stat where there is no spread."""
    if kind == "bounds":
        spread = stats.q99 - stats.q01
        has_spread = spread > _MIN_SPREAD
        loc = jnp.where(has_spread, 0.5 * (stats.q01 + stats.q99), stats.q01)
        return loc, jnp.where(has_spread, 0.5 * spread, 1.0)
    if kind == "gaussian":
        has_spread = stats.std > _MIN_SPREAD
        return stats.mean, jnp.where(has_spread, stats.std, 1.0)
    raise ValueError(f"normalisation kind must be one of {KINDS}, got {kind!r}")


def scale(stats: NormStats, kind: str = "bounds"):
    """The per-dimension divisor of `normalize` `[D]`: one normalised unit in the data's own units."""
    return _location_and_scale(stats, kind)[1]


def normalize(x, stats: NormStats, kind: str = "bounds", clip: bool = False):
    """Normalise `x [..., D]` per dimension; `clip` bounds the result to `[-1, 1]` (bounds kind only)."""
    loc, scale = _location_and_scale(stats, kind)
    y = (x - loc) / scale
    if clip:
        if kind != "bounds":
            raise ValueError("clip=True is only meaningful for kind='bounds'")
        y = jnp.clip(y, -1.0, 1.0)
    return y


def unnormalize(y, stats: NormStats, kind: str = "bounds"):
    """Inverse of `normalize` (without clipping): `x = y * scale + loc`, `y [..., D]`."""
    loc, scale = _location_and_scale(stats, kind)
    return y * scale + loc
