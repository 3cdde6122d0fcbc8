"""Statistics for comparing two pose regressors over several seeds: mean and spread of medians, paired bootstrap.

An experiment row is measured on S seeds (each seed: its own world, NeRF and regressor) and,
per seed, on the same T test frames for every row. A row's figure is the mean over seeds of
the per-seed median translation error; its spread is the standard deviation over seeds.

The reduction of a row B against a baseline A is 1 - mean_s median(B_s) / mean_s median(A_s).
Its 95% interval comes from a paired bootstrap over both sources of noise: each replicate
draws S seeds with replacement and, inside each drawn seed, T test frames with replacement;
the SAME draws are applied to A and B (the rows share seeds and test frames, so the noise
common to both cancels), the reduction is recomputed, and the interval is the 2.5 and 97.5
percentiles over the replicates (percentile bootstrap, 2,000 replicates by default, fixed
seed). With one seed only the frames are resampled.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class SeedSpread:
    """Mean and spread over seeds of per-seed medians."""

    mean: float
    """Mean over seeds of the per-seed medians."""
    std: float
    """Standard deviation over seeds (ddof 1; 0 with one seed)."""
    low: float
    """Smallest per-seed median."""
    high: float
    """Largest per-seed median."""
    seeds: int
    """Seeds measured."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PairedReduction:
    """The reduction of row B's error against row A's, with its paired bootstrap interval."""

    reduction: float
    """1 - mean_s median(B_s) / mean_s median(A_s)."""
    low: float
    """2.5th percentile over the bootstrap replicates."""
    high: float
    """97.5th percentile."""
    replicates: int
    """Bootstrap replicates."""
    seeds: int
    """Seeds paired."""

    def as_dict(self) -> dict:
        return asdict(self)


def _as_runs(errors: Sequence[np.ndarray], what: str) -> list[np.ndarray]:
    runs = [np.asarray(e, dtype=np.float64).reshape(-1) for e in errors]
    if not runs or any(r.size == 0 for r in runs):
        raise ValueError(f"{what}: need at least one seed with at least one test frame")
    if not all(np.all(np.isfinite(r)) for r in runs):
        raise ValueError(f"{what}: NaN or infinite errors")
    return runs


def seed_spread(errors: Sequence[np.ndarray]) -> SeedSpread:
    """Mean, standard deviation, smallest and largest of the per-seed medians of `errors` (one array per seed)."""
    medians = np.array([np.median(r) for r in _as_runs(errors, "errors")])
    return SeedSpread(
        mean=float(medians.mean()),
        std=float(medians.std(ddof=1)) if medians.size > 1 else 0.0,
        low=float(medians.min()),
        high=float(medians.max()),
        seeds=int(medians.size),
    )


def paired_bootstrap_reduction(
    baseline: Sequence[np.ndarray],
    candidate: Sequence[np.ndarray],
    replicates: int = 2000,
    seed: int = 0,
) -> PairedReduction:
    """Reduction of `candidate`'s median error against `baseline`'s, paired over seeds and test frames.

    `baseline[s]` and `candidate[s]` are the (T_s,) per-frame errors of seed s on the same test
    frames in the same order (the module docstring gives the method).
    """
    a_runs, b_runs = _as_runs(baseline, "baseline"), _as_runs(candidate, "candidate")
    if len(a_runs) != len(b_runs) or any(a.size != b.size for a, b in zip(a_runs, b_runs, strict=True)):
        raise ValueError("paired bootstrap: baseline and candidate need the same seeds and test frames")
    if int(replicates) != replicates or replicates < 1:
        raise ValueError(f"replicates: must be a positive integer, got {replicates!r}")

    def reduction(a_medians: np.ndarray, b_medians: np.ndarray) -> float:
        mean_a = float(np.mean(a_medians))
        return 1.0 - float(np.mean(b_medians)) / mean_a if mean_a > 0 else 0.0

    point = reduction(np.array([np.median(a) for a in a_runs]), np.array([np.median(b) for b in b_runs]))
    rng = np.random.default_rng(seed)
    seeds = len(a_runs)
    values = np.empty(replicates)
    for k in range(replicates):
        chosen = rng.integers(seeds, size=seeds) if seeds > 1 else np.zeros(1, dtype=np.int64)
        a_medians, b_medians = np.empty(seeds), np.empty(seeds)
        for j, s in enumerate(chosen):
            frames = rng.integers(a_runs[s].size, size=a_runs[s].size)  # the same frames for both rows
            a_medians[j] = np.median(a_runs[s][frames])
            b_medians[j] = np.median(b_runs[s][frames])
        values[k] = reduction(a_medians, b_medians)
    low, high = np.percentile(values, [2.5, 97.5])
    return PairedReduction(reduction=point, low=float(low), high=float(high), replicates=int(replicates),
                           seeds=seeds)
