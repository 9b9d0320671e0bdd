"""The ``td3`` command: train, sweep, eval, video, plot, compare, export."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from td3.agent.config import PRESETS, field_help
from td3.errors import TD3Error


def _fields_epilog() -> str:
    """Every config field with its default and meaning; ``\\b`` stops click from re-wrapping."""
    rows = field_help()
    width = max(len(name) for name, _, _ in rows)
    fields = [f"  {name:<{width}} {default:<10} {help}" for name, default, help in rows]
    presets = [
        "Presets (--preset):",
        "  fujimoto  the authors' current code (default): 256-256, lr 3e-4, batch 256, 25k random steps",
        "  paper     the 2018 paper: 400-300, lr 1e-3, batch 100, 10k random steps",
        "  ddpg      the paper's DDPG: one critic, no target smoothing, no delay",
        "  no-cdq, no-tps, no-dp   TD3 minus clipped double-Q / target smoothing / delay",
        "  fast      playground:TASK on a GPU, FastTD3's settings: 1024 envs, batch 32768, C51, 3-step",
        "  fast-cpu  playground:TASK on a CPU: the fast recipe at 32 envs, batch 1024, half the widths",
    ]
    head = "Config fields for --set field=value, with the fujimoto defaults:"
    return "\b\n" + "\n".join([head, *fields]) + "\n\n\b\n" + "\n".join(presets)


app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="TD3 (Fujimoto et al. 2018) for Gymnasium continuous-control tasks.",
)


def version_line() -> str:
    """td3's version and those of the JAX, Gymnasium and MuJoCo it finds (from metadata: no import)."""
    from importlib import metadata

    from td3.version import __version__

    def installed(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "not installed"

    engines = ", ".join(f"{pkg} {installed(pkg)}" for pkg in ("jax", "gymnasium", "mujoco"))
    return f"td3 {__version__} ({engines})"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(version_line())
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_print_version,
            is_eager=True,
            help="print td3's version and those of JAX, Gymnasium and MuJoCo, then exit",
        ),
    ] = False,
) -> None:
    """TD3 (Fujimoto et al. 2018) for Gymnasium continuous-control tasks."""


@contextlib.contextmanager
def _user_errors() -> Iterator[None]:
    """Print td3's own errors as one line and exit 2; anything else is a bug and keeps its traceback."""
    try:
        yield
    except TD3Error as err:
        typer.echo(f"td3: error: {err}", err=True)
        raise typer.Exit(2) from None


