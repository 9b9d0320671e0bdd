"""Goal envs and HER: Dict observations, hand-checked relabeling, learning where plain TD3 does not, exact
resume of a HER run with its normalizer, the success rate, and one-line refusals of bad inputs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np
import pytest
from goal_envs import LIMIT, PointGoal, point_goal
from tiny_pendulum import InterruptAt

import td3
from td3.agent.her import HerReplay, Relabel
from td3.envs.goals import reward_fn
from td3.envs.make import make_env, space_info
from td3.errors import ConfigError, EnvError

# A flat observation [achieved goal, desired goal, observation], one number each: column 0 holds the goal
# achieved at s, column 1 the desired goal. The reward of a pair is minus their distance, so every
# recomputed reward below can be checked by hand.
ACHIEVED, DESIRED = (0, 1), (1, 2)


def distance_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    return -np.abs(achieved[:, 0] - desired[:, 0]).astype(np.float32)


def _buffer(strategy: str, capacity: int = 100, k: int = 4) -> HerReplay:
    return HerReplay(capacity, 3, 1, Relabel(ACHIEVED, DESIRED, distance_reward, strategy, k))


def _fill(buf: HerReplay, episodes: list[list[float]], goal: float = -1.0, open_steps: int = 0) -> None:
    """Episodes whose achieved goals after each step are the given values (starting from 0), desired goal
    ``goal``; then an open episode of ``open_steps`` steps (achieved goals 1000, 1001, ...)."""
    runs = [(values, True) for values in episodes]
    if open_steps:
        runs.append(([1000.0 + i for i in range(open_steps)], False))
    for values, ends in runs:
        obs = np.array([0.0, goal, 0.0], np.float32)
        for i, ag in enumerate(values):
            nxt = np.array([ag, goal, ag], np.float32)
            last = ends and i == len(values) - 1
            buf.add(obs, np.zeros(1, np.float32), -abs(ag - goal), nxt, False, last)
            obs = nxt


def _check_rows(batch, relabeled: int, episode_of: dict[float, list[float]], rule) -> list[tuple]:
    """Every row: s' is a stored transition's; the first ``relabeled`` rows carry a goal that ``rule``
    allows from that transition's episode and the recomputed reward; the rest are untouched."""
    picks = []
    for row in range(len(batch.reward)):
        ag_next, goal = float(batch.next_obs[row, 0]), float(batch.obs[row, 1])
        assert batch.next_obs[row, 1] == goal  # the same goal in s and in s'
        if row < relabeled:
            allowed = rule(ag_next, episode_of[ag_next])
            assert goal in allowed, (ag_next, goal, allowed)
            assert batch.reward[row] == pytest.approx(-abs(ag_next - goal))
            picks.append((ag_next, goal))
        else:
            assert goal == -1.0 and batch.reward[row] == pytest.approx(-abs(ag_next + 1.0))
    return picks


EPISODES = [[10.0, 11.0, 12.0], [20.0, 21.0], [30.0, 31.0, 32.0, 33.0]]


def _episode_of() -> dict[float, list[float]]:
    return {ag: values for values in EPISODES for ag in values}


@pytest.mark.parametrize(
    ("strategy", "rule"),
    [
        ("future", lambda ag, ep: ep[ep.index(ag) :]),  # achieved at this step or a later one
        ("final", lambda ag, ep: ep[-1:]),
        ("episode", lambda ag, ep: ep),
    ],
)
def test_relabeled_goals_come_from_their_own_episode(strategy: str, rule) -> None:
    buf = _buffer(strategy)
    _fill(buf, EPISODES, open_steps=2)
    assert buf.sampleable == 9 and len(buf) == 11  # the open episode is stored but never sampled
    rng = np.random.default_rng(0)
    picks = []
    for _ in range(40):
        batch = buf.sample(rng, 10)
        assert 1000.0 not in set(batch.next_obs[:, 0].tolist())
        picks += _check_rows(batch, 8, _episode_of(), rule)  # floor(10 * 4 / 5) = 8 relabeled
    # Every goal the rule allows is drawn, for every transition, over 320 relabeled rows.
    drawn = {(ag, g) for ag, g in picks}
    wanted = {(ag, g) for ag, ep in _episode_of().items() for g in rule(ag, ep)}
    assert drawn == wanted


