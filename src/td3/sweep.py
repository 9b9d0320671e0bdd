"""``td3 sweep``: a grid of (env, setting, seed) trials on Ray Tune, on this machine or a Ray cluster.

Every trial is an ordinary td3 run directory, ``DIR/<env>/<setting>/s<seed>/``, trained in-process by
``loop.train`` (or ``loop.resume``) inside a Tune function trainable; the loop's ``Hooks`` report each
evaluation (return_mean, step) to Tune and hand it each checkpoint. Tune gets a small pointer to td3's
checkpoint, not a copy of it (a replay buffer can be a gigabyte): td3's own checkpoint in the run
directory is what a restarted trial resumes from, and because td3's resume is exact, a trial killed
and restarted writes the same eval.csv as one never stopped. So DIR must be a folder every node of a
cluster reaches (a shared file system); it is also Tune's storage path (``DIR/tune/``).

Faults: a trial whose process dies (kill -9, a lost node) is retried by Tune (``max_failures``) and
resumes from its checkpoint; a trial that fails for a reason of its own (a td3 error: NaN in the env,
an env that cannot be made there) ends with its reason in status.json and is not retried; a stopped
or killed driver is continued by ``td3 sweep --resume DIR``, which leaves finished trials alone.

td3's files are the sweep's record, Tune's are not read back: ``--resume`` starts a fresh Tune
experiment over the trials whose status.json is not final (complete, failed, stopped early), each
resuming from its own checkpoint. Tune's experiment state is cloudpickle, uploaded to ``DIR/tune``
non-atomically, and a driver killed mid-upload leaves it torn (measured: an empty search-state file,
after which ``Tuner.restore`` restarted the experiment with empty trial configs). One driver runs a
sweep at a time (an flock on ``DIR/.lock``). The spec (``DIR/sweep.json``) is plain JSON; the summary
is computed from the trials' files (``td3.stats``), so ``td3 sweep --summary DIR`` needs no Ray.

Ray is imported only inside the functions that use it: ``import td3`` does not pay for it.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import itertools
import json
import math
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3 import checkpoint, rundir, stats
from td3.config import TD3Config, parse_overrides, preset
from td3.errors import ConfigError, RunDirError, RunLockedError, TD3Error, WriteError

SWEEP_FORMAT = "td3-sweep/1"
SPEC_FILE = "sweep.json"
OUTCOMES_FILE = "outcomes.json"
SUMMARY_FILE = "summary.csv"
TUNE_DIR = "tune"  # Ray Tune's experiment folder under DIR
RAY_MISSING = 'td3 sweep needs Ray (Tune): pip install -e ".[sweep]" (or pip install "td3[sweep]")'
SCHEDULERS = ("asha",)
SAMPLERS = ("loguniform", "uniform", "choice")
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
    "wall_s_mean",
    "failed",
    "stopped_early",
    "failures",
)


# -- the trials ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trial:
    """One (env, setting, seed) of a sweep and the fields its setting changes from the preset."""

    env: str
    setting: str
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def dir(self) -> str:
        """The run directory, relative to the sweep's DIR."""
        return f"{_safe(self.env)}/{self.setting}/s{self.seed}"


def _safe(name: str) -> str:
    return name.replace(":", "_").replace("/", "_")


def _shown(value: Any) -> str:
    """A value as a setting's name shows it: 64x64 for layer sizes, true/false, floats as repr."""
    if isinstance(value, (tuple, list)):
        return "x".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


def parse_grid(pairs: Sequence[str]) -> dict[str, list[Any]]:
    """``["critic_lr=3e-4,1e-3"]`` -> {"critic_lr": [0.0003, 0.001]}; layer sizes as 64x64,256x256."""
    grid: dict[str, list[Any]] = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--grid expects field=value1,value2,..., got {pair!r}")
        if name in grid:
            raise ConfigError(f"--grid names {name} twice; give all its values in one --grid {name}=a,b")
        parts = [p.strip() for p in raw.split(",") if p.strip()]
        if not parts:
            raise ConfigError(f"--grid {name}= gives no values; list them, e.g. --grid {name}=a,b")
        values = [parse_overrides([f"{name}={p}"])[name] for p in parts]
        if len({_shown(v) for v in values}) != len(values):
            raise ConfigError(f"--grid {name} repeats a value ({raw}); each value is one setting")
        grid[name] = values
    return grid