@app.command(epilog=_fields_epilog())
def train(
    env_id: Annotated[
        str | None,
        typer.Argument(
            help="Gymnasium env id, e.g. Ant-v5 or module:EnvId; playground:TASK (MuJoCo Playground, "
            "the vectorized loop) or playground-gym:TASK (the same task, one env, the classic loop)"
        ),
    ] = None,
    steps: Annotated[int | None, typer.Option(help="env steps in total [default: 1000000]")] = None,
    seed: Annotated[int, typer.Option(help="seed of networks, exploration, replay and envs")] = 0,
    seeds: Annotated[
        str | None,
        typer.Option(help="several seeds at once, e.g. 0-3 or 0,1,5: one process per core, one run dir each"),
    ] = None,
    jobs: Annotated[int, typer.Option(help="most seeds running at once with --seeds", min=1)] = os.cpu_count()
    or 1,
    preset: Annotated[str, typer.Option(help=f"settings to start from: {', '.join(PRESETS)}")] = "fujimoto",
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="override a config field, field=value (repeatable)")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="run directory [default: runs/<env>__<preset>__s<seed>__<time>]")
    ] = None,
    resume: Annotated[Path | None, typer.Option(help="continue the run in this directory")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress output")] = False,
    video: Annotated[
        bool, typer.Option(help="at the end, render one episode of the trained agent to DIR/video.mp4")
    ] = True,
    logger: Annotated[
        str,
        typer.Option(
            help="tensorboard, or wandb: TensorBoard and a copy of every scalar, the config, the curve "
            "and the video in Weights & Biases (the extra .[wandb]; WANDB_MODE=offline: no account)"
        ),
    ] = "tensorboard",
    wandb_project: Annotated[str, typer.Option(help="the W&B project of --logger wandb")] = "td3",
) -> None:
    """Train TD3 on ENV_ID, writing config.json, eval.csv, episodes.csv, TensorBoard and checkpoints.

    At the end the run directory also gets curve.png (the learning curve) and video.mp4.
    """
    from td3.agent.config import parse_overrides
    from td3.agent.config import preset as make_preset
    from td3.training.lifecycle import Hooks
    from td3.training.run import resume as resume_run
    from td3.training.run import train as train_run

    with _user_errors():
        mirror = _mirror(logger, wandb_project)
    with _mirror_closed(mirror), _user_errors():
        hooks = Hooks(mirrors=(mirror,)) if mirror is not None else None
        if resume is not None:
            if env_id is not None or set_ or out is not None or seeds is not None:
                _usage_error("--resume continues a run as configured; drop ENV_ID, --set, --out and --seeds")
            vector_run = _is_vector_run(resume)
            if vector_run:
                from td3.training.vector import resume as resume_run
            renders = not vector_run and _renders(_recorded_env_id(resume))
            result = resume_run(resume, steps=steps, progress=not quiet, hooks=hooks)
        else:
            if env_id is None:
                _usage_error("give an ENV_ID to train on (e.g. td3 train Pendulum-v1), or --resume DIR")
            config = make_preset(preset, env_id, **parse_overrides(set_ or []))
            vector_run = env_id.startswith("playground:")
            renders = not vector_run and _renders(env_id)
            if vector_run:
                from td3.training.vector import train as train_run
            elif config.num_envs > 1:
                _usage_error("num_envs > 1 needs a JAX-native env, e.g. playground:CheetahRun")
            if vector_run and seeds is not None:
                _usage_error("--seeds runs the classic loop; train playground: tasks one --seed at a time")
            if seeds is not None:
                logging = ["--logger", logger, "--wandb-project", wandb_project] if mirror is not None else []
                failed = _train_seeds(
                    env_id, seeds, steps, preset, set_ or [], out, jobs, quiet, video, logging
                )
                raise typer.Exit(1 if failed else 0)
            result = train_run(
                env_id,
                config,
                steps=steps if steps is not None else 1_000_000,
                seed=seed,
                preset_name=preset,
                out=out,
                progress=not quiet,
                hooks=hooks,
            )
        if result.interrupted:
            raise typer.Exit(130)
        if not quiet and result.eval_returns.size:
            typer.echo(
                f"final eval return {result.eval_returns.mean():.1f} +- {result.eval_returns.std():.1f} "
                f"over {result.eval_returns.size} episodes; run directory: {result.run_dir}"
            )
        _finish(result.run_dir, video=video and renders, quiet=quiet)  # before the mirror takes its media


LOGGERS = ("tensorboard", "wandb")


def _mirror(logger: str, project: str) -> Any:
    """The W&B mirror of ``--logger wandb`` (None for tensorboard); one line if the extra is missing."""
    if logger not in LOGGERS:
        _usage_error(f"--logger must be one of {', '.join(LOGGERS)}, got {logger!r}")
    if logger == "tensorboard":
        return None
    from td3.store.wandb_log import WandbMirror

    return WandbMirror(project=project)


@contextlib.contextmanager
def _mirror_closed(mirror: Any) -> Iterator[None]:
    """Close the W&B run of ``--logger wandb`` as the command ends, with the command's exit code.

    0 when training and its curve and video finished, 130 after Ctrl-C, 2 after td3's one-line errors, 1
    after anything else; nothing to do for TensorBoard alone.
    """
    if mirror is None:
        yield
        return
    code = 0
    try:
        yield
    except typer.Exit as stop:
        code = stop.exit_code
        raise
    except BaseException:
        code = 1
        raise
    finally:
        mirror.finish(exit_code=code)


def _is_vector_run(run_dir: Path) -> bool:
    """Whether ``run_dir`` was written by the vectorized loop (td3.training.vector)."""
    from td3.store.rundir import read_config
    from td3.training.vector import LOOP

    return read_config(run_dir).get("loop") == LOOP


def _recorded_env_id(run_dir: Path) -> str | None:
    from td3.store.rundir import read_config

    return read_config(run_dir).get("env_id")


def _renders(env_id: str | None) -> bool:
    """Whether ``td3 train`` should end with a video: not for JAX-native envs, which have no renderer."""
    from td3.envs.ids import PLAYGROUND_GYM_PREFIX

    return env_id is None or not env_id.startswith(PLAYGROUND_GYM_PREFIX)


