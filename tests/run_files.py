"""Run directories written by hand for the tests that read them (plots, comparisons, the results tables)."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

from td3.store.rundir import RUN_FORMAT


def write_run(
    root: Path,
    name: str,
    seed: int,
    steps: Sequence[int],
    returns: Sequence[float],
    env: str = "Ant-v5",
    preset: str = "fujimoto",
    wall_s: Sequence[float] | None = None,
    std: float = 1.0,
    episodes: int = 10,
    config: dict[str, object] | None = None,
) -> Path:
    """``root/name`` with a config.json and an eval.csv holding ``returns`` at ``steps`` (wall_s
    defaults to step / 10); return_min and return_max are the return -+ 2 * std. ``config``: the
    config.json's full config (the preset's with some fields changed), where the test needs one."""
    d = root / name
    d.mkdir(parents=True)
    record = {"format": RUN_FORMAT, "env_id": env, "env_name": env, "preset": preset, "seed": seed}
    if config is not None:
        record["config"] = config
    (d / "config.json").write_text(json.dumps(record))
    walls = wall_s if wall_s is not None else [s / 10 for s in steps]
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "return_mean", "return_std", "return_min", "return_max", "episodes", "wall_s"])
        for s, r, t in zip(steps, returns, walls, strict=True):
            w.writerow([s, f"{r:.6g}", std, r - 2 * std, r + 2 * std, episodes, t])
    return d
