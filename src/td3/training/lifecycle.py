"""The run lifecycle every training loop shares; a loop supplies only what differs.

What this module owns, once for all loops:

- the run directory's lock, ``config.json`` on a fresh start or an extended ``--steps``, ``status.json``
  (``running`` at each log point, then ``complete``, ``interrupted`` or ``failed`` with a one-line reason),
  and a line in ``sessions.jsonl`` for each start and resume (package versions, CPU, cores; a resume on
  another setup says what changed);
- SIGINT/SIGTERM turned into a flag: the loop stops at its next step boundary, a checkpoint is written,
  and the run ends ``interrupted`` (a second Ctrl-C stops at once);
- the logger (CSV, TensorBoard) and the progress bar, opened and closed whatever happens;
- the cadence: an evaluation before the first step, every ``eval_every`` env steps and at the end; a
  checkpoint every ``checkpoint_every`` steps, at the end and on a stop; the wall clock and episode count
  that checkpoints carry across sessions;
- a failed write turned into one line naming the file, the step, the last good checkpoint and the command
  that continues.

A loop (``Loop`` below) supplies its fresh state, its restore from a checkpoint, the groups it saves, one
chunk of collect-and-update and its evaluation. Two loops implement it today: td3.training.classic (one
Gymnasium env on the host, one update per env step) and td3.training.vector (N JAX-native envs and the
updates in one compiled program).
"""

from __future__ import annotations

import contextlib
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from td3.agent.config import TD3Config
from td3.agent.learners import Learner, LearnerState
from td3.errors import CheckpointError, ConfigError, TD3Error, WriteError, write_error
from td3.store import checkpoint, rundir
from td3.store.logs import Mirror, Progress, RunLogger, note_mirror_failure
from td3.use.policy import Policy

EVAL_SEED_OFFSET = 100  # evaluation is seeded seed + 100, as in the authors' code


@dataclass
class TrainResult:
    """What ``train`` and ``resume`` return."""

    run_dir: Path
    agent: Learner
    state: LearnerState
    steps: int
    eval_returns: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray
    interrupted: bool = False

    def policy(self) -> Policy:
        """The deterministic policy, mapping observations to actions in the env's own units."""
        deployed = self.agent.deployed(self.state)
        return Policy(self.agent, deployed, self.action_low, self.action_high, self.state.obs_norm)


@dataclass(frozen=True)
class Hooks:
    """Calls the loop makes to whoever drives it (a sweep trial reporting to its engine); all optional.

    ``on_evaluation(step, returns)`` runs after each evaluation is logged; ``on_checkpoint(step, folder)``
    after each checkpoint is complete on disk (at a step with both, the evaluation comes first).
    ``mirrors``: loggers that get every scalar the run logs (td3.store.logs.Mirror, e.g. W&B's
    td3.store.wandb_log.WandbMirror); started by the run, closed by whoever made them.
    """

    on_evaluation: Callable[[int, np.ndarray], None] | None = None
    on_checkpoint: Callable[[int, Path], None] | None = None
    mirrors: tuple[Mirror, ...] = ()


class StopRun(BaseException):  # noqa: N818 - a stop, not an error
    """Raised by a hook to end the run at once, status.json already written by the hook.

    A sweep trial raises it when Tune's scheduler stops the trial: Tune may end the process any moment
    after, so the hook writes the status first and the loop leaves it as it is.
    """


def end_status(err: BaseException) -> tuple[str, str] | None:
    """status.json's (status, message) for a run that ``err`` ended; None for a StopRun (already written)."""
    if isinstance(err, StopRun):
        return None
    if isinstance(err, SystemExit):  # sys.exit from a hook or a library: a stop, not a failure
        return "interrupted", f"stopped by SystemExit({err.code})"
    status = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
    return status, (str(err).splitlines()[0] if str(err) else type(err).__name__)


class StopFlag:
    """SIGINT/SIGTERM set a flag; the loop checkpoints at the next step boundary and stops."""

    def __init__(self) -> None:
        self.raised: str | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._old.clear()
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.raised is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.raised = signal.Signals(signum).name

    def __exit__(self, *_: Any) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def check_steps_seed(steps: Any, seed: Any) -> None:
    """A run's step count and seed, as every loop takes them; raises ConfigError naming the bad one."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ConfigError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")


class Session:
    """What a loop's chunk may touch of the run in progress: the stop flag, episode logging, the bar."""

    def __init__(self, logger: RunLogger, bar: Progress, stop: StopFlag) -> None:
        self.logger, self.bar, self.stop = logger, bar, stop
        self.episodes_done = 0

    def episode(self, step: int, ret: float, length: int) -> None:
        """A training episode ended at env step ``step``."""
        self.logger.episode(step, ret, length)
        self.episodes_done += 1