def _finish(run_dir: Path, video: bool, quiet: bool) -> None:
    """The learning curve and a video of the finished run; a rendering problem is reported, not fatal."""
    from td3.errors import RenderError, WriteError
    from td3.use.plot import plot_runs
    from td3.use.video import record_video

    try:
        path = plot_runs([run_dir], run_dir / "curve.png")
        if not quiet:
            typer.echo(f"learning curve: {path}")
        if video:
            if not quiet:
                typer.echo("rendering one episode to video.mp4 (td3 video DIR for more; --no-video skips)")
            try:
                record_video(run_dir, run_dir / "video.mp4", width=480, height=360, quiet=quiet)
            except RenderError as err:
                typer.echo(f"td3: note: no video made: {err}; then: td3 video {run_dir}", err=True)
    except WriteError as err:
        typer.echo(
            f"td3: error: {err}; training finished and its final checkpoint is intact; once fixed: "
            f"td3 plot {run_dir} --out {run_dir / 'curve.png'}"
            + (f" and td3 video {run_dir}" if video else ""),
            err=True,
        )
        raise typer.Exit(1) from None
    except TD3Error as err:
        typer.echo(f"td3: note: {err}", err=True)


def _train_seeds(
    env_id: str,
    seeds: str,
    steps: int | None,
    preset: str,
    sets: list[str],
    out: Path | None,
    jobs: int,
    quiet: bool,
    video: bool,
    logging: list[str],
) -> int:
    """Start one ``td3 train`` per seed (validated here first, so bad input fails once, up front)."""
    from td3.envs.make import make_env
    from td3.store.rundir import default_run_dir
    from td3.training.parallel import parse_seeds, run_parallel

    make_env(env_id).close()
    job_list = []
    for s in parse_seeds(seeds):
        run_dir = out / f"s{s}" if out is not None else default_run_dir(env_id, preset, s)
        if run_dir.exists() and any(run_dir.iterdir()):
            _usage_error(f"{run_dir} already holds files; resume it with --resume or choose another --out")
        args = [env_id, "--seed", str(s), "--preset", preset, "--out", str(run_dir)]
        args += ["--steps", str(steps)] if steps is not None else []
        args += [x for pair in sets for x in ("--set", pair)]
        args += [] if video else ["--no-video"]
        args += logging
        job_list.append((f"s{s}", run_dir, args))
    return run_parallel(job_list, max_procs=jobs, show=not quiet)


def _usage_error(message: str) -> NoReturn:
    from td3.errors import ConfigError

    raise ConfigError(message)