def test_future_is_uniform_over_the_rest_of_the_episode() -> None:
    buf = _buffer("future", k=1)  # k = 1: half of each batch relabeled
    _fill(buf, [[10.0, 11.0, 12.0, 13.0]])
    batch = buf.sample(np.random.default_rng(1), 40_000)
    first = batch.next_obs[:20_000, 0] == 10.0  # relabeled rows of the episode's first transition
    goals, counts = np.unique(batch.obs[:20_000, 1][first], return_counts=True)
    assert goals.tolist() == [10.0, 11.0, 12.0, 13.0]
    assert np.allclose(counts / counts.sum(), 0.25, atol=0.02)


def test_rounds_relabel_each_mini_batch_and_overwritten_steps_are_never_drawn() -> None:
    buf = _buffer("episode", capacity=6)
    _fill(buf, [[10.0, 11.0, 12.0, 13.0], [20.0, 21.0, 22.0, 23.0]])  # 8 steps: 10 and 11 overwritten
    assert len(buf) == 6 and buf.sampleable == 6
    rng = np.random.default_rng(2)
    stored = {"10": [12.0, 13.0], "20": [20.0, 21.0, 22.0, 23.0]}
    episode_of = {
        ag: stored["10"] if ag < 20 else stored["20"] for ag in (12.0, 13.0, 20.0, 21.0, 22.0, 23.0)
    }
    batches = buf.sample(rng, 5, rounds=30)
    assert batches.obs.shape == (30, 5, 3)
    for r in range(30):
        round_batch = jax.tree.map(lambda x, r=r: x[r], batches)
        _check_rows(round_batch, 4, episode_of, lambda ag, ep: ep)


def test_buffer_arrays_round_trip_and_bad_indices_are_refused() -> None:
    buf = _buffer("future", capacity=8)
    _fill(buf, EPISODES, open_steps=1)  # 10 steps in a ring of 8
    again = HerReplay.from_arrays(buf.arrays(), buf.relabel)
    one, two = buf.sample(np.random.default_rng(3), 16), again.sample(np.random.default_rng(3), 16)
    assert all(np.array_equal(a, b) for a, b in zip(one, two, strict=False) if a is not None)
    bad = buf.arrays()
    bad["ep_end"] = bad["ep_end"].copy()
    bad["ep_end"][bad["ep_end"].argmax()] = 99  # past the last finished episode: a goal from nowhere
    with pytest.raises(ValueError, match="run past the last finished episode"):
        HerReplay.from_arrays(bad, buf.relabel)


def _config(strategy: str = "future", **changes) -> td3.TD3Config:
    """The her preset at the point's scale: 64-64 networks, rounds of 20 updates every 2 episodes, and
    targets at tau 0.05, which on a 20-step task learn in the few thousand steps a test can afford."""
    return td3.preset(
        "her",
        None,
        hidden_sizes=(64, 64),
        tau=0.05,
        her_strategy=strategy,
        update_every=40,
        updates_per_round=20,
        batch_size=128,
        **{"buffer_size": 20_000, "eval_every": 1_000, **changes},
    )


def _train(tmp_path: Path, strategy: str, steps: int, name: str, **changes):
    config = _config(strategy, **changes)
    return td3.train(point_goal, config, steps=steps, seed=0, out=tmp_path / name, progress=False)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """One uninterrupted 2000-step HER run, evaluated and checkpointed every 500 steps."""
    return _train(
        tmp_path_factory.mktemp("straight"), "future", 2_000, "run", checkpoint_every=500, eval_every=500
    )


def _success(run: Path) -> list[float]:
    with open(run / "eval.csv", newline="") as f:
        return [float(r["success_rate"]) for r in csv.DictReader(f)]


