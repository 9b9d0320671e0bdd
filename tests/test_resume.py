"""Checkpoints: exact resume, kill -9 robustness, and refusal of bad files without touching them."""

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np
import pytest
import tiny_pendulum
from tiny_pendulum import InterruptAt

import td3
from td3.errors import CheckpointError, RunDirError
from td3.store import checkpoint


def tiny(**changes) -> td3.TD3Config:
    # tiny_pendulum's run, evaluated every 400 and checkpointed every 500 steps: the resume points
    # below (a checkpoint at 500 that is not an evaluation step) are built on these two values.
    return tiny_pendulum.tiny(**{"eval_every": 400, "checkpoint_every": 500, "log_every": 1000, **changes})


def _interrupting_factory(env_id: str, at: int):
    """The first env made (the training env) is interrupted; evaluation envs are plain."""
    made = []

    def factory() -> gym.Env:
        made.append(1)
        env = gym.make(env_id)
        return InterruptAt(env, at) if len(made) == 1 else env

    return factory


def _eval_rows(run: Path) -> list[list[str]]:
    with open(run / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [[r[k] for k in r if k != "wall_s"] for r in rows]


def _same_bits(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@pytest.mark.parametrize(
    ("env_id", "stop_at", "total"), [("Pendulum-v1", 700, 1300), ("Hopper-v5", 650, 1200)]
)
def test_interrupted_and_resumed_equals_uninterrupted(
    tmp_path, env_id: str, stop_at: int, total: int
) -> None:
    """Stop mid-episode (Ctrl-C), resume, and get the same bits and eval.csv as one straight run."""
    config = tiny()
    straight = td3.train(
        lambda: gym.make(env_id), config, steps=total, seed=5, out=tmp_path / "straight", progress=False
    )
    first = td3.train(
        _interrupting_factory(env_id, stop_at),
        config,
        steps=total,
        seed=5,
        out=tmp_path / "cut",
        progress=False,
    )
    assert first.interrupted and first.steps == stop_at
    assert json.loads((tmp_path / "cut" / "status.json").read_text())["status"] == "interrupted"
    resumed = td3.resume(tmp_path / "cut", env=lambda: gym.make(env_id), progress=False)
    assert resumed.steps == total and not resumed.interrupted
    assert _same_bits(straight.state, resumed.state)
    assert _eval_rows(tmp_path / "straight") == _eval_rows(tmp_path / "cut")
    for name in ("episodes.csv",):
        assert (tmp_path / "straight" / name).read_text() == (tmp_path / "cut" / name).read_text()


def _snapshot(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("done") / "run"
    td3.train("Pendulum-v1", tiny(), steps=600, seed=0, out=out, progress=False)
    return out


def _copy(run: Path, dest: Path) -> Path:
    import shutil

    shutil.copytree(run, dest)
    return dest


def _ckpt(run: Path) -> Path:
    return run / "checkpoints" / json.loads((run / "checkpoints" / "latest").read_text())["dir"]


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garbage(path: Path) -> None:
    path.write_bytes(b"not a checkpoint")


def _drop_state_group(run: Path) -> None:
    meta_path = _ckpt(run) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["groups"] = [g for g in meta["groups"] if g != "state"]
    meta_path.write_text(json.dumps(meta))


def _pickled_object(path: Path) -> None:
    arrays = dict(np.load(path))
    arrays[next(iter(arrays))] = np.array([{"evil": 1}], dtype=object)
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda run: _truncate(_ckpt(run) / "state.npz"), r"state.npz is corrupt or truncated"),
        (lambda run: _truncate(_ckpt(run) / "replay.npz"), r"replay.npz is corrupt or truncated"),
        (lambda run: _pickled_object(_ckpt(run) / "state.npz"), r"state.npz is corrupt or truncated"),
        (lambda run: _garbage(_ckpt(run) / "meta.json"), r"meta.json is missing or corrupt"),
        (lambda run: _garbage(run / "checkpoints" / "latest"), r"latest is corrupt"),
        (lambda run: _garbage(run / "config.json"), r"config.json is corrupt"),
        (lambda run: (run / "checkpoints" / "latest").unlink(), r"no checkpoint in"),
        (_drop_state_group, r"holds no network state"),
    ],
    ids=[
        "truncated-state",
        "truncated-replay",
        "object-array",
        "meta",
        "pointer",
        "config",
        "no-checkpoint",
        "no-state",
    ],
)
def test_bad_files_raise_one_line_and_change_nothing(finished_run, tmp_path, damage, message) -> None:
    run = _copy(finished_run, tmp_path / "run")
    damage(run)
    before = _snapshot(run)
    with pytest.raises((CheckpointError, RunDirError), match=message) as err:
        td3.resume(run, steps=900, progress=False)
    assert "\n" not in str(err.value)
    assert _snapshot(run) == before