@app.command(epilog=_fields_epilog())
def sweep(
    env_ids: Annotated[
        list[str] | None, typer.Argument(help="Gymnasium env ids to sweep over, e.g. Hopper-v5 Walker2d-v5")
    ] = None,
    seeds: Annotated[str, typer.Option(help="seeds of every setting, e.g. 0-4 or 0,1,5")] = "0",
    preset: Annotated[str, typer.Option(help=f"settings to start from: {', '.join(PRESETS)}")] = "fujimoto",
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="a field for every trial, field=value (repeatable)")
    ] = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            help="a field's values, field=v1,v2 (repeatable; the settings are their product; "
            "layer sizes as 64x64,256x256)"
        ),
    ] = None,
    sample: Annotated[
        list[str] | None,
        typer.Option(
            help="a field drawn at random: field=loguniform:LOW:HIGH, uniform:LOW:HIGH or choice:A,B"
        ),
    ] = None,
    samples: Annotated[int, typer.Option(help="settings drawn from the --sample specs", min=1)] = 1,
    sample_seed: Annotated[int, typer.Option(help="seed of the --sample draws", min=0)] = 0,
    scheduler: Annotated[
        str | None, typer.Option(help="asha: stop trials early on return_mean (Tune's ASHA)")
    ] = None,
    steps: Annotated[int, typer.Option(help="env steps of every trial", min=1)] = 1_000_000,
    out: Annotated[Path | None, typer.Option(help="the sweep's folder: DIR/<env>/<setting>/s<seed>/")] = None,
    address: Annotated[
        str | None, typer.Option(help="join a Ray cluster (HOST:PORT or auto) [default: a local Ray]")
    ] = None,
    cpus: Annotated[int | None, typer.Option(help="CPUs of the local Ray [default: all]", min=1)] = None,
    cpus_per_trial: Annotated[int, typer.Option(help="CPU cores of each trial (XLA threads)", min=1)] = 1,
    gpus_per_trial: Annotated[float, typer.Option(help="GPUs of each trial (may be a fraction)", min=0)] = 0,
    max_failures: Annotated[
        int, typer.Option(help="restarts of a trial whose process dies, from its checkpoint", min=0)
    ] = 3,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="finish the sweep in DIR: the trials not complete, failed or stopped early go on "
            "from their checkpoints"
        ),
    ] = None,
    summary: Annotated[Path | None, typer.Option(help="print (and rewrite) the summary of DIR")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress output")] = False,
) -> None:
    """Train every (env, setting, seed) on Ray Tune, here or on a cluster; print a summary over seeds.

    Each trial is a td3 run directory (td3 eval, video, plot and train --resume work on it). A trial
    whose process dies restarts from its checkpoint; td3 sweep --resume DIR finishes a killed sweep.
    DIR/summary.csv: per setting, the final return's mean and 95% t-interval over seeds, the IQM, the
    paper's max over evaluations of the mean over seeds, wall time, failures and early stops.
    """
    from td3.agent.config import parse_overrides
    from td3.sweeps.driver import resume_sweep
    from td3.sweeps.driver import sweep as run_sweep
    from td3.sweeps.plan import parse_grid, parse_samples
    from td3.sweeps.summary import summarize

    with _user_errors():
        if summary is not None or resume is not None:
            if env_ids or out is not None or set_ or grid or sample or (summary and resume):
                _usage_error("--resume DIR and --summary DIR take the sweep as configured: drop the rest")
            if summary is not None:
                result = summarize(summary)
                typer.echo(result.table())
            else:
                assert resume is not None  # the branch's condition, summary being None
                result = resume_sweep(resume, address=address, cpus=cpus, quiet=quiet)
        else:
            if not env_ids:
                _usage_error(
                    "give the env ids to sweep (e.g. td3 sweep Pendulum-v1 --out DIR), or --resume DIR"
                )
            if out is None:
                _usage_error("give the sweep's folder: --out DIR")
            result = run_sweep(
                env_ids,
                seeds=seeds,
                preset_name=preset,
                sets=parse_overrides(set_ or []),
                grid=parse_grid(grid or []),
                sample=parse_samples(sample or []),
                samples=samples,
                sample_seed=sample_seed,
                scheduler=scheduler,
                steps=steps,
                out=out,
                address=address,
                cpus=cpus,
                cpus_per_trial=cpus_per_trial,
                gpus_per_trial=gpus_per_trial,
                max_failures=max_failures,
                quiet=quiet,
            )
    if summary is None and (result.unfinished or any(r["failed"] for r in result.rows)):
        raise typer.Exit(1)  # a trial failed, or one is left for --resume (the table says which)


@app.command("eval")
def eval_(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by td3 train")],
    episodes: Annotated[int, typer.Option(help="episodes to run", min=1)] = 10,
    seed: Annotated[
        int, typer.Option(help="seed of the first episode's reset; episode i uses seed+i")
    ] = 1000,
) -> None:
    """Evaluate a trained agent deterministically and print each episode's return."""
    import numpy as np

    from td3.use.evaluate import evaluate_run

    with _user_errors():
        (returns, lengths, success), step = evaluate_run(run_dir, episodes=episodes, seed=seed)
    reported = np.isfinite(success)
    for i, (ret, length) in enumerate(zip(returns, lengths, strict=True)):
        won = f", success {success[i]:.0f}" if reported[i] else ""
        typer.echo(f"episode {i}: return {ret:.2f} (length {length}{won})")
    rate = f", success rate {success[reported].mean():.2f}" if reported.any() else ""
    typer.echo(
        f"checkpoint step {step}: mean {returns.mean():.2f} std {returns.std():.2f} over {episodes}{rate}"
    )


