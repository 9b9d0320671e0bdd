"""The summary of a sweep, from the trials' own files (td3.use.stats): per setting, the final return's mean
with a 95% Student-t interval over seeds, the IQM and the paper's statistic. Needs no Ray."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3.errors import RunDirError
from td3.store import checkpoint, rundir
from td3.sweeps.plan import OUTCOMES_FILE, SUMMARY_FILE, read_spec, read_status
from td3.use import stats

SUMMARY_COLUMNS = (
    "env",
    "setting",
    "seeds",
    "seeds_done",
    "final_mean",
    "final_ci95_low",
    "final_ci95_high",
    "final_iqm",
    "best_mean",
    "best_step",
    "success_final_mean",
    "success_ci95_low",
    "success_ci95_high",
    "wall_s_mean",
    "failed",
    "stopped_early",
    "failures",
)


@dataclass
class Summary:
    """One row per (env, setting) of a sweep, in the order of its spec (SUMMARY_COLUMNS)."""

    rows: list[dict[str, Any]]
    waiting: list[str] = field(default_factory=list)  # where each unfinished trial stands, a line each

    @property
    def unfinished(self) -> int:
        """Trials neither complete, failed nor stopped early: what ``td3 sweep --resume DIR`` runs."""
        return sum(r["seeds"] - r["seeds_done"] - r["failed"] - r["stopped_early"] for r in self.rows)

    def table(self) -> str:
        """The summary as aligned text, for the terminal."""
        head = [
            "env",
            "setting",
            "seeds",
            "final (95% CI)",
            "IQM",
            "best (step)",
            "wall s",
            "failed",
            "early",
        ]
        lines = [head]
        for r in self.rows:
            ci = (
                ""
                if math.isnan(r["final_ci95_low"])
                else f" [{r['final_ci95_low']:.1f}, {r['final_ci95_high']:.1f}]"
            )
            best = "" if math.isnan(r["best_mean"]) else f"{r['best_mean']:.1f} ({r['best_step']})"
            lines.append(
                [
                    r["env"],
                    r["setting"],
                    f"{r['seeds_done']}/{r['seeds']}",
                    ("" if math.isnan(r["final_mean"]) else f"{r['final_mean']:.1f}") + ci,
                    "" if math.isnan(r["final_iqm"]) else f"{r['final_iqm']:.1f}",
                    best,
                    f"{r['wall_s_mean']:.0f}" if not math.isnan(r["wall_s_mean"]) else "",
                    str(r["failed"]),
                    str(r["stopped_early"]),
                ]
            )
        if any(not math.isnan(r["success_final_mean"]) for r in self.rows):  # goal envs: the success rate
            head.append("success (95% CI)")
            for line, r in zip(lines[1:], self.rows, strict=True):
                m, lo, hi = r["success_final_mean"], r["success_ci95_low"], r["success_ci95_high"]
                line.append(
                    "" if math.isnan(m) else f"{m:.2f}" + ("" if math.isnan(lo) else f" [{lo:.2f}, {hi:.2f}]")
                )
        widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
        text = ["  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip() for line in lines]
        for r in self.rows:
            if r["failures"]:
                text.append(f"{r['env']} {r['setting']}: {r['failures']}")
        left = self.unfinished
        if left:
            text.append(f"{left} trial(s) not finished: td3 sweep --resume DIR continues them")
            text.extend(f"  {line}" for line in self.waiting)
        return "\n".join(text)


def summarize(out: str | Path) -> Summary:
    """The summary of the sweep in ``out`` from its trials' files; also written to DIR/summary.csv.

    Per (env, setting), over the seeds that completed: the final evaluation's return, mean and 95%
    t-interval over seeds and the interquartile mean; the paper's statistic (max over evaluations of
    the mean over seeds, at the steps every completed seed evaluated); the mean wall time of a seed;
    failed trials with their reasons and trials stopped early by the scheduler.
    """
    from td3.use.plot import read_run

    out = Path(out)
    spec = read_spec(out)
    steps = int(spec["steps"])
    try:
        outcomes = json.loads((out / OUTCOMES_FILE).read_text())
    except (OSError, ValueError):
        outcomes = {}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for t in spec["trials"]:
        groups.setdefault((t["env"], t["setting"]), []).append(t)
    rows, waiting = [], []
    for (env, setting), trials in groups.items():
        done, failures, stopped, walls = [], [], 0, []
        for t in trials:
            run_dir = out / t["dir"]
            status = read_status(run_dir)
            outcome = outcomes.get(t["dir"], {})
            if status.get("status") == "complete" and status.get("step") == steps:
                run = read_run(run_dir)
                done.append(run)
                walls.append(_last_wall(run_dir))
            elif status.get("status") == "failed":
                failures.append(f"s{t['seed']}: {status.get('message', 'failed')}")
            elif outcome.get("outcome") == "error":
                failures.append(f"s{t['seed']}: {outcome.get('reason', 'error')}")
            elif status.get("status") == "interrupted" and "stopped early" in status.get("message", ""):
                stopped += 1
            else:
                waiting.append(f"{env} {setting} s{t['seed']}: {_where(run_dir, status)}")
        finals = [float(r.returns[-1]) for r in done]
        mean, low, high = stats.t_interval(finals)
        won = [_final_success(r.path) for r in done]  # goal envs: the final evaluation's success rate
        won_mean, won_low, won_high = stats.t_interval([w for w in won if w is not None])
        won_low, won_high = (float(np.clip(x, 0.0, 1.0)) for x in (won_low, won_high))  # a rate's interval
        best, best_step = stats.best_mean(done) if done else (math.nan, -1)
        rows.append(
            {
                "env": env,
                "setting": setting,
                "seeds": len(trials),
                "seeds_done": len(done),
                "final_mean": mean,
                "final_ci95_low": low,
                "final_ci95_high": high,
                "final_iqm": stats.iqm(finals),
                "best_mean": best,
                "best_step": best_step,
                "success_final_mean": won_mean,
                "success_ci95_low": won_low,
                "success_ci95_high": won_high,
                "wall_s_mean": float(np.mean(walls)) if walls else math.nan,
                "failed": len(failures),
                "stopped_early": stopped,
                "failures": "; ".join(failures),
            }
        )
    summary = Summary(rows, waiting)
    text = io.StringIO()
    writer = csv.DictWriter(text, SUMMARY_COLUMNS)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    rundir.write_atomic(out / SUMMARY_FILE, text.getvalue())
    return summary


def _where(run_dir: Path, status: dict[str, Any]) -> str:
    """Where an unfinished trial stands: its state and last step, and the checkpoint it resumes from."""
    if not status:
        return "not started"
    state, step = str(status.get("status", "?")), status.get("step")
    gone = state == "running" and rundir.writer_alive(run_dir) is False
    at = f"{'stopped' if gone else state} at step {step}" if isinstance(step, int) else state
    resume = checkpoint.latest_step(run_dir / "checkpoints")
    return (
        at
        + (" (its process is gone)" if gone else "")
        + ("; no checkpoint: starts over" if resume is None else f"; resumes from step {resume}")
    )


def _final_success(run_dir: Path) -> float | None:
    """The last evaluation's success rate of a goal env's run; None for other runs."""
    from td3.use.plot import read_run

    try:
        return float(read_run(run_dir, "success").returns[-1])
    except RunDirError:
        return None


def _last_wall(run_dir: Path) -> float:
    from td3.use.plot import read_csv_rows

    rows = read_csv_rows(run_dir / "eval.csv") or []
    try:
        return float(rows[-1]["wall_s"])
    except (IndexError, KeyError, ValueError, TypeError):
        return math.nan
