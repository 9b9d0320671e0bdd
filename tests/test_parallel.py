"""Several seeds at once: seed parsing, and `td3 train --seeds` writing one complete run per seed."""

import json

import pytest
from typer.testing import CliRunner

from td3.cli import app
from td3.errors import ConfigError
from td3.training import parallel
from td3.training.parallel import parse_seeds


def test_parse_seeds() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,2,5") == [0, 2, 5]
    assert parse_seeds("0-1,7") == [0, 1, 7]
    for bad in ("a-b", "1,1", "", "-2"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)


def test_train_seeds_in_parallel(tmp_path) -> None:
    sets = ["hidden_sizes=16,16", "start_steps=100", "batch_size=32", "eval_every=200", "eval_episodes=1"]
    args = ["train", "Pendulum-v1", "--seeds", "3-4", "--steps", "300", "--out", str(tmp_path), "--no-video"]
    result = CliRunner().invoke(app, args + [x for s in sets for x in ("--set", s)])
    assert result.exit_code == 0, result.output
    for seed in (3, 4):
        run = tmp_path / f"s{seed}"
        assert json.loads((run / "status.json").read_text())["status"] == "complete"
        assert json.loads((run / "config.json").read_text())["seed"] == seed
        assert (run / "eval.csv").read_text().count("\n") == 4  # header + steps 0, 200, 300
        assert (run / "curve.png").exists() and not (run / "video.mp4").exists()  # --no-video reached it
    returns = [
        [line.split(",")[1] for line in (tmp_path / f"s{seed}" / "eval.csv").read_text().splitlines()[1:]]
        for seed in (3, 4)
    ]
    assert returns[0] != returns[1]  # each process really ran its own seed
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "already holds files" in again.output


class _FakeProc:
    """A child that exits on its second poll."""

    started: list["_FakeProc"] = []

    def __init__(self, cmd: list[str], env: dict[str, str]) -> None:
        self.pid, self.polls, self.returncode = 1000 + len(self.started), 0, None
        self.started.append(self)

    def poll(self) -> int | None:
        self.polls += 1
        self.returncode = 0 if self.polls >= 2 else None
        return self.returncode


def test_each_parallel_seed_gets_a_core_of_its_own(tmp_path, monkeypatch) -> None:
    pinned: dict[int, set[int]] = {}
    monkeypatch.setattr(parallel.os, "sched_getaffinity", lambda pid: {4, 7}, raising=False)
    monkeypatch.setattr(
        parallel.os, "sched_setaffinity", lambda pid, cpus: pinned.update({pid: cpus}), raising=False
    )
    monkeypatch.setattr(parallel.subprocess, "Popen", _FakeProc)
    monkeypatch.setattr(parallel.time, "sleep", lambda s: None)
    _FakeProc.started = []
    jobs = [(f"s{i}", tmp_path / f"s{i}", []) for i in range(3)]
    parallel.run_parallel(jobs, max_procs=2, show=False)
    # Two at once on the two cores; the third takes the core the first one freed.
    assert pinned == {1000: {4}, 1001: {7}, 1002: {4}}
    pinned.clear()
    _FakeProc.started = []
    parallel.run_parallel(jobs, max_procs=3, show=False)  # more processes than cores: left to the OS
    assert pinned == {}
