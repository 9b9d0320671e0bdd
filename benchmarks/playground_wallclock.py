"""Equal wall-clock: the vectorized loop against the classic loop on one MuJoCo Playground task.

    python benchmarks/playground_wallclock.py                     # CheetahRun, 1800 s each, both at once
    python benchmarks/playground_wallclock.py --budget 600 --schedule sequential --out runs/wall

Needs the extra: pip install -e ".[playground]". Trains ``--env`` (default playground:CheetahRun) for
``--budget`` wall-clock seconds (default 1800) twice, each an ordinary td3 run directory under ``--out``:

- ``vector/``: the vectorized loop (td3.training.vector) on ``playground:TASK``, preset ``--preset`` (default
  fast-cpu), plus ``--vector-set`` changes;
- ``classic/``: the classic single-env loop (td3.training.classic) on ``playground-gym:TASK``, the same task
  one env at a time through td3.envs.bridge, preset ``--classic-preset`` (default fujimoto), plus
  ``--classic-set``.

``--schedule parallel`` (default) runs both at once, each pinned to one core of its own (``--cores``,
default the first two this process may use) with one XLA thread; ``sequential`` runs one after the
other, each on all of ``--cores``. Both legs get ``checkpoint_every=0`` (one checkpoint, at the stop)
and the classic leg ``eval_every=10000`` unless set otherwise: an evaluation is 10 episodes of 1000
single-env MJX steps (~25 s on a 2-core CPU), so at the preset's 5000 it would eat a third of the
classic loop's time; the vectorized loop evaluates its episodes side by side in one compiled scan.

The budget is measured on each run's own clock (eval.csv's wall_s: from the start of its training
loop, so JIT compiles and evaluations count; see wallclock.py). Writes ``--out``/summary.json (both
measurements: env-steps/s, updates/s, every evaluation with its wall_s, the return at the budget),
``--out``/return_vs_wallclock.png (td3.use.plot against wall-clock time, both loops) and prints a markdown
table for the docs. Each leg's output goes to ``--out``/<leg>.log.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
CLASSIC_DEFAULTS = {"eval_every": 10_000}


def leg_command(
    env_id: str, preset: str, sets: dict[str, Any], args: argparse.Namespace, leg: str
) -> list[str]:
    pairs = [f"{k}={_shown(v)}" for k, v in sets.items()]
    return [
        sys.executable,
        str(HERE / "wallclock.py"),
        "--env",
        env_id,
        "--preset",
        preset,
        *[x for pair in pairs for x in ("--set", pair)],
        "--budget",
        str(args.budget),
        "--seed",
        str(args.seed),
        "--out",
        str(args.out / leg),
        "--json",
        str(args.out / f"{leg}.json"),
        "--progress",
    ]


def _shown(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


def start(cmd: list[str], cores: list[int], log: Path) -> subprocess.Popen:
    """The leg's process on ``cores`` (set before it imports anything), one XLA thread per core."""
    from td3.training.parallel import SINGLE_THREAD_XLA

    env = dict(os.environ)
    if len(cores) == 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_XLA).strip()
    with open(log, "wb") as f:
        return subprocess.Popen(
            cmd,
            env=env,
            stdout=f,
            stderr=subprocess.STDOUT,
            preexec_fn=lambda: os.sched_setaffinity(0, cores),
        )


