"""Print the README's per-task results over seeds from run directories (issue 15's table).

    python scripts/seed_table.py [DIR ...]          # default: results

Every run directory below the given folders (plain runs and sweeps alike) is grouped by env and setting
(the preset plus any changed field, as ``td3 plot`` labels it). A seed found twice in a group (a short
early run and a longer later one) counts once, by its longest run. Per group, from each run's eval.csv:

- at 500k and at 1M: each seed's evaluation return, and the mean over the seeds that got there with its
  95% Student-t interval (td3.use.stats.t_interval; none for one seed);
- "last 5 <= 500k": per seed the mean of its last five evaluations up to 500k (480k-500k), the measure
  the bfloat16 decision of issue 15 is taken on, and the mean over seeds with its interval;
- the paper's statistic: the max over evaluation steps <= 1M of the mean over the seeds that reached
  1M (Fujimoto et al. 2018, Table 1, over 10 seeds there).

Runs of the td7 preset get a table of their own below (the TD7 issue's): per task, each seed's
evaluation return at 300k and the mean with its interval, td3's TD3 (fujimoto) runs of the task at 300k,
TD7's paper at 300k (Gym v4 there), and per seed the env step and wall-clock time of the first evaluation
at or above the issue's goal (Ant 3000, Humanoid 5000), for td7 and for TD3. A td7 setting with changed
fields (bfloat16 matmuls, an ablation) gets rows of its own, its env followed by the setting. The
published numbers come from td3.use.published.

Below the first table, issue 15's bfloat16 rule, fixed before the runs: on Ant-v5 and on HalfCheetah-v5, the
"last 5 <= 500k" mean over seeds 0-2 with bfloat16 matmuls against float32's; if on both tasks the
bfloat16 mean is at least 90% of the float32 mean and the two 95% intervals overlap, the default becomes
``matmul_dtype="auto"``, otherwise float32 stays. A task fails once it has seeds 0-2 of both; the
decision is "pending" until a task fails or both pass. Issue 55's rule for td7 follows, the same way on
td7's return at 300k over seeds 0-2 (td7 with bfloat16 matmuls against td7 in float32).
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from td3.errors import TD3Error
from td3.use.plot import Run, find_runs, read_run
from td3.use.published import (
    TD3_CURVES_500K,
    TD3_ELSEWHERE,
    TD3_TABLE1,
    TD7_300K,
    TD7_300K_APPROXIMATE,
    task_name,
)
from td3.use.stats import best_mean, t_interval


def markdown(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table: the header row, its rule, one line a row (each as long as the header)."""
    for row in rows:
        assert len(row) == len(head), (head, row)
    lines = ["| " + " | ".join(cells) + " |" for cells in [head, *rows]]
    return "\n".join([lines[0], "|" + "---|" * len(head), *lines[1:]])


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _paper(paper: tuple[float, float] | None) -> str:
    """Table 1's mean +- std, with Reacher's decimals."""
    if paper is None:
        return "-"
    digits = 2 if abs(paper[0]) < 100 else 0
    return f"{paper[0]:.{digits}f} +- {paper[1]:.{digits}f}"


def _value_at(run: Run, step: int) -> float:
    hits = np.nonzero(run.steps == step)[0]
    return float(run.returns[hits[-1]]) if hits.size else math.nan


def _last5(run: Run, step: int = 500_000) -> float:
    wanted = [step - 5_000 * k for k in range(5)]
    values = [_value_at(run, s) for s in wanted]
    return float(np.mean(values)) if not any(math.isnan(v) for v in values) else math.nan


def _digits(values: list[float]) -> int:
    """Decimals that show a task's differences: 2 for returns below 100 in size (Reacher's), else 0."""
    got = [abs(v) for v in values if not math.isnan(v)]
    return 2 if got and max(got) < 100 else 0


def _fmt(values: list[float]) -> str:
    got = [v for v in values if not math.isnan(v)]
    if not got:
        return "-"
    d = _digits(got)
    mean, low, high = t_interval(got)
    if len(got) == 1:
        return f"{mean:.{d}f} (1 seed)"
    return f"{mean:.{d}f} [{low:.{d}f}, {high:.{d}f}] (n={len(got)})"


