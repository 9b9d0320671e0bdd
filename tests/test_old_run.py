"""A run directory written before the package moved into subpackages (tests/fixtures/old_run, made by
make_old_run.py on that code): today's code loads it, evaluates it and resumes it exactly.

"Exactly" is per kind of CPU: XLA compiles for the host's vector instructions, and a float32 sum taken in
another order rounds differently. The fixture was made on a CPU with AVX-512, where the old code's
uninterrupted run is the reference (its resume was exact). On a CPU with AVX2 and no AVX-512 the same
checkpoint resumed by the old code (commit 69369f6) gives one evaluation's std a different last digit
(71.6825 against 71.6824), so there the reference is that resume, made on such a CPU
(``avx2/resumed_*.csv``). On any other CPU the rows are compared to 1e-4."""

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

import td3
from td3.store.rundir import cpu_features
from td3.use.evaluate import evaluate_run

FIXTURE = Path(__file__).parent / "fixtures" / "old_run"


def _reference() -> tuple[Path, Path, bool]:
    """eval.csv and episodes.csv that the resumed run must give on this CPU, and whether bit for bit."""
    flags = set(cpu_features())
    if "avx512f" in flags:
        return FIXTURE / "uninterrupted_eval.csv", FIXTURE / "uninterrupted_episodes.csv", True
    if "avx2" in flags:
        return FIXTURE / "avx2" / "resumed_eval.csv", FIXTURE / "avx2" / "resumed_episodes.csv", True
    return FIXTURE / "uninterrupted_eval.csv", FIXTURE / "uninterrupted_episodes.csv", False


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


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
    eval_ref, episodes_ref, exact = _reference()
    if exact:
        assert _without_wall(run / "eval.csv") == _without_wall(eval_ref)
        assert (run / "episodes.csv").read_text() == episodes_ref.read_text()
        return
    for got, want in (
        (_without_wall(run / "eval.csv"), _without_wall(eval_ref)),
        (_rows(run / "episodes.csv"), _rows(episodes_ref)),
    ):
        assert got[0] == want[0] and len(got) == len(want)
        assert np.asarray(got[1:], float) == pytest.approx(np.asarray(want[1:], float), rel=1e-4)


def test_the_old_run_loads_and_evaluates_without_being_changed(tmp_path) -> None:
    run = tmp_path / "run"
    shutil.copytree(FIXTURE / "run", run)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    loaded = td3.load(run)
    action = loaded.policy(np.zeros(3, np.float32))
    assert action.shape == (1,) and -2.0 <= float(action[0]) <= 2.0  # Pendulum's torque bounds
    (returns, lengths, _), step = evaluate_run(run, episodes=2)
    assert step == 500 and returns.shape == (2,) and list(lengths) == [200, 200]
    assert np.all(returns < 0)  # Pendulum's rewards are never positive
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