def test_her_learns_where_plain_td3_does_not(tmp_path) -> None:
    """3000 steps on the point: HER's evaluations succeed 10 of 10 by then, plain TD3's never."""
    _train(tmp_path, "future", 3_000, "her")
    _train(tmp_path, "none", 3_000, "plain")
    her, plain = _success(tmp_path / "her"), _success(tmp_path / "plain")
    assert len(her) == len(plain) == 4  # evaluations at 0, 1000, 2000, 3000
    assert her[-1] >= 0.9 and max(plain) == 0.0


def test_a_her_run_resumes_exactly_with_its_buffer_and_normalizer(straight, tmp_path) -> None:
    """Ctrl-C mid-episode at step 1530, resume: the same bits, eval.csv and episodes as one straight run.
    The checkpoint at 1500 holds the HER buffer's episodes and the normalizer's statistics."""
    made = []

    def interrupted() -> gym.Env:
        made.append(1)
        return InterruptAt(point_goal(), 1_530) if len(made) == 1 else point_goal()

    config = straight.agent.config
    cut = td3.train(interrupted, config, steps=2_000, seed=0, out=tmp_path / "cut", progress=False)
    assert cut.interrupted and cut.steps == 1_530
    resumed = td3.resume(tmp_path / "cut", env=point_goal, progress=False)
    leaves = zip(jax.tree.leaves(straight.state), jax.tree.leaves(resumed.state), strict=True)
    assert all(np.array_equal(a, b) for a, b in leaves)
    assert resumed.state.obs_norm is not None and float(resumed.state.obs_norm.count) == 2_000 + 100
    for name in ("eval.csv", "episodes.csv"):
        rows = [_drop_wall(r) for r in _rows(straight.run_dir / name)]
        assert rows == [_drop_wall(r) for r in _rows(tmp_path / "cut" / name)]


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _drop_wall(row: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in row.items() if k != "wall_s"}


def test_the_saved_policy_normalizes_as_training_did(straight) -> None:
    """td3.load's policy standardizes and clips with the run's statistics: replaying evaluation's seeds
    gives eval.csv's last success rate and mean return."""
    loaded = td3.load(straight.run_dir)
    norm = loaded.policy.obs_norm
    assert norm is not None and norm.clip == 5.0 and float(norm.count) == 2_000 + 100  # 100 episodes' resets
    from td3.use.evaluate import evaluate

    envs = [make_env(point_goal) for _ in range(10)]
    scores = evaluate(loaded.policy.normalized, envs, 10, seed=100)  # the run's seed 0 + 100
    last = _rows(straight.run_dir / "eval.csv")[-1]
    assert float(last["success_rate"]) == pytest.approx(float(np.mean(scores.success)))
    assert float(last["return_mean"]) == pytest.approx(float(scores.returns.mean()), abs=1e-4)
    assert (scores.lengths == LIMIT).all()


def test_dict_observations_flatten_in_the_recorded_key_order() -> None:
    env = make_env(PointGoal)
    info = space_info(env)
    assert info["obs_keys"] == [["achieved_goal", 2], ["desired_goal", 2], ["observation", 2]]
    assert info["goal"] == {"achieved": [0, 2], "desired": [2, 4]} and info["obs_dim"] == 6
    obs, _ = env.reset(seed=3)
    raw = env.unwrapped._obs()
    assert np.array_equal(
        obs, np.concatenate([raw["achieved_goal"], raw["desired_goal"], raw["observation"]])
    )
    reward = reward_fn(env, info)
    assert reward(np.zeros((3, 2)), np.array([[0.0, 0.0], [0.04, 0.0], [0.06, 0.0]])).tolist() == [0, 0, -1]


class _NoReward(PointGoal):
    compute_reward = None  # type: ignore[assignment]


class _Nested(PointGoal):
    def __init__(self) -> None:
        super().__init__()
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"arm": gym.spaces.Dict({"q": box}), "desired_goal": box})


