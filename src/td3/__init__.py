"""td3: TD3 (Fujimoto et al. 2018) for Gymnasium continuous control, in JAX."""

from td3 import export  # callable: td3.export(DIR, path); onnx is imported only when used
from td3.config import PRESETS, TD3Config, preset
from td3.errors import (
    CheckpointError,
    ConfigError,
    EnvError,
    ExportError,
    NonFiniteError,
    RenderError,
    RunDirError,
    TD3Error,
)
from td3.loop import Hooks, TrainResult, resume, train
from td3.policy import Policy, load

__version__ = "0.1.0"

__all__ = [
    "PRESETS",
    "CheckpointError",
    "ConfigError",
    "EnvError",
    "ExportError",
    "Hooks",
    "NonFiniteError",
    "Policy",
    "RenderError",
    "RunDirError",
    "TD3Config",
    "TD3Error",
    "TrainResult",
    "export",
    "load",
    "preset",
    "resume",
    "train",
]
