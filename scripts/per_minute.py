"""Minutes to a score on a CPU, per preset: the committed runs' env steps to the threshold times the
training rate ``benchmarks/bench.py --td7`` measured for each preset on the machine it names.

    python scripts/per_minute.py results/bench-td7-Ant-v5.json results/bench-td7-HalfCheetah-v5.json \\
        results/bench-td7-Humanoid-v5.json [--json results/per_minute.json]

Each bench JSON is one ``bench.py --env ENV --td7 ...`` run (every preset trained one after the other in
that run, on all the machine's cores, one seed, as a user runs ``td3 train``). For each task and preset,
every committed seed's first evaluation at or above the threshold gives its env steps; minutes are those
steps over the preset's measured learning-phase env-steps/s; the median and range are over every seed,
one that never got there counted as never. Not counted: the faster uniform-random
start, the evaluations (10 episodes every 5000 steps) and start-up, so the minutes are of training
alone. A seed that never reached the threshold is shown with the steps it ran.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path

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
        for key, label in LABELS.items():
            runs = RUNS.get((task, key))
            rate = bench["train"].get(key, {}).get("env_steps_per_s")
            if not runs or not rate:
                continue
            seeds = []
            for folder in runs:
                hit, last = steps_to(ROOT / "results" / folder, threshold)
                seeds.append({"run": folder, "steps": hit, "last_step": last})
            minutes = [math.inf if s["steps"] is None else s["steps"] / rate / 60 for s in seeds]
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
