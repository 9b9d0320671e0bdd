"""Minutes to a score on a CPU, per preset: the committed runs' env steps to the threshold, timed with
the rates ``benchmarks/bench.py --td7`` measured for each preset on the machine it names.

    python scripts/per_minute.py results/bench-td7-Ant-v5.json results/bench-td7-HalfCheetah-v5.json \\
        results/bench-td7-Humanoid-v5.json [--json results/per_minute.json]

Each bench JSON is one ``bench.py --env ENV --td7 ...`` run (every preset trained one after the other in
that run, on all the machine's cores, one seed, as a user runs ``td3 train``). For each task and preset,
every committed seed's first evaluation at or above the threshold gives its env steps S, and its
config.json the random start R (start_steps) and the evaluations (eval_episodes every eval_every steps,
the first at step 0). A seed's minutes are what ``td3 train`` spends on those S steps:

    R / env_rate  +  (S - R) / learn_rate  +  evaluations before S x eval_episodes x T / env_rate

with learn_rate the preset's measured learning-phase env-steps/s, env_rate the env's own random-action
steps/s from the same run (the random start and the evaluations step the env without an update) and T
the env's time limit (every evaluation episode counted at its full length, as trained policies run them;
the batched policy call of the evaluation, one per ten env steps, is left out). Start-up (imports, XLA's
compilation) is not counted. The median and range are over every seed, one that never got there counted
as never; such a seed is shown with the steps it ran.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym

ROOT = Path(__file__).resolve().parent.parent
THRESHOLDS = {"Ant-v5": 3000.0, "HalfCheetah-v5": 10000.0, "Humanoid-v5": 5000.0}
# (task, bench result key) -> the committed runs of that preset (results/ folders, one per seed)
RUNS: dict[tuple[str, str], list[str]] = {
    ("Ant-v5", "td3"): ["Ant-v5/fujimoto/s0", "Ant-v5/fujimoto/s1", "ant-s2/Ant-v5/fujimoto/s2"],
    ("Ant-v5", "td3_bf16"): [f"bf16/Ant-v5/fujimoto/s{i}" for i in range(3)],
    ("Ant-v5", "td7"): [f"td7/Ant-v5/td7/s{i}" for i in range(3)],
    ("Ant-v5", "td7_bf16"): ["td7-bf16/Ant-v5/td7/s0"],
    ("HalfCheetah-v5", "td3"): [
        "HalfCheetah-v5/fujimoto/s0",
        "table1/HalfCheetah-v5/fujimoto/s1",
        "table1/HalfCheetah-v5/fujimoto/s2",
    ],
    ("HalfCheetah-v5", "td3_bf16"): [f"bf16/HalfCheetah-v5/fujimoto/s{i}" for i in range(3)],
    ("HalfCheetah-v5", "td7"): [
        "td7-more/HalfCheetah-v5/td7/s0",
        "td7-more/HalfCheetah-v5/td7/s1",
        "td7-hc-s2/HalfCheetah-v5/td7/s2",
    ],
    ("Humanoid-v5", "td3"): [
        "humanoid/Humanoid-v5/fujimoto/s0",
        "humanoid-s12/Humanoid-v5/fujimoto/s1",
        "humanoid-s12/Humanoid-v5/fujimoto/s2",
    ],
    ("Humanoid-v5", "td7"): [
        "td7/Humanoid-v5/td7/s0",
        "td7-humanoid-s12/Humanoid-v5/td7/s1",
        "td7-humanoid-s12/Humanoid-v5/td7/s2",
    ],
}
LABELS = {
    "td3": "fujimoto (TD3, float32)",
    "td3_bf16": "fujimoto, bfloat16",
    "td7": "td7 (float32)",
    "td7_bf16": "td7, bfloat16",
}


def minutes_to(steps: int, config: dict[str, float], learn_rate: float, env_rate: float, limit: int) -> dict:
    """The minutes ``td3 train`` spends on a run's first ``steps`` env steps (the module's formula), split
    into the random start, the learning steps and the evaluations."""
    start = min(int(config["start_steps"]), steps)
    evaluations = steps // int(config["eval_every"]) + 1  # at 0, eval_every, ..., up to ``steps``
    parts = {
        "random_start": start / env_rate / 60,
        "learning": (steps - start) / learn_rate / 60,
        "evaluations": evaluations * int(config["eval_episodes"]) * limit / env_rate / 60,
    }
    return {**parts, "total": sum(parts.values())}


def run_config(run: Path) -> dict[str, float]:
    """The run's start_steps, eval_every and eval_episodes, from its config.json."""
    try:
        config = json.loads((run / "config.json").read_text())["config"]
        return {k: config[k] for k in ("start_steps", "eval_every", "eval_episodes")}
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"{run}: no readable config.json with start_steps, eval_every and eval_episodes ({e})")


