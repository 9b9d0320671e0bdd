"""Atomic, pickle-free checkpoints: groups of numpy arrays (npz) plus one JSON document.

Layout of ``<run>/checkpoints/``::

    step_000050000/          one complete checkpoint: <group>.npz files and meta.json
    latest                   JSON {"dir": "step_000050000"}, replaced atomically

A checkpoint is written into ``tmp_<step>/``, every file fsynced, the folder renamed to its final
name, and only then is ``latest`` replaced (write a temp file, fsync, rename) and the older
checkpoint removed. A kill at any instant leaves ``latest`` naming a complete checkpoint.
Members are stored uncompressed (``np.savez``, never ``savez_compressed``).

Reading takes files from strangers (a run directory someone sent) and checks before it reads: ``latest``
and meta.json are small regular files inside the checkpoints folder, naming a ``step_<N>`` folder in it
and groups of the known set; each npz member is a stored (uncompressed, unencrypted) ``<name>.npy`` lying
inside the file and overlapping no other, whose .npy header (version 1 or 2, parsed by numpy's header
readers) declares a plain number dtype and a shape whose size is exactly the member's; and where the run's
config.json is beside the checkpoints folder, every member's name, dtype and shape are what that run needs
(``td3.store.expect``). Only then is each array allocated, read straight from the file and checked against
the archive's CRC-32. So a header declaring 10^12 elements is refused from its header, a file can make td3
allocate no more than its own size, nothing is unpickled or decompressed, and every refusal is one
CheckpointError line naming the file and what is wrong. Nothing is written while reading.
This module knows nothing of training: it stores what it is given.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import stat
import struct
import tokenize
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from td3.errors import CheckpointError, write_error
from td3.store import expect as expectations
from td3.store.expect import GROUPS, Expected, Member

FORMAT = "td3-checkpoint/1"
_POINTER = "latest"
_STEP_DIR = re.compile(r"step_[0-9]{1,18}")
_POINTER_MAX = 4096  # bytes; td3's pointer is ~30
_META_MAX = 4 << 20  # bytes; td3's meta.json is a few KB
_MEMBERS_MAX = 100_000  # npz members in one group; td3's largest (a td7 state) has ~150
_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")  # a zip local file header (APPNOTE 4.3.7)
_LOCAL_MAGIC = b"PK\x03\x04"
_NPY_HEADER_MAX = 10_000  # numpy's own limit on a .npy header (read_array_header_*'s default)
_NPY_HEAD_READ = 12 + _NPY_HEADER_MAX  # magic, version, length field and the longest header numpy reads
# What parsing hostile bytes can raise in zipfile's central directory and numpy's header readers.
_PARSE_ERRORS = (
    zipfile.BadZipFile,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    EOFError,
    OverflowError,
    SyntaxError,
    RecursionError,
    MemoryError,
    NotImplementedError,
    struct.error,
    tokenize.TokenError,  # numpy tokenizes a version 1.0 header to filter Python 2 long literals
    OSError,
)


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
                # numpy's stub types savez's **kwds beside a bool allow_pickle, which a dict of arrays
                # could bind; no member is named allow_pickle
                np.savez(f, **arrays)  # pyright: ignore[reportArgumentType]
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


# -- reading: every name, size and header checked before an array is allocated ---------------------------


def _short(value: Any, limit: int = 60) -> str:
    """``value``'s repr cut to ``limit`` characters: what a stranger's file holds goes into one short line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _reason(err: BaseException) -> str:
    return getattr(err, "strerror", None) or str(err) or type(err).__name__


def _inside(path: Path, root: Path) -> Path:
    """``path`` with its symlinks resolved; CheckpointError when it leads out of ``root`` (resolved)."""
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError) as err:  # RuntimeError: a symlink loop (Python < 3.13)
        raise CheckpointError(f"{path} cannot be read ({_reason(err)})") from None
    if not real.is_relative_to(root):
        raise CheckpointError(
            f"{path} leads out of {root} (to {real}); td3 reads only files inside the checkpoints folder"
        )
    return real


