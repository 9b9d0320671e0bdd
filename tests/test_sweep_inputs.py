"""td3 sweep's input checks: each bad input is one line, before anything runs or is made (no Ray needed)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from td3.cli import app
from td3.errors import ConfigError
from td3.store import rundir
from td3.sweeps.driver import unfinished
from td3.sweeps.plan import RAY_MISSING, SPEC_FILE, SWEEP_FORMAT, parse_grid, parse_samples, plan

runner = CliRunner()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "critc_lr=1e-3,3e-4"], "unknown config field 'critc_lr'; did you mean 'critic_lr'?"),
        (
            ["--grid", "critic_lr=3e-4,-1"],
            "setting fujimoto,critic_lr=-1.0 on Pendulum-v1: critic_lr must be > 0",
        ),
        (["--grid", "batch_size=64,lots"], "batch_size must be an integer, got 'lots'"),
        (["--grid", "critic_lr="], "--grid critic_lr= gives no values"),
        (["--grid", "critic_lr=1e-3,0.001"], "--grid critic_lr repeats a value"),
        (["--grid", "tau"], "--grid expects field=value1,value2"),
        (["--set", "critic_lr=1e-3", "--grid", "critic_lr=1e-3,3e-4"], "critic_lr is set more than once"),
        (
            ["--set", "batch_size=1000", "--set", "buffer_size=10"],
            "batch_size (1000) must be <= buffer_size (10)",
        ),
        (
            ["--sample", "actor_lr=loguniform:1e-4"],
            "--sample actor_lr=loguniform:1e-4: loguniform takes LOW:HIGH",
        ),
        (["--sample", "actor_lr=normal:0:1"], "--sample expects field=loguniform:LOW:HIGH"),
        (["--sample", "actor_lr=loguniform:0:1"], "loguniform needs LOW > 0"),
        (["--sample", "actor_lr=uniform:1:0.5"], "need finite LOW < HIGH"),
        (["--sample", "tau=uniform:0.5:2", "--samples", "20"], "tau must be in (0, 1]"),
        (["--samples", "3"], "--samples draws from --sample specs"),
        (["--seeds", "0-x"], "--seeds expects a range like 0-3"),
        (["--preset", "nope"], "unknown preset 'nope'"),
        (["--scheduler", "pbt"], "unknown scheduler 'pbt'; choose asha"),
    ],
)
def test_bad_input_is_one_line_and_creates_nothing(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "sweep"
    result = runner.invoke(app, ["sweep", "Pendulum-v1", "--steps", "1000", "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("td3: error: ") and message in lines[0], result.output
    assert not out.exists()


def test_missing_ray_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError, as without the extra
    out = tmp_path / "sweep"
    result = runner.invoke(app, ["sweep", "Pendulum-v1", "--steps", "1000", "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip() == f"td3: error: {RAY_MISSING}" and '".[sweep]"' in RAY_MISSING
    assert not out.exists()


def test_an_existing_sweep_is_not_overwritten(tmp_path: Path) -> None:
    (tmp_path / "sweep").mkdir()
    (tmp_path / "sweep" / "sweep.json").write_text("{}")
    result = runner.invoke(app, ["sweep", "Pendulum-v1", "--out", str(tmp_path / "sweep")])
    assert result.exit_code == 2 and "td3 sweep --resume" in result.output


def _spec(out: Path, n: int, steps: int = 1000) -> list[str]:
    dirs = [f"Pendulum-v1/fujimoto/s{s}" for s in range(n)]
    trials = [
        {"env": "Pendulum-v1", "setting": "fujimoto", "seed": s, "overrides": {}, "dir": d}
        for s, d in enumerate(dirs)
    ]
    out.mkdir(parents=True)
    rundir.write_json_atomic(out / SPEC_FILE, {"format": SWEEP_FORMAT, "steps": steps, "trials": trials})
    return dirs


def test_resume_takes_the_unfinished_trials_from_their_own_files(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    dirs = _spec(out, 7)
    statuses = [
        ("complete", 1000, ""),  # done
        ("failed", 300, "NonFiniteError: NaN in the observation at step 300"),  # done, not retried
        ("interrupted", 333, "stopped early by the sweep's scheduler at step 333"),  # done (ASHA)
        ("complete", 500, ""),  # a shorter run's end, not this sweep's: continue to 1000
        ("running", 600, ""),  # its driver was killed
        ("interrupted", 400, "to be retried after OSError: gone"),
    ]  # and the 7th never started
    for d, (state, step, message) in zip(dirs, statuses, strict=False):
        (out / d).mkdir(parents=True)
        rundir.set_status(out / d, state, step, message)
    assert [t["dir"] for t in unfinished(out)] == dirs[3:]


def test_resume_runs_the_furthest_checkpoint_first(tmp_path: Path) -> None:
    # On fewer cores than trials, a half-done run ends before new ones start; ties keep the sweep's order.
    out = tmp_path / "sweep"
    dirs = _spec(out, 5)
    for d, step in zip(dirs, [None, 200, 700, None, 200], strict=True):
        if step is not None:
            root = out / d / "checkpoints"
            (root / f"step_{step:09d}").mkdir(parents=True)
            rundir.write_json_atomic(root / "latest", {"dir": f"step_{step:09d}"})
    (out / dirs[3] / "checkpoints").mkdir(parents=True)
    (out / dirs[3] / "checkpoints" / "latest").write_text("{torn")  # the trial itself reports this
    assert [t["dir"] for t in unfinished(out)] == [dirs[2], dirs[1], dirs[4], dirs[0], dirs[3]]


def test_a_second_driver_on_a_sweep_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    _spec(out, 1)
    with rundir.lock(out):  # as a running driver holds it
        result = runner.invoke(app, ["sweep", "--resume", str(out)])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and f"being written by another td3 process (pid {os.getpid()}" in lines[0]
    assert lines[0].endswith(f"continue with `td3 sweep --resume {out}`")
    assert not (out / "tune").exists()


def test_grid_and_samples_plan() -> None:
    grid = parse_grid(["critic_lr=3e-4,1e-3", "hidden_sizes=64x64,32x32x32"])
    assert grid == {"critic_lr": [3e-4, 1e-3], "hidden_sizes": [(64, 64), (32, 32, 32)]}
    trials = plan(["Pendulum-v1", "Hopper-v5"], [0, 1, 2], "paper", {"tau": 0.01}, grid)
    assert len(trials) == 2 * 4 * 3
    first = trials[0]
    assert first.setting == "paper,critic_lr=0.0003,hidden_sizes=64x64" and first.seed == 0
    assert first.dir == "Pendulum-v1/paper,critic_lr=0.0003,hidden_sizes=64x64/s0"
    assert first.overrides == {"tau": 0.01, "critic_lr": 3e-4, "hidden_sizes": (64, 64)}

    spec = parse_samples(
        ["actor_lr=loguniform:1e-4:1e-3", "batch_size=choice:64,256", "tau=uniform:0.001:0.01"]
    )
    drawn = plan(["Pendulum-v1"], [0, 1], sample=spec, samples=5, sample_seed=7)
    again = plan(["Pendulum-v1"], [0, 1], sample=spec, samples=5, sample_seed=7)
    assert drawn == again and len(drawn) == 10  # seeded: the same settings every time
    settings = [t.overrides for t in drawn[::2]]
    assert [t.overrides for t in drawn[1::2]] == settings  # both seeds of a setting share its values
    for o in settings:
        assert 1e-4 <= o["actor_lr"] <= 1e-3 and o["batch_size"] in (64, 256) and 0.001 <= o["tau"] <= 0.01
        assert o["actor_lr"] == float(f"{o['actor_lr']:.3g}")  # the name shows the value exactly
    assert drawn[0].setting.startswith("fujimoto,n0,actor_lr=") and drawn[2].setting.startswith(
        "fujimoto,n1,"
    )


def test_plan_refuses_an_empty_grid() -> None:
    with pytest.raises(ConfigError, match="gives critic_lr no values"):
        plan(["Pendulum-v1"], [0], grid={"critic_lr": []})


def test_import_td3_does_not_import_ray() -> None:
    import subprocess

    code = "import sys, td3; assert callable(td3.sweep); print('ray' in sys.modules)"
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        == "False\n"
    )


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="core pinning is Linux-only")
def test_trials_take_free_cores_wait_for_one_and_never_go_unpinned(tmp_path: Path) -> None:
    import subprocess

    code = (
        "import os, sys, time; from td3.sweeps.trial import _claim_cores; "
        "got = _claim_cores(1, wait_s=float(sys.argv[1])); "
        "print(','.join(map(str, got)), sorted(os.sched_getaffinity(0)) == got, flush=True); "
        "time.sleep(float(sys.argv[2]))"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # a private lock folder

    def start(wait: float, hold: float) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-c", code, str(wait), str(hold)], env=env, stdout=subprocess.PIPE, text=True
        )

    cores = sorted(os.sched_getaffinity(0))
    holders = [start(0, 6) for _ in cores]  # one trial per core
    held = sorted(int(p.stdout.readline().split()[0]) for p in holders)
    assert held == cores
    late = start(0.5, 0).communicate(timeout=60)[0].split()  # no core frees up: shares one, still pinned
    assert int(late[0]) in cores and late[1] == "True"
    waiting = start(30, 0)  # a slot frees up when a holder exits: the waiting trial takes it
    for p in holders:
        p.wait(timeout=60)
    assert waiting.communicate(timeout=60)[0].split()[1] == "True"


def test_a_local_sweep_keeps_ray_on_loopback_and_a_later_cluster_sweep_in_its_process_is_refused(
    monkeypatch,
) -> None:
    """A local sweep sets RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before Ray's import (Ray then binds every
    server to 127.0.0.1); a value from the environment is left as it is; an --address sweep in a process
    whose Ray was imported that way is refused in one line, and one before that import is not."""
    import types

    from td3.sweeps import driver

    monkeypatch.setenv(driver._LOCAL_ONLY, "x")
    monkeypatch.delenv(driver._LOCAL_ONLY)
    monkeypatch.setattr(driver, "_set_here", [])
    monkeypatch.delitem(sys.modules, "ray", raising=False)
    driver._local_only("10.0.0.1:6379")  # a cluster sweep first: nothing set, nothing refused
    assert driver._LOCAL_ONLY not in os.environ
    driver._local_only(None)
    assert os.environ[driver._LOCAL_ONLY] == "0"
    driver._local_only("10.0.0.1:6379")  # Ray not imported yet: it will make ordinary nodes
    monkeypatch.setitem(sys.modules, "ray", types.ModuleType("ray"))
    with pytest.raises(ConfigError, match="run the --address sweep in a new process"):
        driver._local_only("10.0.0.1:6379")
    # The user's own setting is theirs: td3 neither overrides it nor refuses a cluster sweep for it.
    monkeypatch.setattr(driver, "_set_here", [])
    monkeypatch.delitem(sys.modules, "ray")
    monkeypatch.setenv(driver._LOCAL_ONLY, "1")
    driver._local_only(None)
    assert os.environ[driver._LOCAL_ONLY] == "1"
    monkeypatch.setitem(sys.modules, "ray", types.ModuleType("ray"))
    driver._local_only("10.0.0.1:6379")


def test_the_summary_says_where_each_unfinished_trial_stands(tmp_path: Path) -> None:
    import json
    import platform
    import subprocess

    out = tmp_path / "sweep"
    dirs = _spec(out, 5)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    here = platform.node()
    writers = [int(gone.stdout), os.getpid(), None, None, os.getpid()]
    hosts = [here, here, here, here, "elsewhere"]
    states = [("running", 600, ""), ("running", 700, ""), ("interrupted", 400, "to be retried after X")]
    states += [None, ("running", 800, "")]
    for d, writer, host, state, ckpt in zip(
        dirs, writers, hosts, states, [500, None, 300, None, 750], strict=True
    ):
        if state is None:
            continue  # never started: no run directory
        (out / d).mkdir(parents=True)
        rundir.set_status(out / d, *state)
        if writer is not None:
            (out / d / rundir.LOCK_FILE).write_text(json.dumps({"pid": writer, "host": host}))
        if ckpt is not None:
            root = out / d / "checkpoints"
            (root / f"step_{ckpt:09d}").mkdir(parents=True)
            rundir.write_json_atomic(root / "latest", {"dir": f"step_{ckpt:09d}"})
    result = runner.invoke(app, ["sweep", "--summary", str(out)])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[-6:] == [
        "5 trial(s) not finished: td3 sweep --resume DIR continues them",
        "  Pendulum-v1 fujimoto s0: stopped at step 600 (its process is gone); resumes from step 500",
        "  Pendulum-v1 fujimoto s1: running at step 700; no checkpoint: starts over",  # writer: this process
        "  Pendulum-v1 fujimoto s2: interrupted at step 400; resumes from step 300",
        "  Pendulum-v1 fujimoto s3: not started",
        "  Pendulum-v1 fujimoto s4: running at step 800; resumes from step 750",  # written on another host
    ]
