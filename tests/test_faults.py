"""Faults of the machine: a full disk (simulated at the write call, and for real on a small tmpfs), a
replay buffer too big for memory, and two writers on one run directory."""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tiny_pendulum import STEPS, actor, eval_rows, tiny

import td3
import td3.store.checkpoint
import td3.store.logs
from td3.agent.replay import ReplayBuffer
from td3.errors import MemoryLimitError, RunDirError, WriteError
from td3.store.logs import CsvLog
from td3.training.memory import RESERVE_BYTES, available_bytes, check_buffer


def _status(run: Path) -> dict:
    return json.loads((run / "status.json").read_text())


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted run every faulty run must equal once resumed."""
    out = tmp_path_factory.mktemp("straight") / "run"
    td3.train("Pendulum-v1", tiny(), steps=STEPS, seed=4, out=out, progress=False)
    return out


def _assert_resumes_exactly(run: Path, straight: Path) -> None:
    td3.resume(run, progress=False)
    assert _status(run)["status"] == "complete"
    np.testing.assert_array_equal(actor(run), actor(straight))
    assert eval_rows(run) == eval_rows(straight)


# -- a full disk, simulated where the bytes are written -------------------------------------------------


def test_no_space_during_a_checkpoint(tmp_path, straight, monkeypatch) -> None:
    """ENOSPC half-way through the second checkpoint's replay.npz: one line, temp folder gone,
    the first checkpoint and `latest` intact, status failed, and a resume equals the straight run."""
    savez = np.savez

    def fills_up(file, **arrays):
        if Path(file.name).parent.name == f"tmp_{STEPS:09d}" and "obs" in arrays:
            file.write(b"x" * 100)  # a partial file, as a real full disk leaves
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return savez(file, **arrays)

    monkeypatch.setattr(td3.store.checkpoint.np, "savez", fills_up)
    run = tmp_path / "run"
    with pytest.raises(WriteError) as err:
        td3.train("Pendulum-v1", tiny(), steps=STEPS, seed=4, out=run, progress=False)
    message = str(err.value)
    assert message == (
        f"could not write {run}/checkpoints/tmp_{STEPS:09d}/replay.npz: No space left on device "
        f"(at step {STEPS}); the last good checkpoint is step 600 ({run}/checkpoints/step_000000600); "
        f"once fixed, continue with `td3 train --resume {run}`"
    )
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step_000000600"]
    assert _status(run) == {**_status(run), "status": "failed", "step": STEPS, "message": message}
    assert [r[0] for r in eval_rows(run)][-1] == str(STEPS)  # the logs ran ahead of the checkpoint ...
    monkeypatch.setattr(td3.store.checkpoint.np, "savez", savez)
    _assert_resumes_exactly(run, straight)  # ... and resume cuts them back to it


def test_no_space_on_the_command_line(tmp_path, monkeypatch) -> None:
    """The CLI prints the one line (no traceback) and exits non-zero."""
    from typer.testing import CliRunner

    from td3.cli import app

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(td3.store.checkpoint.np, "savez", full)
    run = tmp_path / "run"
    sets = ["hidden_sizes=16,16", "start_steps=100", "batch_size=32", "eval_every=200", "eval_episodes=1"]
    args = ["train", "Pendulum-v1", "--steps", "200", "--out", str(run), "--no-video"]
    result = CliRunner().invoke(app, [*args, *[x for s in sets for x in ("--set", s)]])
    assert result.exit_code == 2
    assert result.stderr.splitlines() == [
        f"td3: error: could not write {run}/checkpoints/tmp_000000200/state.npz: No space left on device "
        "(at step 200); no checkpoint was written yet, so start the run again once it is fixed"
    ]
    assert not (run / "checkpoints" / f"tmp_{200:09d}").exists()


def test_a_row_that_cannot_be_appended_is_not_torn(tmp_path, monkeypatch) -> None:
    log = CsvLog(tmp_path / "eval.csv", ("step", "value"))
    log.write(1, "0.5")
    before = (tmp_path / "eval.csv").read_bytes()
    real_write = os.write

    def half_then_full(fd, data):
        real_write(fd, data[: len(data) // 2])  # the disk took half the row ...
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # ... then ran out

    monkeypatch.setattr(td3.store.logs.os, "write", half_then_full)
    with pytest.raises(WriteError, match=r"could not write .*eval\.csv: No space left on device$"):
        log.write(2, "0.25")
    monkeypatch.setattr(
        td3.store.logs.os, "write", lambda fd, data: real_write(fd, data[:3])
    )  # a short write
    with pytest.raises(WriteError, match="No space left on device"):
        log.write(3, "0.125")
    monkeypatch.setattr(td3.store.logs.os, "write", real_write)
    assert (tmp_path / "eval.csv").read_bytes() == before
    log.write(4, "1")
    log.close()
    assert (tmp_path / "eval.csv").read_bytes() == b"step,value\r\n1,0.5\r\n4,1\r\n"


def test_a_failed_status_write_leaves_no_temp_file(tmp_path, monkeypatch) -> None:
    from td3.store import rundir

    rundir.set_status(tmp_path, "running", 5)
    before = (tmp_path / "status.json").read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(rundir.os, "fsync", full)
    with pytest.raises(WriteError, match=r"status\.json: No space left on device"):
        rundir.set_status(tmp_path, "failed", 6)
    assert (tmp_path / "status.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]


def test_tensorboard_thread_failure_is_raised_in_the_loop(tmp_path) -> None:
    """An OSError in tensorboardX's writer thread is kept and raised by the next check, once."""
    logger = td3.store.logs.RunLogger(tmp_path)
    guard = logger._events
    assert guard is not None, "tensorboardX's writer layout changed: the guard could not be installed"

    def full(*_args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    guard._inner.write_event = full
    logger.tb.add_scalar("x", 1.0, 1)
    logger.tb.flush()
    deadline = time.time() + 10
    while guard.error is None and time.time() < deadline:
        time.sleep(0.01)
    with pytest.raises(WriteError, match=r"could not write .*tb: No space left on device"):
        logger.scalars(2, {"y": 1.0})
    with pytest.raises(WriteError):
        logger.close()


# -- a full disk for real: a small tmpfs ---------------------------------------------------------------


@contextlib.contextmanager
def _tmpfs(path: Path, size: str):
    path.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _fill(disk: Path) -> Path:
    """Write a file until the disk is full; returns it."""
    filler = disk / "filler"
    with open(filler, "wb") as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 65536)
                f.flush()
    with contextlib.suppress(OSError):  # and the last few bytes
        with open(filler, "ab", buffering=0) as f:
            while True:
                f.write(b"\0")
    return filler


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_really_full_disk(tmp_path, straight) -> None:
    """The disk fills after the evaluation at the last step: the final checkpoint cannot be written."""
    with _tmpfs(tmp_path / "disk", "16m") as disk:
        run = disk / "run"
        filler: list[Path] = []

        def fill_at_the_end(step: int, _returns) -> None:
            if step == STEPS:
                filler.append(_fill(disk))

        with pytest.raises(WriteError) as err:
            td3.train(
                "Pendulum-v1",
                tiny(),
                steps=STEPS,
                seed=4,
                out=run,
                progress=False,
                hooks=td3.Hooks(on_evaluation=fill_at_the_end),
            )
        assert str(err.value).startswith(f"could not write {run}/checkpoints/tmp_{STEPS:09d}/")
        assert str(err.value).endswith(
            f"No space left on device (at step {STEPS}); the last good checkpoint is step 600 "
            f"({run}/checkpoints/step_000000600); once fixed, continue with `td3 train --resume {run}`"
        )
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step_000000600"]
        for name in ("eval.csv", "episodes.csv"):  # whole rows only
            rows = list(csv.reader(open(run / name, newline="")))
            assert all(len(r) == len(rows[0]) for r in rows), name
        status = _status(run)  # written if removing the temp folder freed enough room
        assert status["status"] in ("failed", "running") and status.get("message", str(err.value)) == str(
            err.value
        )
        # Still full: the resume fails in one line too, and changes nothing.
        with pytest.raises(WriteError, match="No space left on device"):
            td3.resume(run, progress=False)
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step_000000600"]
        filler[0].unlink()  # space freed: the run continues exactly
        _assert_resumes_exactly(run, straight)


