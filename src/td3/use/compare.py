"""``td3 compare``: groups of runs compared over tasks with rliable (Agarwal et al., NeurIPS 2021).

A group is one setting trained on one or more tasks: a sweep directory, a folder of run directories, or
a comma-separated set of them, optionally named (``float32=DIR,DIR``). Every group must hold the same
tasks (envs), at least two runs of each, the same number of runs of every task, each seed once, and one
setting per task (the preset and changed fields, as ``td3 plot`` labels runs).

Each run's score on its task: the mean of its last ``last`` evaluation returns at or before the task's
step (by default the last step that every run of the task, in every group, evaluated), normalized as
(return - low) / (reference - low). The reference is Table 1's TD3 score (Fujimoto et al. 2018: 1M
steps, v1 tasks; low 0) for the tasks that table lists, or one the user gives (``TASK=HIGH`` or
``TASK=LOW:HIGH``), so 1 means "as good as the reference". A group's scores are a (runs x tasks)
matrix, as rliable takes them.

What rliable computes, and td3 takes from it:

- the aggregate metrics (``rliable.metrics``): the IQM (the mean of the middle 50% of all runs' scores),
  the mean and median of the per-task mean scores, and the optimality gap (how far the scores fall below
  1, on average, scores above 1 counting as 1);
- their 95% stratified bootstrap intervals (``rliable.library.StratifiedBootstrap``, percentile method:
  each task's runs resampled with replacement, task by task);
- the probability of improvement of a group X over a group Y (``metrics.probability_of_improvement``:
  per task P(score of a run of X > score of a run of Y), ties counting half, averaged over tasks), with
  its interval from ``StratifiedIndependentBootstrap`` (the two groups resampled independently);
- the performance profile (``rliable.library.score_distributions``: the fraction of runs scoring above
  tau), with a stratified bootstrap band.

Beside them, per task and group, the paper's statistic (Fujimoto et al. 2018, Table 1): the max over
evaluations (up to the task's step) of the mean over seeds (``td3.use.stats.best_mean``).

One departure: rliable 1.2's bootstraps draw their resamples from numpy's global random state and ignore
their ``random_state`` (``update_indices`` calls ``np.random.choice``), so the intervals change from call
to call. td3 subclasses them to draw the same resamples from the bootstrap's own Generator, seeded by
``seed`` (arch's ``generator``): the same seed gives the same intervals, a group's intervals do not
depend on the other groups, and numpy's global random state is never touched.

rliable (with its bootstrap engine arch) and matplotlib are imported inside the functions that need them
(the ``compare`` extra: ``pip install -e ".[compare]"``), so ``import td3`` stays light.
"""

from __future__ import annotations

import functools
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3.errors import CompareError
from td3.store.rundir import write_atomic
from td3.use import stats
from td3.use.plot import Run, find_runs, read_run
from td3.use.published import TD3_TABLE1, task_name

INSTALL = 'pip install -e ".[compare]"'
# Table 1's TD3 scores (td3.use.published) for the tasks whose score is positive: Reacher's, -3.60, is
# negative; give it as --ref Reacher-v5=LOW:HIGH with a low score of your own.
TABLE1 = {task: mean for task, (mean, _) in TD3_TABLE1.items() if mean > 0}
TABLE1_SOURCE = "Table 1"
METRICS = ("IQM", "mean", "median", "optimality gap")
MIN_RUNS = 2  # per task and group: one run gives a bootstrap interval of width zero, which says nothing
MIN_REPS = 100
CONFIDENCE = 0.95
PROFILE_POINTS = 51  # taus of the performance profile, besides every run's own score
FEW_RUNS = 10  # below this many runs per task, the table says that the intervals are wide


@dataclass(frozen=True)
class Reference:
    """A task's normalization: ``(return - low) / (high - low)``, so ``low`` scores 0 and ``high`` 1."""

    high: float
    low: float = 0.0
    source: str = "--ref"

    def normalize(self, returns: np.ndarray | float) -> np.ndarray:
        """Returns as normalized scores."""
        return (np.asarray(returns, np.float64) - self.low) / (self.high - self.low)

    def label(self) -> str:
        """``4372 (Table 1)``, or ``-1200..-150 (--ref)`` where the low score is not 0."""
        value = f"{self.high:g}" if self.low == 0 else f"{self.low:g}..{self.high:g}"
        return f"{value} ({self.source})"


