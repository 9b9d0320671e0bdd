"""The training loop through the Python API: learning, reproducibility, bounds, bad input."""

import csv
import json

import gymnasium as gym
import jax
import numpy as np
import pytest
from toy_envs import RecordingEnv

import td3
from td3.errors import ConfigError, NonFiniteError, RunDirError


def tiny(**changes) -> td3.TD3Config:
    base = dict(hidden_sizes=(32, 32), start_steps=300, batch_size=64, eval_every=500, eval_episodes=3)
    return td3.TD3Config(**{**base, **changes})


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("matmul_dtype", ["float32", "bfloat16"])
def test_pendulum_learns(tmp_path, matmul_dtype: str) -> None:
    """TD3 reaches a deterministic eval return >= -400 on Pendulum-v1 within 20k steps (issue 2).

    Small networks and Pendulum's usual lr 1e-3 / gamma 0.98 keep it fast; seeds 0-2 all pass -200 by
    10k steps on the development machine, so -400 leaves room for other CPUs' rounding. The same holds
    with bfloat16 matmuls (the speed switch of issue 4).
    """
    config = td3.TD3Config(
        hidden_sizes=(64, 64),
        actor_lr=1e-3,
        critic_lr=1e-3,
        gamma=0.98,
        start_steps=1000,
        batch_size=128,
        eval_every=2500,
        matmul_dtype=matmul_dtype,
    )
    result = td3.train("Pendulum-v1", config, steps=10_000, seed=0, out=tmp_path / "run", progress=False)
    returns = [float(r["return_mean"]) for r in _rows(tmp_path / "run" / "eval.csv")]
    assert returns[0] < -900  # the untrained policy is bad ...
    assert result.eval_returns.mean() >= -400, returns  # ... and the trained one swings up


def _params(result) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(result.state)]


def test_same_seed_same_bits_other_seed_differs(tmp_path) -> None:
    runs = [
        td3.train("Pendulum-v1", tiny(), steps=800, seed=s, out=tmp_path / f"r{i}", progress=False)
        for i, s in enumerate((3, 3, 4))
    ]
    a, b, c = (_params(r) for r in runs)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    evals = [[r["return_mean"] for r in _rows(tmp_path / f"r{i}" / "eval.csv")] for i in range(3)]
    assert evals[0] == evals[1] and evals[0] != evals[2]


def test_exploration_actions_stay_within_asymmetric_bounds(tmp_path) -> None:
    envs: list[RecordingEnv] = []

    def factory() -> gym.Env:
        envs.append(RecordingEnv(low=(-1.0, 0.0), high=(3.0, 0.5)))
        return envs[-1]

    config = tiny(start_steps=100, batch_size=32, expl_noise=2.0, eval_every=10_000)
    result = td3.train(factory, config, steps=400, seed=0, out=tmp_path / "run", progress=False)
    actions = np.asarray(envs[0].received)  # the first env made is the training env
    assert actions.shape == (400, 2)
    assert np.all(actions >= [-1.0, 0.0]) and np.all(actions <= [3.0, 0.5])
    # Large noise after the random phase hits the bounds, so clipping really happened.
    assert np.isclose(actions[100:, 0], 3.0).any() or np.isclose(actions[100:, 0], -1.0).any()
    policy = result.policy()
    a = policy(np.zeros(2, np.float32))
    assert a.shape == (2,) and np.all(a >= [-1.0, 0.0]) and np.all(a <= [3.0, 0.5])


def test_run_directory_files(tmp_path) -> None:
    out = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(), steps=1200, seed=1, out=out, progress=False)
    record = json.loads((out / "config.json").read_text())
    assert record["env_id"] == "Pendulum-v1" and record["seed"] == 1 and record["steps"] == 1200
    assert record["config"]["hidden_sizes"] == [32, 32] and record["spaces"]["act_dim"] == 1
    assert {"td3", "jax", "gymnasium", "mujoco"} <= set(record["versions"])
    evals = _rows(out / "eval.csv")
    assert [int(r["step"]) for r in evals] == [0, 500, 1000, 1200]  # before, every eval_every, at the end
    assert {"step", "return_mean", "return_std", "episodes", "wall_s"} <= set(evals[0])
    episodes = _rows(out / "episodes.csv")
    assert [int(r["step"]) for r in episodes] == [200, 400, 600, 800, 1000, 1200]  # 200-step episodes
    assert all(int(r["length"]) == 200 for r in episodes)
    assert json.loads((out / "status.json").read_text())["status"] == "complete"
    assert list((out / "tb").glob("events.out.tfevents.*"))


def test_out_directory_holding_a_run_is_refused(tmp_path) -> None:
    out = tmp_path / "run"
    td3.train("Pendulum-v1", tiny(), steps=300, seed=0, out=out, progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(RunDirError, match="already holds files; continue that run with `td3 train --resume"):
        td3.train("Pendulum-v1", tiny(), steps=300, seed=1, out=out, progress=False)
    assert before == {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def test_nan_observation_stops_with_the_step(tmp_path) -> None:
    out = tmp_path / "run"
    with pytest.raises(NonFiniteError, match="NaN or inf observation at step 250"):
        td3.train(
            lambda: RecordingEnv(nan_at=250),
            tiny(eval_every=100),
            steps=1000,
            seed=0,
            out=out,
            progress=False,
        )
    assert json.loads((out / "status.json").read_text())["status"] == "failed"
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["0", "100", "200"]  # what was written stays


def test_inf_reward_stops_with_the_step(tmp_path) -> None:
    with pytest.raises(NonFiniteError, match=r"NaN or inf reward \(inf\) at step 123"):
        td3.train(
            lambda: RecordingEnv(inf_reward_at=123), tiny(), steps=500, out=tmp_path / "r", progress=False
        )


@pytest.mark.parametrize("steps", [0, -5, 2.5])
def test_bad_step_counts(tmp_path, steps) -> None:
    with pytest.raises(ConfigError, match="steps must be a positive integer"):
        td3.train("Pendulum-v1", tiny(), steps=steps, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # nothing half-written


def test_hooks_see_every_evaluation_and_checkpoint(tmp_path) -> None:
    """A driver (the sweep) is told of each evaluation and of each checkpoint once it is on disk."""
    seen: list[tuple] = []

    def on_checkpoint(step: int, folder) -> None:
        assert (folder / "meta.json").is_file()  # complete before the hook runs
        seen.append(("checkpoint", step, folder.name))

    hooks = td3.Hooks(
        on_evaluation=lambda step, returns: seen.append(("eval", step, returns.shape)),
        on_checkpoint=on_checkpoint,
    )
    config = tiny(eval_every=400, checkpoint_every=600, eval_episodes=2)
    td3.train("Pendulum-v1", config, steps=1200, out=tmp_path / "run", progress=False, hooks=hooks)
    assert seen == [
        ("eval", 0, (2,)),
        ("eval", 400, (2,)),
        ("checkpoint", 600, "step_000000600"),
        ("eval", 800, (2,)),
        ("eval", 1200, (2,)),
        ("checkpoint", 1200, "step_000001200"),
    ]