# -- memory ----------------------------------------------------------------------------------------------


def test_buffer_too_big_for_memory_is_refused_with_the_numbers() -> None:
    row = ReplayBuffer.row_bytes(105, 8)  # Ant-v5
    assert row == 4 * (105 + 8 + 1 + 1) + 8 + 8 == 476
    available = 16 * 2**30
    with pytest.raises(MemoryLimitError) as err:
        check_buffer(1_000_000_000, row, available=available)
    fits = (available - RESERVE_BYTES) // row
    assert fits == 33_836_402  # 15 GiB // 476 B
    assert str(err.value) == (
        "buffer_size=1,000,000,000 needs 443.3 GiB of memory (476 bytes a transition), but this machine "
        "has 16.0 GiB available, 1.0 GiB of it kept for the rest of the run; the largest buffer_size that "
        f"fits is {fits:,}: --set buffer_size={fits}"
    )
    check_buffer(fits, row, available=available)  # the largest that fits passes
    with pytest.raises(MemoryLimitError):
        check_buffer(fits + 1, row, available=available)


def test_available_memory_reads_meminfo(tmp_path) -> None:
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       24000000 kB\nMemAvailable:    2000000 kB\n")
    assert available_bytes(meminfo) <= 2_000_000 * 1024  # and no more than the cgroup allows
    assert available_bytes() > 0


