"""``plot_runs(DIRS, OUT)``: learning curves of run directories, one line per (env, setting), as a PNG.

Against env steps (the default) or, with ``x="wall"``, against wall-clock time (eval.csv's wall_s:
from the start of the training loop, compiles and evaluations included; the axis reads in minutes for
runs longer than 10 minutes), to compare loops or machines at equal time.

A setting is the preset plus any config field the run changed from it (``--set``), e.g.
"fujimoto, matmul_dtype=bfloat16". Runs that share env and setting are different seeds of it: their
line is the mean over seeds at the evaluation steps all of them reached, with a band across seeds
(min-max for 1-2 seeds, a 95% Student-t interval of the mean for 3 or more). With ``per_seed`` each
run is a line of its own instead (labelled with its seed): the honest view against wall-clock time of
seeds that ran on different cores or machines, where a mean would mix their speeds and stop where the
fastest run ended. The figure is drawn without pyplot, so it never touches the caller's matplotlib
backend.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from td3.agent.config import preset
from td3.errors import ConfigError, RunDirError, TD3Error, write_error
from td3.store import rundir
from td3.use import stats

# Fields that change what is logged or saved, not what is learned: runs differing only here are one setting.
_BOOKKEEPING = ("checkpoint_every", "log_every")
X_AXES = ("steps", "wall")


def t975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom (scipy.stats.t)."""
    return stats.t_quantile(df, 0.95)


@dataclass
class Run:
    """One run directory's evaluation curve."""

    path: Path
    env_name: str
    preset: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    episodes: set[int]
    setting: str  # the preset and the fields changed from it; the line's label
    wall_s: np.ndarray | None = None  # wall seconds at each evaluation; None where eval.csv has none


LEGEND_INSIDE_CHARS = 60  # longer labels go below the axes, where the figure grows to hold them


def setting_label(record: dict) -> str:
    """The preset's name, then each config field whose value differs from that preset's."""
    return ", ".join([str(record.get("preset", "")), *changed_fields(record)])


def changed_fields(record: dict, bookkeeping: bool = False) -> list[str]:
    """``field=value`` (as ``--set`` takes it) for each config field of config.json's ``record`` that
    differs from its preset's value; none where the preset is not a built-in one. ``bookkeeping`` keeps
    the fields that change only what is logged or saved (checkpoint_every, log_every)."""
    name, config = str(record.get("preset", "")), record.get("config")
    if not isinstance(config, dict):
        return []
    try:
        base = preset(name, record.get("env_id") or record.get("env_name")).to_dict()
    except TD3Error:  # not a built-in preset: nothing to compare with
        return []
    return [
        f"{key}={_shown(value)}"
        for key, value in sorted(config.items())
        if key in base and (bookkeeping or key not in _BOOKKEEPING) and base[key] != value
    ]


def _shown(value: object) -> str:
    """A config value as ``--set`` takes it: 64,64 for lists, true/false for booleans."""
    if isinstance(value, list):
        return ",".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


def find_runs(path: str | Path) -> list[Path]:
    """``path`` itself if it is a run directory, else every run directory below it (e.g. a sweep's)."""
    path = Path(path)
    if (path / "config.json").is_file() or not path.is_dir():
        return [path]  # read_run reports what is wrong with it
    found = []
    for config in sorted(path.rglob("config.json")):
        try:
            rundir.read_config(config.parent)
        except RunDirError:
            continue
        found.append(config.parent)
    if not found:
        raise RunDirError(f"{path} is neither a td3 run directory nor holds any (no config.json below it)")
    return found


def _step(text: str) -> int:
    """An env step of a CSV row: an integer in [0, 2**63); ValueError otherwise."""
    step = int(text)
    if not 0 <= step < 2**63:
        raise ValueError(text)
    return step