def parse_refs(texts: Sequence[str]) -> dict[str, Reference]:
    """``TASK=HIGH`` or ``TASK=LOW:HIGH`` (e.g. ``Ant-v5=4372``, ``Pendulum-v1=-1200:-150``) per task."""
    refs: dict[str, Reference] = {}
    for text in texts:
        task, sep, value = text.partition("=")
        low_text, colon, high_text = value.rpartition(":")
        try:
            high, low = float(high_text), float(low_text) if colon else 0.0
        except ValueError:
            high = low = math.nan
        if not sep or not task.strip() or not (math.isfinite(high) and math.isfinite(low)):
            raise CompareError(
                f"--ref {text!r} is not TASK=SCORE or TASK=LOW:SCORE (e.g. Ant-v5=4372 or "
                "Pendulum-v1=-1200:-150)"
            )
        if high <= low:
            raise CompareError(f"--ref {text!r}: the reference score must be above the low score {low:g}")
        refs[task.strip()] = Reference(high, low, "--ref")
    return refs


def reference(task: str, refs: Mapping[str, Reference]) -> Reference | None:
    """``task``'s reference: given for the task or its versionless name, else Table 1's, else None."""
    base = task_name(task)
    if task in refs:
        return refs[task]
    if base in refs:
        return refs[base]
    if base in TABLE1:
        return Reference(TABLE1[base], 0.0, TABLE1_SOURCE)
    return None


def parse_group(text: str) -> tuple[str, list[Path]]:
    """``[NAME=]PATH[,PATH...]`` as (name, paths); the name defaults to the text itself."""
    if Path(text).exists():
        return text, [Path(text)]
    name, sep, rest = text.partition("=")
    if not sep or not name or "/" in name or "\\" in name:
        name, rest = text, text
    paths = [Path(p) for p in rest.split(",") if p]
    if not paths:
        raise CompareError(f"group {text!r} names no run directory; give NAME=DIR[,DIR...] or DIR")
    return name, paths


@dataclass
class Group:
    """One group's runs, by task, each task's runs in seed order."""

    name: str
    runs: dict[str, list[Run]]


def read_group(name: str, paths: Sequence[str | Path], metric: str = "return") -> Group:
    """The runs under ``paths`` (run directories or folders holding them), by task, checked; ``metric``
    "success" reads each evaluation's success rate in place of its return (td3.use.plot.read_run)."""
    runs: list[Run] = []
    seen: set[Path] = set()
    for given in paths:
        for path in find_runs(given):  # RunDirError (one line) where a path holds no run
            resolved = Path(path).resolve()
            if resolved not in seen:
                seen.add(resolved)
                runs.append(read_run(path, metric))
    by_task: dict[str, list[Run]] = {}
    for run in runs:
        by_task.setdefault(run.env_name, []).append(run)
    for task, task_runs in by_task.items():
        settings = sorted({r.setting for r in task_runs})
        if len(settings) > 1:
            raise CompareError(
                f"group {name} holds runs of {task} with {len(settings)} settings ({'; '.join(settings)}); "
                "give each setting as a group of its own"
            )
        task_runs.sort(key=lambda r: r.seed)
        for a, b in zip(task_runs[:-1], task_runs[1:], strict=True):
            if a.seed == b.seed:
                raise CompareError(
                    f"group {name} holds seed {a.seed} of {task} twice ({a.path} and {b.path}); keep one"
                )
    return Group(name, dict(sorted(by_task.items())))


@dataclass
class _Curve:
    """A run's evaluations, one per step (the last row wins where a resumed run evaluated a step twice)."""

    steps: np.ndarray
    returns: np.ndarray


def _evaluations(run: Run, step: int) -> _Curve:
    """``run``'s evaluations at or before ``step``, one per step."""
    steps = np.unique(run.steps[run.steps <= step])
    returns = run.returns[np.searchsorted(run.steps, steps, side="right") - 1]
    return _Curve(steps, returns)


