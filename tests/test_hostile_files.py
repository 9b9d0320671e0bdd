"""Files from strangers: every check td3.store.checkpoint makes before it reads, on a real (tiny) checkpoint.

Each damaged file must end in one line of a td3 error naming the file and what is wrong, quickly, without
allocating what a header claims and without changing a byte of the run (td3.load, checkpoint.load and
td3.resume, which is `td3 train --resume`; `td3 eval` once through the CLI). tests/test_fuzz.py throws
random damage at the same readers.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

import td3
from td3.errors import TD3Error
from td3.store import checkpoint, expect

# -- helpers (test_fuzz.py uses them too) -----------------------------------------------------------------


def ckpt(run: Path) -> Path:
    """The checkpoint folder ``latest`` names."""
    return run / "checkpoints" / json.loads((run / "checkpoints" / "latest").read_text())["dir"]


def snapshot(where: Path) -> dict[str, bytes | str]:
    """Every regular file's bytes and every symlink's target under ``where`` (FIFOs are not read)."""
    out: dict[str, bytes | str] = {}
    for p in sorted(where.rglob("*")):
        key = str(p.relative_to(where))
        if p.is_symlink():
            out[key] = f"-> {os.readlink(p)}"
        elif p.is_file():
            out[key] = p.read_bytes()
    return out


@contextlib.contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Fail instead of hanging: SIGALRM after ``seconds`` raises TimeoutError in the reader."""

    def on_alarm(*_: object) -> None:
        raise TimeoutError(f"still reading after {seconds} s: a hang")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def npy(descr: object, shape: tuple, data: bytes = b"", fortran: bool = False) -> bytes:
    """A .npy file: numpy's own version 1.0 header declaring ``descr`` and ``shape``, then ``data``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": fortran, "shape": shape})
    return buf.getvalue() + data


def members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist()}


def write_npz(path: Path, content: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> None:
    """An npz of exactly these members (names with .npy, their bytes), as np.savez lays it out."""
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in content.items():
            zf.writestr(name, data)


def edit_npz(path: Path, change: Callable[[dict[str, bytes]], dict[str, bytes]], **kw) -> None:
    write_npz(path, change(members(path)), **kw)


def header_len(data: bytes) -> int:
    """Bytes of a .npy version 1.0 header (magic, version, length field and the header itself)."""
    return 10 + struct.unpack("<H", data[8:10])[0]


def first(content: dict[str, bytes]) -> str:
    return next(iter(content))


# -- the readers, and what a refusal must look like ---------------------------------------------------------

READERS = {
    "td3.load": lambda run: td3.load(run),
    "checkpoint.load": lambda run: checkpoint.load(run / "checkpoints"),
    "td3.resume": lambda run: td3.resume(run, steps=800, progress=False),
}


def refused(
    run: Path, match: str, readers: tuple[str, ...] = ("td3.load", "checkpoint.load", "td3.resume")
) -> list[str]:
    """Every reader ends in one line of a TD3Error holding ``match``; nothing under run.parent changed."""
    before = snapshot(run.parent)
    messages = []
    for name in readers:
        with time_limit(60), pytest.raises(TD3Error) as err:
            READERS[name](run)
        message = str(err.value)
        assert "\n" not in message, (name, message)
        assert match in message, (name, message)
        messages.append(message)
        assert snapshot(run.parent) == before, f"{name} changed the run's files"
    return messages


@pytest.fixture
def run(tiny_run: Path, tmp_path: Path) -> Path:
    """A fresh copy of the tiny finished run, in a folder of its own (the snapshot covers the folder)."""
    return Path(shutil.copytree(tiny_run, tmp_path / "room" / "run", symlinks=True))


# -- npz members: sizes, headers, compression -------------------------------------------------------------


def test_a_header_declaring_a_trillion_elements_is_refused_from_the_header(run: Path) -> None:
    """The issue's case: float32 (10^6, 10^6) declared over a few bytes of data. The old reader gave a
    MemoryError traceback; now one line, fast, with no allocation beyond the file's size."""
    state = ckpt(run) / "state.npz"
    content = members(state)
    name = first(content)
    data = content[name][header_len(content[name]) :]
    content[name] = npy("<f4", (10**6, 10**6), data)
    write_npz(state, content)
    expected = expect.of_run(run)  # what td3.load computes from config.json first (no checkpoint file read)
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(TD3Error) as err:
        checkpoint.load(run / "checkpoints", only=("state",), expect=expected)
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    message = str(err.value)
    assert str(state) in message and "declares float32 (1000000, 1000000)" in message, message
    assert seconds < 0.5, seconds
    assert peak < 8 * 2**20, peak  # bytes traced while refusing: headers only
    refused(run, "state.npz is corrupt or truncated: member")


