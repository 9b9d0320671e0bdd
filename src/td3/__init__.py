"""td3: TD3 (Fujimoto et al. 2018) for Gymnasium continuous control, in JAX.

The package's face: the names below are plain functions and classes of the subpackages, imported on
first use (PEP 562), so ``import td3`` loads neither JAX nor Ray and nothing inside the package imports
this file for a name. Where each lives:

- ``td3.agent``: ``TD3Config``, ``preset``, ``PRESETS`` (and the update, networks, replay buffers);
- ``td3.training``: ``train``, ``resume``, ``Hooks``, ``TrainResult`` (the classic and vectorized loops);
- ``td3.use``: ``load``, ``Policy``, ``export``, ``compare`` (the extra ``.[compare]``);
- ``td3.sweeps``: ``sweep``, ``resume_sweep``, ``summarize``, ``Summary``;
- ``td3.errors``: the errors td3 raises on purpose.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from td3.errors import (
    CheckpointError,
    CompareError,
    ConfigError,
    EnvError,
    ExportError,
    NonFiniteError,
    RenderError,
    RunDirError,
    RunLockedError,
    TD3Error,
)
from td3.version import __version__

if TYPE_CHECKING:
    from td3.agent.config import PRESETS, TD3Config, preset
    from td3.sweeps.driver import resume_sweep, sweep
    from td3.sweeps.summary import Summary, summarize
    from td3.training.lifecycle import Hooks, TrainResult
    from td3.training.run import resume, train
    from td3.use.compare import compare
    from td3.use.export import export
    from td3.use.policy import Policy, load

_WHERE = {
    "PRESETS": "td3.agent.config",
    "TD3Config": "td3.agent.config",
    "preset": "td3.agent.config",
    "Hooks": "td3.training.lifecycle",
    "TrainResult": "td3.training.lifecycle",
    "train": "td3.training.run",
    "resume": "td3.training.run",
    "Policy": "td3.use.policy",
    "load": "td3.use.policy",
    "export": "td3.use.export",
    "compare": "td3.use.compare",
    "sweep": "td3.sweeps.driver",
    "resume_sweep": "td3.sweeps.driver",
    "summarize": "td3.sweeps.summary",
    "Summary": "td3.sweeps.summary",
}


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module 'td3' has no attribute {name!r}")
    value = getattr(importlib.import_module(where), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


__all__ = [
    "PRESETS",
    "CheckpointError",
    "CompareError",
    "ConfigError",
    "EnvError",
    "ExportError",
    "Hooks",
    "NonFiniteError",
    "Policy",
    "RenderError",
    "RunDirError",
    "RunLockedError",
    "Summary",
    "TD3Config",
    "TD3Error",
    "TrainResult",
    "__version__",
    "compare",
    "export",
    "load",
    "preset",
    "resume",
    "resume_sweep",
    "summarize",
    "sweep",
    "train",
]