def run_score(run: Run, step: int, last: int = 1) -> float:
    """The mean of ``run``'s last ``last`` evaluation returns at or before ``step`` (not normalized)."""
    evals = _evaluations(run, step)
    if evals.steps.size < last:
        raise CompareError(
            f"{run.path} has {evals.steps.size} evaluation(s) at or before step {step}; --last {last} "
            "needs that many"
        )
    return float(evals.returns[-last:].mean())


@functools.cache
def _bootstraps() -> tuple[type, type]:
    """rliable's two stratified bootstraps, drawing from their own seeded Generator (module docstring)."""
    library = _require_rliable()

    class SeededStratifiedBootstrap(library.StratifiedBootstrap):
        """rliable's StratifiedBootstrap: each task's runs resampled with replacement, task by task."""

        def update_indices(self) -> tuple[np.ndarray, ...]:
            # rliable's own line, with the bootstrap's Generator for np.random
            indices = self.generator.choice(self._num_items, self._args_shape, replace=True)
            return (indices, *self._strata_indices)

    class SeededStratifiedIndependentBootstrap(library.StratifiedIndependentBootstrap):
        """rliable's StratifiedIndependentBootstrap: each input stratified-resampled on its own."""

        def _get_indices(
            self, num_runs: int, array_shape: tuple[int, ...], strata_indices: list[np.ndarray]
        ) -> tuple[np.ndarray, ...]:
            indices = self.generator.choice(num_runs, array_shape, replace=True)
            return (indices, *strata_indices)

    return SeededStratifiedBootstrap, SeededStratifiedIndependentBootstrap


def _require_rliable() -> Any:
    """rliable.library, or a one-line CompareError that names the extra."""
    try:
        from rliable import library
    except ImportError:
        raise CompareError(f"td3 compare needs the rliable package: {INSTALL}") from None
    except TypeError as err:  # arch < 8 (rliable 1.2's pin) fails to import under pandas >= 3
        raise CompareError(
            f"rliable could not be imported (TypeError: {str(err)[:80]}); its arch < 8 needs "
            f"pandas < 3: {INSTALL}"
        ) from None
    return library


def aggregate_metrics(scores: np.ndarray) -> np.ndarray:
    """[IQM, mean, median, optimality gap at 1] of a (runs x tasks) matrix of normalized scores (rliable)."""
    _require_rliable()
    from rliable import metrics

    return np.array(
        [
            metrics.aggregate_iqm(scores),
            metrics.aggregate_mean(scores),
            metrics.aggregate_median(scores),
            metrics.aggregate_optimality_gap(scores, 1),  # gamma 1: the reference
        ]
    )


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """P(X > Y) averaged over tasks, of two (runs x tasks) matrices (rliable; 0.5 for equal scores)."""
    _require_rliable()
    from rliable import metrics

    return float(metrics.probability_of_improvement(scores_x, scores_y))


def interval(scores: np.ndarray, func: Any, reps: int, seed: int) -> np.ndarray:
    """The 95% stratified bootstrap (percentile) interval of ``func(scores)``: an array of (low, high)."""
    bootstrap, _ = _bootstraps()
    bs = bootstrap(scores, seed=np.random.default_rng(seed))
    return np.asarray(bs.conf_int(func, reps=reps, size=CONFIDENCE, method="percentile"))


def improvement_interval(scores_x: np.ndarray, scores_y: np.ndarray, reps: int, seed: int) -> np.ndarray:
    """The 95% interval (low, high) of the probability of improvement, the two groups resampled apart."""
    _, bootstrap = _bootstraps()
    bs = bootstrap(scores_x, scores_y, seed=np.random.default_rng(seed))
    ci = bs.conf_int(
        lambda x, y: np.array([probability_of_improvement(x, y)]),
        reps=reps,
        size=CONFIDENCE,
        method="percentile",
    )
    return np.asarray(ci)[:, 0]


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """The fraction of runs (over all tasks) whose normalized score exceeds each tau (rliable)."""
    library = _require_rliable()
    return np.asarray(library.score_distributions(scores, taus), np.float64)