def test_the_replay_buffer_is_checked_before_it_is_allocated(run: Path) -> None:
    """A replay capacity of 10^13 (the buffer td3 would allocate at resume) and a buffer longer than the
    run's buffer_size are both refused from the file, naming replay.npz."""
    replay = ckpt(run) / "replay.npz"
    pristine = replay.read_bytes()
    edit_npz(replay, lambda c: {**c, "capacity.npy": npy("<i8", (), np.int64(10**13).tobytes())})
    refused(
        run,
        "capacity is 10,000,000,000,000, this run has 1,000,000",
        readers=("checkpoint.load", "td3.resume"),
    )
    replay.write_bytes(pristine)
    record = json.loads((run / "config.json").read_text())
    record["config"]["buffer_size"] = 100  # the checkpoint's 401 observation rows no longer fit
    (run / "config.json").write_text(json.dumps(record))
    message = refused(
        run, "replay.npz: obs is float32 (401, 3), this run needs float32 (N, 3), N <= 101", ("td3.resume",)
    )
    assert "does not match this run's replay buffer" in message[0]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda c: {k: v + b"\0" if k == first(c) else v for k, v in c.items()}, "bytes of data, but holds"),
        (lambda c: {k: v[:-4] if k == first(c) else v for k, v in c.items()}, "bytes of data, but holds"),
        (lambda c: {**c, first(c): npy("|O", (1,), b"\0" * 8)}, "holds dtype object"),
        (lambda c: {**c, first(c): npy("<U4", (8,), b"\0" * 128)}, "holds dtype <U4"),
        (lambda c: {**c, first(c): npy([("a", "<f4")], (32,), b"\0" * 128)}, "holds dtype [('a', '<f4')]"),
        (lambda c: {**c, first(c): b"\x93NUMPY\x03\x00" + c[first(c)][8:]}, "version (3, 0)"),
        (lambda c: {**c, first(c): b"\x93NUMPY\x01\x00\xff\xff" + b" " * 60}, "no valid .npy header"),
        (lambda c: {**c, first(c): b"not an array at all"}, "no valid .npy header"),
        (lambda c: {**c, "notes.txt": b"hello"}, "member 'notes.txt' is not a .npy array"),
    ],
    ids=[
        "longer",
        "shorter",
        "object",
        "unicode",
        "structured",
        "npy-v3",
        "header-len",
        "garbage",
        "not-npy",
    ],
)
def test_a_member_must_be_a_plain_array_of_exactly_its_size(run: Path, change, match: str) -> None:
    edit_npz(ckpt(run) / "state.npz", change)
    refused(run, match)


def test_compressed_members_are_refused_before_anything_is_inflated(run: Path) -> None:
    """td3 writes np.savez (stored); a deflated member could inflate to any size, so it is never opened."""
    edit_npz(ckpt(run) / "state.npz", lambda c: c, method=zipfile.ZIP_DEFLATED)
    refused(run, "is compressed (zip method 8); td3 writes stored members only")


def test_a_bit_flip_in_the_data_fails_the_crc(run: Path) -> None:
    state = ckpt(run) / "state.npz"
    data = bytearray(state.read_bytes())
    data[300] ^= 0x10  # inside the first member's data (its header is 128 bytes after a ~100-byte zip header)
    state.write_bytes(bytes(data))
    refused(run, "fails its CRC-32")