def read_csv_rows(file: Path) -> list[dict[str, str]] | None:
    """eval.csv's rows as dicts; None when it has no header with step and return_mean. RunDirError (one line)
    for a file that is not CSV text: not UTF-8, a NUL byte, a field longer than csv allows."""
    try:
        with open(file, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or not {"step", "return_mean"} <= set(reader.fieldnames):
                return None
            return list(reader)
    except (UnicodeDecodeError, csv.Error) as err:
        raise RunDirError(
            f"{file} is not a CSV file td3 writes ({type(err).__name__}: {str(err)[:80]})"
        ) from None
    except OSError as err:
        raise RunDirError(f"{file} cannot be read ({err.strerror or err})") from None


METRICS = {"return": "return_mean", "success": "success_rate"}  # what a curve shows: eval.csv's column


def read_run(path: str | Path, metric: str = "return") -> Run:
    """config.json and eval.csv of a run directory; RunDirError (one line) when either is unusable.

    ``metric="success"`` reads a goal env's success rate into ``Run.returns`` instead of the mean return
    (each evaluation's share of successful episodes), so every curve and statistic works on it alike.
    """
    if metric not in METRICS:
        raise ConfigError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    column = METRICS[metric]
    path = Path(path)
    record = rundir.read_config(path)
    missing = [k for k in ("env_name", "preset", "seed") if k not in record]
    if missing:
        raise RunDirError(f"{path / 'config.json'} lacks {', '.join(missing)}; it is not a td3 run config")
    seed = record["seed"]
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63:
        raise RunDirError(
            f"{path / 'config.json'} has seed {str(seed)[:40]!r}, not a seed; it is not a td3 run config"
        )
    file = path / "eval.csv"
    if not file.is_file():
        raise RunDirError(f"{path} has no eval.csv; the run has not been evaluated yet (or is not a td3 run)")
    rows = read_csv_rows(file)
    if rows is None:
        raise RunDirError(f"{file} is empty or lacks the step and return_mean columns")
    if not rows:
        raise RunDirError(f"{file} holds no evaluations yet; plot the run after its first evaluation")
    if column not in rows[0]:
        raise RunDirError(
            f"{file} has no {column} column: only runs on a goal env (a Dict observation with achieved_goal "
            "and desired_goal) log their success rate"
        )
    steps, returns, episodes, walls = [], [], set(), []
    for i, row in enumerate(rows, start=2):
        try:
            steps.append(_step(row["step"]))
            returns.append(float(row[column]))
            if row.get("episodes"):
                episodes.add(int(row["episodes"]))
            walls.append(float(row["wall_s"]) if row.get("wall_s") else math.nan)
        except (TypeError, ValueError):
            raise RunDirError(f"{file} line {i} is not a valid evaluation row: {str(row)[:200]}") from None
    order = np.argsort(steps, kind="stable")
    wall_s = np.asarray(walls, np.float64)[order]
    return Run(
        path=path,
        env_name=str(record["env_name"]),
        preset=str(record["preset"]),
        seed=seed,
        steps=np.asarray(steps, np.int64)[order],
        returns=np.asarray(returns, np.float64)[order],
        episodes=episodes,
        setting=setting_label(record),
        wall_s=None if np.isnan(wall_s).any() else wall_s,
    )


@dataclass
class Curve:
    """One line of the plot: the runs of one (env, setting) on their common steps."""

    env_name: str
    setting: str  # preset and changed fields
    seeds: list[int]
    steps: np.ndarray  # the x values: env steps, or wall seconds for wall_curve
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    band: str  # what the shaded band is, for the legend ("" when there is none)


def curve(runs: Sequence[Run]) -> Curve:
    """Mean over runs at the steps every run evaluated, with a min-max (n <= 2) or 95% t band (n >= 3)."""
    first = runs[0]
    common, table = stats.seed_table(runs)  # the last row for a step wins (a resumed run may repeat one)
    if common.size == 0:
        dirs = ", ".join(str(r.path) for r in runs)
        raise RunDirError(
            f"runs of {first.env_name} ({first.setting}) share no evaluation step ({dirs}); "
            "give them the same eval_every"
        )
    return Curve(first.env_name, first.setting, [r.seed for r in runs], common, *_band(table))


def wall_curve(runs: Sequence[Run]) -> Curve:
    """``curve`` against wall-clock seconds: at each time some run finished an evaluation, from when every
    run had finished its first to when the first run ended, the mean over runs of each run's latest
    evaluation by then (a step function: what each run had reached at that moment)."""
    first = runs[0]
    for run in runs:
        if run.wall_s is None:
            raise RunDirError(f"{run.path}/eval.csv has no wall_s column to plot against wall-clock time")
    # rows are in step order; no wall_s is None (checked above)
    walls = [np.maximum.accumulate(cast(np.ndarray, r.wall_s)) for r in runs]
    start, end = max(w[0] for w in walls), min(w[-1] for w in walls)
    grid = np.unique(np.concatenate(walls))
    grid = grid[(grid >= start) & (grid <= end)]
    if grid.size == 0:
        dirs = ", ".join(str(r.path) for r in runs)
        raise RunDirError(
            f"runs of {first.env_name} ({first.setting}) share no span of wall-clock time: {dirs}"
        )
    table = np.stack(
        [r.returns[np.searchsorted(w, grid, side="right") - 1] for r, w in zip(runs, walls, strict=True)]
    )
    return Curve(first.env_name, first.setting, [r.seed for r in runs], grid, *_band(table))


def _band(table: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(mean, low, high, what the band is) over the rows (runs) of ``table``."""
    mean = table.mean(axis=0)
    n = table.shape[0]
    if n == 1:
        return mean, mean, mean, ""
    if n == 2:
        return mean, table.min(axis=0), table.max(axis=0), "band: min-max"
    half = t975(n - 1) * table.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half, "band: 95% t-interval of the mean"


def group_runs(runs: Sequence[Run], per_seed: bool = False) -> list[list[Run]]:
    """The plot's lines, in the order their first run was given: the runs of each (env, setting), or,
    with ``per_seed``, each run alone (seeds of one setting next to each other, in seed order)."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.env_name, run.setting), []).append(run)
    if not per_seed:
        return list(groups.values())
    return [[run] for g in groups.values() for run in sorted(g, key=lambda r: r.seed)]


WALL_MINUTES_AFTER_S = 600.0  # wall-clock axes longer than this read in minutes


def wall_unit(longest_s: float) -> tuple[float, str]:
    """(seconds per unit, unit) of a wall-clock axis whose runs last up to ``longest_s`` seconds:
    minutes beyond 10 minutes (training goals are said in minutes), seconds below."""
    return (60.0, "minutes") if longest_s > WALL_MINUTES_AFTER_S else (1.0, "seconds")


def ref_legend(label: str, ref: float) -> str:
    """The reference line's legend entry: ``label: value``, or the label alone where it holds the value."""
    value = f"{ref:g}"
    return label if value in label else f"{label}: {value}"


def format_steps(x: float, _pos: object = None) -> str:
    """Axis label for an env step count: 0, 500, 20k, 100k, 1.5M."""
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g}{suffix}"
    return f"{x:.3g}" if x != int(x) else str(int(x))


def plot_runs(
    run_dirs: Sequence[str | Path],
    out_path: str | Path,
    ref: float | None = None,
    title: str | None = None,
    ref_label: str = "reference",
    max_step: int | None = None,
    x: str = "steps",
    per_seed: bool = False,
    metric: str = "return",
) -> Path:
    """Plot the evaluation curves of ``run_dirs`` into the PNG ``out_path`` (written atomically).

    Runs with the same env and setting (preset plus changed fields) become one line (mean over seeds,
    shaded band across seeds). A directory that is not a run stands for every run below it (a sweep).
    ``ref`` draws a dashed horizontal line labelled ``ref_label`` and its value (e.g. a paper's score).
    ``max_step`` keeps the evaluations up to that env step (e.g. to compare runs of different lengths).
    ``x``: ``"steps"`` (env steps) or ``"wall"`` (wall-clock seconds of each run, see ``wall_curve``).
    ``per_seed``: one line per run directory, labelled with its seed, instead of the mean over seeds.
    ``metric``: ``"return"`` or ``"success"`` (a goal env's evaluation success rate, from 0 to 1).
    """
    if x not in X_AXES:
        raise ConfigError(f"x must be one of {', '.join(X_AXES)}, got {x!r}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    if not run_dirs:
        raise RunDirError("no run directories given to plot")
    runs: list[Run] = []
    seen: set[Path] = set()
    for d in [run for given in run_dirs for run in find_runs(given)]:
        resolved = Path(d).resolve()
        if resolved not in seen:
            seen.add(resolved)
            run = read_run(d, metric)
            if max_step is not None:
                keep = run.steps <= max_step
                if not keep.any():
                    raise RunDirError(f"{d} has no evaluation at or before step {max_step}")
                run.steps, run.returns = run.steps[keep], run.returns[keep]
                run.wall_s = run.wall_s[keep] if run.wall_s is not None else None
            runs.append(run)
    curves = [(wall_curve if x == "wall" else curve)(g) for g in group_runs(runs, per_seed)]
    if metric == "success":  # a rate: its band is drawn within [0, 1]
        for c in curves:
            c.low, c.high = np.clip(c.low, 0.0, 1.0), np.clip(c.high, 0.0, 1.0)
    per_unit, unit = wall_unit(max(float(c.steps[-1]) for c in curves)) if x == "wall" else (1.0, "")

    fig = Figure(figsize=(8, 5), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colors = [f"C{i % 10}" for i in range(len(curves))]
    envs = {c.env_name for c in curves}
    for c, color in zip(curves, colors, strict=True):
        n = len(c.seeds)
        name = c.setting if len(envs) == 1 else f"{c.env_name} {c.setting}"
        if per_seed:
            label = f"{name}: s{c.seeds[0]}"
        else:
            label = f"{name}: {'1 seed' if n == 1 else f'mean of {n} seeds'}"
        if c.band:
            label += f" ({c.band})"
        marker = "o" if c.steps.size <= 25 else None
        # against wall-clock time, the latest evaluation by then
        steps: dict[str, Any] = {"drawstyle": "steps-post"} if x == "wall" else {}
        xs = c.steps / per_unit
        ax.plot(xs, c.mean, color=color, lw=2, marker=marker, ms=4, label=label, **steps)
        if c.band:
            where: dict[str, Any] = {"step": "post"} if x == "wall" else {}
            ax.fill_between(xs, c.low, c.high, color=color, alpha=0.2, lw=0, **where)
    if ref is not None:
        ax.axhline(ref, color="0.3", ls="--", lw=1.5, label=ref_legend(ref_label, ref))
        ax.annotate(
            f"{ref:g}",
            xy=(1.0, ref),
            xycoords=("axes fraction", "data"),
            xytext=(-4, 4),
            textcoords="offset points",
            ha="right",
            va="bottom",
            color="0.3",
            fontsize=10,
        )

    counts = sorted({e for r in runs for e in r.episodes})
    what = "evaluation success rate" if metric == "success" else "evaluation return"
    if counts:
        n_eps = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
        of = "share" if metric == "success" else "mean"
        ylabel = f"{what} (deterministic, {of} of {n_eps} episodes)"
    else:
        ylabel = f"{what} (deterministic)"
    if metric == "success":
        ax.set_ylim(-0.03, 1.03)
    if x == "wall":
        ax.set_xlabel(f"wall-clock {unit} (from the start of training, compiles included)", fontsize=12)
    else:
        ax.set_xlabel("environment steps", fontsize=12)
        ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
    ax.set_ylabel(ylabel, fontsize=11)
    ax.tick_params(labelsize=10)
    ax.set_xlim(left=0)
    ax.grid(True, alpha=0.35)
    labels = ax.get_legend_handles_labels()[1]
    if max(map(len, labels)) <= LEGEND_INSIDE_CHARS:
        ax.legend(loc="best", fontsize=9, framealpha=0.9)
    else:  # long settings would run off the axes: one row each below them, the figure taller to hold them
        fig.set_size_inches(8, 5 + 0.2 * len(labels))
        fig.legend(loc="outside lower center", fontsize=9, frameon=False)
    ax.set_title(title if title is not None else " / ".join(sorted(envs)), fontsize=13)

    out = Path(out_path)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.png")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(tmp, format="png")
        os.replace(tmp, out)
    except OSError as err:
        raise write_error(err, out) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return out
