"""td3 sweep's trainable, called in this process with Tune's two calls recorded instead of Ray's (no Ray
needed; the tests on real Ray are test_sweep.py): how a trial ends when the scheduler stops it, when its
disk fills up, and when its env cannot be made on its node."""

from __future__ import annotations

import errno
import json
import os
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tiny_pendulum import FIELDS, STEPS, actor, eval_rows

import td3
import td3.store.checkpoint
import td3.store.rundir
import td3.training.run
from td3.store.rundir import write_json_atomic
from td3.sweeps import trial as sweep  # the trial's module (td3.sweep is the function)
from td3.sweeps.driver import unfinished
from td3.sweeps.plan import INTERRUPTED_FILE, SPEC_FILE, SWEEP_FORMAT

SEED = 4


class FakeTune:
    """tune.report and tune.Checkpoint as the trainable uses them; ``stop_at`` is where the scheduler
    stops the trial: report raises SystemExit(0) there, as Ray's does."""

    def __init__(self, stop_at: int | None = None) -> None:
        self.stop_at, self.reports = stop_at, []
        self.Checkpoint = types.SimpleNamespace(from_directory=lambda path: path)

    def report(self, metrics: dict[str, Any], checkpoint: Any = None) -> None:
        self.reports.append(metrics)
        if metrics["step"] == self.stop_at:
            sys.exit(0)


@pytest.fixture
def trial(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, dict, list]:
    """A one-trial sweep folder, Tune faked, and every status.json the trial writes, in order."""
    monkeypatch.setattr(sweep, "_claim_cores", lambda n: [])  # leave this process's affinity alone
    written: list[tuple[str, int, str]] = []
    set_status = td3.store.rundir.set_status

    def recording(path: Path, status: str, step: int, message: str = "") -> None:
        written.append((status, step, message))
        set_status(path, status, step, message)

    monkeypatch.setattr(td3.store.rundir, "set_status", recording)
    overrides = {k: list(v) if isinstance(v, tuple) else v for k, v in FIELDS.items()}
    spec = {
        "env": "Pendulum-v1",
        "setting": "custom",
        "seed": SEED,
        "overrides": overrides,
        "dir": "P/custom/s4",
    }
    out = tmp_path / "sweep"
    out.mkdir()
    write_json_atomic(out / SPEC_FILE, {"format": SWEEP_FORMAT, "steps": STEPS, "trials": [spec]})
    trial = {**spec, "out": str(out), "preset": "fujimoto", "steps": STEPS, "cpus": 1, "scheduler": "asha"}
    config = {"trial": trial}
    return out / spec["dir"], config, written


def fake_tune(monkeypatch: pytest.MonkeyPatch, stop_at: int | None = None) -> FakeTune:
    tune = FakeTune(stop_at)
    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(tune=tune))
    return tune


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("straight") / "run"
    td3.train("Pendulum-v1", td3.TD3Config(**FIELDS), steps=STEPS, seed=SEED, out=out, progress=False)
    return out


def ends(written: list[tuple[str, int, str]]) -> list[tuple[str, int, str]]:
    return [w for w in written if w[0] != "running"]


def test_a_scheduler_stop_is_written_once_and_first(trial, monkeypatch: pytest.MonkeyPatch) -> None:
    # Tune ends the process right after its stop, so the one status written must be the stop itself
    # (before the fix the loop first wrote "failed: 0", and a trial killed then stayed failed).
    run, config, written = trial
    tune = fake_tune(monkeypatch, stop_at=900)
    with pytest.raises(SystemExit) as stop:
        sweep.trial_main(config)
    assert stop.value.code == 0  # Tune's graceful exit
    assert ends(written) == [("interrupted", 900, "stopped early by the sweep's scheduler at step 900")]
    assert [r["step"] for r in tune.reports] == [0, 300, 600, 900]
    assert [int(r[0]) for r in eval_rows(run)[1:]][-1] == 900
    assert unfinished(run.parents[2]) == []  # final: --resume leaves it alone


def test_an_error_while_tune_ends_a_stopped_trial_leaves_the_stop_written(
    trial, monkeypatch: pytest.MonkeyPatch
) -> None:
    # After its stop Tune ends the process under the trial's thread; what unwinds then can fail on
    # module globals already gone (seen once: "'NoneType' object has no attribute 'close'" after an
    # ASHA stop). That error must not turn the written stop into "to be retried".
    run, config, written = trial
    fake_tune(monkeypatch, stop_at=600)
    train = td3.training.run.train

    def dying(*args: Any, **kwargs: Any) -> Any:
        try:
            return train(*args, **kwargs)
        except BaseException:
            raise AttributeError("'NoneType' object has no attribute 'close'") from None

    monkeypatch.setattr(td3.training.run, "train", dying)
    with pytest.raises(AttributeError):
        sweep.trial_main(config)
    assert ends(written) == [("interrupted", 600, "stopped early by the sweep's scheduler at step 600")]
    assert json.loads((run / "status.json").read_text())["message"].startswith("stopped early")