@app.command()
def video(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by td3 train")],
    out: Annotated[Path | None, typer.Option(help="MP4 file to write [default: RUN_DIR/video.mp4]")] = None,
    episodes: Annotated[int, typer.Option(help="episodes to record, one after the other", min=1)] = 1,
    width: Annotated[int, typer.Option(help="frame width in pixels (even)", min=16)] = 640,
    height: Annotated[int, typer.Option(help="frame height in pixels (even)", min=16)] = 480,
    seed: Annotated[int, typer.Option(help="reset seed of the first episode; episode i uses seed+i")] = 1000,
    max_steps: Annotated[int | None, typer.Option(help="cap on env steps shown per episode", min=1)] = None,
    strip: Annotated[
        Path | None, typer.Option(help="also write a PNG strip of 6 frames of the video")
    ] = None,
) -> None:
    """Render the trained agent's deterministic episodes to an MP4 (headless: OSMesa on Linux)."""
    from td3.use.video import frame_strip, record_video

    with _user_errors():
        path = record_video(
            run_dir, out, episodes=episodes, width=width, height=height, seed=seed, max_steps=max_steps
        )
        if strip is not None:
            typer.echo(f"wrote {frame_strip(path, strip)}")


@app.command()
def plot(
    run_dirs: Annotated[
        list[Path],
        typer.Argument(
            help="run directories, or folders holding them (a sweep's DIR); same env and setting "
            "(preset and --set changes) form one line"
        ),
    ],
    out: Annotated[Path, typer.Option(help="PNG file to write")] = Path("curve.png"),
    ref: Annotated[
        float | None, typer.Option(help="draw a reference line at this return (e.g. the paper's)")
    ] = None,
    ref_label: Annotated[str, typer.Option(help="legend label of the reference line")] = "reference",
    title: Annotated[str | None, typer.Option(help="plot title [default: the env names]")] = None,
    max_step: Annotated[
        int | None, typer.Option(help="plot evaluations up to this env step only [default: all]", min=1)
    ] = None,
    x: Annotated[
        str, typer.Option("--x", help="x axis: steps (env steps) or wall (wall-clock time of each run)")
    ] = "steps",
    per_seed: Annotated[
        bool,
        typer.Option(
            "--per-seed",
            help="one line per run, labelled with its seed, instead of the mean over seeds (for --x wall "
            "when seeds ran on different cores or machines)",
        ),
    ] = False,
    metric: Annotated[
        str,
        typer.Option(help="y axis: return, or success (a goal env's evaluation success rate, 0 to 1)"),
    ] = "return",
) -> None:
    """Plot evaluation return (or success rate) against steps or wall-clock time: mean over seeds with a
    band across them."""
    from td3.use.plot import plot_runs

    with _user_errors():
        path = plot_runs(
            run_dirs,
            out,
            ref=ref,
            title=title,
            ref_label=ref_label,
            max_step=max_step,
            x=x,
            per_seed=per_seed,
            metric=metric,
        )
    typer.echo(f"wrote {path}")