def steps_to(run: Path, threshold: float) -> tuple[int | None, int]:
    """(the first evaluated step with return_mean >= threshold or None, the last step evaluated)."""
    with (run / "eval.csv").open(newline="") as f:
        rows = [(int(r["step"]), float(r["return_mean"])) for r in csv.DictReader(f)]
    hit = next((s for s, ret in rows if ret >= threshold), None)
    return hit, rows[-1][0] if rows else 0


def summary(minutes: list[float]) -> str:
    """Median [min, max] over every seed, a seed that never reached the threshold counted as infinite
    (shown as "not reached"), so the median is a real one, not the reached seeds' alone."""
    if not minutes:
        return "-"

    def show(x: float) -> str:
        return "not reached" if x == math.inf else f"{x:.0f}"

    med = statistics.median(minutes)
    return show(med) if len(minutes) == 1 else f"{show(med)} [{show(min(minutes))}, {show(max(minutes))}]"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.partition("\n\n")[0])
    p.add_argument("bench", nargs="+", type=Path, help="bench.py --td7 JSON files, one per task")
    p.add_argument("--json", type=Path, help="also write the table's figures here")
    args = p.parse_args(argv)
    rows, out = [], []
    machine = None
    for path in args.bench:
        bench = json.loads(path.read_text())
        task = bench["settings"]["env"]
        if task not in THRESHOLDS:
            sys.exit(f"{path}: task {task} has no threshold here (one of {', '.join(THRESHOLDS)})")
        machine = machine or bench["machine"]
        threshold = THRESHOLDS[task]
        env_rate = bench.get("env_alone", {}).get("env_steps_per_s")
        if not env_rate:
            sys.exit(f"{path}: no env_alone rate (a bench.py --td7 run of this version writes one)")
        limit = int(gym.spec(task).max_episode_steps)
        for key, label in LABELS.items():
            runs = RUNS.get((task, key))
            rate = bench["train"].get(key, {}).get("env_steps_per_s")
            if not runs or not rate:
                continue
            seeds = []
            for folder in runs:
                hit, last = steps_to(ROOT / "results" / folder, threshold)
                seed: dict[str, Any] = {"run": folder, "steps": hit, "last_step": last}
                if hit is not None:
                    config = run_config(ROOT / "results" / folder)
                    seed["minutes"] = minutes_to(hit, config, rate, env_rate, limit)
                seeds.append(seed)
            minutes = [math.inf if s["steps"] is None else s["minutes"]["total"] for s in seeds]
            cell = ", ".join(
                f"{s['steps'] // 1000}k" if s["steps"] is not None else f"not by {s['last_step'] // 1000}k"
                for s in seeds
            )
            rows.append(
                f"| {task} >= {threshold:.0f} | {label} | {cell} | {rate:.1f} | "
                f"{summary(minutes)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}) |"
            )
            out.append(
                {
                    "task": task,
                    "threshold": threshold,
                    "preset": key,
                    "env_steps_per_s": rate,
                    "env_alone_steps_per_s": env_rate,
                    "time_limit": limit,
                    "seeds": seeds,
                    "minutes": [None if m == math.inf else m for m in minutes],  # None: never got there
                }
            )
    print("| task | preset | env steps to it (each seed) | env-steps/s | minutes, median [range] |")
    print("|---|---|---|---:|---|")
    print("\n".join(rows))
    if machine:
        print(f"\nmachine: {machine.get('cpu')}, {machine.get('usable_cores')} cores")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "rows": out}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
