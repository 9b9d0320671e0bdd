"""The success rate of trained goal-env runs on episodes their training evaluations never saw.

During training every evaluation replays the same ``eval_episodes`` resets (seeds 1000, 1001, ...), so
on a Fetch task its success rate is over ten fixed goals, in steps of 0.1. This script evaluates each
run directory's latest checkpoint (``td3.use.evaluate.evaluate_run``, the policy as ``td3 eval`` runs
it) on ``--episodes`` resets from ``--seed`` on, and writes one CSV row a run:

    python scripts/heldout_success.py results/her-push/FetchPush-v4/her/s0 ... --out results/her-heldout.csv

Rows already in ``--out`` for other runs are kept; a run evaluated again replaces its row. A run's
directory is recorded relative to the current folder, so run it from the repository's root.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
from pathlib import Path

import numpy as np

from td3.use.evaluate import evaluate_run, success_rate

FIELDS = [
    "run",
    "env",
    "setting",
    "seed",
    "step",
    "episodes",
    "first_seed",
    "success_rate",
    "ci95_low",
    "ci95_high",
    "return_mean",
]


def wilson(successes: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval of a binomial proportion (scipy's binomtest)."""
    from scipy.stats import binomtest

    ci = binomtest(successes, n).proportion_ci(0.95, method="wilson")
    return float(ci.low), float(ci.high)


def row(run: Path, episodes: int, seed: int) -> dict[str, object]:
    scores, step = evaluate_run(run, episodes, seed)
    rate = success_rate(scores.success)
    if math.isnan(rate):
        raise SystemExit(f"{run}: its env reports no is_success; this script is for goal envs")
    known = scores.success[np.isfinite(scores.success)]  # the interval over the episodes that reported
    low, high = wilson(int(known.sum()), known.size)
    parts = run.parts
    return {
        "run": os.path.relpath(run),
        "env": parts[-3],
        "setting": parts[-2],
        "seed": parts[-1].lstrip("s"),
        "step": step,
        "episodes": episodes,
        "first_seed": seed,
        "success_rate": round(rate, 4),
        "ci95_low": round(low, 4),
        "ci95_high": round(high, 4),
        "return_mean": round(float(np.mean(scores.returns)), 3),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (ENV/SETTING/sSEED of a sweep)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per run (default 100)")
    p.add_argument("--seed", type=int, default=100_000, help="reset seed of the first (default 100000)")
    p.add_argument("--out", type=Path, required=True, help="CSV to write (rows of other runs kept)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    rows: dict[str, dict[str, object]] = {}
    if args.out.exists():
        with args.out.open(newline="") as f:
            rows = {r["run"]: r for r in csv.DictReader(f)}
    for run in args.runs:
        new = row(run, args.episodes, args.seed)
        rows[str(new["run"])] = new
        print(
            f"{new['run']}: step {new['step']}, success {new['success_rate']} "
            f"[{new['ci95_low']}, {new['ci95_high']}] over {args.episodes} episodes"
        )
    with args.out.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(sorted(rows.values(), key=lambda r: str(r["run"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
