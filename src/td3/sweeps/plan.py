"""Planning a sweep: the grid, --sample draws and the trials, each validated before anything starts;
the sweep's file names and the small helpers its other modules share."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3.agent.config import parse_overrides, preset
from td3.errors import ConfigError, RunDirError
from td3.store import rundir

SWEEP_FORMAT = "td3-sweep/1"
SPEC_FILE = "sweep.json"
OUTCOMES_FILE = "outcomes.json"
SUMMARY_FILE = "summary.csv"
TUNE_DIR = "tune"  # Ray Tune's experiment folder under DIR
# Written by the driver when it is interrupted (Ctrl-C), before Tune stops the trials: a trial stopped
# then is resumable, not stopped early by the scheduler.
INTERRUPTED_FILE = "interrupted"
RAY_MISSING = 'td3 sweep needs Ray (Tune): pip install -e ".[sweep]" (or pip install "td3[sweep]")'
SCHEDULERS = ("asha",)
SAMPLERS = ("loguniform", "uniform", "choice")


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


def to_json(overrides: Mapping[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}


def from_json(overrides: Mapping[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def read_status(run_dir: Path) -> dict[str, Any]:
    """A run's status.json as a dict; {} where it is missing, unreadable or not an object."""
    try:
        record = json.loads(rundir.read_small(run_dir / "status.json", rundir.CONFIG_MAX))
        return record if isinstance(record, dict) else {}
    except (OSError, ValueError, RecursionError, RunDirError):
        return {}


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