def test_train_refuses_a_huge_buffer_before_creating_anything(tmp_path) -> None:
    run = tmp_path / "run"
    with pytest.raises(MemoryLimitError, match=r"^buffer_size=10,000,000,000,000 needs .* the largest"):
        td3.train("Pendulum-v1", tiny(buffer_size=10**13), steps=1000, out=run, progress=False)
    assert not run.exists()


def test_buffer_larger_than_the_run_is_fine(tmp_path) -> None:
    """A buffer ten times the run's steps that fits in memory trains; its untouched rows are never saved."""
    run = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(buffer_size=100_000), steps=600, out=run, progress=False)
    assert _status(run)["status"] == "complete"
    groups, _ = td3.store.checkpoint.load(run / "checkpoints")
    assert groups["replay"]["action"].shape == (600, 1)


# -- two writers -----------------------------------------------------------------------------------------


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "td3.cli", *args]


def test_a_second_writer_is_refused_and_a_killed_one_does_not_block(tmp_path) -> None:
    run = tmp_path / "run"
    sets = ["hidden_sizes=32,32", "start_steps=300", "batch_size=64", "eval_every=300", "eval_episodes=2"]
    sets += ["checkpoint_every=600", "log_every=300"]
    args = ["train", "Pendulum-v1", "--steps", "100000", "--seed", "4", "--out", str(run), "--quiet"]
    proc = subprocess.Popen(_cli(*args, *[x for s in sets for x in ("--set", s)]), stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 240
        while not (run / "checkpoints" / "latest").exists() and time.time() < deadline:
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.05)
        holder = f"pid {proc.pid} on {os.uname().nodename}"
        with pytest.raises(RunDirError) as err:
            td3.resume(run, progress=False)
        assert str(err.value) == (
            f"{run} is being written by another td3 process ({holder}); wait for it to finish or stop it, "
            f"then continue with `td3 train --resume {run}`"
        )
        with pytest.raises(RunDirError, match=rf"being written by another td3 process \({holder}\)"):
            td3.train("Pendulum-v1", tiny(), steps=STEPS, seed=4, out=run, progress=False)
        assert td3.load(run).step >= 600  # readers are not locked out
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (run / ".lock").exists()  # left behind by the killed process, and no obstacle:
    step = td3.load(run).step
    td3.resume(run, steps=step + 300, progress=False)
    assert _status(run) == {**_status(run), "status": "complete", "step": step + 300}
    assert eval_rows(run)[-1][0] == str(step + 300)


def test_no_space_for_the_curve_after_training_keeps_the_final_checkpoint(tmp_path, monkeypatch) -> None:
    from matplotlib.figure import Figure
    from typer.testing import CliRunner

    from td3.cli import app

    def full(self, *_args, **_kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", full)
    run = tmp_path / "run"
    sets = ["hidden_sizes=16,16", "start_steps=100", "batch_size=32", "eval_every=200", "eval_episodes=1"]
    args = ["train", "Pendulum-v1", "--steps", "200", "--out", str(run), "--no-video", "--quiet"]
    result = CliRunner().invoke(app, [*args, *[x for s in sets for x in ("--set", s)]])
    assert result.exit_code == 1
    assert result.stderr.splitlines() == [
        f"td3: error: could not write {run}/curve.png: No space left on device; training finished and its "
        f"final checkpoint is intact; once fixed: td3 plot {run} --out {run}/curve.png"
    ]
    assert td3.load(run).step == 200 and _status(run)["status"] == "complete"
    assert not list(run.glob(".*tmp*"))
