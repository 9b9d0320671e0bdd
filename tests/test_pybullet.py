"""The optional PyBullet extra: AntBulletEnv-v0 by its bare id, one short training run and an evaluation."""

import numpy as np
import pytest

import td3
from td3.envs.make import make_env
from td3.errors import EnvError


@pytest.mark.needs_module("pybullet_envs_gymnasium", 'the extra: pip install -e ".[pybullet]"')
def test_ant_bullet_trains_and_evaluates(tmp_path) -> None:
    config = td3.TD3Config(
        hidden_sizes=(32, 32), start_steps=200, batch_size=64, eval_every=10_000, eval_episodes=1
    )
    result = td3.train("AntBulletEnv-v0", config, steps=500, seed=0, out=tmp_path / "run", progress=False)
    assert result.steps == 500 and np.isfinite(result.eval_returns).all()
    assert td3.load(tmp_path / "run").record["spaces"]["obs_dim"] == 28  # the course's ant: obs 28, 8 actions
    from td3.use.evaluate import evaluate_run

    (returns, lengths, _), step = evaluate_run(tmp_path / "run", episodes=1, seed=3)
    assert step == 500 and returns.shape == (1,) and 1 <= lengths[0] <= 1000


def test_missing_extra_names_the_install(monkeypatch) -> None:
    import td3.envs.make

    def refuse(name: str):
        raise ImportError(name)

    monkeypatch.setattr(td3.envs.make.importlib, "import_module", refuse)
    with pytest.raises(EnvError, match=r"needs the optional extra: pip install -e '\.\[pybullet\]'"):
        make_env("HumanoidBulletEnv-v9")