def _open_regular(path: Path, root: Path) -> io.FileIO:
    """``path`` opened for reading: a regular file inside ``root``, never a FIFO or device (which could block
    or never end) and never a symlink swapped in after the check."""
    real = _inside(path, root)
    try:
        fd = os.open(real, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as err:
        raise CheckpointError(f"{path} cannot be read ({_reason(err)})") from None
    f = os.fdopen(fd, "rb", buffering=0)
    try:
        regular = stat.S_ISREG(os.fstat(fd).st_mode)
    except OSError:
        regular = False
    if not regular:
        f.close()
        raise CheckpointError(f"{path} is not a regular file; td3 writes only regular files there")
    return f


def _read_small(path: Path, root: Path, limit: int) -> bytes:
    """The bytes of a small regular file inside ``root``, refused when longer than ``limit``."""
    with _open_regular(path, root) as f:
        try:
            data = f.read(limit + 1)
        except OSError as err:
            raise CheckpointError(f"{path} cannot be read ({_reason(err)})") from None
    if len(data) > limit:
        raise CheckpointError(
            f"{path} is longer than td3 ever writes there ({limit:,} bytes); it is not td3's"
        )
    return data


def _json(data: bytes, error: str) -> Any:
    try:
        return json.loads(data)
    except (ValueError, RecursionError):  # UnicodeDecodeError is a ValueError; RecursionError: [[[[...
        raise CheckpointError(error) from None


def _pointed(root: Path) -> str | None:
    """The folder name ``latest`` holds, or None when it is missing or unreadable."""
    try:
        folder = latest(root)
    except CheckpointError:
        return None
    return None if folder is None else folder.name


def latest_step(root: Path) -> int | None:
    """The step of the checkpoint ``latest`` names, or None when there is none or it is unreadable."""
    name = _pointed(root)
    if name is None:
        return None
    return int(name[5:]) if (root / name).is_dir() else None


def latest(root: Path) -> Path | None:
    """The folder ``latest`` points to (``root/step_<N>``), or None when there is no checkpoint.

    CheckpointError when ``latest`` is not a small regular file inside ``root`` holding
    ``{"dir": "step_<N>"}``: so the folder it names can only be a child of ``root``.
    """
    pointer = root / _POINTER
    if not os.path.lexists(pointer):
        return None
    data = _read_small(pointer, root.resolve(), _POINTER_MAX)
    corrupt = f"{pointer} is corrupt; it should name a checkpoint folder"
    try:
        name = _json(data, corrupt)["dir"]
    except (KeyError, TypeError, IndexError):
        raise CheckpointError(corrupt) from None
    if not isinstance(name, str) or not _STEP_DIR.fullmatch(name):
        raise CheckpointError(f"{pointer} names {_short(name)}, which is not a checkpoint folder (step_<N>)")
    return root / name


def _count(value: Any, top: int = 2**63) -> bool:
    """An integer in [0, top) (JSON's true and false are not counts)."""
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < top


def _number(value: Any) -> bool:
    """A finite number (an integer JSON holds may be too large for a float: those are refused too)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return -(2**63) <= value < 2**63 if isinstance(value, int) else math.isfinite(value)


def _rng_ok(value: Any) -> bool:
    """A numpy PCG64 generator state, as ``Generator.bit_generator.state`` gives it."""
    if not (isinstance(value, dict) and value.get("bit_generator") == "PCG64"):
        return False
    inner = value.get("state")
    if not (
        isinstance(inner, dict) and _count(inner.get("state"), 2**128) and _count(inner.get("inc"), 2**128)
    ):
        return False
    if not (_count(value.get("has_uint32"), 2) and _count(value.get("uinteger"), 2**32)):
        return False
    try:
        # numpy types the setter as its own TypedDict; the dict it takes is what the checks above ask for
        np.random.PCG64(0).state = value  # pyright: ignore[reportAttributeAccessIssue]
    except (TypeError, ValueError, KeyError, OverflowError):
        return False
    return True


def _episode_ok(value: Any) -> bool:
    return isinstance(value, dict) and _count(value.get("reset_seed"), 2**32) and _number(value.get("return"))


def _td7_ok(value: Any) -> bool:
    if not (isinstance(value, dict) and isinstance(value.get("allow_train"), bool)):
        return False
    schedule = value.get("schedule")
    return isinstance(schedule, dict) and all(_number(v) for v in schedule.values())


# meta.json's keys that some td3 code reads, each with its check and what it must be.
_META_CHECKS = {
    "elapsed_s": (lambda v: _number(v) and v >= 0, "a number of seconds >= 0"),
    "episodes_done": (_count, "a count >= 0"),
    "episode": (_episode_ok, "an object with reset_seed (an integer in [0, 2**32)) and return (a number)"),
    "rng": (_rng_ok, "a numpy PCG64 generator state"),
    "td7": (_td7_ok, "an object with allow_train (true or false) and schedule (names to numbers)"),
    "loop": (lambda v: isinstance(v, str), "a string"),
}


def _check_meta(meta: Any, folder: Path, file: Path, required: tuple[str, ...]) -> None:
    """meta.json's format, step, groups and every key td3 reads, before any array is opened."""
    if not isinstance(meta, dict):
        raise CheckpointError(f"{folder} is not a td3 checkpoint (format {FORMAT} expected)")
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"{folder} is not a td3 checkpoint this td3 reads: its format is {_short(meta.get('format'))}, "
            f"{FORMAT} expected"
        )

    def bad(key: str, what: str) -> CheckpointError:
        return CheckpointError(
            f"{file}: {key} is {_short(meta.get(key))}, not {what}; it is corrupt or not td3's"
        )

    step = int(folder.name[5:])
    if not _count(meta.get("step")) or meta["step"] != step:
        raise bad("step", f"{step} (the step its folder is named after)")
    groups = meta.get("groups")
    if not (
        isinstance(groups, list)
        and all(isinstance(g, str) for g in groups)
        and len(set(groups)) == len(groups)
    ):
        raise bad("groups", "a list of distinct group names")
    for group in groups:
        if group not in GROUPS:
            raise CheckpointError(
                f"{file} lists group {_short(group)}, which td3 does not write ({', '.join(GROUPS)}); "
                "it is corrupt or not td3's"
            )
    for key in required:
        if key not in meta:
            raise CheckpointError(
                f"{file} lacks {key!r}, which this run's checkpoints hold; it is corrupt or not td3's"
            )
    for key, (ok, what) in _META_CHECKS.items():
        if key in meta and not ok(meta[key]):
            raise bad(key, what)