class _Discrete(PointGoal):
    def __init__(self) -> None:
        super().__init__()
        box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict({"mode": gym.spaces.Discrete(3), "desired_goal": box})


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (_NoReward, r"^HER recomputes rewards with env.unwrapped.compute_reward.*which _NoReward lacks"),
        (lambda: gym.make("Pendulum-v1"), r"^HER needs a goal env: a Dict observation with achieved_goal"),
        (_Nested, r"^observation key 'arm' is a nested Dict; td3 reads a Dict of Boxes one level deep"),
        (_Discrete, r"^observation key 'mode' is a Discrete space; td3 reads Dicts of Box spaces only"),
    ],
)
def test_bad_goal_envs_are_refused_in_one_line(tmp_path, env, message) -> None:
    config = td3.preset("her", None, hidden_sizes=(16, 16), buffer_size=1_000)
    with pytest.raises(EnvError, match=message) as err:
        td3.train(env, config, steps=100, out=tmp_path / "r", progress=False)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"her_strategy": "later"}, "her_strategy must be one of none, future, final, episode"),
        ({"her_k": 0}, "her_k must be >= 1"),
        ({"obs_clip": 5.0}, "obs_clip clips standardized observations: set normalize_obs=true"),
        ({"random_action_prob": 1.5}, r"random_action_prob must be in \[0, 1\]"),
        ({"updates_per_round": 40}, "set update_every > 1 too"),
        ({"clip_target": True, "gamma": 1.0}, "needs gamma < 1"),
        ({"algorithm": "td7", "her_strategy": "future"}, "her_strategy=future is not part of td7"),
    ],
)
def test_bad_goal_settings_say_the_fix(changes, message) -> None:
    with pytest.raises(ConfigError, match=message):
        td3.TD3Config(**changes)


def test_the_her_preset_is_plappert_et_al_on_td3s_update() -> None:
    c = td3.preset("her", "FetchPush-v4")
    assert (c.hidden_sizes, c.actor_lr, c.critic_lr, c.batch_size, c.gamma, c.tau) == (
        (256, 256, 256),
        1e-3,
        1e-3,
        256,
        0.98,
        0.00256,
    )
    # Plappert et al.'s polyak 0.95 once per cycle of 40 updates: the same decay over a cycle's 20 target
    # updates (steps 14-15 run at every second update)
    assert (1 - c.tau) ** (c.round_updates // c.policy_delay) == pytest.approx(0.95, abs=5e-4)
    assert (c.update_every, c.round_updates, c.her_strategy, c.her_k, c.obs_clip) == (
        100,
        40,
        "future",
        4,
        5.0,
    )
    assert (c.num_critics, c.policy_noise, c.policy_delay) == (2, 0.2, 2)  # TD3's three changes stay
    assert td3.preset("her", "FetchReach-v4").eval_every == 1_000 and c.eval_every == 5_000
    ddpg = td3.preset("her-ddpg", "FetchPush-v4")
    assert (ddpg.num_critics, ddpg.policy_noise, ddpg.policy_delay) == (1, 0.0, 1)
    assert (1 - ddpg.tau) ** ddpg.round_updates == pytest.approx(0.95, abs=5e-4)  # 40 target updates a cycle
    assert json.loads(json.dumps(c.to_dict()))["her_strategy"] == "future"


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory) -> list[Path]:
    """Two seeds of a short HER run on the point, evaluated every 500 steps."""
    out = tmp_path_factory.mktemp("her")
    config = _config(eval_every=500)
    runs = []
    for seed in (0, 1):
        td3.train(point_goal, config, steps=1_500, seed=seed, out=out / f"s{seed}", progress=False)
        runs.append(out / f"s{seed}")
    return runs