def test_checkpoint_of_other_networks_or_spaces_is_refused(finished_run, tmp_path) -> None:
    run = _copy(finished_run, tmp_path / "run")
    record = json.loads((run / "config.json").read_text())
    record["config"]["hidden_sizes"] = [16, 16]
    (run / "config.json").write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="does not match this run's networks"):
        td3.resume(run, steps=900, progress=False)
    with pytest.raises(CheckpointError, match="spaces .* do not match the run's"):
        td3.resume(_copy(finished_run, tmp_path / "run2"), steps=900, env="MountainCarContinuous-v0")
    with pytest.raises(RunDirError, match="does not exist"):
        td3.resume(tmp_path / "missing")


def test_load_gives_a_policy_in_env_units(finished_run) -> None:
    loaded = td3.load(finished_run)
    assert loaded.step == 600 and loaded.config == tiny()
    action = loaded.policy(np.zeros(3, np.float32))
    assert action.shape == (1,) and -2.0 <= action[0] <= 2.0
    assert loaded.policy(np.zeros((5, 3), np.float32)).shape == (5, 1)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from td3.cli import main; main()", *args]


def test_kill_9_loses_at_most_the_steps_since_the_last_checkpoint(tmp_path) -> None:
    out = tmp_path / "run"
    args = ["train", "Pendulum-v1", "--steps", "2400", "--seed", "2", "--out", str(out), "--quiet"]
    sets = ["hidden_sizes=32,32", "start_steps=300", "batch_size=64", "eval_every=400", "eval_episodes=2"]
    args += [x for s in [*sets, "checkpoint_every=500"] for x in ("--set", s)]
    env = dict(os.environ)
    proc = subprocess.Popen(_cli(*args), env=env)
    pointer = out / "checkpoints" / "latest"
    deadline = time.time() + 240
    while not pointer.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(np.random.default_rng().uniform(0.0, 1.5))  # a random moment after the first checkpoint
    proc.kill()
    proc.wait()
    saved = json.loads(pointer.read_text())["dir"]
    resumed = subprocess.run(
        _cli("train", "--resume", str(out), "--quiet"), env=env, capture_output=True, text=True
    )
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "status.json").read_text())["status"] == "complete"
    steps = [row[0] for row in _eval_rows(out)]
    assert steps == ["0", "400", "800", "1200", "1600", "2000", "2400"], (saved, steps)
    # The resumed run equals one that was never killed.
    straight = td3.train("Pendulum-v1", tiny(), steps=2400, seed=2, out=tmp_path / "straight", progress=False)
    np.testing.assert_array_equal(
        np.concatenate([np.ravel(x) for x in jax.tree.leaves(straight.state.actor)]),
        np.concatenate([np.ravel(x) for x in jax.tree.leaves(td3.load(out).policy.actor)]),
    )
    assert _eval_rows(out) == _eval_rows(tmp_path / "straight")


def test_load_reads_only_the_networks(finished_run) -> None:
    groups, meta = checkpoint.load(finished_run / "checkpoints", only=("state",))
    assert sorted(groups) == ["state"] and meta["step"] == 600
    full, _ = checkpoint.load(finished_run / "checkpoints")
    assert {"state", "replay"} <= set(full)


def test_an_episode_return_does_not_depend_on_how_many_are_asked(finished_run) -> None:
    """Every policy call has the same batch shape, so episode i is the same in td3 eval --episodes 1 and 3."""
    from td3.use.evaluate import evaluate_run

    (one, _, _), _ = evaluate_run(finished_run, episodes=1, seed=50)
    (three, _, _), _ = evaluate_run(finished_run, episodes=3, seed=50)
    assert one[0] == three[0]