@pytest.mark.parametrize("why", ["no scheduler", "driver interrupted"])
def test_a_stop_that_is_not_the_schedulers_leaves_the_trial_for_resume(
    why: str, trial, straight, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Tune stops trials in the same way when its scheduler decides to and when the driver gets Ctrl-C.
    # Seen once: a Ctrl-C'd sweep without a scheduler marked its running trial "stopped early", which
    # --resume then skipped for good. A stop is the scheduler's only in a sweep that has one and whose
    # driver has not written INTERRUPTED_FILE (it does so before Tune stops anything).
    run, config, written = trial
    if why == "no scheduler":
        config["trial"]["scheduler"] = None
    else:
        (run.parents[2] / INTERRUPTED_FILE).write_text("")
    fake_tune(monkeypatch, stop_at=900)
    with pytest.raises(SystemExit):
        sweep.trial_main(config)
    message = f"stopped with its sweep at step 900; `td3 sweep --resume {run.parents[2]}` continues it"
    assert ends(written) == [("interrupted", 900, message)]
    assert [t["dir"] for t in unfinished(run.parents[2])] == ["P/custom/s4"]
    (run.parents[2] / INTERRUPTED_FILE).unlink(missing_ok=True)  # the next driver removes it
    fake_tune(monkeypatch)
    sweep.trial_main(config)  # what --resume runs: from the checkpoint at 600, to the straight run's end
    assert ends(written)[-1] == ("complete", STEPS, "")
    np.testing.assert_array_equal(actor(run), actor(straight))
    assert eval_rows(run) == eval_rows(straight)


def test_a_stop_at_the_final_checkpoint_is_complete(trial, straight, monkeypatch: pytest.MonkeyPatch) -> None:
    run, config, written = trial
    fake_tune(monkeypatch, stop_at=STEPS)  # ASHA stops every trial that reaches max_t
    with pytest.raises(SystemExit):
        sweep.trial_main(config)
    assert ends(written) == [("complete", STEPS, "")]
    np.testing.assert_array_equal(actor(run), actor(straight))
    assert eval_rows(run) == eval_rows(straight)


def test_a_full_disk_leaves_the_trial_for_resume(trial, straight, monkeypatch: pytest.MonkeyPatch) -> None:
    # Not failed, which --resume would skip: unfinished, and the next run of it ends as the straight run.
    run, config, written = trial
    tune = fake_tune(monkeypatch)
    savez = np.savez

    def fills_up(file, **arrays):
        if Path(file.name).parent.name == f"tmp_{STEPS:09d}":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return savez(file, **arrays)

    monkeypatch.setattr(td3.store.checkpoint.np, "savez", fills_up)
    sweep.trial_main(config)  # ends the trial, no exception for Tune to retry on now
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "interrupted" and status["step"] == STEPS
    assert status["message"].startswith(f"WriteError: could not write {run}/checkpoints/tmp_{STEPS:09d}/")
    assert [t["dir"] for t in unfinished(run.parents[2])] == ["P/custom/s4"]
    monkeypatch.setattr(td3.store.checkpoint.np, "savez", savez)
    sweep.trial_main(config)  # what --resume runs: the trial from its checkpoint at 600
    assert ends(written)[-1] == ("complete", STEPS, "") and unfinished(run.parents[2]) == []
    assert td3.load(run).config == td3.load(straight).config
    np.testing.assert_array_equal(actor(run), actor(straight))
    assert eval_rows(run) == eval_rows(straight)
    assert tune.reports[-1]["step"] == STEPS and tune.reports[-1]["pid"] == os.getpid()


def test_a_trial_whose_env_cannot_be_made_on_its_node_fails_with_its_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The env id is checked on the driver, so a node without the env is the case left; make_env fails
    # before any report to Tune.
    fake_tune(monkeypatch)
    monkeypatch.setattr(sweep, "_claim_cores", lambda n: [])
    spec = {
        "env": "NoSuchEnv-v9",
        "setting": "fujimoto",
        "seed": 0,
        "overrides": {},
        "dir": "NoSuchEnv-v9/fujimoto/s0",
    }
    sweep.trial_main({"trial": {**spec, "out": str(tmp_path), "preset": "fujimoto", "steps": 100, "cpus": 1}})
    status = json.loads((tmp_path / spec["dir"] / "status.json").read_text())
    assert status["status"] == "failed" and status["message"].startswith(
        "EnvError: unknown env id 'NoSuchEnv-v9'"
    )
