"""What a run writes as it goes: eval.csv, episodes.csv, TensorBoard events and the progress display.

CSV rows are flushed as they are written, so a run stopped at any moment leaves readable files.
On resume, rows past the checkpoint's step are dropped (they belong to steps that will be re-run).
Mirrors (Weights & Biases: td3.store.wandb_log) get every scalar too; they are copies, never the record.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import os
import sys
import time
from pathlib import Path
from typing import Any, Protocol

from td3.errors import RunDirError, write_error
from td3.store import rundir

EVAL_COLUMNS = ("step", "return_mean", "return_std", "return_min", "return_max", "episodes", "wall_s")
SUCCESS_COLUMN = "success_rate"  # a goal env's runs: the share of evaluation episodes that succeeded
EPISODE_COLUMNS = ("step", "return", "length")


class CsvLog:
    """An append-only CSV file with a fixed header; a row is written whole or not at all.

    Each row goes to the file in one ``write``; if that fails or is short (no space left), the file is
    cut back to its length before the row, so a full disk never leaves a torn row behind.
    """

    def __init__(self, path: Path, columns: tuple[str, ...]) -> None:
        self.path, self.columns = path, columns
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            new = os.fstat(self._fd).st_size == 0
        except OSError as err:
            raise write_error(err, path) from None
        if new:
            self.write(*columns)

    def write(self, *values: Any) -> None:
        line = io.StringIO()
        csv.writer(line).writerow(values)
        data = line.getvalue().encode()
        try:
            size = os.fstat(self._fd).st_size
            written = os.write(self._fd, data)
            if written != len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        except OSError as err:
            with contextlib.suppress(OSError, UnboundLocalError):
                os.ftruncate(self._fd, size)
            raise write_error(err, self.path) from None

    def close(self) -> None:
        os.close(self._fd)


def truncate_csv(path: Path, max_step: int) -> None:
    """Keep the header and the rows with step <= max_step; atomic (temp file, then rename).

    RunDirError (one line, the file left as it was) when it is not the CSV td3 writes.
    """
    if not path.exists():
        return
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise RunDirError(
            f"{path} is not a CSV file td3 writes ({type(err).__name__}); restore or remove it, then resume"
        ) from None
    if not rows:
        return
    kept = [rows[0]]
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            step = int(row[0])
        except ValueError:
            raise RunDirError(
                f"{path} line {i} does not start with a step ({row[0][:40]!r}); fix or remove that line, "
                "then resume"
            ) from None
        if step <= max_step:
            kept.append(row)
    text = io.StringIO()
    csv.writer(text).writerows(kept)
    rundir.write_atomic(path, text.getvalue())


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Progress:
    """A rich progress bar on a terminal; plain lines (one per evaluation) otherwise."""

    def __init__(self, total: int, start: int, description: str, enabled: bool = True) -> None:
        self.total, self.enabled = total, enabled
        self.interactive = enabled and sys.stderr.isatty()
        self._t0, self._s0 = time.perf_counter(), start
        self.step, self.last_eval = start, float("nan")
        self._bar = None
        if self.interactive:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rate]:>6.0f} steps/s"),
                TextColumn("eval {task.fields[eval]}"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                refresh_per_second=4,
            )
            self._task = self._bar.add_task(description, total=total, completed=start, rate=0.0, eval="-")
            self._bar.start()

    @property
    def rate(self) -> float:
        elapsed = time.perf_counter() - self._t0
        return (self.step - self._s0) / elapsed if elapsed > 0 else 0.0

    def advance(self, step: int) -> None:
        self.step = step
        if self._bar is not None and (step % 100 == 0 or step == self.total):
            self._bar.update(self._task, completed=step, rate=self.rate)

    def evaluated(self, step: int, mean: float, std: float, success: float | None = None) -> None:
        """An evaluation's mean return (and, for a goal env, its success rate) on the bar or a line."""
        self.last_eval = mean
        won = f" success {success:.0%}" if success is not None and success == success else ""
        if self._bar is not None:
            self._bar.update(self._task, eval=f"{mean:.1f}{won}")
        elif self.enabled:
            remaining = (self.total - step) / self.rate if self.rate > 0 else float("nan")
            print(
                f"step {step}/{self.total}  eval {mean:.1f} +- {std:.1f}{won}  "
                f"{self.rate:.0f} steps/s  ETA {_hms(remaining)}",
                flush=True,
            )

    def message(self, text: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.console.print(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _hms(seconds: float) -> str:
    if seconds != seconds:  # NaN
        return "-"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _summary_writer() -> type:
    """tensorboardX's SummaryWriter, imported without torch.

    tensorboardX imports torch when it is installed (+0.5 GB of RSS, measured); td3 logs only Python
    floats, so unless the user's program already uses torch, it is hidden while tensorboardX loads.
    """
    if "torch" in sys.modules or "tensorboardX" in sys.modules:
        from tensorboardX import SummaryWriter

        return SummaryWriter
    sys.modules["torch"] = None  # type: ignore[assignment]  # `import torch` now raises ImportError
    try:
        from tensorboardX import SummaryWriter
    finally:
        del sys.modules["torch"]
    return SummaryWriter


class _GuardedEvents:
    """Stands in for tensorboardX's events writer: an OSError in its background thread (no space left)
    is kept for the loop to raise as one line, and later events are dropped instead of raising again
    (in that thread, at exit)."""

    def __init__(self, inner: Any, path: Path) -> None:
        self._inner, self.path = inner, path
        self.error: OSError | None = None

    def _guard(self, method: str, *args: Any) -> Any:
        if self.error is None:
            try:
                return getattr(self._inner, method)(*args)
            except OSError as err:
                self.error = err
        return None

    def write_event(self, event: Any) -> Any:
        return self._guard("write_event", event)

    def flush(self) -> Any:
        return self._guard("flush")

    def close(self) -> Any:
        if self.error is None:
            return self._guard("close")
        with contextlib.suppress(OSError):  # the buffered bytes cannot go anywhere: drop them
            self._inner._py_recordio_writer._writer.close()
        return None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _guard_events(writer: Any, path: Path) -> _GuardedEvents | None:
    """Put a _GuardedEvents around a SummaryWriter's events writer (tensorboardX >= 2.6's layout)."""
    events = getattr(getattr(writer, "file_writer", None), "event_writer", None)
    if events is None or not hasattr(events, "_ev_writer") or not hasattr(events, "_worker"):
        return None
    guard = _GuardedEvents(events._ev_writer, path)
    events._ev_writer = guard
    events._worker._record_writer = guard
    return guard


class Mirror(Protocol):
    """Another logger that gets every scalar a run logs, e.g. td3.store.wandb_log.WandbMirror.

    ``start`` is called once the run directory and its config.json exist (``resume_step``: the
    checkpoint's step on resume, else None); ``log`` with the env step and the scalars of that step.
    Whoever made the mirror closes it. A mirror that raises is dropped with a one-line note: the run
    directory is the record, and a mirror's failure never ends the run.
    """

    def start(self, run_dir: Path, record: dict[str, Any], resume_step: int | None) -> None:
        """The run begins (or resumes at ``resume_step``) in ``run_dir``; ``record`` is its config.json."""
        ...

    def log(self, step: int, values: dict[str, float]) -> None:
        """The scalars logged at env step ``step`` (NaN values already left out)."""
        ...


def note_mirror_failure(mirror: Mirror, err: Exception) -> None:
    first = str(err).splitlines()[0] if str(err) else ""
    print(
        f"td3: note: {type(mirror).__name__} stopped ({type(err).__name__}: {first}); "
        "the run goes on and its files are complete",
        file=sys.stderr,
        flush=True,
    )


class RunLogger:
    """eval.csv, episodes.csv and TensorBoard scalars of one run directory, and its mirrors' copies.

    Every write either lands or raises WriteError; TensorBoard's, which happen in tensorboardX's
    thread, are raised at the next ``check`` (called at each evaluation and log step).
    """

    def __init__(
        self,
        run_dir: Path,
        resume_step: int | None = None,
        mirrors: tuple[Mirror, ...] = (),
        success: bool = False,
    ) -> None:
        SummaryWriter = _summary_writer()  # noqa: N806 - a class

        self.mirrors = list(mirrors)

        if resume_step is not None:
            truncate_csv(run_dir / "eval.csv", resume_step)
            truncate_csv(run_dir / "episodes.csv", resume_step)
        self.success = success  # eval.csv's last column is the success rate (goal envs)
        self.eval = CsvLog(run_dir / "eval.csv", EVAL_COLUMNS + ((SUCCESS_COLUMN,) if success else ()))
        self.episodes = CsvLog(run_dir / "episodes.csv", EPISODE_COLUMNS)
        try:
            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=resume_step, flush_secs=30)
        except OSError as err:
            raise write_error(err, run_dir / "tb") from None
        self._events = _guard_events(self.tb, run_dir / "tb")

    def check(self) -> None:
        """Raise WriteError if TensorBoard's thread could not write its events."""
        if self._events is not None and self._events.error is not None:
            raise write_error(self._events.error, self._events.path)

    def _mirror(self, step: int, values: dict[str, float]) -> None:
        for mirror in list(self.mirrors):
            try:
                mirror.log(step, values)
            except Exception as err:  # a copy failing: say so once, keep the run and its files going
                self.mirrors.remove(mirror)
                note_mirror_failure(mirror, err)

    def episode(self, step: int, ret: float, length: int) -> None:
        self.episodes.write(step, f"{ret:.6g}", length)
        self.tb.add_scalar("train/episode_return", ret, step)
        self.tb.add_scalar("train/episode_length", length, step)
        if self.mirrors:  # every episode: no dict to build where nothing mirrors
            self._mirror(step, {"train/episode_return": float(ret), "train/episode_length": float(length)})

    def evaluation(self, step: int, returns: Any, wall_s: float, success: Any = None) -> float | None:
        """One evaluation's row; a goal env's run also logs the success rate of ``success`` (per episode:
        1, 0 or NaN where not reported), which it returns (NaN if no episode reported one)."""
        self.check()
        rate = None
        if self.success:
            known = [float(s) for s in (success if success is not None else []) if s == s]
            rate = sum(known) / len(known) if known else float("nan")
        values = [
            step,
            f"{returns.mean():.6g}",
            f"{returns.std():.6g}",
            f"{returns.min():.6g}",
            f"{returns.max():.6g}",
            len(returns),
            f"{wall_s:.2f}",
        ]
        self.eval.write(*values, *([f"{rate:.6g}"] if rate is not None else []))
        self.tb.add_scalar("eval/return_mean", float(returns.mean()), step)
        self.tb.add_scalar("eval/return_std", float(returns.std()), step)
        scalars = {
            "eval/return_mean": float(returns.mean()),
            "eval/return_std": float(returns.std()),
            "eval/return_min": float(returns.min()),
            "eval/return_max": float(returns.max()),
            "eval/wall_s": float(wall_s),
        }
        if rate is not None and rate == rate:
            self.tb.add_scalar("eval/success_rate", rate, step)
            scalars["eval/success_rate"] = rate
        self._mirror(step, scalars)
        return rate

    def scalars(self, step: int, values: dict[str, float]) -> None:
        self.check()
        kept = {name: float(value) for name, value in values.items() if value == value}  # NaN: skipped
        for name, value in kept.items():  # (e.g. no actor update in the window)
            self.tb.add_scalar(name, value, step)
        self._mirror(step, kept)

    def close(self) -> None:
        """Close every file; the first failure (e.g. TensorBoard's last flush) is raised after all closed."""
        first: OSError | None = None
        for close in (self.eval.close, self.episodes.close, self.tb.close):
            try:
                close()
            except OSError as err:
                first = first or err
        if first is None and self._events is not None:
            first = self._events.error
        if first is not None:
            raise write_error(first, getattr(first, "filename", None) or "the run's logs")
