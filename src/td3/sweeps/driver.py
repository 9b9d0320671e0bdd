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
is computed from the trials' files (``td3.use.stats``), so ``td3 sweep --summary DIR`` needs no Ray.

Ray is imported only inside the functions that use it: ``import td3`` does not pay for it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from td3.agent.config import preset
from td3.errors import ConfigError, RunDirError
from td3.store import checkpoint, rundir
from td3.sweeps.plan import (
    INTERRUPTED_FILE,
    OUTCOMES_FILE,
    RAY_MISSING,
    SCHEDULERS,
    SPEC_FILE,
    SUMMARY_FILE,
    SWEEP_FORMAT,
    TUNE_DIR,
    from_json,
    plan,
    read_spec,
    read_status,
    to_json,
)
from td3.sweeps.summary import Summary, summarize
from td3.sweeps.trial import trial_main


def _import_tune() -> Any:
    try:
        from ray import tune
    except ImportError:
        raise ConfigError(RAY_MISSING) from None
    return tune


# Ray binds its servers (GCS, raylet, object manager, every worker's gRPC server) to the node's IP, which
# on Linux is the address other machines reach; only where Ray thinks clusters are off (its default on
# macOS and Windows, this variable on Linux) is the node 127.0.0.1, and then every server binds to loopback.
# Read when Ray is imported, so it is set before the first import, and only for a local sweep.
_LOCAL_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


_set_here: list[bool] = []  # whether this process set _LOCAL_ONLY for a local sweep (then imported Ray)


def _local_only(address: str | None) -> None:
    """A local sweep's Ray listens on loopback only: set _LOCAL_ONLY before Ray is imported (unless the
    environment sets it). A cluster sweep in a process that did so and then imported Ray is refused in one
    line: that process's Ray can only make loopback nodes."""
    if address is None:
        if "ray" not in sys.modules and _LOCAL_ONLY not in os.environ:
            os.environ[_LOCAL_ONLY] = "0"
            _set_here.append(True)
    elif _set_here and "ray" in sys.modules:
        raise ConfigError(
            "this Python process ran a local sweep, whose Ray listens on loopback only; run the "
            "--address sweep in a new process"
        )


def _start_ray(address: str | None, cpus: int | None, cpus_per_trial: int, quiet: bool, out: Path) -> None:
    """Local Ray in this process (a new instance, never a stale one) or join the cluster at ``address``.

    A cluster that refuses this driver's token, or that cannot be reached, is a one-line error that says
    what to do; the sweep's files are written by then, so ``td3 sweep --resume OUT`` continues it."""
    import logging

    import ray

    from td3.training.parallel import SINGLE_THREAD_XLA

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
        return
    from ray.exceptions import AuthenticationError

    try:
        ray.init(address=address, **kwargs)
    except AuthenticationError as err:
        where = os.environ.get("RAY_AUTH_TOKEN_PATH") or "~/.ray/auth_token"
        raise ConfigError(
            f"the Ray cluster at {address} wants its token and this machine's ({where}) is missing or "
            f"another: copy the head's token (`ray get-auth-token` there) to {where}, then "
            f"`td3 sweep --resume {out}` ({_first_line(err)})"
        ) from None
    except ConnectionError as err:
        raise ConfigError(
            f"no Ray cluster answers at {address} ({_first_line(err)}); start it with `ray start --head` "
            f"or fix --address, then `td3 sweep --resume {out}`"
        ) from None


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0].split(". ")[0][:200].rstrip(".") if text else type(err).__name__


def _finished(run_dir: Path, steps: int) -> bool:
    """Whether a trial's own files say it is done: complete, failed, or stopped early by the scheduler."""
    status = read_status(run_dir)
    state = status.get("status")
    if state == "complete":
        return status.get("step") == steps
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
        trial_main, {"cpu": spec["cpus_per_trial"], "gpu": spec["gpus_per_trial"]}
    )
    scheduler = None
    if spec["scheduler"] == "asha":
        from ray.tune.schedulers import ASHAScheduler

        eval_every = preset(spec["preset"], spec["envs"][0], **from_json(spec["sets"])).eval_every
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
            "scheduler": spec["scheduler"],  # whether a Tune stop can be the scheduler's (trial.py)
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
            callbacks=[_interrupt_marker(tune, out)],
        ),
    )


def _interrupt_marker(tune: Any, out: Path) -> Any:
    """A Tune callback that, once Tune has set its Ctrl-C handler (fit() does, then calls the callbacks'
    setup), puts one in front of it that first writes ``out/INTERRUPTED_FILE``: the trials Tune then
    stops read it and stay resumable instead of reading as stopped early by the scheduler."""
    import signal
    import threading

    class MarkInterrupted(tune.Callback):
        def setup(self, **info: Any) -> None:
            if threading.current_thread() is not threading.main_thread():
                return  # signal handlers only from the main thread; Tune sets none either then
            for sig in (signal.SIGINT, getattr(signal, "SIGUSR1", None)):
                if sig is None:
                    continue
                tunes = signal.getsignal(sig)
                if not callable(tunes):
                    continue

                def marked(signum: int, frame: Any, tunes: Any = tunes) -> None:
                    with contextlib.suppress(OSError):
                        (out / INTERRUPTED_FILE).write_text("the sweep's driver was interrupted\n")
                    tunes(signum, frame)

                signal.signal(sig, marked)

    return MarkInterrupted()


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
    _local_only(address)  # resume_sweep comes here first; sweep() has already called it
    _import_tune()
    import ray

    trials = unfinished(out)
    if trials:
        # A previous driver's Tune state is not read back (see the module's docstring): start afresh.
        shutil.rmtree(out / TUNE_DIR, ignore_errors=True)
        (out / INTERRUPTED_FILE).unlink(missing_ok=True)  # a previous driver's, now resumed
        _start_ray(address, cpus, int(spec["cpus_per_trial"]), quiet, out)
        try:
            results = _tuner(out, spec, trials, quiet).fit()
            _record_outcomes(out, results)
        finally:
            ray.shutdown()
            with contextlib.suppress(OSError):  # every trial has stopped: the marker has done its job
                (out / INTERRUPTED_FILE).unlink(missing_ok=True)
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
    from td3.envs.make import make_env
    from td3.training.parallel import parse_seeds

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
    _local_only(address)  # before Ray is first imported, just below
    _import_tune()  # the missing extra is reported before anything is made
    for env in envs:
        make_env(env).close()
    spec = {
        "format": SWEEP_FORMAT,
        "envs": envs,
        "seeds": seeds,
        "preset": preset_name,
        "sets": to_json(sets or {}),
        "grid": {k: [to_json({k: v})[k] for v in vs] for k, vs in (grid or {}).items()},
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
                "overrides": to_json(t.overrides),
                "dir": t.dir,
            }
            for t in trials
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    with rundir.lock(out, then=f"td3 sweep --resume {out}"):
        rundir.write_json_atomic(out / SPEC_FILE, spec)
        return _run(out, spec, address=address, cpus=cpus, quiet=quiet)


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


def _trial_dirname(trial: Any) -> str:
    """Tune's folder of a trial (Tune's own files only; the run directory is DIR/<env>/<setting>/s<seed>)."""
    return f"trial_{trial.trial_id}"