def test_success_rate_reaches_plots_cards_summaries_and_compare(two_seeds, tmp_path) -> None:
    from td3.sweeps.summary import _final_success
    from td3.use.card import last_evaluation
    from td3.use.compare import compare
    from td3.use.plot import plot_runs, read_run

    column = [[float(r["success_rate"]) for r in _rows(run / "eval.csv")] for run in two_seeds]
    assert [read_run(run, "success").returns.tolist() for run in two_seeds] == column
    assert [_final_success(run) for run in two_seeds] == [c[-1] for c in column]
    assert last_evaluation(two_seeds[0])["success_rate"] == column[0][-1]
    png = plot_runs(two_seeds, tmp_path / "success.png", metric="success")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The same runs as two groups: their success scores are equal, so P(X > Y) is exactly one half.
    result = compare([("a", two_seeds), ("b", two_seeds)], reps=200, metric="success")
    assert result.scores["a"].tolist() == [[c[-1]] for c in column]
    assert result.improvement[0][2] == pytest.approx(0.5)


def test_a_run_without_goals_has_no_success_curve(two_seeds, tmp_path) -> None:
    from td3.errors import RunDirError
    from td3.use.plot import read_run

    run = tmp_path / "plain"
    run.mkdir()
    (run / "config.json").write_text((two_seeds[0] / "config.json").read_text())
    rows = (two_seeds[0] / "eval.csv").read_text().splitlines()
    (run / "eval.csv").write_text("\n".join(line.rsplit(",", 1)[0] for line in rows) + "\n")
    with pytest.raises(RunDirError, match="has no success_rate column: only runs on a goal env"):
        read_run(run, "success")


@pytest.mark.needs_module("onnxruntime", 'the extra: pip install -e ".[export]"')
def test_export_holds_the_key_order_and_the_clipped_normalizer(two_seeds, tmp_path) -> None:
    """ONNX and npz take the flat observation, standardize and clip it inside, and act as td3.load's policy;
    observations 100 standard deviations out are clipped at 5 by all three."""
    import onnxruntime as ort

    from td3.use.export import export, numpy_policy

    onnx = export(two_seeds[0], tmp_path / "p.onnx")
    export(two_seeds[0], tmp_path / "p.npz")
    assert onnx.metadata["obs_keys"] == [["achieved_goal", 2], ["desired_goal", 2], ["observation", 2]]
    assert onnx.metadata["obs_clip"] == 5.0 and "clipped to +-5" in onnx.metadata["input"]
    policy = td3.load(two_seeds[0]).policy
    norm = policy.obs_norm
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (32, 6)).astype(np.float32)
    obs[:8] = np.asarray(norm.mean) + 100 * np.sqrt(np.asarray(norm.var))  # far out: clipped
    want = policy(obs)
    session = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {"obs": obs})
    assert np.allclose(got, want, atol=1e-5) and np.allclose(
        numpy_policy(tmp_path / "p.npz")(obs), want, atol=1e-5
    )
    clipped = obs.copy()
    clipped[:8] = np.asarray(norm.mean) + 5 * (np.sqrt(np.asarray(norm.var)) + 0.01)  # exactly at the clip
    assert np.allclose(policy(clipped[:8]), want[:8], atol=1e-5)


def test_the_committed_fetchpush_summary_by_hand(tmp_path) -> None:
    """results/her-push (three seeds to 500k) summarized again: the seeds' final success rates 1.0, 0.2
    and 1.0 give a mean of 0.7333 and a t-interval of 0.7333 +- 4.303 * 0.4619 / sqrt(3) = [-0.414, 1.881],
    which a rate's interval shows clipped to [0, 1]."""
    import shutil

    from td3.sweeps.summary import summarize

    committed = Path(__file__).resolve().parent.parent / "results" / "her-push"
    out = tmp_path / "her-push"
    shutil.copytree(committed, out, ignore=shutil.ignore_patterns("tune", "checkpoints", "tb"))
    (row,) = summarize(out).rows
    assert (row["seeds"], row["seeds_done"]) == (3, 3)
    assert row["success_final_mean"] == pytest.approx(0.7333333, abs=1e-6)
    assert (row["success_ci95_low"], row["success_ci95_high"]) == (0.0, 1.0)
    unclipped = 0.7333333 - 4.302653 * np.std([1.0, 0.2, 1.0], ddof=1) / np.sqrt(3)
    assert unclipped == pytest.approx(-0.41404, abs=1e-4)