def parse_samples(pairs: Sequence[str]) -> dict[str, list[Any]]:
    """``["actor_lr=loguniform:1e-4:1e-3", "batch_size=choice:64,256"]`` -> {field: [kind, args...]}."""
    specs: dict[str, list[Any]] = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        name = name.strip()
        kind, _, rest = raw.partition(":")
        kind = kind.strip()
        if not sep or not name or kind not in SAMPLERS or not rest:
            raise ConfigError(
                f"--sample expects field=loguniform:LOW:HIGH, field=uniform:LOW:HIGH or "
                f"field=choice:A,B,..., got {pair!r}"
            )
        if name in specs:
            raise ConfigError(f"--sample names {name} twice")
        if kind == "choice":
            parts = [p.strip() for p in rest.split(",") if p.strip()]
            values = [parse_overrides([f"{name}={p}"])[name] for p in parts]
            if not values:
                raise ConfigError(f"--sample {name}=choice: lists no values")
            specs[name] = ["choice", *values]
            continue
        bounds = rest.split(":")
        typed = parse_overrides([f"{name}={bounds[0]}"])[name] if bounds else None
        if len(bounds) != 2 or isinstance(typed, (bool, str, tuple)):
            raise ConfigError(
                f"--sample {name}={raw}: {kind} takes LOW:HIGH of a numeric field, "
                f"e.g. {name}={kind}:1e-4:1e-3"
            )
        try:
            low, high = float(bounds[0]), float(bounds[1])
        except ValueError:
            raise ConfigError(f"--sample {name}={raw}: LOW and HIGH must be numbers") from None
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ConfigError(f"--sample {name}={raw}: need finite LOW < HIGH")
        if kind == "loguniform" and low <= 0:
            raise ConfigError(f"--sample {name}={raw}: loguniform needs LOW > 0")
        specs[name] = [kind, low, high]
    return specs


def _draw(spec: list[Any], is_int: bool, rng: np.random.Generator) -> Any:
    """One value of a --sample spec; floats rounded to 3 significant digits so the name is the value."""
    kind = spec[0]
    if kind == "choice":
        return spec[1 + int(rng.integers(len(spec) - 1))]
    low, high = spec[1], spec[2]
    x = (
        math.exp(rng.uniform(math.log(low), math.log(high)))
        if kind == "loguniform"
        else rng.uniform(low, high)
    )
    return int(round(x)) if is_int else float(f"{x:.3g}")


