"""The optional Gymnasium-Robotics extra (td3.envs.robotics): the Fetch tasks build, reset and step on the
installed MuJoCo, replay bit-identically from a seed, and reward and succeed where the goal is within 0.05."""

import sys

import numpy as np
import pytest

from td3.errors import EnvError

needs_robotics = pytest.mark.needs_module("gymnasium_robotics", 'the extra: pip install -e ".[robotics]"')


def _make(env_id: str):
    import gymnasium

    from td3.envs.robotics import load_robotics

    load_robotics()
    return gymnasium.make(env_id)


@needs_robotics
@pytest.mark.parametrize(
    ("env_id", "obs_size"), [("FetchReach-v4", 10), ("FetchPush-v4", 25), ("FetchPickAndPlace-v4", 25)]
)
def test_fetch_builds_resets_and_steps(env_id: str, obs_size: int) -> None:
    env = _make(env_id)
    obs, _ = env.reset(seed=0)
    sizes = {"observation": obs_size, "achieved_goal": 3, "desired_goal": 3}
    assert {key: value.shape for key, value in obs.items()} == {key: (n,) for key, n in sizes.items()}
    assert env.action_space.shape == (4,) and env.spec is not None and env.spec.max_episode_steps == 50
    obs, reward, terminated, truncated, info = env.step(np.full(4, 0.5, dtype=np.float32))
    assert obs["observation"].shape == (obs_size,) and np.isfinite(obs["observation"]).all()
    assert reward in (-1.0, 0.0) and not terminated and not truncated and info["is_success"] in (0.0, 1.0)
    env.close()


@needs_robotics
def test_same_seed_and_actions_give_bit_identical_observations() -> None:
    """td3's exact resume replays an episode's actions from its reset seed."""
    first, second = _make("FetchPush-v4"), _make("FetchPush-v4")
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 4)).astype(np.float32)
    runs = []
    for env in (first, second):
        obs, _ = env.reset(seed=7)
        seen = [obs]
        for action in actions:
            seen.append(env.step(action)[0])
        runs.append(seen)
    for a, b in zip(*runs, strict=True):
        for key in a:
            assert a[key].tobytes() == b[key].tobytes(), key
    assert not np.array_equal(runs[0][0]["achieved_goal"], runs[0][-1]["achieved_goal"])  # the arm moved
    other, _ = second.reset(seed=8)
    assert not np.array_equal(other["desired_goal"], runs[0][0]["desired_goal"])  # the seed matters


