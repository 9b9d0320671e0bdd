"""Property-based tests (hypothesis): each reader of a file or string from someone else survives random input.

Byte flips, truncations and .npy header edits of a real (tiny) checkpoint; random JSON as ``latest`` and
meta.json; random ``--set``, ``--grid`` and ``--sample`` strings; random eval.csv and episodes.csv as
``td3 plot``, the sweep summary and resume read them. Each must end in one line of a td3 error (a TD3Error)
or a correct result: never another exception, a hang (SIGALRM turns one into a failure), a file written
outside the run directory or a changed file of the run (the whole folder holding the run is compared byte
for byte before and after). Seeded (derandomize) and bounded (max_examples), so CI sees the same examples
every run; the file runs in well under a minute beside the tiny run it trains once.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_hostile_files import ckpt, members, snapshot, time_limit, write_npz

import td3
from td3.agent.config import TD3Config, parse_overrides, preset
from td3.errors import ConfigError, RunDirError, TD3Error
from td3.store import checkpoint
from td3.store.logs import truncate_csv
from td3.sweeps.plan import SPEC_FILE, SWEEP_FORMAT, parse_grid, parse_samples, plan
from td3.sweeps.summary import summarize
from td3.use.plot import curve, read_run


def fuzz(n: int) -> settings:
    """A fixed seed (derandomize), n examples (times TD3_FUZZ_SCALE, for a longer search by hand), no
    example database written into the repository."""
    return settings(
        derandomize=True,
        max_examples=n * int(os.environ.get("TD3_FUZZ_SCALE", "1")),
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=10,
)


class Room:
    """A folder holding one copy of the tiny run, made afresh for each example."""

    def __init__(self, tiny_run: Path, where: Path) -> None:
        self.tiny_run, self.where = tiny_run, where
        self.run = where / "run"

    def fresh(self) -> Path:
        if self.where.exists():
            shutil.rmtree(self.where)
        shutil.copytree(self.tiny_run, self.run, symlinks=True)
        return self.run


@pytest.fixture(scope="module")
def room(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Room:
    return Room(tiny_run, tmp_path_factory.mktemp("fuzz") / "room")


class Baseline:
    """The tiny run's actor as td3.load gives it (a short repr: hypothesis prints its arguments)."""

    def __init__(self, tiny_run: Path) -> None:
        self.actor = jax.tree.leaves(td3.load(tiny_run).policy.actor)

    def __repr__(self) -> str:
        return "Baseline(tiny run)"


@pytest.fixture(scope="module")
def baseline(tiny_run: Path) -> Baseline:
    return Baseline(tiny_run)


def attempt(where: Path, call: Callable[[], Any], writes: bool = False) -> Any:
    """``call()``'s result, or None after a one-line TD3Error; ``where`` unchanged unless ``writes`` and it
    succeeded. Any other exception fails the example (hypothesis shows the smallest input causing it)."""
    before = snapshot(where)
    try:
        with time_limit(60):
            result = call()
    except TD3Error as err:
        message = str(err)
        assert message and "\n" not in message, message
        assert snapshot(where) == before, "a refused file changed the run's files"
        return None
    if not writes:
        assert snapshot(where) == before, "a reader changed the run's files"
    return result


def same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return list(a) == list(b) and all(
        a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and a[k].tobytes() == b[k].tobytes() for k in a
    )