def plan(
    envs: Sequence[str],
    seeds: Sequence[int],
    preset_name: str = "fujimoto",
    sets: Mapping[str, Any] | None = None,
    grid: Mapping[str, Sequence[Any]] | None = None,
    sample: Mapping[str, list[Any]] | None = None,
    samples: int = 1,
    sample_seed: int = 0,
) -> list[Trial]:
    """Every trial of a sweep, each setting validated by TD3Config for every env; raises ConfigError.

    The settings are the product of the grid's values (times ``samples`` draws of the ``sample`` specs,
    from a Generator seeded by ``sample_seed``); every setting runs every seed on every env.
    """
    sets, grid, sample = dict(sets or {}), dict(grid or {}), dict(sample or {})
    if not envs:
        raise ConfigError("give at least one env id to sweep over")
    if len(set(envs)) != len(envs):
        raise ConfigError(f"an env is named twice: {' '.join(envs)}")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"seeds must be distinct non-negative integers, got {list(seeds)}")
    if not isinstance(samples, int) or samples < 1:
        raise ConfigError(f"--samples must be >= 1, got {samples}")
    if samples > 1 and not sample:
        raise ConfigError(
            "--samples draws from --sample specs; add one, e.g. --sample actor_lr=loguniform:1e-4:1e-3"
        )
    for name, values in grid.items():
        if not values:
            raise ConfigError(f"the grid gives {name} no values")
    twice = (set(sets) & set(grid)) | (set(sets) & set(sample)) | (set(grid) & set(sample))
    if twice:
        raise ConfigError(f"{', '.join(sorted(twice))} is set more than once (--set, --grid, --sample)")
    base = preset(preset_name, envs[0], **sets)  # unknown preset or a bad --set: fail before the grid
    is_int = {
        k: isinstance(getattr(base, k, None), int) and not isinstance(getattr(base, k), bool) for k in sample
    }
    rng = np.random.default_rng(sample_seed)
    points: list[tuple[str, dict[str, Any]]] = []
    for i in range(samples if sample else 1):
        drawn = {k: _draw(spec, is_int[k], rng) for k, spec in sample.items()}
        for values in itertools.product(*grid.values()):
            point = {**dict(zip(grid, values, strict=True)), **drawn}
            name = ",".join([preset_name, *(f"{k}={_shown(v)}" for k, v in point.items())])
            if sample and samples > 1:
                name = f"{preset_name},n{i}" + name[len(preset_name) :]
            points.append((name, point))
    trials = []
    for env in envs:
        for name, point in points:
            try:
                preset(preset_name, env, **sets, **point)
            except ConfigError as err:
                raise ConfigError(f"setting {name} on {env}: {err}") from None
            for seed in seeds:
                trials.append(Trial(env, name, int(seed), {**sets, **point}))
    return trials


# -- inside a trial (a Ray worker) ----------------------------------------------------------------

_HELD_LOCKS: list[Any] = []  # the core lock this worker holds; the kernel drops it when the process dies


CORE_WAIT_S = 30.0  # how long a trial waits for the cores of a trial that just ended (its process exiting)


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
    lock_dir = Path(tempfile.gettempdir()) / f"td3-cores-{os.getuid()}"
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


def _read_status(run_dir: Path) -> dict[str, Any]:
    try:
        record = json.loads((run_dir / "status.json").read_text())
        return record if isinstance(record, dict) else {}
    except (OSError, ValueError):
        return {}


class _Reporter:
    """The loop's Hooks for a Tune trial: every evaluation reported, every checkpoint handed over."""

    def __init__(
        self, tune: Any, run_dir: Path, steps: int, config: TD3Config, extra: dict[str, Any]
    ) -> None:
        self.tune, self.run_dir, self.steps, self.config, self.extra = tune, run_dir, steps, config, extra
        self.last: dict[str, Any] = {"step": 0, "return_mean": math.nan, "return_std": math.nan}
        self.pending: dict[str, Any] | None = None
        with contextlib.suppress(TD3Error):  # a resumed trial: its last evaluation so far
            from td3.plot import read_run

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
            from td3.loop import StopRun

            if step >= self.steps and checkpoint:
                rundir.set_status(self.run_dir, "complete", step)
            else:
                rundir.set_status(
                    self.run_dir,
                    "interrupted",
                    step,
                    f"stopped early by the sweep's scheduler at step {step}",
                )
            raise StopRun from None

    def flush(self) -> None:
        if self.pending is not None:
            self.tune.report({**self.pending, **self.extra})
            self.pending = None