@dataclass
class Comparison:
    """What ``compare`` found: per task, the scores of every group; the metrics with their intervals."""

    groups: list[str]
    tasks: list[str]
    references: dict[str, Reference]
    steps: dict[str, int]  # per task, the step scored
    last: int
    seeds: dict[str, dict[str, list[int]]]  # group -> task -> seeds
    returns: dict[str, np.ndarray]  # group -> (runs x tasks) scores before normalization
    scores: dict[str, np.ndarray]  # group -> (runs x tasks) normalized scores
    best: dict[str, dict[str, tuple[float, int]]]  # group -> task -> the paper's statistic and its step
    metrics: dict[str, np.ndarray]  # group -> [IQM, mean, median, optimality gap]
    intervals: dict[str, np.ndarray]  # group -> (2 x 4): low and high of each metric
    improvement: list[tuple[str, str, float, float, float]]  # (X, Y, P(X > Y), low, high), X before Y
    taus: np.ndarray
    profiles: dict[str, np.ndarray]  # group -> fraction of runs above each tau
    profile_bands: dict[str, np.ndarray]  # group -> (2 x taus)
    reps: int
    seed: int
    notes: list[str] = field(default_factory=list)

    def runs_per_task(self, group: str) -> int:
        """How many runs of each task ``group`` holds."""
        return int(self.scores[group].shape[0])

    def table(self) -> str:
        """The comparison as aligned text: per task, the aggregate metrics, the probabilities of
        improvement, and how the scores were made."""
        task_rows = [["task", "group", "seeds", "step", "return", "normalized", "max of mean (step)", "ref"]]
        for t, task in enumerate(self.tasks):
            for g in self.groups:
                best, best_step = self.best[g][task]
                task_rows.append(
                    [
                        task,
                        g,
                        ",".join(map(str, self.seeds[g][task])),
                        f"{self.steps[task]}",
                        f"{self.returns[g][:, t].mean():.0f}",
                        f"{self.scores[g][:, t].mean():.3f}",
                        f"{best:.0f} ({best_step})",
                        self.references[task].label(),
                    ]
                )
        metric_rows = [["group", *METRICS]]
        for g in self.groups:
            point, (low, high) = self.metrics[g], self.intervals[g]
            metric_rows.append(
                [g, *(f"{p:.3f} [{lo:.3f}, {hi:.3f}]" for p, lo, hi in zip(point, low, high, strict=True))]
            )
        what = (
            "its last evaluation return"
            if self.last == 1
            else f"the mean of its last {self.last} evaluation returns"
        )
        lines = [
            f"A run's score: {what} up to the task's step; normalized: (return - low) / (ref - low).",
            "return and normalized: means over the group's runs; max of mean: the paper's statistic, the",
            "max over evaluations (up to the step) of the mean over seeds.",
            _aligned(task_rows),
            "",
            f"Aggregate normalized scores (rliable), with 95% stratified bootstrap intervals "
            f"({self.reps} reps, seed {self.seed}):",
            _aligned(metric_rows),
        ]
        if self.improvement:
            lines += ["", "Probability of improvement (rliable; 0.5: neither is better), 95% interval:"]
            for x, y, p, low, high in self.improvement:
                lines.append(f"P({x} > {y}) = {p:.3f} [{low:.3f}, {high:.3f}]")
        lines += ["", *self.notes] if self.notes else []
        return "\n".join(lines)


def _aligned(rows: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows)