def test_members_that_overlap_are_refused(run: Path) -> None:
    """Two directory entries over the same bytes would let a small file fill memory many times over."""
    state = ckpt(run) / "state.npz"
    content = members(state)
    name = first(content)
    # a zip holding only the victim member: its local record (header, name, data) as bytes
    alone = io.BytesIO()
    with zipfile.ZipFile(alone, "w") as zf:
        zf.writestr(name, content[name])
    with zipfile.ZipFile(alone) as zf:
        record = alone.getvalue()[: zf.infolist()[0].compress_size + 30 + len(name)]
    carrier = npy("|u1", (len(record),), record)  # another member whose data is that record
    rest = {k: v for k, v in content.items() if k != name}
    write_npz(state, {"carrier.npy": carrier, name: content[name], **rest})
    raw = bytearray(state.read_bytes())
    # point the victim's directory entry at the copy inside the carrier's data
    entry = [i for i in range(len(raw)) if raw[i : i + 4] == b"PK\x01\x02"][1]  # the victim's, second
    assert raw[entry + 46 : entry + 46 + len(name)] == name.encode()
    raw[entry + 42 : entry + 46] = struct.pack("<L", 30 + len("carrier.npy") + header_len(carrier))
    state.write_bytes(bytes(raw))
    refused(run, "overlap", readers=("checkpoint.load",))


def test_arrays_of_other_networks_are_refused_by_name_dtype_and_shape(run: Path) -> None:
    state = ckpt(run) / "state.npz"
    pristine = state.read_bytes()
    content = members(state)
    name = first(content)
    array = np.load(io.BytesIO(content[name]))
    buf = io.BytesIO()
    np.save(buf, array.astype(np.float64))
    write_npz(state, {**content, name: buf.getvalue()})
    refused(
        run,
        "is float64 (32,), this run needs float32 (32,): the checkpoint does not match this run's networks",
    )
    state.write_bytes(pristine)
    write_npz(state, {k: v for k, v in content.items() if k != name})
    refused(run, "lacks 1 arrays this run needs")
    write_npz(state, {**content, "extra.npy": content[name]})
    refused(run, "holds 1 arrays this run has not (first 'extra')")


# -- names and paths: latest, meta.json, symlinks, special files ------------------------------------------


@pytest.mark.parametrize(
    ("pointer", "match"),
    [
        ({"dir": "../../room"}, "names '../../room', which is not a checkpoint folder"),
        ({"dir": "/etc"}, "names '/etc', which is not a checkpoint folder"),
        ({"dir": 5}, "names 5, which is not a checkpoint folder"),
        ({"dir": "step_000000900"}, "names step_000000900, which is not in"),
        ([1, 2], "latest is corrupt"),
        (
            {"dir": "step_１２"},
            "which is not a checkpoint folder",
        ),  # fullwidth digits: str.isdigit() says yes
    ],
    ids=["dotdot", "absolute", "number", "missing", "list", "unicode-digits"],
)
def test_latest_names_only_a_step_folder_inside_the_checkpoints(run: Path, pointer, match: str) -> None:
    (run / "checkpoints" / "latest").write_text(json.dumps(pointer))
    refused(run, match)