def _trial_main(config: dict[str, Any]) -> None:
    """The Tune function trainable: train (or resume) one run directory; td3 errors end the trial."""
    spec = config.get("trial")
    if not isinstance(spec, dict):
        raise RuntimeError(
            f"a td3 sweep trial needs its 'trial' entry in the Tune config, got {sorted(config)}"
        )
    cores = _claim_cores(int(spec["cpus"]))  # before anything starts JAX's thread pools
    from ray import tune

    from td3 import checkpoint
    from td3.loop import Hooks, StopRun, resume, train

    run_dir = Path(spec["out"]) / spec["dir"]
    steps = int(spec["steps"])
    extra = {"pid": os.getpid(), "cores": ",".join(map(str, cores))}
    status = _read_status(run_dir)
    if status.get("status") in ("complete", "failed"):
        return  # finished before the driver could record it: leave its files exactly as they are
    try:
        cfg = preset(spec["preset"], spec["env"], **_from_json(spec["overrides"]))
        reporter = _Reporter(tune, run_dir, steps, cfg, extra)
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
        _stopped_by_tune(run_dir, steps)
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
            from td3.rundir import set_status

            set_status(
                run_dir, "interrupted", int(_read_status(run_dir).get("step", 0)), f"WriteError: {message}"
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
        if _read_status(run_dir).get("status") != "failed":
            from td3.rundir import set_status

            run_dir.mkdir(parents=True, exist_ok=True)
            set_status(
                run_dir,
                "failed",
                int(_read_status(run_dir).get("step", 0)),
                f"{type(err).__name__}: {message}",
            )
        print(f"td3 sweep: trial {spec['dir']} failed: {message}", file=sys.stderr, flush=True)
    except Exception as err:
        # Anything else (out of memory, a lost file system) may pass: Tune retries the trial from its
        # checkpoint (max_failures), so the run is not left marked failed by the loop.
        if (run_dir / "config.json").is_file():
            from td3.rundir import set_status

            step = int(_read_status(run_dir).get("step", 0))
            first = str(err).splitlines()[0] if str(err) else ""
            set_status(run_dir, "interrupted", step, f"to be retried after {type(err).__name__}: {first}")
        raise


def _stopped_by_tune(run_dir: Path, steps: int) -> None:
    from td3 import checkpoint
    from td3.rundir import set_status

    status = _read_status(run_dir)
    if not (run_dir / "config.json").is_file() or status.get("status") == "complete":
        return
    folder = checkpoint.latest(run_dir / "checkpoints")
    if folder is not None and folder.name == f"step_{steps:09d}":
        set_status(run_dir, "complete", steps)  # stopped at its very end, with everything written
    else:
        step = int(status.get("step", 0))
        set_status(run_dir, "interrupted", step, f"stopped early by the sweep's scheduler at step {step}")


def _trial_dirname(trial: Any) -> str:
    """Tune's folder of a trial (Tune's own files only; the run directory is DIR/<env>/<setting>/s<seed>)."""
    return f"trial_{trial.trial_id}"


def _to_json(overrides: Mapping[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}


def _from_json(overrides: Mapping[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


# -- the driver ----------------------------------------------------------------------------------


def _import_tune() -> Any:
    try:
        from ray import tune
    except ImportError:
        raise ConfigError(RAY_MISSING) from None
    return tune


def _start_ray(address: str | None, cpus: int | None, cpus_per_trial: int, quiet: bool) -> None:
    """Local Ray in this process (a new instance, never a stale one) or join the cluster at ``address``."""
    import logging

    import ray

    from td3.parallel import SINGLE_THREAD_XLA

    os.environ["RAY_CHDIR_TO_TRIAL_DIR"] = "0"  # Tune passes it on to the trials: they keep the cwd
    # Tune warns when checkpoints come often; a td3 checkpoint hands Tune only a small pointer file.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    env_vars = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false", "RAY_CHDIR_TO_TRIAL_DIR": "0"}
    xla = os.environ.get("XLA_FLAGS", "")
    if cpus_per_trial == 1:
        xla = f"{xla} {SINGLE_THREAD_XLA}".strip()
    if xla:
        env_vars["XLA_FLAGS"] = xla
    if "PYTHONPATH" in os.environ:
        env_vars["PYTHONPATH"] = os.environ["PYTHONPATH"]
    kwargs: dict[str, Any] = {
        "runtime_env": {"env_vars": env_vars},
        "logging_level": logging.WARNING,
        "log_to_driver": not quiet,
    }
    if address is None:
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, **kwargs)
    else:
        ray.init(address=address, **kwargs)


def _finished(run_dir: Path, steps: int) -> bool:
    """Whether a trial's own files say it is done: complete, failed, or stopped early by the scheduler."""
    status = _read_status(run_dir)
    state = status.get("status")
    if state == "complete":
        return int(status.get("step", -1)) == steps
    return state == "failed" or (state == "interrupted" and "stopped early" in status.get("message", ""))


def unfinished(out: str | Path) -> list[dict[str, Any]]:
    """The trials of the sweep in ``out`` that ``--resume`` runs: those whose status.json is not final.

    Furthest checkpoint first (ties in the sweep's order), so that on fewer cores than trials the
    half-done runs end before new ones start.
    """
    out = Path(out)
    spec = read_spec(out)
    left = [t for t in spec["trials"] if not _finished(out / t["dir"], int(spec["steps"]))]
    return sorted(left, key=lambda t: -(checkpoint.latest_step(out / t["dir"] / "checkpoints") or 0))


def _tuner(out: Path, spec: dict[str, Any], trials: list[dict[str, Any]], quiet: bool) -> Any:
    tune = _import_tune()
    if quiet:
        os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # Tune's older reporter, silent at verbose=0
    trainable = tune.with_resources(
        _trial_main, {"cpu": spec["cpus_per_trial"], "gpu": spec["gpus_per_trial"]}
    )
    scheduler = None
    if spec["scheduler"] == "asha":
        from ray.tune.schedulers import ASHAScheduler

        eval_every = preset(spec["preset"], spec["envs"][0], **_from_json(spec["sets"])).eval_every
        scheduler = ASHAScheduler(
            time_attr="step",
            max_t=spec["steps"],
            grace_period=max(eval_every, spec["steps"] // 9),
            reduction_factor=3,
        )
    param_trials = [
        {
            **t,
            "out": str(out.resolve()),
            "preset": spec["preset"],
            "steps": spec["steps"],
            "cpus": spec["cpus_per_trial"],
        }
        for t in trials
    ]
    return tune.Tuner(
        trainable,
        param_space={"trial": tune.grid_search(param_trials)},
        tune_config=tune.TuneConfig(
            metric="return_mean",
            mode="max",
            scheduler=scheduler,
            reuse_actors=False,  # a fresh process per trial: JAX starts in it after the cores are pinned
            trial_dirname_creator=_trial_dirname,
        ),
        run_config=tune.RunConfig(
            name=TUNE_DIR,
            storage_path=str(out.resolve()),
            failure_config=tune.FailureConfig(max_failures=spec["max_failures"]),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
            verbose=0 if quiet else 1,
        ),
    )


def _record_outcomes(out: Path, results: Any) -> None:
    """What only Tune knows: the trials that errored after their last retry, and why (one line each)."""
    outcomes: dict[str, dict[str, str]] = {}
    for result in results:
        d = (result.config or {}).get("trial", {}).get("dir")
        if d is not None and result.error is not None:
            outcomes[d] = {"outcome": "error", "reason": _error_line(result.error)}
    rundir.write_json_atomic(out / OUTCOMES_FILE, outcomes)


def _error_line(error: BaseException) -> str:
    """A Ray error in one line: the raised exception's own line where the text has one, else its first."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    raised = [line for line in lines if re.match(r"^[A-Za-z_.]+(Error|Exception): ", line)]
    return f"{type(error).__name__}: {(raised or lines or [''])[-1 if raised else 0]}"


def _run(out: Path, spec: dict[str, Any], address: str | None, cpus: int | None, quiet: bool) -> Summary:
    """Run the trials the sweep's files say are not finished (all of them, the first time)."""
    _import_tune()
    import ray

    trials = unfinished(out)
    if trials:
        # A previous driver's Tune state is not read back (see the module's docstring): start afresh.
        shutil.rmtree(out / TUNE_DIR, ignore_errors=True)
        _start_ray(address, cpus, int(spec["cpus_per_trial"]), quiet)
        try:
            results = _tuner(out, spec, trials, quiet).fit()
            _record_outcomes(out, results)
        finally:
            ray.shutdown()
    summary = summarize(out)
    if not quiet:
        print(summary.table())
        print(f"summary: {out / SUMMARY_FILE}")
    return summary


def sweep(
    envs: str | Sequence[str],
    *,
    seeds: Sequence[int] | str = (0,),
    preset_name: str = "fujimoto",
    sets: Mapping[str, Any] | None = None,
    grid: Mapping[str, Sequence[Any]] | None = None,
    sample: Mapping[str, list[Any]] | None = None,
    samples: int = 1,
    sample_seed: int = 0,
    scheduler: str | None = None,
    steps: int = 1_000_000,
    out: str | Path,
    address: str | None = None,
    cpus: int | None = None,
    cpus_per_trial: int = 1,
    gpus_per_trial: float = 0,
    max_failures: int = 3,
    quiet: bool = False,
) -> Summary:
    """Train every (env, setting, seed) of a grid on Ray Tune into ``out``; returns the summary.

    ``grid`` maps fields to values ({"critic_lr": [3e-4, 1e-3]}); ``sample`` maps fields to
    ["loguniform", low, high], ["uniform", low, high] or ["choice", a, b, ...], drawn ``samples`` times.
    ``address`` joins a Ray cluster ("auto" or "HOST:PORT"); without it a local Ray instance with
    ``cpus`` CPUs (default: all) runs here. Everything is validated before anything is created.
    """
    from td3.envs import make_env
    from td3.parallel import parse_seeds

    envs = [envs] if isinstance(envs, str) else list(envs)
    seeds = parse_seeds(seeds) if isinstance(seeds, str) else [int(s) for s in seeds]
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ConfigError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(cpus_per_trial, int) or cpus_per_trial < 1:
        raise ConfigError(f"--cpus-per-trial must be an integer >= 1, got {cpus_per_trial!r}")
    if not isinstance(gpus_per_trial, (int, float)) or gpus_per_trial < 0:
        raise ConfigError(f"--gpus-per-trial must be >= 0, got {gpus_per_trial!r}")
    if not isinstance(max_failures, int) or max_failures < 0:
        raise ConfigError(f"max_failures must be >= 0, got {max_failures!r}")
    if cpus is not None and (address is not None or cpus < cpus_per_trial):
        raise ConfigError("--cpus sizes the local Ray instance: >= --cpus-per-trial, and not with --address")
    if scheduler is not None and scheduler not in SCHEDULERS:
        raise ConfigError(f"unknown scheduler {scheduler!r}; choose {', '.join(SCHEDULERS)}")
    trials = plan(envs, seeds, preset_name, sets, grid, sample, samples, sample_seed)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RunDirError(f"{out} already holds files; continue that sweep with `td3 sweep --resume {out}`")
    _import_tune()  # the missing extra is reported before anything is made
    for env in envs:
        make_env(env).close()
    spec = {
        "format": SWEEP_FORMAT,
        "envs": envs,
        "seeds": seeds,
        "preset": preset_name,
        "sets": _to_json(sets or {}),
        "grid": {k: [_to_json({k: v})[k] for v in vs] for k, vs in (grid or {}).items()},
        "sample": dict(sample or {}),
        "samples": samples,
        "sample_seed": sample_seed,
        "scheduler": scheduler,
        "steps": steps,
        "address": address,
        "cpus_per_trial": cpus_per_trial,
        "gpus_per_trial": gpus_per_trial,
        "max_failures": max_failures,
        "trials": [
            {
                "env": t.env,
                "setting": t.setting,
                "seed": t.seed,
                "overrides": _to_json(t.overrides),
                "dir": t.dir,
            }
            for t in trials
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    with rundir.lock(out, then=f"td3 sweep --resume {out}"):
        rundir.write_json_atomic(out / SPEC_FILE, spec)
        return _run(out, spec, address=address, cpus=cpus, quiet=quiet)


def read_spec(out: str | Path) -> dict[str, Any]:
    """DIR/sweep.json; RunDirError (one line) when DIR is not a td3 sweep."""
    out = Path(out)
    try:
        spec = json.loads((out / SPEC_FILE).read_text())
    except FileNotFoundError:
        raise RunDirError(
            f"{out} is not a td3 sweep (no {SPEC_FILE}); start one with td3 sweep ENV --out DIR"
        ) from None
    except (OSError, ValueError):
        raise RunDirError(f"{out / SPEC_FILE} is corrupt") from None
    if not isinstance(spec, dict) or spec.get("format") != SWEEP_FORMAT:
        raise RunDirError(f"{out / SPEC_FILE} is not a td3 sweep spec (format {SWEEP_FORMAT} expected)")
    return spec


def resume_sweep(
    out: str | Path, *, address: str | None = None, cpus: int | None = None, quiet: bool = False
) -> Summary:
    """Finish a stopped or killed sweep: the trials not finished continue from their checkpoints.

    Finished trials (complete, failed, stopped early) are left alone, their files untouched.
    """
    out = Path(out)
    spec = read_spec(out)
    with rundir.lock(out, then=f"td3 sweep --resume {out}"):
        return _run(out, spec, address=address or spec.get("address"), cpus=cpus, quiet=quiet)


# -- the summary -----------------------------------------------------------------------------------


@dataclass
class Summary:
    """One row per (env, setting) of a sweep, in the order of its spec (SUMMARY_COLUMNS)."""

    rows: list[dict[str, Any]]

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
        widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
        text = ["  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip() for line in lines]
        for r in self.rows:
            if r["failures"]:
                text.append(f"{r['env']} {r['setting']}: {r['failures']}")
        left = self.unfinished
        if left:
            text.append(f"{left} trial(s) not finished: td3 sweep --resume DIR continues them")
        return "\n".join(text)


def summarize(out: str | Path) -> Summary:
    """The summary of the sweep in ``out`` from its trials' files; also written to DIR/summary.csv.

    Per (env, setting), over the seeds that completed: the final evaluation's return, mean and 95%
    t-interval over seeds and the interquartile mean; the paper's statistic (max over evaluations of
    the mean over seeds, at the steps every completed seed evaluated); the mean wall time of a seed;
    failed trials with their reasons and trials stopped early by the scheduler.
    """
    from td3.plot import read_run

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
    rows = []
    for (env, setting), trials in groups.items():
        done, failures, stopped, walls = [], [], 0, []
        for t in trials:
            run_dir = out / t["dir"]
            status = _read_status(run_dir)
            outcome = outcomes.get(t["dir"], {})
            if status.get("status") == "complete" and int(status.get("step", -1)) == steps:
                run = read_run(run_dir)
                done.append(run)
                walls.append(_last_wall(run_dir))
            elif status.get("status") == "failed":
                failures.append(f"s{t['seed']}: {status.get('message', 'failed')}")
            elif outcome.get("outcome") == "error":
                failures.append(f"s{t['seed']}: {outcome.get('reason', 'error')}")
            elif status.get("status") == "interrupted" and "stopped early" in status.get("message", ""):
                stopped += 1
        finals = [float(r.returns[-1]) for r in done]
        mean, low, high = stats.t_interval(finals)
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
                "wall_s_mean": float(np.mean(walls)) if walls else math.nan,
                "failed": len(failures),
                "stopped_early": stopped,
                "failures": "; ".join(failures),
            }
        )
    summary = Summary(rows)
    text = io.StringIO()
    writer = csv.DictWriter(text, SUMMARY_COLUMNS)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    rundir.write_atomic(out / SUMMARY_FILE, text.getvalue())
    return summary


def _last_wall(run_dir: Path) -> float:
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        return float(rows[-1]["wall_s"])
    except (IndexError, KeyError, ValueError):
        return math.nan