@dataclass(frozen=True)
class _Npy:
    """One npz member, checked: where its data starts, what it holds, its .npy header bytes and CRC-32."""

    name: str
    start: int
    dtype: np.dtype
    shape: tuple[int, ...]
    fortran: bool
    head: bytes
    crc: int


def _read_exact(f: io.FileIO, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise EOFError
    return data


def _entries(f: io.FileIO, length: int, path: Path) -> list[_Npy]:
    """Every member of the npz ``f`` (``length`` bytes), checked from the zip directory and the .npy headers
    alone: nothing is allocated beyond a header's bytes."""

    def corrupt(what: str) -> CheckpointError:
        return CheckpointError(f"{path} is corrupt or truncated: {what}")

    try:
        infos = zipfile.ZipFile(f).infolist()  # the central directory: bounded by the file's length
    except _PARSE_ERRORS as err:
        raise corrupt(f"not a zip archive td3 can read ({type(err).__name__})") from None
    if len(infos) > _MEMBERS_MAX:
        raise corrupt(f"{len(infos):,} members, more than td3 ever writes ({_MEMBERS_MAX:,})")
    out, spans, seen = [], [], set()
    for info in infos:
        name = info.filename
        member = f"member {_short(name)}"
        if not name.endswith(".npy"):
            raise corrupt(f"{member} is not a .npy array")
        if name in seen:
            raise corrupt(f"{member} appears twice")
        seen.add(name)
        if info.flag_bits & 0x1:
            raise corrupt(f"{member} is encrypted; td3 writes no encrypted member")
        if info.compress_type != zipfile.ZIP_STORED:
            raise corrupt(
                f"{member} is compressed (zip method {info.compress_type}); td3 writes stored members only"
            )
        size = info.file_size
        if info.compress_size != size:
            raise corrupt(f"{member} declares {info.compress_size:,} stored bytes for {size:,} of data")
        offset = info.header_offset
        if not 0 <= offset <= length - _LOCAL_HEADER.size:
            raise corrupt(f"{member} starts outside the file (at byte {offset:,} of {length:,})")
        try:
            f.seek(offset)
            fields = _LOCAL_HEADER.unpack(_read_exact(f, _LOCAL_HEADER.size))
            magic, flags, method = fields[0], fields[3], fields[4]
            name_len, extra_len = fields[10], fields[11]
            raw_name = _read_exact(f, name_len)
            encoding = "utf-8" if info.flag_bits & 0x800 else "cp437"
            same_name = raw_name == info.orig_filename.encode(encoding)
        except (EOFError, OSError, ValueError):
            raise corrupt(f"{member}'s local header is cut short") from None
        if magic != _LOCAL_MAGIC or not same_name:
            raise corrupt(f"{member}'s local header does not match the zip directory")
        if method != zipfile.ZIP_STORED or flags & 0x1:
            raise corrupt(f"{member} is compressed or encrypted; td3 writes stored members only")
        start = offset + _LOCAL_HEADER.size + name_len + extra_len
        if start + size > length:
            raise corrupt(f"{member} runs past the end of the file ({start + size:,} > {length:,} bytes)")
        spans.append((offset, start + size, name))
        try:
            f.seek(start)
            head = f.read(min(size, _NPY_HEAD_READ))
        except OSError as err:
            raise CheckpointError(f"{path} cannot be read ({_reason(err)})") from None
        out.append(_header(io.BytesIO(head), name, start, size, info.CRC, length, corrupt))
    spans.sort()
    for (_, end, first), (begin, _, second) in zip(spans, spans[1:], strict=False):
        if begin < end:
            raise corrupt(f"members {_short(first)} and {_short(second)} overlap")
    return out


def _header(fp: io.BytesIO, name: str, start: int, size: int, crc: int, length: int, corrupt: Any) -> _Npy:
    """The member's .npy header (numpy's own parsers, at most 10,000 bytes), checked against its size."""
    member = f"member {_short(name)}"
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp, max_header_size=_NPY_HEADER_MAX)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp, max_header_size=_NPY_HEADER_MAX)
        else:
            raise corrupt(f"{member} is a .npy file of version {version}; td3 reads versions 1.0 and 2.0")
    except CheckpointError:
        raise
    except _PARSE_ERRORS as err:
        raise corrupt(f"{member} has no valid .npy header ({type(err).__name__})") from None
    if (
        not isinstance(dtype, np.dtype)
        or dtype.hasobject
        or dtype.kind not in "biuf"
        or dtype.fields is not None
        or dtype.subdtype is not None
    ):
        raise corrupt(
            f"{member} holds dtype {str(dtype)[:60]}; td3 writes only bool, integer and float arrays"
        )
    if not (isinstance(shape, tuple) and len(shape) <= 32 and all(type(d) is int and d >= 0 for d in shape)):
        raise corrupt(f"{member} declares shape {_short(shape)}")
    header_len = fp.tell()
    nbytes = math.prod(shape) * dtype.itemsize
    if header_len + nbytes != size:
        raise corrupt(
            f"{member} declares {dtype} {_short(shape)}, {nbytes:,} bytes of data, but holds "
            f"{size - header_len:,}"
        )
    if math.prod(max(d, 1) for d in shape) * dtype.itemsize > length:  # an empty axis beside huge ones
        raise corrupt(f"{member} declares shape {_short(shape)}, more than its file holds")
    return _Npy(name[:-4], start + header_len, dtype, shape, bool(fortran), fp.getvalue()[:header_len], crc)