@app.command()
def compare(
    groups: Annotated[
        list[str],
        typer.Argument(
            help="the groups, each [NAME=]DIR[,DIR...]: a sweep's folder, a folder of run directories, "
            "or run directories joined by commas (e.g. float32=runs/a,runs/b); NAME labels the group "
            "[default: the text given]",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(help="also draw the comparison into this PNG: the metrics' intervals, the profile"),
    ] = None,
    ref: Annotated[
        list[str] | None,
        typer.Option(
            help="a task's reference, TASK=SCORE or TASK=LOW:SCORE (repeatable; TASK may drop its "
            "version, Ant for Ant-v5): normalized = (return - LOW) / (SCORE - LOW), LOW 0 if not given",
            show_default=False,
        ),
    ] = None,
    step: Annotated[
        int | None,
        typer.Option(
            help="score every run at this env step [default: per task, the last step all its runs evaluated]"
        ),
    ] = None,
    last: Annotated[
        int, typer.Option(help="a run's score: the mean of its last N evaluations up to the step")
    ] = 1,
    reps: Annotated[
        int, typer.Option(help="bootstrap resamples (rliable advises 2000 or more; at least 100)")
    ] = 2000,
    seed: Annotated[
        int, typer.Option(help="seed of the bootstrap: the same seed gives the same intervals")
    ] = 0,
    metric: Annotated[
        str,
        typer.Option(
            help="score: return, or success (goal envs' evaluation success rate, already on 0 to 1)"
        ),
    ] = "return",
) -> None:
    """Compare groups of runs over tasks with rliable (Agarwal et al., NeurIPS 2021).

    \b
    For example, float32 against bfloat16, each a folder of runs over the same tasks:
      td3 compare float32=runs/f32 bfloat16=runs/bf16 --out compare.png

    Every group must hold the same tasks (envs), at least 2 runs of each task and the same number of
    runs of every task, each seed once, one setting (preset and --set changes) per task. A run's score
    is its last evaluation return (--last N: the mean of its last N) at or before the task's step,
    normalized per task against a reference: Table 1 of the TD3 paper (Fujimoto et al. 2018: Ant 4372,
    HalfCheetah 9637, Hopper 3564, Walker2d 4683, InvertedPendulum 1000, InvertedDoublePendulum 9337)
    where no --ref is given, so 1 means as good as the paper's TD3 after 1M steps.

    Printed: per task and group, the seeds, the step, the mean return and normalized score, and the
    paper's statistic (max over evaluations of the mean over seeds); per group, rliable's aggregate
    normalized scores with 95% stratified bootstrap intervals:

    \b
      IQM             the mean of the middle 50% of all runs' scores
      mean, median    of the per-task mean scores
      optimality gap  how far scores fall below 1 on average (lower is better)

    and for each pair of groups the probability of improvement P(X > Y): the chance that a run of X
    beats a run of Y on a task, averaged over tasks (0.5: neither is better). The PNG shows the
    intervals and the performance profile (the fraction of runs scoring above each tau). With few
    runs (3 seeds of 1-4 tasks) the intervals are wide. Needs pip install -e ".[compare]".
    """
    from td3.use.compare import compare as run_compare
    from td3.use.compare import plot_comparison

    with _user_errors():
        result = run_compare(
            groups, refs=ref or [], step=step, last=last, reps=reps, seed=seed, metric=metric
        )
        typer.echo(result.table())
        if out is not None:
            typer.echo(f"wrote {plot_comparison(result, out)}")


@app.command("export")
def export_(
    run_dir: Annotated[Path, typer.Argument(help="a run directory written by td3 train")],
    out: Annotated[
        Path | None, typer.Option(help="file to write [default: RUN_DIR/policy.onnx, or policy.npz]")
    ] = None,
    format_: Annotated[
        str | None,
        typer.Option("--format", help="onnx or npz [default: npz for an --out ending in .npz, else onnx]"),
    ] = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="overwrite an existing --out (and README.md, curve.png, video.mp4)"),
    ] = False,
    card: Annotated[
        bool,
        typer.Option(help="also write README.md beside --out: a Hugging Face model card (see below)"),
    ] = True,
) -> None:
    """Export the deterministic policy for use without JAX: ONNX (onnxruntime, C++, browsers) or npz.

    Observation in, action out in the env's own units, float32, any batch size; the file carries the
    env id, spaces, checkpoint step and config digest. A td7 run exports its checkpoint policy with the
    state encoder it reads. ONNX needs pip install -e ".[export]".

    Beside the file, README.md: a Hugging Face model card (its YAML metadata: library td3, tags, the
    evaluation return +/- std of eval.csv's last row and its step, the settings; its text: the command
    that trains the same settings, how to run the policy, the run's curve.png and video.mp4, copied
    beside it), so the folder can be uploaded to the Hub as it is, e.g. td3 export DIR --out
    hub/policy.onnx. An existing README.md there is kept (no card then; a note says so) unless --force.
    """
    from td3.use.export import export, infer_format

    with _user_errors():
        fmt = infer_format(out if out is not None else "", format_)
        path = out if out is not None else run_dir / f"policy.{fmt}"
        result = export(run_dir, path, fmt, force=force, card=card)
    meta = result.metadata
    size = result.path.stat().st_size
    typer.echo(
        f"wrote {result.path} ({result.format}, {size / 1024:.0f} KiB): {meta['env_name']} at step "
        f"{meta['step']}, obs {meta['obs_dim']} -> action {meta['act_dim']}"
    )
    if result.card is not None:
        typer.echo(f"wrote {result.card} (a Hugging Face model card)")
    for note in result.notes:
        typer.echo(f"td3: note: {note}", err=True)


def main() -> None:
    app(prog_name="td3")


if __name__ == "__main__":
    sys.exit(main())