def table(results: dict[str, dict[str, Any]], budget: float) -> str:
    lines = [
        f"| loop | env | preset | env-steps/s | updates/s | env steps | updates | return at {budget:g} s "
        "(eval at s) | best eval |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for leg, r in results.items():
        lines.append(
            f"| {leg} | {r['env_id']} | {r['preset']} | {r['env_steps_per_s']:,.0f} "
            f"| {r['updates_per_s']:,.1f} "
            f"| {r['env_steps']:,} | {r['updates']:,} | {r['return_at_budget']:.1f} "
            f"({r['return_at_budget_wall_s']:.0f}) | {r['best_return']:.1f} |"
        )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="playground:CheetahRun", help="playground:TASK")
    p.add_argument("--budget", type=float, default=1800.0, help="wall-clock seconds of training per loop")
    p.add_argument("--preset", default="fast-cpu", help="preset of the vectorized loop")
    p.add_argument("--classic-preset", default="fujimoto", help="preset of the classic loop")
    p.add_argument("--vector-set", action="append", default=[], help="field=value for the vectorized loop")
    p.add_argument("--classic-set", action="append", default=[], help="field=value for the classic loop")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--schedule", choices=("parallel", "sequential"), default="parallel")
    p.add_argument("--cores", default=None, help="cores to use, e.g. 0,1 [default: the first two allowed]")
    p.add_argument("--out", type=Path, default=None, help="[default: runs/playground_wallclock__<time>]")
    args = p.parse_args()

    from td3.agent.config import parse_overrides
    from td3.envs.ids import PLAYGROUND_PREFIX, gym_env_id
    from td3.errors import TD3Error
    from td3.use.plot import plot_runs

    try:
        if not args.env.startswith(PLAYGROUND_PREFIX):
            raise SystemExit(f"playground_wallclock: error: --env must be playground:TASK, got {args.env!r}")
        vector_sets = parse_overrides(args.vector_set)
        classic_sets = {**CLASSIC_DEFAULTS, **parse_overrides(args.classic_set)}
    except TD3Error as err:
        raise SystemExit(f"playground_wallclock: error: {err}") from None
    allowed = sorted(os.sched_getaffinity(0))
    cores = [int(c) for c in args.cores.split(",")] if args.cores else allowed[:2]
    if args.schedule == "parallel" and len(cores) < 2:
        raise SystemExit("playground_wallclock: error: --schedule parallel needs two cores; use sequential")
    if args.out is None:
        args.out = Path("runs") / f"playground_wallclock__{time.strftime('%Y%m%d-%H%M%S')}"
    if args.out.exists() and any(args.out.iterdir()):
        raise SystemExit(f"playground_wallclock: error: {args.out} already holds files; choose another --out")
    args.out.mkdir(parents=True, exist_ok=True)

    legs = {
        "vector": (leg_command(args.env, args.preset, vector_sets, args, "vector"), cores[:1]),
        "classic": (
            leg_command(gym_env_id(args.env), args.classic_preset, classic_sets, args, "classic"),
            cores[1:2],
        ),
    }
    if args.schedule == "sequential":
        legs = {leg: (cmd, cores) for leg, (cmd, _) in legs.items()}
    tick = time.perf_counter()
    codes: dict[str, int] = {}
    if args.schedule == "parallel":
        procs = {leg: start(cmd, c, args.out / f"{leg}.log") for leg, (cmd, c) in legs.items()}
        codes = {leg: proc.wait() for leg, proc in procs.items()}
    else:
        for leg, (cmd, c) in legs.items():
            codes[leg] = start(cmd, c, args.out / f"{leg}.log").wait()
    failed = [leg for leg, code in codes.items() if code != 0]
    if failed:
        for leg in failed:
            tail = (args.out / f"{leg}.log").read_text(errors="replace").strip().splitlines()[-1:]
            print(
                f"playground_wallclock: {leg} failed (exit {codes[leg]}): {' '.join(tail)}", file=sys.stderr
            )
        return 1
    results = {leg: json.loads((args.out / f"{leg}.json").read_text()) for leg in legs}
    task = args.env.removeprefix(PLAYGROUND_PREFIX)
    png = plot_runs(
        [args.out / leg for leg in legs],
        args.out / "return_vs_wallclock.png",
        x="wall",
        title=f"{task}: vectorized vs classic loop, {args.budget:g} s each",
    )
    summary = {
        "env": args.env,
        "budget_s": args.budget,
        "schedule": args.schedule,
        "cores": {leg: c for leg, (_, c) in legs.items()},
        "total_s": round(time.perf_counter() - tick, 1),
        "runs": results,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table(results, args.budget))
    print(f"\nwrote {args.out / 'summary.json'} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
