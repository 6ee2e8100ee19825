"""Statistics of an experiment's runs: seeds x worlds, intervals, and paired tests against `full`.

Pure numpy/scipy functions of arrays. Layout: one arm's values are `[S, W]`, S training seeds
by W closed-loop worlds (1 where a world's episode succeeded, else 0), or `[S, 1]` for a metric
measured once per run (an offline error). Two arms are *paired*: row s of both is training seed
s (the same initialisation and data order), and column w is the same simulated episode (the
closed-loop evaluation seeds its worlds by index, so every arm meets the same worlds).

- `seed_summary(values [S])`: mean, sample std and the Student-t 95 % interval of the mean over
  seeds (NaN spread and interval with one seed: unknown, not zero).
- `bootstrap_interval(values [S, W])`: the 95 % percentile interval of the grand mean under the
  two-level bootstrap (seeds resampled, then worlds within each drawn seed), which carries both
  the seed-to-seed spread and the finite number of worlds.
- `paired_bootstrap(a, b)`: the same resampling applied to the paired differences `a - b`; the
  interval of the mean difference and the two-sided p-value that inverts it (p < 0.05 exactly
  when the interval, up to the resolution of the resamples, excludes 0).
- `paired_t(a, b)`: the paired Student-t test over seeds `[S]` for a metric measured once per
  run; with a handful of seeds the bootstrap's few distinct resamples make its p-value too
  small (two seeds that agree in sign give p ~ 0), where the t distribution accounts for them.
- `mcnemar(a, b)`: the exact McNemar test on binary outcomes, its discordant pairs pooled over
  seeds. Under "no difference" each discordant pair is (a wins) or (b wins) with probability
  1/2, independently across worlds and seeds, so the pooled count of a's wins is
  Binomial(discordant, 1/2): the stratified McNemar (Mantel-Haenszel for matched pairs).
  It treats the seeds as fixed; the paired bootstrap also resamples them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import stats as scipy_stats

ALPHA = 0.05  # the test level; "no detectable difference" where p >= ALPHA
CONFIDENCE = 1.0 - ALPHA  # the intervals that match the test
RESAMPLES = 10_000
NO_DIFFERENCE = "no detectable difference"


@dataclasses.dataclass(frozen=True)
class SeedSummary:
    mean: float
    std: float  # sample std over seeds; NaN with one seed
    low: float  # Student-t 95 % interval of the mean; NaN with one seed
    high: float
    n: int


@dataclasses.dataclass(frozen=True)
class PairedTest:
    difference: float  # mean of a - b over seeds x worlds
    low: float  # 95 % interval of the difference (NaN for McNemar, which gives none)
    high: float
    p_value: float
    method: str


def _as_grid(values, what: str) -> np.ndarray:
    grid = np.asarray(values, np.float64)
    if grid.ndim == 1:
        grid = grid[:, None]
    if grid.ndim != 2 or grid.size == 0:
        raise ValueError(f"{what}: expected a non-empty [seeds, worlds] array, got shape {np.shape(values)}")
    if not np.all(np.isfinite(grid)):
        raise ValueError(f"{what}: values must be finite")
    return grid


def _pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _as_grid(a, "paired test: a"), _as_grid(b, "paired test: b")
    if a.shape != b.shape:
        raise ValueError(f"paired test: a and b must cover the same seeds x worlds, got {a.shape} and {b.shape}")
    return a, b


def seed_summary(values) -> SeedSummary:
    """Mean ± sample std over seeds `[S]` and the Student-t 95 % interval of the mean."""
    x = _as_grid(values, "seed_summary").ravel()
    n, mean = len(x), float(x.mean())
    if n < 2:
        return SeedSummary(mean, math.nan, math.nan, math.nan, n)
    std = float(x.std(ddof=1))
    half = float(scipy_stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * std / math.sqrt(n)
    return SeedSummary(mean, std, mean - half, mean + half, n)


def resampled_means(values, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """`[resamples]` grand means of the two-level bootstrap of `values [S, W]`: S seeds drawn with
    replacement, then W worlds drawn with replacement within each drawn seed."""
    grid = _as_grid(values, "bootstrap")
    s, w = grid.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, (resamples, s, 1))
    worlds = rng.integers(0, w, (resamples, s, w))
    return grid[seeds, worlds].mean(axis=(1, 2))


def _percentiles(means: np.ndarray) -> tuple[float, float]:
    low, high = np.quantile(means, [ALPHA / 2, 1 - ALPHA / 2])
    return float(low), float(high)


def bootstrap_interval(values, resamples: int = RESAMPLES, seed: int = 0) -> tuple[float, float]:
    """The 95 % percentile interval of the grand mean of `values [S, W]` (two-level bootstrap)."""
    return _percentiles(resampled_means(values, resamples, seed))


def paired_bootstrap(a, b, resamples: int = RESAMPLES, seed: int = 0) -> PairedTest:
    """Mean of `a - b` over paired seeds x worlds, its 95 % interval and two-sided p-value.

    p = 2 min(#{d* <= 0}, #{d* >= 0}) over the resampled mean differences d*, each count plus one
    over resamples plus one (so p is never 0 from finitely many resamples), capped at 1.
    """
    a, b = _pair(a, b)
    differences = resampled_means(a - b, resamples, seed)
    tail = min(int(np.sum(differences <= 0)), int(np.sum(differences >= 0)))
    p_value = min(1.0, 2.0 * (tail + 1) / (resamples + 1))
    return PairedTest(float((a - b).mean()), *_percentiles(differences), p_value, "paired bootstrap")


def paired_t(a, b) -> PairedTest:
    """Paired Student-t test of per-seed values `a`, `b` `[S]` (S >= 2): the mean difference, its
    95 % t interval and the two-sided p-value (p 1 where every difference is 0)."""
    a, b = _pair(a, b)
    differences = (a - b).ravel()
    if len(differences) < 2:
        raise ValueError(f"paired_t: needs at least two paired seeds, got {len(differences)}")
    summary = seed_summary(differences)
    if summary.std == 0:
        p_value = 1.0 if summary.mean == 0 else 0.0
    else:
        p_value = float(scipy_stats.ttest_rel(a.ravel(), b.ravel()).pvalue)
    return PairedTest(summary.mean, summary.low, summary.high, p_value, "paired t over seeds")


def mcnemar(a, b) -> PairedTest:
    """The exact McNemar test of binary outcomes `a`, `b` `[S, W]`, discordant pairs pooled over seeds."""
    a, b = _pair(a, b)
    if not np.all(np.isin(a, (0.0, 1.0))) or not np.all(np.isin(b, (0.0, 1.0))):
        raise ValueError("mcnemar: outcomes must be 0 (failure) or 1 (success)")
    a_only, b_only = int(np.sum((a == 1) & (b == 0))), int(np.sum((a == 0) & (b == 1)))
    discordant = a_only + b_only
    p_value = 1.0 if discordant == 0 else float(scipy_stats.binomtest(a_only, discordant, 0.5).pvalue)
    return PairedTest(float((a - b).mean()), math.nan, math.nan, p_value, "exact McNemar, seeds pooled")


def verdict(test: PairedTest) -> str:
    """The table's reading of a paired test at the 5 % level."""
    if test.p_value >= ALPHA:
        return NO_DIFFERENCE
    return "higher" if test.difference > 0 else "lower"