def _per_seed(runs: list[Run], values: list[float]) -> str:
    d = _digits(values)
    shown = [f"s{r.seed} {v:.{d}f}" for r, v in zip(runs, values, strict=True) if not math.isnan(v)]
    return ", ".join(shown) or "-"


def groups(roots: list[Path]) -> dict[tuple[str, str], list[Run]]:
    by_key: dict[tuple[str, str], dict[int, Run]] = defaultdict(dict)
    for root in roots:
        for path in find_runs(root):
            try:
                run = read_run(path)
            except TD3Error:
                continue
            seeds = by_key[(run.env_name, run.setting)]
            old = seeds.get(run.seed)
            if old is None or run.steps.max() > old.steps.max():
                seeds[run.seed] = run
    return {k: [v[s] for s in sorted(v)] for k, v in sorted(by_key.items())}


def main(argv: list[str]) -> int:
    roots = [Path(a) for a in argv] or [Path("results")]
    rows = []
    for (env, setting), runs in groups(roots).items():
        if setting.startswith("td7"):
            continue  # TD7's own table, at 300k
        task = task_name(env)
        at500 = [_value_at(r, 500_000) for r in runs]
        at1m = [_value_at(r, 1_000_000) for r in runs]
        last5 = [_last5(r) for r in runs]
        full = [r for r, v in zip(runs, at1m, strict=True) if not math.isnan(v)]
        if full:
            best, step = best_mean(full)
            paper_stat = f"{best:.{_digits([best])}f} at {step // 1000}k (n={len(full)})"
        else:
            paper_stat = "-"
        paper = TD3_TABLE1.get(task)
        rows.append(
            [
                env,
                setting,
                ", ".join(str(r.seed) for r in runs),
                _per_seed(runs, at500),
                _fmt(at500),
                _fmt(last5),
                _per_seed(runs, at1m),
                _fmt(at1m),
                paper_stat,
                _paper(paper),
                _number(TD3_CURVES_500K.get(task)),
                TD3_ELSEWHERE.get(task, "-"),
            ]
        )
    head = [
        "env",
        "setting",
        "seeds",
        "500k per seed",
        "500k mean [95% CI]",
        "last 5 <= 500k",
        "1M per seed",
        "1M mean [95% CI]",
        "max over evals of the mean (paper's statistic)",
        "paper Table 1 (10 seeds)",
        "paper at 500k",
        "other published TD3 (CleanRL: 1M, v4)",
    ]
    print(markdown(head, rows))
    print()
    found = groups(roots)
    for rule in RULES:
        print(bf16_rule(found, rule))
    td7 = td7_table(found)
    if td7:
        print()
        print(td7)
    return 0


TD7_STEP = 300_000
BF16_TASKS = ("Ant-v5", "HalfCheetah-v5")
BF16_SEEDS = (0, 1, 2)


@dataclass(frozen=True)
class DtypeRule:
    """A bfloat16-default rule fixed before its runs: on each of BF16_TASKS, the measure over seeds 0-2
    with bfloat16 matmuls at least 90% of float32's mean, and the two 95% t-intervals overlapping."""

    title: str
    float32: str  # the float32 setting's name, as td3 plot labels it
    measure_name: str
    measure: Callable[[Run], float]
    step: int  # the step every seed must have reached
    passes_to: str  # the default when both tasks pass


RULES = (
    DtypeRule("issue 15, TD3", "fujimoto", "last 5 <= 500k", _last5, 500_000, 'matmul_dtype="auto" for TD3'),
    DtypeRule(
        "issue 55, td7",
        "td7",
        "at 300k",
        lambda run: _value_at(run, TD7_STEP),
        TD7_STEP,
        'matmul_dtype="auto" for td7',
    ),
)


