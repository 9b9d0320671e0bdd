"""A run directory written before the package moved into subpackages (tests/fixtures/old_run, made by
make_old_run.py on that code): today's code loads it, evaluates it and resumes it exactly."""

import csv
import shutil
from pathlib import Path

import numpy as np

import td3
from td3.use.evaluate import evaluate_run

FIXTURE = Path(__file__).parent / "fixtures" / "old_run"


def _without_wall(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    wall = rows[0].index("wall_s")
    return [[v for i, v in enumerate(row) if i != wall] for row in rows]


def test_the_old_run_resumed_to_2n_gives_the_old_codes_uninterrupted_files(tmp_path) -> None:
    run = tmp_path / "run"
    shutil.copytree(FIXTURE / "run", run)
    result = td3.resume(run, progress=False)
    assert result.steps == 1000 and not result.interrupted
    assert _without_wall(run / "eval.csv") == _without_wall(FIXTURE / "uninterrupted_eval.csv")
    assert (run / "episodes.csv").read_text() == (FIXTURE / "uninterrupted_episodes.csv").read_text()


def test_the_old_run_loads_and_evaluates_without_being_changed(tmp_path) -> None:
    run = tmp_path / "run"
    shutil.copytree(FIXTURE / "run", run)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    loaded = td3.load(run)
    action = loaded.policy(np.zeros(3, np.float32))
    assert action.shape == (1,) and -2.0 <= float(action[0]) <= 2.0  # Pendulum's torque bounds
    returns, lengths, step = evaluate_run(run, episodes=2)
    assert step == 500 and returns.shape == (2,) and list(lengths) == [200, 200]
    assert np.all(returns < 0)  # Pendulum's rewards are never positive
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
