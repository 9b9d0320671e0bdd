"""Statistics over seeds, shared by ``td3 plot`` (the band of a curve) and ``td3 sweep`` (its summary).

Everything is computed from the evaluation curves of run directories (``plot.read_run``):

- ``seed_table``: the seeds' returns at the evaluation steps every seed reached (the last row wins
  where a resumed run evaluated a step twice);
- ``t_interval``: mean over seeds and its two-sided Student-t confidence interval, mean +- t * s / sqrt(n)
  (scipy.stats.t); it says where the mean over *seeds* would lie, not where one seed's return would;
- ``iqm``: the interquartile mean, the mean of the middle 50% of seeds (scipy.stats.trim_mean, 25% off
  each end; Agarwal et al. 2021: the very function rliable's ``aggregate_iqm`` calls, kept here so that
  ``td3 sweep`` and ``td3 plot`` need no rliable; ``td3 compare`` takes every metric and interval from
  rliable itself, td3.use.compare);
- ``best_mean``: the paper's statistic (Fujimoto et al. 2018, Table 1), the max over evaluations of the
  mean over seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np


class Curve(Protocol):
    """What the statistics need of a run: its evaluation steps and returns, sorted by step."""

    steps: np.ndarray
    returns: np.ndarray


def t_quantile(df: int, confidence: float = 0.95) -> float:
    """The two-sided ``confidence`` quantile of Student's t with ``df`` degrees of freedom."""
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    from scipy import stats

    return float(stats.t.ppf(0.5 + confidence / 2, df))


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the mean of ``values`` and its t-interval; low = high = nan for one value."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size == 1:
        return mean, math.nan, math.nan
    half = t_quantile(x.size - 1, confidence) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """The interquartile mean: scipy.stats.trim_mean with 25% cut from each end; nan when empty."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return math.nan
    from scipy import stats

    return float(stats.trim_mean(x, 0.25))


def seed_table(runs: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray]:
    """(steps, table): the evaluation steps every run reached, and table[run, step] of their returns."""
    common = runs[0].steps
    for run in runs[1:]:
        common = np.intersect1d(common, run.steps)
    table = np.stack([r.returns[np.searchsorted(r.steps, common, side="right") - 1] for r in runs])
    return common, table.reshape(len(runs), common.size)


def best_mean(runs: Sequence[Curve]) -> tuple[float, int]:
    """The paper's statistic: (max over common evaluation steps of the mean over runs, at which step)."""
    steps, table = seed_table(runs)
    if steps.size == 0:
        return math.nan, -1
    mean = table.mean(axis=0)
    i = int(np.argmax(mean))
    return float(mean[i]), int(steps[i])