def numpy_reads(path: Path) -> dict[str, np.ndarray]:
    """What numpy's own reader gives for an npz (the oracle, called only once td3 accepted the file)."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def check_loaded(run: Path, result: Any) -> None:
    """A checkpoint.load that succeeded returned exactly what the files hold."""
    if result is None:
        return
    groups, meta = result
    folder = ckpt(run)
    assert meta == json.loads((folder / "meta.json").read_text())
    for group, arrays in groups.items():
        assert same_arrays(arrays, numpy_reads(folder / f"{group}.npz")), group


# -- the checkpoint's bytes ---------------------------------------------------------------------------------

NPZ = ("state.npz", "replay.npz", "episode.npz")


def structure(path: Path) -> list[int]:
    """Offsets where an npz's structure lies (local headers, .npy headers, the zip directory): flips there
    test the checks rather than the CRC."""
    data = path.read_bytes()
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
    offsets = [i.header_offset for i in infos] + [i.header_offset + 30 + len(i.filename) + 20 for i in infos]
    offsets.append(data.rindex(b"PK\x05\x06"))
    offsets.append(data.index(b"PK\x01\x02"))
    return offsets


@st.composite
def flips(draw: st.DrawFn, length: int, anchors: list[int]) -> list[tuple[int, int]]:
    out = []
    for _ in range(draw(st.integers(1, 4))):
        if draw(st.booleans()):
            pos = draw(st.sampled_from(anchors)) + draw(st.integers(0, 140))
        else:
            pos = draw(st.integers(0, length - 1))
        out.append((min(pos, length - 1), draw(st.integers(1, 255))))
    return out


@fuzz(60)
@given(data=st.data())
def test_byte_flips_end_in_one_line_or_the_same_arrays(
    room: Room, baseline: Baseline, data: st.DataObject
) -> None:
    run = room.fresh()
    name = data.draw(st.sampled_from((*NPZ, "meta.json")), label="file")
    path = ckpt(run) / name
    raw = bytearray(path.read_bytes())
    anchors = structure(path) if name.endswith(".npz") else [0]
    for pos, xor in data.draw(flips(len(raw), anchors), label="flips"):
        raw[pos] ^= xor
    path.write_bytes(bytes(raw))
    check_loaded(run, attempt(room.where, lambda: checkpoint.load(run / "checkpoints")))
    loaded = attempt(room.where, lambda: td3.load(run))
    if loaded is not None and name != "meta.json":  # td3.load reads only state.npz: the pristine actor
        assert all(
            np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(loaded.policy.actor), baseline.actor, strict=True)
        )


@fuzz(40)
@given(name=st.sampled_from((*NPZ, "meta.json", "latest")), cut=st.floats(0, 1, exclude_max=True))
def test_truncated_files_end_in_one_line(room: Room, name: str, cut: float) -> None:
    run = room.fresh()
    path = run / "checkpoints" / "latest" if name == "latest" else ckpt(run) / name
    raw = path.read_bytes()
    path.write_bytes(raw[: int(cut * len(raw))])
    result = attempt(room.where, lambda: checkpoint.load(run / "checkpoints"))
    assert result is None, f"{name} cut to {int(cut * len(raw))} of {len(raw)} bytes still loaded"


DESCRS = ["<f4", ">f4", "<f8", "<i8", "<i4", "|b1", "|u1", "|O", "<U3", "|V8", "<c8", "<M8[s]", "float32"]
DIMS = st.integers(-3, 40) | st.sampled_from([64, 401, 2**31, 2**40, 10**12, 2**63, 2**64])


@st.composite
def npy_headers(draw: st.DrawFn, data: bytes) -> bytes:
    """A .npy member: the original data under an edited header (numpy's layout, or raw text)."""
    if draw(st.booleans()):
        descr: Any = draw(st.sampled_from(DESCRS) | st.text(max_size=8) | st.just([("a", "<f4")]))
        header = {
            "descr": descr,
            "fortran_order": draw(st.booleans() | st.sampled_from([0, 1, "yes", None])),
            "shape": tuple(draw(st.lists(DIMS, max_size=4))),
        }
        if draw(st.booleans()):
            header[draw(st.text(max_size=6))] = draw(JSON)
        text = repr(header).encode("latin1", "replace")
    else:
        text = draw(st.binary(max_size=120))
    version = draw(st.sampled_from([b"\x01\x00", b"\x01\x00", b"\x02\x00", b"\x03\x00", b"\x00\x09"]))
    pad = b" " * ((-(12 + len(text) + 1)) % 64) + b"\n"
    field = struct.pack("<I" if version == b"\x02\x00" else "<H", min(len(text + pad), 0xFFFF))
    body = data if draw(st.booleans()) else data[: draw(st.integers(0, len(data)))]
    return b"\x93NUMPY" + version + field + text + pad + body


@fuzz(60)
@given(data=st.data())
def test_npy_header_edits_end_in_one_line_or_what_numpy_reads(room: Room, data: st.DataObject) -> None:
    run = room.fresh()
    path = ckpt(run) / data.draw(st.sampled_from(NPZ), label="file")
    content = members(path)
    name = data.draw(st.sampled_from(sorted(content)), label="member")
    old = content[name]
    content[name] = data.draw(
        npy_headers(old[10 + struct.unpack("<H", old[8:10])[0] :]), label="member bytes"
    )
    write_npz(path, content)
    check_loaded(run, attempt(room.where, lambda: checkpoint.load(run / "checkpoints")))


# -- JSON: latest and meta.json -----------------------------------------------------------------------------


@fuzz(50)
@given(value=JSON | st.fixed_dictionaries({"dir": JSON}) | st.binary(max_size=40).map(lambda b: ("bytes", b)))
def test_random_latest_pointer(room: Room, value: Any) -> None:
    run = room.fresh()
    pointer = run / "checkpoints" / "latest"
    raw = value[1] if isinstance(value, tuple) else json.dumps(value).encode()
    pointer.write_bytes(raw)
    result = attempt(room.where, lambda: checkpoint.load(run / "checkpoints"))
    if result is not None:
        assert json.loads(raw)["dir"] == ckpt(room.tiny_run).name
        check_loaded(run, result)


@fuzz(40)
@given(value=JSON)
def test_random_json_as_meta(room: Room, value: Any) -> None:
    run = room.fresh()
    (ckpt(run) / "meta.json").write_text(json.dumps(value))
    assert attempt(room.where, lambda: checkpoint.load(run / "checkpoints")) is None
    assert attempt(room.where, lambda: td3.load(run)) is None


META_KEYS = ["format", "step", "groups", "rng", "episode", "elapsed_s", "episodes_done", "other"]


@fuzz(30)
@given(key=st.sampled_from(META_KEYS), value=JSON | st.just(None), drop=st.booleans())
def test_one_meta_value_changed_then_resumed(room: Room, key: str, value: Any, drop: bool) -> None:
    """A changed meta.json value fails in one line at resume (`td3 train --resume`), or the resume runs."""
    run = room.fresh()
    path = ckpt(run) / "meta.json"
    meta = json.loads(path.read_text())
    if drop:
        meta.pop(key, None)
    else:
        meta[key] = value
    path.write_text(json.dumps(meta))
    check_loaded(run, attempt(room.where, lambda: checkpoint.load(run / "checkpoints")))
    attempt(room.where, lambda: td3.resume(run, steps=400, progress=False), writes=True)


# -- --set, --grid, --sample ---------------------------------------------------------------------------------

FIELDS = [f.name for f in dataclasses.fields(TD3Config)]
VALUES = (
    st.text(max_size=12)
    | st.integers().map(str)
    | st.floats().map(repr)
    | st.sampled_from(["true", "no", "1,2", "64x64", "", "1_000", "nan", "-inf", "1e999", "0", "-1", "x"])
)
PAIR = st.builds(lambda k, v: f"{k}={v}", st.sampled_from(FIELDS), VALUES) | st.text(max_size=20)


@fuzz(150)
@given(pairs=st.lists(PAIR, max_size=4))
def test_set_strings(pairs: list[str]) -> None:
    try:
        parsed = parse_overrides(pairs)
    except ConfigError as err:
        assert "\n" not in str(err)
        return
    assert set(parsed) <= set(FIELDS)
    try:
        config = preset("fujimoto", "Pendulum-v1", **parsed)
    except ConfigError as err:
        assert "\n" not in str(err)
        return
    for name, value in parsed.items():
        assert getattr(config, name) == value


def _trials_stay_inside(trials: list) -> None:
    """Each trial's run directory is a relative path below the sweep's DIR (no .., not absolute)."""
    for trial in trials:
        parts = Path(trial.dir).parts
        assert not Path(trial.dir).is_absolute() and ".." not in parts and "" not in parts, trial.dir


GRID = st.builds(
    lambda k, vs: f"{k}={','.join(vs)}", st.sampled_from(FIELDS), st.lists(VALUES, max_size=3)
) | st.text(max_size=20)
SAMPLE = (
    st.builds(
        lambda k, kind, a, b: f"{k}={kind}:{a}:{b}",
        st.sampled_from(FIELDS),
        st.sampled_from(["uniform", "loguniform", "choice", "normal", ""]),
        VALUES,
        VALUES,
    )
    | st.builds(
        lambda k, vs: f"{k}=choice:{','.join(vs)}", st.sampled_from(FIELDS), st.lists(VALUES, max_size=3)
    )
    | st.text(max_size=20)
)


@fuzz(100)
@given(grids=st.lists(GRID, max_size=2), samples=st.lists(SAMPLE, max_size=2), n=st.integers(1, 3))
def test_grid_and_sample_strings(grids: list[str], samples: list[str], n: int) -> None:
    try:
        grid, sample = parse_grid(grids), parse_samples(samples)
        trials = plan(["Pendulum-v1"], [0, 1], grid=grid, sample=sample, samples=n if sample else 1)
    except ConfigError as err:
        assert "\n" not in str(err)
        return
    _trials_stay_inside(trials)
    assert len(trials) % 2 == 0 and trials


# -- eval.csv and episodes.csv -----------------------------------------------------------------------------


@st.composite
def csv_texts(draw: st.DrawFn, real: str) -> bytes:
    """Random text or bytes, or the real file with rows, cells and characters changed."""
    kind = draw(st.sampled_from(["bytes", "text", "edit", "edit", "edit"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "text":
        return draw(st.text(max_size=200)).encode("utf-8", "surrogatepass")
    rows = [line.split(",") for line in real.splitlines()]
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(rows) - 1))
        what = draw(st.sampled_from(["cell", "drop", "dup", "short", "long", "nul"]))
        if what == "cell" and rows[i]:
            rows[i][draw(st.integers(0, len(rows[i]) - 1))] = draw(VALUES | st.just("9" * 30))
        elif what == "drop":
            rows.pop(i)
        elif what == "dup":
            rows.insert(i, list(rows[i]))
        elif what == "short":
            rows[i] = rows[i][: draw(st.integers(0, len(rows[i])))]
        elif what == "long":
            rows[i] = [*rows[i], *draw(st.lists(VALUES, max_size=3))]
        else:
            rows[i] = [*rows[i][:-1], "\0"]
        if not rows:
            break
    return ("\n".join(",".join(r) for r in rows) + "\n").encode("utf-8", "surrogatepass")


@pytest.fixture(scope="module")
def sweep_room(tiny_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-trial sweep folder around a copy of the tiny run, as `td3 sweep` lays it out."""
    where = tmp_path_factory.mktemp("sweep") / "sw"
    trial = {"env": "Pendulum-v1", "setting": "fujimoto", "seed": 0, "dir": "Pendulum-v1/fujimoto/s0"}
    shutil.copytree(tiny_run, where / trial["dir"], symlinks=True)
    spec = {"format": SWEEP_FORMAT, "steps": 400, "trials": [trial]}
    (where / SPEC_FILE).write_text(json.dumps(spec))
    return where


@fuzz(80)
@given(data=st.data())
def test_eval_csv_as_plot_and_the_summary_read_it(
    sweep_room: Path, tiny_run: Path, data: st.DataObject
) -> None:
    run = sweep_room / "Pendulum-v1" / "fujimoto" / "s0"
    text = data.draw(csv_texts((tiny_run / "eval.csv").read_text()), label="eval.csv")
    (run / "eval.csv").write_bytes(text)
    read = attempt(run, lambda: read_run(run))
    if read is not None:
        assert len(read.steps) == len(read.returns) >= 1 and np.all(np.diff(read.steps) >= 0)
        attempt(run, lambda: curve([read]))
    summary = attempt(run, lambda: summarize(sweep_room))
    if summary is not None:
        assert summary.rows[0]["seeds_done"] == (read is not None)


@fuzz(60)
@given(data=st.data(), which=st.sampled_from(["eval.csv", "episodes.csv"]), step=st.integers(-1, 500))
def test_csv_truncated_at_resume(room: Room, data: st.DataObject, which: str, step: int) -> None:
    """Resume cuts eval.csv and episodes.csv back to the checkpoint's step (truncate_csv): a file it cannot
    read is refused in one line and left as it was."""
    run = room.fresh()
    path = run / which
    path.write_bytes(data.draw(csv_texts(path.read_text()), label=which))
    before = path.read_bytes()
    try:
        truncate_csv(path, step)
    except RunDirError as err:
        assert "\n" not in str(err) and path.read_bytes() == before
        return
    with open(path, newline="", encoding="utf-8") as f:
        rows = [r for r in list(csv.reader(f))[1:] if r]
    assert all(int(r[0]) <= step for r in rows)