def test_symlinks_out_of_the_checkpoints_folder_are_refused(run: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    shutil.copytree(ckpt(run), outside)
    folder = ckpt(run)
    for target in ("meta.json", "state.npz"):
        pristine = (folder / target).read_bytes()
        (folder / target).unlink()
        (folder / target).symlink_to(outside / target)
        refused(run, "leads out of")
        (folder / target).unlink()
        (folder / target).write_bytes(pristine)
    shutil.rmtree(folder)
    folder.symlink_to(outside, target_is_directory=True)
    refused(run, "leads out of")


def test_symlinks_inside_are_followed_and_a_symlinked_run_directory_loads(run: Path, tmp_path: Path) -> None:
    folder = ckpt(run)
    shutil.move(folder / "state.npz", run / "checkpoints" / "kept.npz")
    (folder / "state.npz").symlink_to(run / "checkpoints" / "kept.npz")
    alias = tmp_path / "alias"
    alias.symlink_to(run, target_is_directory=True)
    assert td3.load(alias).step == 400


def test_special_files_and_huge_files_are_refused_without_blocking(run: Path) -> None:
    folder = ckpt(run)
    for target in (folder / "meta.json", run / "checkpoints" / "latest", folder / "state.npz"):
        pristine = target.read_bytes()
        target.unlink()
        os.mkfifo(target)  # opening a FIFO for reading waits for a writer: it must never be opened so
        refused(run, "is not a regular file", readers=("checkpoint.load",))
        target.unlink()
        target.write_bytes(pristine)
    meta = folder / "meta.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "pad": " " * (5 << 20)}))
    refused(run, "meta.json is longer than td3 ever writes there")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (
            lambda m: {**m, "format": "td3-checkpoint/2"},
            "its format is 'td3-checkpoint/2', td3-checkpoint/1 expected",
        ),
        (
            lambda m: {**m, "groups": ["state", "../../../x"]},
            "lists group '../../../x', which td3 does not write",
        ),
        (lambda m: {**m, "groups": "state"}, "groups is 'state', not a list of distinct group names"),
        (lambda m: {**m, "step": 401}, "step is 401, not 400 (the step its folder is named after)"),
        (lambda m: {**m, "step": True}, "step is True"),
        (lambda m: {**m, "elapsed_s": "soon"}, "elapsed_s is 'soon', not a number of seconds"),
        (lambda m: {**m, "rng": {**m["rng"], "uinteger": 2**70}}, "rng is"),
        (lambda m: {**m, "rng": {**m["rng"], "state": {"state": -1, "inc": 1}}}, "rng is"),
        (lambda m: {**m, "episode": {"reset_seed": 1e300, "return": 0.0}}, "episode is"),
        (lambda m: {**m, "episode": {"reset_seed": 1, "return": float("inf")}}, "episode is"),
        (lambda m: [m], "is not a td3 checkpoint"),
    ],
    ids=[
        "format",
        "group-path",
        "groups-str",
        "step",
        "step-bool",
        "elapsed",
        "rng-uint",
        "rng-negative",
        "seed-float",
        "return-inf",
        "list",
    ],
)
def test_meta_json_is_checked_before_any_array_is_read(run: Path, change, match: str) -> None:
    path = ckpt(run) / "meta.json"
    path.write_text(json.dumps(change(json.loads(path.read_text()))))
    refused(run, match)


def test_what_only_a_resume_reads_is_required_only_by_a_resume(run: Path) -> None:
    """td3.load reads the networks alone: a meta.json without a key only the training loop reads, one that
    lists a group of the other loop, or a config.json relabelled as a vectorized run (as td3 eval of a
    playground-gym run is tested) still gives the policy; a resume refuses what it would need."""
    path = ckpt(run) / "meta.json"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({k: v for k, v in meta.items() if k != "episodes_done"}))
    assert td3.load(run).step == 400
    refused(run, "lacks 'episodes_done'", readers=("checkpoint.load", "td3.resume"))
    path.write_text(json.dumps({**meta, "groups": ["vector", *meta["groups"]]}))
    assert td3.load(run).step == 400
    refused(run, "vector.npz is missing; its meta.json lists it", readers=("checkpoint.load", "td3.resume"))
    path.write_text(json.dumps(meta))
    record = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**record, "env_id": "Pendulum-v1", "loop": "vector"}))
    assert td3.load(run).step == 400
    refused(run, "meta.json lacks 'loop', which this run's checkpoints hold", readers=("checkpoint.load",))


def test_deeply_nested_json_is_one_line(run: Path) -> None:
    """json.loads raises RecursionError (not a ValueError) on deep nesting."""
    (ckpt(run) / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    refused(run, "meta.json is missing or corrupt")
    (run / "checkpoints" / "latest").write_text("{" * 1000 + '"dir":' + "[" * 2000)
    refused(run, "latest is corrupt")


# -- every format td3 writes still loads; the command line -----------------------------------------------


def test_the_checkpoint_of_older_code_passes_every_check() -> None:
    old = Path(__file__).parent / "fixtures" / "old_run" / "run"
    before = snapshot(old)
    groups, meta = checkpoint.load(old / "checkpoints")
    assert sorted(groups) == ["episode", "replay", "state"] and meta["step"] == 500
    assert td3.load(old).step == 500
    assert snapshot(old) == before


def test_td3_eval_prints_one_line_and_no_traceback(run: Path) -> None:
    state = ckpt(run) / "state.npz"
    content = members(state)
    content[first(content)] = npy("<f4", (10**6, 10**6), b"\0" * 128)
    write_npz(state, content)
    before = snapshot(run.parent)
    out = subprocess.run(
        [sys.executable, "-m", "td3.cli", "eval", str(run), "--episodes", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("td3: error: ") and "state.npz" in lines[0], out.stderr
    assert snapshot(run.parent) == before
