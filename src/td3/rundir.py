"""The run directory: its name, config.json, status.json, and the refusal to overwrite a run.

``status.json`` says whether the run is ``running``, ``interrupted``, ``failed`` or ``complete``,
so a directory left by a crash never looks like a finished run.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

from td3.errors import RunDirError

RUN_FORMAT = "td3-run/1"


def default_run_dir(env_name: str, preset: str, seed: int, root: Path = Path("runs")) -> Path:
    safe = env_name.replace(":", "_").replace("/", "_")
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return root / f"{safe}__{preset}__s{seed}__{stamp}"


def write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("td3", "jax", "jaxlib", "flax", "optax", "gymnasium", "mujoco", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def create(path: Path, record: dict[str, Any]) -> None:
    """Make a new run directory holding config.json; refuse one that already holds anything."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise RunDirError(
            f"{path} already holds files; continue that run with `td3 train --resume {path}` "
            "or choose another --out"
        )
    path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path / "config.json", {"format": RUN_FORMAT, **record, "versions": versions()})
    set_status(path, "running", step=0)


def read_config(path: Path) -> dict[str, Any]:
    """config.json of an existing run; RunDirError when the directory is not a td3 run."""
    if not path.is_dir():
        raise RunDirError(f"run directory {path} does not exist")
    file = path / "config.json"
    try:
        record = json.loads(file.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path} is not a td3 run directory (no config.json)") from None
    except (OSError, ValueError):
        raise RunDirError(f"{file} is corrupt; it is not a td3 run config") from None
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT:
        raise RunDirError(f"{file} is not a td3 run config (format {RUN_FORMAT} expected)")
    return record


def set_status(path: Path, status: str, step: int, message: str = "") -> None:
    record = {"status": status, "step": step, "updated": dt.datetime.now().isoformat(timespec="seconds")}
    if message:
        record["message"] = message
    write_json_atomic(path / "status.json", record)