def compare(
    groups: Sequence[str | tuple[str, Sequence[str | Path]]],
    refs: Mapping[str, Reference] | Sequence[str] | None = None,
    step: int | None = None,
    last: int = 1,
    reps: int = 2000,
    seed: int = 0,
    metric: str = "return",
) -> Comparison:
    """Compare ``groups`` of runs over their tasks (the module docstring says how).

    ``groups``: ``[NAME=]PATH[,PATH...]`` strings, or (name, paths) pairs. ``refs``: per task, a
    Reference or ``TASK=HIGH`` / ``TASK=LOW:HIGH`` strings; Table 1's scores where none is given.
    ``step``: score every task at this env step (default: per task, the last step every run evaluated);
    ``last``: the evaluations averaged per run; ``reps`` and ``seed``: the bootstrap's. ``metric``
    "success" scores goal envs' runs by their success rate, already on [0, 1] (the reference 0:1 for
    every task unless ``refs`` says otherwise). Raises a
    CompareError or RunDirError (one line) on input that cannot be compared.
    """
    if reps < MIN_REPS:
        raise CompareError(f"reps must be at least {MIN_REPS} (rliable advises 2000 or more), got {reps}")
    if last < 1:
        raise CompareError(f"last must be at least 1, got {last}")
    if step is not None and step < 0:
        raise CompareError(f"step must be >= 0, got {step}")
    if not groups:
        raise CompareError("no groups to compare; give one or more, e.g. td3 compare SWEEP_A SWEEP_B")
    given = refs if isinstance(refs, Mapping) else parse_refs(list(refs or []))
    _require_rliable()  # before reading anything, so a missing extra fails at once
    parsed = [parse_group(g) if isinstance(g, str) else (g[0], [Path(p) for p in g[1]]) for g in groups]
    names = [name for name, _ in parsed]
    for name in names:
        if names.count(name) > 1:
            raise CompareError(f"two groups are named {name}; name them, e.g. float32=DIR bfloat16=DIR")
    read = [read_group(name, paths, metric) for name, paths in parsed]

    first = read[0]
    tasks = list(first.runs)
    for group in read[1:]:
        missing = [t for t in tasks if t not in group.runs]
        extra = [t for t in group.runs if t not in first.runs]
        if missing or extra:
            which, other, lacks = (group, first, missing) if missing else (first, group, extra)
            raise CompareError(
                f"group {which.name} lacks {', '.join(lacks)}, which group {other.name} has; "
                "every group must hold the same tasks"
            )
    references: dict[str, Reference] = {}
    for task in tasks:
        ref = reference(task, given) if metric == "return" else given.get(task, Reference(1.0, 0.0, "rate"))
        if ref is None:
            raise CompareError(
                f"no reference score for {task}; give one: --ref {task}=SCORE (or {task}=LOW:SCORE)"
            )
        references[task] = ref
    for key in given:
        if key not in tasks and key not in {task_name(t) for t in tasks}:
            raise CompareError(f"--ref {key}: no group holds that task (tasks: {', '.join(tasks)})")
    for group in read:
        counts = {task: len(group.runs[task]) for task in tasks}
        for task, n in counts.items():
            if n < MIN_RUNS:
                raise CompareError(
                    f"group {group.name} has {n} run of {task}; intervals over runs need at least "
                    f"{MIN_RUNS} of every task (train more seeds, e.g. td3 train {task} --seeds 0-2)"
                )
        if len(set(counts.values())) > 1:
            shown = ", ".join(f"{n} of {task}" for task, n in counts.items())
            raise CompareError(
                f"group {group.name} has {shown}; rliable needs the same number of runs of every task"
            )

    steps: dict[str, int] = {}
    for task in tasks:
        runs = [r for g in read for r in g.runs[task]]
        if step is None:
            steps[task] = int(min(r.steps.max() for r in runs))
            continue
        short = [r for r in runs if r.steps.max() < step]
        if short:
            raise CompareError(
                f"{short[0].path} ends at step {short[0].steps.max()}, before --step {step}; "
                "give a step every run reached"
            )
        steps[task] = step

    returns, scores, seeds, best = {}, {}, {}, {}
    for group in read:
        raw = np.array(
            [[run_score(r, steps[t], last) for r in group.runs[t]] for t in tasks], np.float64
        ).T  # (runs x tasks)
        returns[group.name] = raw
        scores[group.name] = np.stack(
            [references[t].normalize(raw[:, i]) for i, t in enumerate(tasks)], axis=1
        )
        seeds[group.name] = {t: [r.seed for r in group.runs[t]] for t in tasks}
        best[group.name] = {
            t: stats.best_mean([_evaluations(r, steps[t]) for r in group.runs[t]]) for t in tasks
        }

    metrics, intervals = {}, {}
    for name in names:
        metrics[name] = aggregate_metrics(scores[name])
        intervals[name] = interval(scores[name], aggregate_metrics, reps, seed)
    improvement = []
    for i, x in enumerate(names):
        for y in names[i + 1 :]:
            low, high = improvement_interval(scores[x], scores[y], reps, seed)
            improvement.append(
                (x, y, probability_of_improvement(scores[x], scores[y]), float(low), float(high))
            )
    everything = np.concatenate([s.ravel() for s in scores.values()])
    top = max(1.0, float(everything.max()))
    grid = np.linspace(min(0.0, float(everything.min())), top * 1.05, PROFILE_POINTS)
    taus = np.union1d(grid, everything)  # the profile steps down exactly at the runs' scores
    profiles, bands = {}, {}
    for name in names:
        profiles[name] = performance_profile(scores[name], taus)
        bands[name] = interval(scores[name], lambda s: performance_profile(s, taus), reps, seed)

    notes = []
    runs = min(s.shape[0] for s in scores.values())
    if runs < FEW_RUNS:
        notes.append(
            f"{runs} runs of each of {len(tasks)} task(s) per group: with so few runs the intervals are "
            "wide, and a bootstrap over so few may still understate the spread."
        )
    return Comparison(
        groups=names,
        tasks=tasks,
        references=references,
        steps=steps,
        last=last,
        seeds=seeds,
        returns=returns,
        scores=scores,
        best=best,
        metrics=metrics,
        intervals=intervals,
        improvement=improvement,
        taus=taus,
        profiles=profiles,
        profile_bands=bands,
        reps=reps,
        seed=seed,
        notes=notes,
    )