@needs_robotics
def test_compute_reward_on_a_batch_is_zero_exactly_within_the_threshold() -> None:
    env = _make("FetchPush-v4")
    _, info = env.reset(seed=0)
    rng = np.random.default_rng(1)
    achieved = rng.uniform(0.5, 1.5, (5, 3))
    direction = rng.normal(size=(5, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    distance = np.array([0.0, 0.02, 0.049, 0.051, 0.3])
    desired = achieved + distance[:, None] * direction
    reward = env.unwrapped.compute_reward(achieved, desired, info)
    assert reward.shape == (5,)
    np.testing.assert_array_equal(reward, [0.0, 0.0, 0.0, -1.0, -1.0])


@needs_robotics
def test_is_success_is_one_exactly_where_compute_reward_is_zero() -> None:
    env = _make("FetchReach-v4")
    obs, _ = env.reset(seed=0)
    seen = set()
    for offset in (0.01, 0.2, 0.0, 0.1):  # the goal put near the gripper, then far from it
        env.unwrapped.goal = obs["achieved_goal"] + np.array([offset, 0.0, 0.0])
        obs, reward, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        again = env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        assert reward == again and info["is_success"] == float(again == 0.0)
        seen.add(float(info["is_success"]))
    assert seen == {0.0, 1.0}


@needs_robotics
def test_joint_qpos_and_qvel_round_trip_for_free_hinge_and_slide_joints() -> None:
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    env = _make("FetchPush-v4")
    env.reset(seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data
    cases = [  # joint, its MuJoCo type, qpos, qvel
        (
            "object0:joint",
            mujoco.mjtJoint.mjJNT_FREE,
            [1.3, 0.7, 0.42, 0.6, 0.0, 0.8, 0.0],
            np.arange(1.0, 7.0),
        ),
        ("robot0:shoulder_pan_joint", mujoco.mjtJoint.mjJNT_HINGE, [0.3], [-0.25]),
        ("robot0:torso_lift_joint", mujoco.mjtJoint.mjJNT_SLIDE, [0.125], [0.5]),
    ]
    for name, kind, qpos, qvel in cases:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert int(model.jnt_type[joint]) == int(kind)
        before_pos, before_vel = data.qpos.copy(), data.qvel.copy()
        mujoco_utils.set_joint_qpos(model, data, name, qpos)
        mujoco_utils.set_joint_qvel(model, data, name, qvel)
        np.testing.assert_array_equal(mujoco_utils.get_joint_qpos(model, data, name), qpos)
        np.testing.assert_array_equal(mujoco_utils.get_joint_qvel(model, data, name), qvel)
        pos, vel = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
        changed_pos = np.flatnonzero(data.qpos != before_pos)  # nothing outside the joint's own slice
        changed_vel = np.flatnonzero(data.qvel != before_vel)
        assert set(changed_pos) <= set(range(pos, pos + len(qpos)))
        assert set(changed_vel) <= set(range(vel, vel + len(qvel)))


@needs_robotics
def test_load_robotics_twice_changes_nothing() -> None:
    from gymnasium_robotics.utils import mujoco_utils

    from td3.envs.robotics import load_robotics

    load_robotics()
    functions = [mujoco_utils.get_joint_qpos, mujoco_utils.set_joint_qpos]
    load_robotics()
    assert [mujoco_utils.get_joint_qpos, mujoco_utils.set_joint_qpos] == functions


def test_missing_gymnasium_robotics_names_the_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from td3.envs.robotics import load_robotics

    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)  # import raises ModuleNotFoundError
    with pytest.raises(EnvError, match=r"pip install -e '\.\[robotics\]'"):
        load_robotics()


@needs_robotics
@pytest.mark.needs_render
@pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")  # imageio's ffmpeg
def test_td3_trains_evaluates_and_films_fetch_reach_by_its_id(tmp_path) -> None:
    """`td3 train FetchReach-v4 --preset her` end to end, small: the run records the flat layout and
    logs the success rate; td3 eval replays evaluation's success; td3 video films the arm."""
    import imageio.v2 as imageio

    import td3
    from td3.use.evaluate import evaluate_run
    from td3.use.video import record_video

    config = td3.preset("her", "FetchReach-v4", hidden_sizes=(32, 32), buffer_size=5_000, eval_every=400)
    td3.train("FetchReach-v4", config, steps=400, seed=0, out=tmp_path / "run", progress=False)
    record = td3.load(tmp_path / "run").record
    assert record["spaces"]["obs_keys"] == [["achieved_goal", 3], ["desired_goal", 3], ["observation", 10]]
    assert record["spaces"]["goal"] == {"achieved": [0, 3], "desired": [3, 6]}
    last = (tmp_path / "run" / "eval.csv").read_text().splitlines()[-1].split(",")
    (returns, lengths, success), step = evaluate_run(tmp_path / "run", episodes=10, seed=100)
    assert step == 400 and (lengths == 50).all() and set(success.tolist()) <= {0.0, 1.0}
    assert float(last[-1]) == success.mean() and float(last[1]) == pytest.approx(returns.mean())
    video = record_video(
        tmp_path / "run", tmp_path / "reach.mp4", width=160, height=120, max_steps=10, quiet=True
    )
    with imageio.get_reader(video, format="FFMPEG") as reader:
        frames = np.stack([reader.get_data(i) for i in range(reader.count_frames())])
    assert frames.shape[1:] == (120, 160, 3) and len(frames) == 11  # the reset frame and 10 steps
    assert frames.std() > 5  # a scene, not a blank frame