def _match(entries: list[_Npy], members: dict[str, Member], path: Path, label: str) -> None:
    """Every member is one the run needs, with its dtype and shape, and none is missing."""
    tail = f"the checkpoint does not match this run's {label} (it was made with other settings or spaces)"
    names = [e.name for e in entries]
    missing = [n for n in members if n not in set(names)]
    extra = [n for n in names if n not in members]
    if missing:
        raise CheckpointError(
            f"{path} lacks {len(missing)} arrays this run needs (first {_short(missing[0])}): {tail}"
        )
    if extra:
        raise CheckpointError(
            f"{path} holds {len(extra)} arrays this run has not (first {_short(extra[0])}): {tail}"
        )
    for e in entries:
        want = members[e.name]
        if not want.fits(e.dtype, e.shape):
            raise CheckpointError(
                f"{path}: {e.name} is {e.dtype} {e.shape}, this run needs {want.describe()}: {tail}"
            )


def _read_array(f: io.FileIO, e: _Npy, path: Path) -> np.ndarray:
    """The member's data read straight into its array, and checked against the archive's CRC-32."""
    flat = np.empty(math.prod(e.shape), e.dtype)
    # an ndarray has the buffer protocol; numpy's stubs declare it (__buffer__) only for Python >= 3.12
    view = memoryview(flat.view(np.uint8))  # pyright: ignore[reportArgumentType]
    f.seek(e.start)
    got = 0
    while got < len(view):
        n = f.readinto(view[got:])
        if not n:
            break
        got += n
    if got != len(view):
        raise CheckpointError(f"{path} is corrupt or truncated: member {_short(e.name + '.npy')} ends early")
    if zlib.crc32(view, zlib.crc32(e.head)) != e.crc:
        raise CheckpointError(
            f"{path} is corrupt or truncated: member {_short(e.name + '.npy')} fails its CRC-32"
        )
    return flat.reshape(e.shape[::-1]).T if e.fortran else flat.reshape(e.shape)