def plot_comparison(comparison: Comparison, out_path: str | Path, title: str | None = None) -> Path:
    """Draw ``comparison`` into the PNG ``out_path`` (written atomically): on top, the four aggregate
    metrics with their intervals (a bar per group, its point estimate a black tick), rliable's interval
    plot; below, the performance profile with its band. Drawn without pyplot."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c = comparison
    n = len(c.groups)
    colors = {g: f"C{i % 10}" for i, g in enumerate(c.groups)}
    fig = Figure(figsize=(12, 2.2 + 0.45 * n + 4.2), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, len(METRICS), height_ratios=[1.0 + 0.45 * n, 4.2])
    for m, metric in enumerate(METRICS):
        ax = fig.add_subplot(grid[0, m])
        for i, g in enumerate(c.groups):
            low, high = c.intervals[g][:, m]
            ax.barh(y=i, width=high - low, left=low, height=0.6, color=colors[g], alpha=0.75)
            ax.vlines(c.metrics[g][m], i - 0.3, i + 0.3, color="k", lw=2)
        ax.set_yticks(range(n))
        ax.set_yticklabels(c.groups if m == 0 else [""] * n, fontsize=11)
        ax.set_ylim(n - 0.5, -0.5)
        ax.set_title(metric + (" (lower is better)" if metric == "optimality gap" else ""), fontsize=12)
        ax.set_xlabel("normalized score", fontsize=10)
        ax.use_sticky_edges = False  # bars stick to their ends otherwise, and margins would not apply
        ax.margins(x=0.08)
        ax.grid(True, axis="x", alpha=0.3)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    ax = fig.add_subplot(grid[1, :])
    for g in c.groups:
        ax.plot(c.taus, c.profiles[g], color=colors[g], lw=2, label=g, drawstyle="steps-post")
        ax.fill_between(c.taus, *c.profile_bands[g], color=colors[g], alpha=0.2, lw=0, step="post")
    ax.axvline(1.0, color="0.3", ls="--", lw=1.2, label="the reference (normalized score 1)")
    ax.set_xlabel(r"normalized score $\tau$", fontsize=12)
    ax.set_ylabel(r"fraction of runs with score > $\tau$", fontsize=12)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlim(c.taus[0], c.taus[-1])
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=10, framealpha=0.9)
    ax.set_title("performance profile (band: 95% stratified bootstrap)", fontsize=12)
    runs = ", ".join(f"{g}: {c.runs_per_task(g)} runs x {len(c.tasks)} tasks" for g in c.groups)
    refs = "; ".join(f"{t} {c.references[t].label()} at step {c.steps[t]}" for t in c.tasks)
    fig.suptitle(
        (title or " vs ".join(c.groups)) + f"\n{runs}; 95% stratified bootstrap intervals (rliable)\n{refs}",
        fontsize=11,
    )
    out = Path(out_path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        from td3.errors import write_error

        raise write_error(err, out.parent) from None
    write_atomic(out, buffer.getvalue())
    return out