def bf16_rule(found: dict[tuple[str, str], list[Run]], rule: DtypeRule = RULES[0]) -> str:
    """A rule's decision on the default matmul dtype, from seeds 0-2 of both settings on both tasks."""
    lines, passes = (
        [
            f"bfloat16 rule, {rule.title} ({rule.measure_name}, seeds 0-2; "
            "bf16 >= 90% of f32 and intervals overlap):"
        ],
        [],
    )
    for env in BF16_TASKS:
        measured = {}
        for name, setting in (
            ("float32", rule.float32),
            ("bfloat16", f"{rule.float32}, matmul_dtype=bfloat16"),
        ):
            runs = {r.seed: r for r in found.get((env, setting), [])}
            values = [rule.measure(runs[s]) if s in runs else math.nan for s in BF16_SEEDS]
            measured[name] = values
        if any(math.isnan(v) for vs in measured.values() for v in vs):
            got = {k: sum(not math.isnan(v) for v in vs) for k, vs in measured.items()}
            lines.append(
                f"  {env}: pending (seeds at {rule.step // 1000}k: "
                f"float32 {got['float32']}/3, bfloat16 {got['bfloat16']}/3)"
            )
            passes.append(None)
            continue
        (m32, lo32, hi32), (m16, lo16, hi16) = (
            t_interval(measured["float32"]),
            t_interval(measured["bfloat16"]),
        )
        ratio, overlap = m16 / m32, lo16 <= hi32 and lo32 <= hi16
        ok = ratio >= 0.9 and overlap
        passes.append(ok)
        verdict = "pass" if ok else "fail"
        lines.append(
            f"  {env}: float32 {m32:.0f} [{lo32:.0f}, {hi32:.0f}], "
            f"bfloat16 {m16:.0f} [{lo16:.0f}, {hi16:.0f}]: ratio {ratio:.2f}, "
            f"intervals {'overlap' if overlap else 'do not overlap'} -> {verdict}"
        )
    failed = [env for env, ok in zip(BF16_TASKS, passes, strict=True) if ok is False]
    if failed:  # the rule needs both tasks to pass, so one failure decides it
        pending = " (the other task's runs complete the record)" if None in passes else ""
        lines.append(f"  decision: keep float32 (fails on {', '.join(failed)}){pending}")
    elif None in passes:
        lines.append("  decision: pending")
    else:
        lines.append(f"  decision: {rule.passes_to}")
    return "\n".join(lines)


# The wall-clock goals of the TD7 issue: the first evaluation at or above these returns.
THRESHOLDS = {"Ant": 3000.0, "Humanoid": 5000.0}


def first_reaching(run: Run, threshold: float) -> tuple[int, float] | None:
    """(env step, wall seconds) of the run's first evaluation whose mean is at least ``threshold``."""
    hits = np.nonzero(run.returns >= threshold)[0]
    if not hits.size:
        return None
    wall = math.nan if run.wall_s is None else float(run.wall_s[hits[0]])
    return int(run.steps[hits[0]]), wall


def _reaching(runs: list[Run], threshold: float) -> str:
    shown = []
    for run in runs:
        hit = first_reaching(run, threshold)
        if hit is not None:
            shown.append(f"s{run.seed} {hit[0] // 1000}k / {hit[1] / 60:.0f} min")
        else:
            shown.append(f"s{run.seed} not by {int(run.steps.max()) // 1000}k")
    return ", ".join(shown) or "-"


def td7_table(found: dict[tuple[str, str], list[Run]]) -> str:
    """The TD7 issue's table: per task with td7 runs, the return at 300k of td7 and of td3's TD3
    (fujimoto, float32) beside TD7's paper, and when each seed first reached the wall-clock goal."""
    head = [
        "env",
        "td7 300k per seed",
        "td7 300k mean [95% CI]",
        "TD3 (fujimoto) 300k mean [95% CI]",
        "TD7 paper 300k (v4)",
        "first eval >= goal, td7: step / wall",
        "TD3: step / wall",
    ]
    rows = []
    for (env, setting), runs in found.items():
        if not setting.startswith("td7"):
            continue  # td7 itself, and td7 with changed fields (bfloat16, an ablation) as rows of their own
        task = task_name(env)
        td7 = [_value_at(r, TD7_STEP) for r in runs]
        td3_runs = found.get((env, "fujimoto"), [])
        td3 = [_value_at(r, TD7_STEP) for r in td3_runs]
        paper = TD7_300K.get(task)
        paper_text = "-" if paper is None else ("~" if task in TD7_300K_APPROXIMATE else "") + f"{paper:.0f}"
        goal = THRESHOLDS.get(task)
        rows.append(
            [
                env if setting == "td7" else f"{env} ({setting})",
                _per_seed(runs, td7),
                _fmt(td7),
                _fmt(td3),
                paper_text,
                f"{goal:.0f}: {_reaching(runs, goal)}" if goal is not None else "-",
                _reaching(td3_runs, goal) if goal is not None else "-",
            ]
        )
    return markdown(head, rows) if rows else ""


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