class Loop(Protocol):
    """What a training loop supplies; ``Carry`` is whatever state it carries between chunks."""

    @property
    def agent(self) -> Learner: ...

    @property
    def config(self) -> TD3Config: ...

    def fresh(self) -> Any:
        """The carry before the first env step."""
        ...

    def restore(self, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Any:
        """The carry a checkpoint (as ``checkpoint.load`` returns it) holds."""
        ...

    def steps_done(self, carry: Any) -> int:
        """Env steps done so far."""
        ...

    def save_groups(self, carry: Any) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
        """The array groups and JSON metadata of a checkpoint of ``carry`` (the lifecycle adds its own)."""
        ...

    def advance(self, carry: Any, until: int, session: Session) -> tuple[Any, dict[str, float] | None]:
        """Collect and update from the carry's step towards ``until`` and return the new carry.

        May stop earlier (at ``session.stop``, after finishing a step) or later (a loop whose chunks have a
        fixed length). The dict, when not None, holds scalars to log at the new step (``perf/...``,
        ``losses/...``).
        """
        ...

    def evaluate(self, carry: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """One deterministic evaluation of the carry's policy: each episode's return, and where the env is
        a goal env its success (1, 0, or NaN where the env did not report it), else None."""
        ...

    def train_state(self, carry: Any) -> LearnerState:
        """The carry's learner state (what ``td3.load`` reads back)."""
        ...


def _crossed(before: int, now: int, every: int) -> bool:
    return bool(every) and now // every > before // every


def _next_boundary(t: int, steps: int, config: TD3Config) -> int:
    """The first step after ``t`` at which something is due: a log line, an evaluation, a checkpoint."""
    due = [steps]
    for every in (config.log_every, config.eval_every, config.checkpoint_every):
        if every:
            due.append((t // every + 1) * every)
    return min(due)


class Lifecycle:
    """One training run in one directory, driven through a ``Loop``."""

    def __init__(self, run_dir: Path, record: dict[str, Any], loop: Loop, hooks: Hooks | None) -> None:
        self.run_dir, self.record, self.loop = run_dir, record, loop
        self.hooks = hooks or Hooks()
        self._setup: dict[str, Any] = {}  # rundir.setup() of this process, in each checkpoint it writes

    def run(self, steps: int, restored: tuple[dict, dict] | None, show: bool) -> TrainResult:
        """Train to ``steps`` env steps from scratch (``restored`` None) or from a loaded checkpoint."""
        loop, config = self.loop, self.loop.config
        carry = loop.fresh() if restored is None else loop.restore(*restored)
        t = loop.steps_done(carry)
        elapsed0 = float(restored[1]["elapsed_s"]) if restored is not None else 0.0
        bar = Progress(steps, t, self.record["env_name"], enabled=show)
        stop = StopFlag()
        logger: RunLogger | None = None
        last = np.zeros(0)
        try:
            if restored is not None and rundir.read_config(self.run_dir)["steps"] != steps:
                rundir.write_json_atomic(self.run_dir / "config.json", self.record)  # --steps extended it
            # First, before the logs are cut back to the checkpoint: a disk that cannot take this line
            # stops the resume with nothing changed.
            event, written_by = ("start", None) if restored is None else ("resume", restored[1].get("setup"))
            self._setup = rundir.setup()
            changes = rundir.record_session(self.run_dir, event, t, self._setup, written_by)
            resume_step = t if restored is not None else None
            success = "goal" in self.record["spaces"]  # a goal env: eval.csv has its success rate
            logger = RunLogger(self.run_dir, resume_step, self._started_mirrors(resume_step), success)
            session = Session(logger, bar, stop)
            if restored is not None:
                session.episodes_done = int(restored[1]["episodes_done"])
            bar.message(f"run directory: {self.run_dir}")
            if changes:
                bar.message(
                    f"note: this run's checkpoint was computed on another setup ({'; '.join(changes)}): "
                    "it goes on exactly from the checkpoint as this setup computes, but not bit for bit "
                    "as it would have gone on there (docs/checkpoints.md)"
                )
            if config.start_steps >= steps > t:
                bar.message(
                    f"note: start_steps ({config.start_steps}) >= steps ({steps}): this run only "
                    "takes random actions and never learns; lower it with --set start_steps=N"
                )
            t_start = time.perf_counter() - elapsed0

            def evaluation(carry: Any, step: int) -> np.ndarray:
                returns, won = loop.evaluate(carry)
                returns = np.asarray(returns, np.float64)
                rate = session.logger.evaluation(step, returns, time.perf_counter() - t_start, won)
                bar.evaluated(step, float(returns.mean()), float(returns.std()), rate)
                if self.hooks.on_evaluation is not None:
                    self.hooks.on_evaluation(step, returns)
                return returns

            with stop:
                if t == 0:
                    last = evaluation(carry, 0)
                while t < steps:
                    carry, scalars = loop.advance(carry, _next_boundary(t, steps, config), session)
                    before, t = t, loop.steps_done(carry)
                    if scalars is not None:
                        logger.scalars(t, scalars)
                        rundir.set_status(self.run_dir, "running", t)
                    if _crossed(before, t, config.eval_every) or t >= steps:
                        last = evaluation(carry, t)
                    bar.advance(t)
                    if _crossed(before, t, config.checkpoint_every) or t >= steps or stop.raised:
                        self._save(carry, t, time.perf_counter() - t_start, session.episodes_done)
                    if stop.raised:
                        break
            logger, closing = None, logger
            closing.close()
            if stop.raised:
                rundir.set_status(self.run_dir, "interrupted", t, f"stopped by {stop.raised}")
                bar.message(
                    f"stopped at step {t} ({stop.raised}); continue: td3 train --resume {self.run_dir}"
                )
            else:
                rundir.set_status(self.run_dir, "complete", t)
        except BaseException as err:
            if logger is not None:
                with contextlib.suppress(OSError):  # the error being raised says more than this one
                    logger.close()
            if isinstance(err, WriteError):  # the disk or the directory failed: say where things stand
                err = WriteError(self._write_failure(err, t))
            ended = end_status(err)
            if ended is not None:
                with contextlib.suppress(OSError):  # status.json too may be impossible to write
                    rundir.set_status(self.run_dir, ended[0], t, ended[1])
            if isinstance(err, WriteError):
                raise err from None
            raise
        finally:
            bar.close()
        spaces = self.record["spaces"]
        low, high = (np.asarray(spaces[k], np.float32) for k in ("action_low", "action_high"))
        state = loop.train_state(carry)
        return TrainResult(self.run_dir, loop.agent, state, t, last, low, high, bool(stop.raised))

    def _started_mirrors(self, resume_step: int | None) -> tuple[Mirror, ...]:
        started = []
        for mirror in self.hooks.mirrors:
            try:
                mirror.start(self.run_dir, self.record, resume_step)
                started.append(mirror)
            except Exception as err:  # e.g. W&B online without a login: the run goes on without it
                note_mirror_failure(mirror, err)
        return tuple(started)

    def _save(self, carry: Any, step: int, elapsed: float, episodes: int) -> None:
        groups, meta = self.loop.save_groups(carry)
        meta = {**meta, "elapsed_s": elapsed, "episodes_done": episodes, "setup": self._setup}
        folder = checkpoint.save(self.run_dir / "checkpoints", step, groups, meta)
        if self.hooks.on_checkpoint is not None:
            self.hooks.on_checkpoint(step, folder)

    def _write_failure(self, err: OSError, step: int) -> str:
        """One line: what could not be written, at which step, the last good checkpoint, how to go on."""
        try:
            folder = checkpoint.latest(self.run_dir / "checkpoints")
        except TD3Error:
            folder = None
        where = f"{write_error(err, self.run_dir)} (at step {step})"
        if folder is None or not folder.is_dir():
            return f"{where}; no checkpoint was written yet, so start the run again once it is fixed"
        good = int(folder.name.removeprefix("step_"))
        return (
            f"{where}; the last good checkpoint is step {good} ({folder}); once fixed, continue with "
            f"`td3 train --resume {self.run_dir}`"
        )


def new_record(
    env_id: str | None,
    env_name: str,
    preset_name: str,
    seed: int,
    steps: int,
    config: TD3Config,
    spaces: dict[str, Any],
    **extra: Any,
) -> dict[str, Any]:
    """config.json of a new run: the env, preset, seed, steps, every resolved setting and the spaces,
    plus what a loop adds of its own (``extra``)."""
    return {
        "env_id": env_id,
        "env_name": env_name,
        "preset": preset_name,
        "seed": seed,
        "steps": steps,
        "config": config.to_dict(),
        "spaces": spaces,
        **extra,
    }


def read_record(run_dir: Path) -> tuple[dict[str, Any], TD3Config]:
    """A run's config.json and the TD3Config in it; CheckpointError where the config is not valid."""
    record = rundir.read_config(run_dir)
    try:
        return record, TD3Config.from_dict(record["config"])
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{run_dir / 'config.json'} has no valid config ({err})") from None


def start(
    run_dir: Path, record: dict[str, Any], make_loop: Callable[[], Loop], hooks: Hooks | None, show: bool
) -> TrainResult:
    """A new run: lock ``run_dir``, create it with ``record`` (config.json), train to ``record["steps"]``."""
    with rundir.lock(run_dir):
        rundir.create(run_dir, record)
        return Lifecycle(run_dir, record, make_loop(), hooks).run(int(record["steps"]), None, show)


def resume_run(
    run_dir: Path,
    record: dict[str, Any],
    steps: int | None,
    make_loop: Callable[[], Loop],
    hooks: Hooks | None,
    show: bool,
) -> TrainResult:
    """Continue a run from its latest checkpoint to ``steps`` (default: its configured count).

    The lock is taken before the checkpoint is read (a live writer may be replacing it); ``make_loop``
    runs after the checkpoint loaded and may refuse the run (an env whose spaces differ).
    """
    with rundir.lock(run_dir):
        groups, meta = checkpoint.load(run_dir / "checkpoints")
        target = steps if steps is not None else int(record["steps"])
        if target < meta["step"]:
            raise ConfigError(f"--steps {target} is below the checkpoint's step {meta['step']}")
        record["steps"] = target  # written to config.json only once the checkpoint has loaded
        loop = make_loop()
        return Lifecycle(run_dir, record, loop, hooks).run(target, (groups, meta), show)
