"""Training for a fixed wall-clock budget, and what such a run measured (playground_wallclock.py and
gpu_playground.py build on it).

A budget run is an ordinary td3 run directory, trained by td3's own loops (``playground:TASK``: the
vectorized loop, td3.training.vector; any other id, e.g. ``playground-gym:TASK``: the classic loop,
td3.training.classic).
Its clock is the run's own: eval.csv's ``wall_s``, which starts with the training loop, so JIT compiles
and evaluations count and importing and loading the env do not. The run is stopped at the budget the
way Ctrl-C stops it: a timer, started at the step-0 evaluation for the time left, sends this process
SIGTERM, which the loop answers at its next step boundary (classic: the env step; vectorized: the end
of the chunk in flight) with a checkpoint and status ``interrupted`` (``td3 train --resume`` continues
it). Evaluations keep their config's cadence (``eval_every`` env steps); the return reached is that of
the latest evaluation finished within the budget.

One run as a command (what playground_wallclock.py starts, one process per loop)::

    python benchmarks/wallclock.py --env playground:CheetahRun --preset fast-cpu --budget 1800 \\
        --out runs/wall/vector --json runs/wall/vector.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

STEPS_CAP = 1_000_000_000  # the steps the loop is given: the budget ends the run long before (int32-safe)
BOOKKEEPING = {"checkpoint_every": 0}  # one checkpoint, at the stop: a vectorized checkpoint holds the buffer


class BudgetStop:
    """``on_evaluation`` for td3's Hooks: at the first evaluation, a timer for what is left of ``budget_s``
    on the run's clock (read back from eval.csv); at any evaluation past the budget, the stop at once.
    ``echo``: print one line per evaluation (the loop's own progress would count down to STEPS_CAP)."""

    def __init__(self, run_dir: Path, budget_s: float, echo: bool = False) -> None:
        self.run_dir, self.budget_s, self.echo = run_dir, budget_s, echo
        self._timer: threading.Timer | None = None
        self._sent = threading.Event()

    def _stop(self) -> None:
        if not self._sent.is_set():
            self._sent.set()
            os.kill(os.getpid(), signal.SIGTERM)  # the loop's _StopFlag: checkpoint, then return

    def on_evaluation(self, step: int, returns: Any) -> None:
        wall = latest_wall_s(self.run_dir)
        if self.echo:
            print(
                f"{wall:7.1f} s  step {step:>12,}  eval {returns.mean():9.1f} +- {returns.std():.1f}",
                flush=True,
            )
        if wall >= self.budget_s:
            self._stop()
        elif self._timer is None:
            self._timer = threading.Timer(self.budget_s - wall, self._stop)
            self._timer.daemon = True
            self._timer.start()

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()

    @property
    def stopped(self) -> bool:
        return self._sent.is_set()


def latest_wall_s(run_dir: Path) -> float:
    from td3.store.logs import read_csv

    rows = read_csv(run_dir / "eval.csv")
    return float(rows[-1]["wall_s"]) if rows else 0.0


def train_for(
    env_id: str,
    preset_name: str,
    sets: dict[str, Any],
    budget_s: float,
    out: Path,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """Train on ``env_id`` with the preset plus ``sets`` until ``budget_s`` wall seconds; the run dir.

    ``progress``: one line per evaluation (wall seconds, step, return)."""
    from td3.agent.config import preset
    from td3.envs.ids import PLAYGROUND_PREFIX
    from td3.training import run as loop
    from td3.training import vector

    config = preset(preset_name, env_id, **{**BOOKKEEPING, **sets})
    train = vector.train if env_id.startswith(PLAYGROUND_PREFIX) else loop.train
    stop = BudgetStop(out, budget_s, echo=progress)
    try:
        result = train(
            env_id,
            config,
            steps=STEPS_CAP,
            seed=seed,
            preset_name=preset_name,
            out=out,
            progress=False,
            hooks=loop.Hooks(on_evaluation=stop.on_evaluation),
        )
    finally:
        stop.cancel()
    if not result.interrupted:
        raise RuntimeError(f"{out} ended before its budget at step {result.steps}")
    return out


def measure(run_dir: Path, budget_s: float) -> dict[str, Any]:
    """What a budget run did, from its run directory: rates over the whole run and its evaluations."""
    import jax

    from td3.store import checkpoint, rundir
    from td3.store.logs import read_csv

    record = rundir.read_config(run_dir)
    groups, meta = checkpoint.load(run_dir / "checkpoints", only=("state",))
    updates = int(groups["state"][".step"])  # TrainState.step: critic updates done
    steps, elapsed = int(meta["step"]), float(meta["elapsed_s"])
    rows = [
        {
            "step": int(r["step"]),
            "wall_s": float(r["wall_s"]),
            "return_mean": float(r["return_mean"]),
            "return_std": float(r["return_std"]),
        }
        for r in read_csv(run_dir / "eval.csv")
    ]
    within = [r for r in rows if r["wall_s"] <= budget_s] or rows[:1]
    later = [r for r in rows if r["step"] > 0]
    steady = None  # too few evaluations to tell
    if len(later) >= 2 and later[-1]["wall_s"] > later[0]["wall_s"]:
        rate = (later[-1]["step"] - later[0]["step"]) / (later[-1]["wall_s"] - later[0]["wall_s"])
        steady = round(rate, 1)
    return {
        "run_dir": str(run_dir),
        "env_id": record["env_id"],
        "loop": record.get("loop", "classic"),
        "preset": record["preset"],
        "seed": record["seed"],
        "config": record["config"],
        "device": str(jax.devices()[0]),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "budget_s": budget_s,
        "elapsed_s": round(elapsed, 1),
        "env_steps": steps,
        "updates": updates,
        # Over the whole run: compiles, evaluations and the random start included.
        "env_steps_per_s": round(steps / elapsed, 1),
        "updates_per_s": round(updates / elapsed, 1),
        # From the first evaluation after step 0 to the last: compiles excluded, evaluations included.
        "steady_env_steps_per_s": steady,
        "evaluations": rows,
        "return_at_budget": within[-1]["return_mean"],
        "return_at_budget_wall_s": within[-1]["wall_s"],
        "best_return": max(r["return_mean"] for r in within),
    }


def machine() -> dict[str, Any]:
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()}


def parse_sets(pairs: list[str]) -> dict[str, Any]:
    from td3.agent.config import parse_overrides

    return parse_overrides(pairs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Train one td3 run for a wall-clock budget; write what it did.")
    p.add_argument("--env", required=True, help="playground:TASK (vectorized loop) or any td3 env id")
    p.add_argument("--preset", required=True)
    p.add_argument("--set", dest="sets", action="append", default=[], help="field=value (repeatable)")
    p.add_argument("--budget", type=float, required=True, help="wall-clock seconds of training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="the run directory (must not exist)")
    p.add_argument("--json", type=Path, required=True, help="where to write the measurement")
    p.add_argument("--progress", action="store_true", help="one line per evaluation")
    args = p.parse_args(argv)
    from td3.errors import TD3Error

    try:
        tick = time.perf_counter()
        train_for(
            args.env, args.preset, parse_sets(args.sets), args.budget, args.out, args.seed, args.progress
        )
        result = measure(args.out, args.budget)
        result["process_s"] = round(time.perf_counter() - tick, 1)  # with env loading and the last save
    except TD3Error as err:
        print(f"wallclock: error: {err}", file=sys.stderr)
        return 2
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