# -- where each part of a run ran: sessions.jsonl and the setup in each checkpoint -----------------------


def _sessions(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "sessions.jsonl").read_text().splitlines()]


def test_each_start_and_resume_is_a_session_line_and_each_checkpoint_names_its_setup(
    tmp_path, capsys
) -> None:
    from td3.store import rundir

    run = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(), steps=500, seed=2, out=run, progress=False)
    td3.resume(run, steps=1000, progress=True)
    assert "another setup" not in capsys.readouterr().out  # the same process, the same setup
    here = rundir.setup()
    lines = _sessions(run)
    assert [(s["event"], s["step"]) for s in lines] == [("start", 0), ("resume", 500)]
    assert all({k: s[k] for k in ("versions", "cpu", "cores")} == here for s in lines)
    assert all("changes" not in s for s in lines)
    assert json.loads((run / "checkpoints" / "step_000001000" / "meta.json").read_text())["setup"] == here


def test_a_resume_on_another_setup_says_what_changed(tmp_path, capsys) -> None:
    """A checkpoint computed with other CPU features, another jaxlib and other cores: the resume goes on
    (exactly as this setup computes) and says so in one note and in its session line."""
    from td3.store import rundir

    run = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(), steps=500, seed=2, out=run, progress=False)
    meta_file = run / "checkpoints" / "step_000000500" / "meta.json"
    meta = json.loads(meta_file.read_text())
    here = meta["setup"]
    features = sorted({*here["cpu"]["features"], "amx_tile"} - {"avx2"})
    meta["setup"] = {
        "versions": {**here["versions"], "jaxlib": "0.0.1"},
        "cpu": {"machine": here["cpu"]["machine"], "features": features},
        "cores": here["cores"] + 3,
    }
    meta_file.write_text(json.dumps(meta))
    td3.resume(run, steps=700, progress=True)
    out = capsys.readouterr().out
    jaxlib = rundir.versions()["jaxlib"]
    gone = ["-amx_tile"] if "amx_tile" not in here["cpu"]["features"] else []
    came = ["+avx2"] if "avx2" in here["cpu"]["features"] else []
    want = [
        f"jaxlib 0.0.1 -> {jaxlib}",
        f"CPU features {', '.join(gone + came)}",
        f"cores {here['cores'] + 3} -> {here['cores']}",
    ]
    assert _sessions(run)[-1]["changes"] == want
    assert f"note: this run's checkpoint was computed on another setup ({'; '.join(want)})" in " ".join(
        out.split()
    )
    assert json.loads((run / "status.json").read_text())["status"] == "complete"


def test_a_torn_session_line_is_passed_over_and_ended(tmp_path) -> None:
    """A kill mid-append leaves half a line: the next resume compares with the last whole line (here: an
    old checkpoint without a setup) and starts its own line on a line of its own."""
    run = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(), steps=500, seed=2, out=run, progress=False)
    meta_file = run / "checkpoints" / "step_000000500" / "meta.json"
    meta = json.loads(meta_file.read_text())
    del meta["setup"]  # as the checkpoints written before sessions.jsonl existed
    meta_file.write_text(json.dumps(meta))
    with open(run / "sessions.jsonl", "a") as f:
        f.write('{"event": "resume", "step": 500, "cores": 99')  # torn
    td3.resume(run, steps=700, progress=False)
    text = (run / "sessions.jsonl").read_text()
    assert text.count("\n") == 3 and text.endswith("\n")
    lines = text.splitlines()
    assert json.loads(lines[-1])["event"] == "resume" and "changes" not in json.loads(lines[-1])
    with pytest.raises(ValueError):
        json.loads(lines[1])  # the torn line stays as it was, on its own


def test_cpu_features_are_read_from_the_flags_or_features_line() -> None:
    from td3.store.rundir import cpu_features

    x86 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma avx512f avx512_bf16 amx_tile ht\n"
    assert cpu_features(x86) == ["amx_tile", "avx", "avx2", "avx512_bf16", "avx512f", "fma"]
    assert cpu_features("processor\t: 0\nFeatures\t: fp asimd sve bf16 crc32\n") == ["asimd", "bf16", "sve"]
    assert cpu_features("no such line") == []
