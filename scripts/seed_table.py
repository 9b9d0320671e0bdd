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

Below the table, issue 15's bfloat16 rule, fixed before the runs: on Ant-v5 and on HalfCheetah-v5, the
"last 5 <= 500k" mean over seeds 0-2 with bfloat16 matmuls against float32's; if on both tasks the
bfloat16 mean is at least 90% of the float32 mean and the two 95% intervals overlap, the default becomes
``matmul_dtype="auto"``, otherwise float32 stays. A task fails once it has seeds 0-2 of both; the
decision is "pending" until a task fails or both pass.
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from td3.errors import TD3Error
from td3.use.plot import Run, find_runs, read_run
from td3.use.stats import best_mean, t_interval

# Fujimoto et al. 2018: Table 1 (max over evaluations of the mean over 10 seeds, 1M steps, v1 envs,
# mean +- std over seeds) and the mean of the authors' published curves at 500k steps.
PAPER_TABLE1 = {
    "Ant": (4372.44, 1000.33),
    "HalfCheetah": (9636.95, 859.07),
    "Hopper": (3564.07, 114.74),
    "Walker2d": (4682.82, 539.64),
}
PAPER_500K = {"Ant": 2890, "HalfCheetah": 8445, "Hopper": 2933, "Walker2d": 4196}
# CleanRL's TD3 at 1M steps (v4 envs, returns of training episodes, so not quite like with like).
CLEANRL = {"HalfCheetah": "9583", "Hopper": "3135", "Walker2d": "4058"}


def _value_at(run: Run, step: int) -> float:
    hits = np.nonzero(run.steps == step)[0]
    return float(run.returns[hits[-1]]) if hits.size else math.nan


def _last5(run: Run, step: int = 500_000) -> float:
    wanted = [step - 5_000 * k for k in range(5)]
    values = [_value_at(run, s) for s in wanted]
    return float(np.mean(values)) if not any(math.isnan(v) for v in values) else math.nan


def _fmt(values: list[float]) -> str:
    got = [v for v in values if not math.isnan(v)]
    if not got:
        return "-"
    mean, low, high = t_interval(got)
    if len(got) == 1:
        return f"{mean:.0f} (1 seed)"
    return f"{mean:.0f} [{low:.0f}, {high:.0f}] (n={len(got)})"


def _per_seed(runs: list[Run], values: list[float]) -> str:
    shown = [f"s{r.seed} {v:.0f}" for r, v in zip(runs, values, strict=True) if not math.isnan(v)]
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
        task = env.split("-")[0]
        at500 = [_value_at(r, 500_000) for r in runs]
        at1m = [_value_at(r, 1_000_000) for r in runs]
        last5 = [_last5(r) for r in runs]
        full = [r for r, v in zip(runs, at1m, strict=True) if not math.isnan(v)]
        if full:
            best, step = best_mean(full)
            paper_stat = f"{best:.0f} at {step // 1000}k (n={len(full)})"
        else:
            paper_stat = "-"
        paper = PAPER_TABLE1.get(task)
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
                f"{paper[0]:.0f} +- {paper[1]:.0f}" if paper else "-",
                str(PAPER_500K.get(task, "-")),
                CLEANRL.get(task, "-"),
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
        "CleanRL",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print()
    print(bf16_rule(groups(roots)))
    return 0


BF16_TASKS = ("Ant-v5", "HalfCheetah-v5")
BF16_SEEDS = (0, 1, 2)


def bf16_rule(found: dict[tuple[str, str], list[Run]]) -> str:
    """Issue 15's decision on the default matmul dtype, from seeds 0-2 of both settings on both tasks."""
    lines, passes = (
        ["bfloat16 rule (last 5 <= 500k, seeds 0-2; bf16 >= 90% of f32 and intervals overlap):"],
        [],
    )
    for env in BF16_TASKS:
        measured = {}
        for name, setting in (("float32", "fujimoto"), ("bfloat16", "fujimoto, matmul_dtype=bfloat16")):
            runs = {r.seed: r for r in found.get((env, setting), [])}
            values = [_last5(runs[s]) if s in runs else math.nan for s in BF16_SEEDS]
            measured[name] = values
        if any(math.isnan(v) for vs in measured.values() for v in vs):
            got = {k: sum(not math.isnan(v) for v in vs) for k, vs in measured.items()}
            lines.append(
                f"  {env}: pending (seeds at 500k: float32 {got['float32']}/3, bfloat16 {got['bfloat16']}/3)"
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
        lines.append("  decision: matmul_dtype=auto")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
