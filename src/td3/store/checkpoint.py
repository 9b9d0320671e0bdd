"""Atomic, pickle-free checkpoints: groups of numpy arrays (npz) plus one JSON document.

Layout of ``<run>/checkpoints/``::

    step_000050000/          one complete checkpoint: <group>.npz files and meta.json
    latest                   JSON {"dir": "step_000050000"}, replaced atomically

A checkpoint is written into ``tmp_<step>/``, every file fsynced, the folder renamed to its final
name, and only then is ``latest`` replaced (write a temp file, fsync, rename) and the older
checkpoint removed. A kill at any instant leaves ``latest`` naming a complete checkpoint.
Loading uses ``allow_pickle=False`` and JSON, so a file from a stranger cannot run code.
This module knows nothing of training: it stores what it is given.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from td3.errors import CheckpointError, write_error

FORMAT = "td3-checkpoint/1"
_POINTER = "latest"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, data: Any) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


def save(root: Path, step: int, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Path:
    """Write one checkpoint under ``root`` atomically and drop the previous one; returns its folder.

    A failure to write (no space, a read-only directory) removes what this call wrote, leaves the
    previous checkpoint and ``latest`` as they were, and raises WriteError naming the file.
    """
    name = f"step_{step:09d}"
    tmp, final, pointer_tmp = root / f"tmp_{step:09d}", root / name, root / f"{_POINTER}.tmp"
    if final.is_dir() and _pointed(root) == name:
        # `latest` already holds this step (a run stopped right after resuming from it): it is the same
        # state, and replacing it would leave a moment with no checkpoint at all.
        return final
    current = root  # the file being written, for the error message
    published = False
    try:
        root.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        current = tmp
        tmp.mkdir()
        for group, arrays in groups.items():
            current = tmp / f"{group}.npz"
            with open(current, "wb") as f:
                np.savez(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
        current = tmp / "meta.json"
        _write_json(current, {"format": FORMAT, "step": step, "groups": sorted(groups), **meta})
        _fsync_dir(tmp)
        current = final
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(root)
        current = root / _POINTER
        _write_json(pointer_tmp, {"dir": name})
        os.replace(pointer_tmp, root / _POINTER)
        published = True
        _fsync_dir(root)
    except OSError as err:
        # Free what this call wrote (the space is what the user needs back); `latest` still names the
        # previous checkpoint unless it was already replaced, in which case the new one is kept.
        shutil.rmtree(tmp, ignore_errors=True)
        with contextlib.suppress(OSError):
            pointer_tmp.unlink(missing_ok=True)
        if not published and _pointed(root) != name:
            shutil.rmtree(final, ignore_errors=True)
        if not published:
            raise write_error(err, current) from None
    with contextlib.suppress(OSError):
        for old in root.iterdir():
            if old.is_dir() and old.name != name:
                shutil.rmtree(old, ignore_errors=True)
    return final


def _pointed(root: Path) -> str | None:
    """The folder name ``latest`` holds, or None when it is missing or unreadable."""
    try:
        name = json.loads((root / _POINTER).read_text())["dir"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return name if isinstance(name, str) else None


def latest_step(root: Path) -> int | None:
    """The step of the checkpoint ``latest`` names, or None when there is none or it is unreadable."""
    name = _pointed(root)
    if name is None or not name.startswith("step_") or not name[5:].isdigit():
        return None
    return int(name[5:]) if (root / name).is_dir() else None


def latest(root: Path) -> Path | None:
    """The folder ``latest`` points to, or None when there is no checkpoint."""
    pointer = root / _POINTER
    if not pointer.exists():
        return None
    try:
        name = json.loads(pointer.read_text())["dir"]
    except (ValueError, KeyError, TypeError):
        raise CheckpointError(f"{pointer} is corrupt; it should name a checkpoint folder") from None
    if not isinstance(name, str) or "/" in name or name.startswith("."):
        raise CheckpointError(f"{pointer} names {name!r}, which is not a checkpoint folder")
    return root / name


def load(
    root: Path, only: tuple[str, ...] | None = None
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
    """Read the latest checkpoint under ``root``: (groups of arrays, meta). Raises CheckpointError.

    ``only`` names the groups to read (e.g. ``("state",)`` to act, without the replay buffer).
    """
    folder = latest(root)
    if folder is None:
        raise CheckpointError(f"no checkpoint in {root}; the run stopped before its first one")
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError):
        raise CheckpointError(f"{folder / 'meta.json'} is missing or corrupt") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{folder} is not a td3 checkpoint (format {FORMAT} expected)")
    groups = {}
    for group in meta["groups"]:
        if only is not None and group not in only:
            continue
        path = folder / f"{group}.npz"
        try:
            with np.load(path, allow_pickle=False) as data:
                groups[group] = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as err:
            raise CheckpointError(f"{path} is corrupt or truncated ({type(err).__name__})") from None
    return groups, meta


def tree_to_arrays(tree: Any) -> dict[str, np.ndarray]:
    """Flatten a pytree to {path: numpy array}."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def arrays_to_tree(template: Any, arrays: dict[str, np.ndarray], what: str) -> Any:
    """Fill ``template``'s structure from ``arrays``; every path, shape and dtype must match."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    if len(arrays) != len(paths):
        raise CheckpointError(
            f"{what} holds {len(arrays)} arrays, the run needs {len(paths)}: "
            "the checkpoint was made with other settings or spaces"
        )
    leaves = []
    for path, ref in paths:
        name = jax.tree_util.keystr(path)
        value = arrays.get(name)
        if value is None or value.shape != np.shape(ref) or value.dtype != np.asarray(ref).dtype:
            raise CheckpointError(
                f"{what}: {name} does not match this run's networks "
                "(the checkpoint was made with other settings or spaces)"
            )
        leaves.append(value)
    return jax.tree_util.tree_unflatten(treedef, leaves)
