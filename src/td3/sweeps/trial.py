"""Inside one sweep trial (a Ray worker process): claim cores of its own, train or resume its run
directory through the classic loop, report each evaluation and checkpoint to Tune, and turn every way a
trial can end into the right status.json."""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from td3.agent.config import TD3Config, preset
from td3.errors import RunLockedError, TD3Error, WriteError
from td3.store import checkpoint, rundir
from td3.sweeps.plan import INTERRUPTED_FILE, from_json, read_status

_HELD_LOCKS: list[Any] = []  # the core lock this worker holds; the kernel drops it when the process dies


CORE_WAIT_S = 30.0  # how long a trial waits for the cores of a trial that just ended (its process exiting)


def core_lock_dir() -> Path:
    """Where the trials of every td3 sweep on this machine (this user) hold their cores' locks."""
    return Path(tempfile.gettempdir()) / f"td3-cores-{os.getuid()}"


def cores_held() -> list[str]:
    """The core slots some live process holds now (their lock files' names), from any sweep."""
    held = []
    for path in sorted(core_lock_dir().glob("cores-*.lock")):
        with open(path, "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                held.append(path.stem)
            else:
                fcntl.flock(f, fcntl.LOCK_UN)
    return held


def _claim_cores(n: int, wait_s: float = CORE_WAIT_S) -> list[int]:
    """Pin this whole process (every thread) to ``n`` cores no other td3 trial on this node holds.

    Ray hands out CPUs as a count, not as cores, and sets no affinity; XLA ignores OMP_NUM_THREADS. So
    each trial takes the first free slot of n cores, held by an flock for the life of its process (a
    killed worker frees it), and pins itself before JAX starts its thread pools. A trial that starts
    while the previous one's process is still exiting waits for its slot. If none frees up (more
    trials than cores), it still pins to n cores, shared: XLA's CPU code depends on how many cores
    it sees, and a trial must compute the same numbers wherever it runs (measured: one unpinned trial
    of 8 gave other returns from step 5000 on).
    """
    if not hasattr(os, "sched_setaffinity"):
        return []
    import time

    cores = sorted(os.sched_getaffinity(0))
    n = min(n, len(cores))
    slots = [cores[k * n : (k + 1) * n] for k in range(len(cores) // n)]
    lock_dir = core_lock_dir()
    lock_dir.mkdir(exist_ok=True)
    deadline = time.monotonic() + wait_s
    chosen = None
    while chosen is None:
        for slot in slots:
            f = open(lock_dir / f"cores-{'-'.join(map(str, slot))}.lock", "w")  # noqa: SIM115 - held
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.close()
                continue
            _HELD_LOCKS.append(f)
            chosen = slot
            break
        if chosen is None:
            if time.monotonic() > deadline:
                chosen = slots[os.getpid() % len(slots)]  # shared with another trial, but n cores
                break
            time.sleep(0.2)
    tasks = os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ["0"]
    for tid in tasks:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(int(tid), chosen)
    return chosen


class _Reporter:
    """The loop's Hooks for a Tune trial: every evaluation reported, every checkpoint handed over."""

    def __init__(
        self, tune: Any, run_dir: Path, spec: dict[str, Any], config: TD3Config, extra: dict[str, Any]
    ) -> None:
        self.tune, self.run_dir, self.spec, self.config, self.extra = tune, run_dir, spec, config, extra
        self.steps = int(spec["steps"])
        self.last: dict[str, Any] = {"step": 0, "return_mean": math.nan, "return_std": math.nan}
        self.pending: dict[str, Any] | None = None
        self.stopped = False  # the scheduler stopped the trial in tune.report; its status is written
        with contextlib.suppress(TD3Error):  # a resumed trial: its last evaluation so far
            from td3.use.plot import read_run

            run = read_run(run_dir)
            self.last.update(step=int(run.steps[-1]), return_mean=float(run.returns[-1]))

    def _checkpoint_follows(self, step: int) -> bool:
        every = self.config.checkpoint_every
        return step == self.steps or bool(step and every and step % every == 0)

    def on_evaluation(self, step: int, returns: np.ndarray) -> None:
        self.last = {"step": step, "return_mean": float(returns.mean()), "return_std": float(returns.std())}
        if self._checkpoint_follows(step):
            self.pending = self.last  # reported with the checkpoint that comes next
        else:
            self._report(step, {**self.last, **self.extra})

    def on_checkpoint(self, step: int, folder: Path) -> None:
        metrics = {**self.last, "step": step}
        self.pending = None
        with tempfile.TemporaryDirectory(prefix="td3-ckpt-") as tmp:
            pointer = {"run_dir": str(self.run_dir), "checkpoint": folder.name, "step": step}
            (Path(tmp) / "td3_checkpoint.json").write_text(json.dumps(pointer) + "\n")
            self._report(step, {**metrics, **self.extra}, checkpoint=self.tune.Checkpoint.from_directory(tmp))

    def _report(self, step: int, metrics: dict[str, Any], **checkpoint: Any) -> None:
        """tune.report; when the scheduler stops the trial there (sys.exit inside report), status first.

        Tune ends the trial's process right after, without waiting for this thread, so the status is
        written before anything else unwinds: complete at the final checkpoint (everything is on disk),
        else stopped early at this step. StopRun then ends the loop without writing it again.
        """
        try:
            self.tune.report(metrics, **checkpoint)
        except SystemExit:
            from td3.training.lifecycle import StopRun

            self.stopped = True
            if step >= self.steps and checkpoint:
                rundir.set_status(self.run_dir, "complete", step)
            else:
                rundir.set_status(self.run_dir, "interrupted", step, stop_message(self.spec, step))
            raise StopRun from None

    def flush(self) -> None:
        if self.pending is not None:
            self.tune.report({**self.pending, **self.extra})
            self.pending = None


def trial_main(config: dict[str, Any]) -> None:
    """The Tune function trainable: train (or resume) one run directory; td3 errors end the trial."""
    spec = config.get("trial")
    if not isinstance(spec, dict):
        raise RuntimeError(
            f"a td3 sweep trial needs its 'trial' entry in the Tune config, got {sorted(config)}"
        )
    cores = _claim_cores(int(spec["cpus"]))  # before anything starts JAX's thread pools
    from ray import tune

    from td3.training.lifecycle import Hooks, StopRun
    from td3.training.run import resume, train

    run_dir = Path(spec["out"]) / spec["dir"]
    steps = int(spec["steps"])
    extra = {"pid": os.getpid(), "cores": ",".join(map(str, cores))}
    status = read_status(run_dir)
    if status.get("status") in ("complete", "failed"):
        return  # finished before the driver could record it: leave its files exactly as they are
    reporter: _Reporter | None = None
    try:
        cfg = preset(spec["preset"], spec["env"], **from_json(spec["overrides"]))
        reporter = _Reporter(tune, run_dir, spec, cfg, extra)
        hooks = Hooks(on_evaluation=reporter.on_evaluation, on_checkpoint=reporter.on_checkpoint)
        if checkpoint.latest(run_dir / "checkpoints") is not None:
            resume(run_dir, steps=steps, progress=False, hooks=hooks)
        else:
            if run_dir.exists():  # started before, killed before its first checkpoint: nothing to resume
                shutil.rmtree(run_dir)
            train(
                spec["env"],
                cfg,
                steps=steps,
                seed=int(spec["seed"]),
                preset_name=spec["preset"],
                out=run_dir,
                progress=False,
                hooks=hooks,
            )
        reporter.flush()
    except StopRun:
        raise SystemExit(0) from None  # the scheduler's stop, its status written: Tune's graceful exit
    except SystemExit:
        # Tune's stop (sys.exit(0) inside tune.report) outside the loop's hooks: say what happened.
        _stopped_by_tune(run_dir, spec)
        raise
    except RunLockedError as err:
        # Another process writes this run (a killed driver's worker not yet gone): not this trial's
        # failure and not its files to touch. Tune retries it (max_failures) once that process is gone.
        raise RuntimeError(str(err)) from None
    except WriteError as err:
        # The disk or the directory failed (full, read-only, gone), not the trial: its last good
        # checkpoint is intact, so it is left unfinished for `td3 sweep --resume DIR` once that is fixed.
        # Not retried by Tune now: a full disk stays full.
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        with contextlib.suppress(OSError):
            from td3.store.rundir import set_status

            set_status(
                run_dir, "interrupted", int(read_status(run_dir).get("step", 0)), f"WriteError: {message}"
            )
        print(
            f"td3 sweep: trial {spec['dir']} stopped: {message}; or, for the whole sweep, "
            f"`td3 sweep --resume {spec['out']}`",
            file=sys.stderr,
            flush=True,
        )
    except TD3Error as err:
        # The trial's own failure (NaN in the env, an env this node cannot make): record it, do not retry.
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        if read_status(run_dir).get("status") != "failed":
            from td3.store.rundir import set_status

            run_dir.mkdir(parents=True, exist_ok=True)
            set_status(
                run_dir,
                "failed",
                int(read_status(run_dir).get("step", 0)),
                f"{type(err).__name__}: {message}",
            )
        print(f"td3 sweep: trial {spec['dir']} failed: {message}", file=sys.stderr, flush=True)
    except Exception as err:
        # Anything else (out of memory, a lost file system) may pass: Tune retries the trial from its
        # checkpoint (max_failures), so the run is not left marked failed by the loop. After the
        # scheduler's stop the process is being ended under this thread (module globals gone, hence
        # errors like "'NoneType' object has no attribute ..."): the stop's status stands.
        if (run_dir / "config.json").is_file() and not (reporter is not None and reporter.stopped):
            from td3.store.rundir import set_status

            step = int(read_status(run_dir).get("step", 0))
            first = str(err).splitlines()[0] if str(err) else ""
            set_status(run_dir, "interrupted", step, f"to be retried after {type(err).__name__}: {first}")
        raise


def stop_message(spec: dict[str, Any], step: int) -> str:
    """Why Tune stopped the trial of ``spec`` at ``step``, for its status.json.

    Tune stops a trial in the same way when its scheduler decides to (final: ``--resume`` leaves it)
    and when the sweep's driver is interrupted (Ctrl-C: the driver has written INTERRUPTED_FILE first;
    resumable). A sweep without a scheduler is never stopped early.
    """
    if spec.get("scheduler") and not (Path(spec["out"]) / INTERRUPTED_FILE).exists():
        return f"stopped early by the sweep's scheduler at step {step}"
    return f"stopped with its sweep at step {step}; `td3 sweep --resume {spec['out']}` continues it"


def _stopped_by_tune(run_dir: Path, spec: dict[str, Any]) -> None:
    from td3.store.rundir import set_status

    steps = int(spec["steps"])

    status = read_status(run_dir)
    if not (run_dir / "config.json").is_file() or status.get("status") == "complete":
        return
    folder = checkpoint.latest(run_dir / "checkpoints")
    if folder is not None and folder.name == f"step_{steps:09d}":
        set_status(run_dir, "complete", steps)  # stopped at its very end, with everything written
    else:
        step = int(status.get("step", 0))
        set_status(run_dir, "interrupted", step, stop_message(spec, step))