def _read_npz(path: Path, root: Path, members: dict[str, Member] | None, label: str) -> dict[str, np.ndarray]:
    """The arrays of one group's npz, every member checked (and against ``members``, when known) first."""
    if not os.path.lexists(path):
        raise CheckpointError(f"{path} is missing; its meta.json lists it")
    with _open_regular(path, root) as f:
        try:
            entries = _entries(f, os.fstat(f.fileno()).st_size, path)
            if members is not None:
                _match(entries, members, path, label)
            arrays = {e.name: _read_array(f, e, path) for e in entries}
        except OSError as err:
            raise CheckpointError(f"{path} cannot be read ({_reason(err)})") from None
    for name, want in (members or {}).items():
        if want.value is not None and int(arrays[name]) != want.value:
            raise CheckpointError(
                f"{path}: {name} is {int(arrays[name]):,}, this run has {want.value:,}: the checkpoint "
                f"does not match this run's {label} (it was made with other settings)"
            )
    return arrays


def load(
    root: Path, only: tuple[str, ...] | None = None, expect: Expected | None = None
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
    """Read the latest checkpoint under ``root``: (groups of arrays, meta). Raises CheckpointError.

    ``only`` names the groups to read (e.g. ``("state",)`` to act, without the replay buffer). ``expect``
    says what the arrays must be; by default, where ``root`` is a run's checkpoints folder (config.json
    beside it), what that run needs (``td3.store.expect.of_run``); elsewhere only the checks every file
    gets (sizes, headers, names, no compression).
    """
    folder = latest(root)
    if folder is None:
        raise CheckpointError(f"no checkpoint in {root}; the run stopped before its first one")
    base = root.resolve()
    if not os.path.lexists(folder):
        raise CheckpointError(f"{root / _POINTER} names {folder.name}, which is not in {root}")
    if not _inside(folder, base).is_dir():
        raise CheckpointError(f"{folder} is not a folder; {root / _POINTER} should name a checkpoint folder")
    meta_path = folder / "meta.json"
    if not os.path.lexists(meta_path):
        raise CheckpointError(f"{meta_path} is missing or corrupt")
    meta = _json(_read_small(meta_path, base, _META_MAX), f"{meta_path} is missing or corrupt")
    _check_meta(meta, folder, meta_path, ())
    if expect is None and os.path.lexists(root.parent / "config.json"):
        expect = expectations.of_run(root.parent)
    if expect is not None and only is None:  # all of it, as a resume reads it: the keys its loop needs too
        _check_meta(meta, folder, meta_path, expect.meta)
    groups = {}
    group: str  # _check_meta checked meta["groups"]: a list of names
    for group in meta["groups"]:
        if only is not None and group not in only:
            continue
        # A group of the known set that this kind of run does not write (a run relabelled, say) gets the
        # checks every member gets; its reader (if any) checks it against its own template.
        members = expect.groups.get(group) if expect is not None else None
        label = expect.labels.get(group, group) if expect is not None else group
        groups[group] = _read_npz(folder / f"{group}.npz", base, members, label)
    return groups, meta


def tree_to_arrays(tree: Any) -> dict[str, np.ndarray]:
    """Flatten a pytree to {path: numpy array}."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def arrays_to_tree(template: Any, arrays: dict[str, np.ndarray], what: str) -> Any:
    """Fill ``template``'s structure from ``arrays``; every path, shape and dtype must match.

    ``template`` may hold arrays or ``jax.ShapeDtypeStruct``s (``jax.eval_shape`` of an init).
    """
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
        want = (
            np.dtype(ref.dtype) if hasattr(ref, "dtype") else np.asarray(ref).dtype
        )  # ShapeDtypeStructs too
        if value is None or value.shape != np.shape(ref) or value.dtype != want:
            raise CheckpointError(
                f"{what}: {name} does not match this run's networks "
                "(the checkpoint was made with other settings or spaces)"
            )
        leaves.append(value)
    return jax.tree_util.tree_unflatten(treedef, leaves)
