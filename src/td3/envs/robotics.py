"""Gymnasium-Robotics (the Fetch tasks: FetchReach-v4, FetchPush-v4, FetchSlide-v4, FetchPickAndPlace-v4)
on the MuJoCo that td3's other envs use. Imported only when such an id is made, never with ``td3``.

Gymnasium-Robotics 1.4.2, the newest release, reads a joint's qpos/qvel slice in
``gymnasium_robotics.utils.mujoco_utils`` by comparing ``model.jnt_type[i]`` (a numpy int32) with
``mujoco.mjtJoint`` members, partly as ``joint_type in (mjJNT_HINGE, mjJNT_SLIDE)``. MuJoCo 3.12 and later
bundle pybind11 3.1, where ``mjtJoint member == np.int32`` is False (the other order is still True), so
that membership test fails for every hinge and slide joint and each Fetch task dies in its constructor
with an AssertionError. Pinning MuJoCo to 3.2.7 would avoid it, but would also change the MuJoCo under
td3's published v5 locomotion results, and that MuJoCo stays. So ``load_robotics`` probes the installed
functions on a two-joint model and, where they fail, swaps in the four below, which compare
``int(joint_type)`` with the enum's ints (on MuJoCo 3.2.7 they step the Fetch tasks bit for bit as the
originals do). Upstream fixed it in Gymnasium-Robotics PR #330 ("Fix joint-type comparisons with
MuJoCo 3.12"); once a release holds that, the probe passes, nothing is replaced, and this module's
replacements can go (``pyproject.toml`` pins the ``robotics`` extra to 1.4.2 for that reason).
"""

# mujoco's compiled bindings carry no stubs pyright reads (td3.use.video ignores the same, line by line)
# pyright: reportAttributeAccessIssue=false

from __future__ import annotations

import sys
from types import ModuleType

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from td3.errors import EnvError

INSTALL = "pip install -e '.[robotics]' (or pip install 'td3[robotics]')"
_REPLACED = ("get_joint_qpos", "get_joint_qvel", "set_joint_qpos", "set_joint_qvel")
# One hinge and one free joint: the probe's model (compiles in well under a millisecond).
_PROBE_XML = """<mujoco><worldbody>
  <body><joint name="hinge" type="hinge"/><geom size="0.1"/></body>
  <body pos="1 0 0"><freejoint name="free"/><geom size="0.1"/></body>
</worldbody></mujoco>"""


def load_robotics() -> None:
    """Register Gymnasium-Robotics' envs with gymnasium and, where the installed release still has the
    broken joint-type comparison, replace its joint qpos/qvel functions. Calling it again is harmless.

    Raises:
        EnvError: gymnasium-robotics is not installed.
    """
    try:
        import gymnasium_robotics
    except ModuleNotFoundError as err:
        if err.name != "gymnasium_robotics":
            raise  # installed, but something it needs is missing: its own message says what
        raise EnvError(f"the Fetch tasks need gymnasium-robotics: {INSTALL}") from None
    import gymnasium
    from gymnasium_robotics.utils import mujoco_utils

    gymnasium.register_envs(gymnasium_robotics)  # the import registered the ids; this names that use
    if _works(mujoco_utils):
        return
    for new in (get_joint_qpos, get_joint_qvel, set_joint_qpos, set_joint_qvel):
        name = new.__name__
        old = getattr(mujoco_utils, name)
        # The module itself, and any gymnasium_robotics module that imported the function by name (none in
        # 1.4.2: the envs call it through the module, MujocoRobotEnv._utils, and robot_get_obs through its
        # globals). Modules imported later get the replacement from mujoco_utils.
        for module in list(sys.modules.values()):
            if _is_robotics(module) and getattr(module, name, None) is old:
                setattr(module, name, new)


def _is_robotics(module: ModuleType | None) -> bool:
    name = getattr(module, "__name__", None)
    return isinstance(name, str) and name.partition(".")[0] == "gymnasium_robotics"


def _works(utils: ModuleType) -> bool:
    """Whether ``utils``' joint functions give the right slices for a hinge and a free joint."""
    if all(getattr(utils, name).__module__ == __name__ for name in _REPLACED):
        return True  # already ours
    model = mujoco.MjModel.from_xml_string(_PROBE_XML)
    data = mujoco.MjData(model)
    try:
        utils.set_joint_qpos(model, data, "hinge", 0.5)
        utils.set_joint_qvel(model, data, "hinge", -0.5)
        utils.set_joint_qpos(model, data, "free", np.arange(7.0))
        utils.set_joint_qvel(model, data, "free", np.arange(6.0))
        return (
            utils.get_joint_qpos(model, data, "hinge").tolist() == [0.5]
            and utils.get_joint_qvel(model, data, "hinge").tolist() == [-0.5]
            and utils.get_joint_qpos(model, data, "free").tolist() == list(range(7))
            and utils.get_joint_qvel(model, data, "free").tolist() == list(range(6))
        )
    except AssertionError:
        return False


# The replacements: mujoco_utils' names, arguments and results, joint types compared as ints, and its
# asserts as ValueErrors. A ball joint's qvel slice has 3 entries (1.4.2's get_joint_qvel took 4, one of
# the next joint's; no 1.4.2 env reads a ball joint's qvel).
_FREE, _BALL = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
_SCALAR = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


def _span(model: mujoco.MjModel, name: str, velocity: bool) -> slice:
    """Joint ``name``'s slice of ``data.qvel`` (velocity) or ``data.qpos``."""
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if joint == -1:
        raise ValueError(f"Joint with name '{name}' is not part of the model!")
    kind = int(model.jnt_type[joint])
    if kind == _FREE:
        size = 6 if velocity else 7
    elif kind == _BALL:
        size = 3 if velocity else 4
    elif kind in _SCALAR:
        size = 1
    else:
        raise ValueError(f"joint {name!r} has an unknown MuJoCo joint type {kind}")
    start = int(model.jnt_dofadr[joint] if velocity else model.jnt_qposadr[joint])
    return slice(start, start + size)


def _checked(name: str, span: slice, value: ArrayLike) -> NDArray[np.float64]:
    value = np.asarray(value, dtype=np.float64)
    size = span.stop - span.start
    if size > 1 and value.shape != (size,):
        raise ValueError(f"Value has incorrect shape {name}: {value}")
    return value


def set_joint_qpos(model: mujoco.MjModel, data: mujoco.MjData, name: str, value: ArrayLike) -> None:
    """Set joint ``name``'s positions (7 for a free joint, 4 for a ball, 1 for a hinge or slide)."""
    span = _span(model, name, velocity=False)
    data.qpos[span] = _checked(name, span, value)


def set_joint_qvel(model: mujoco.MjModel, data: mujoco.MjData, name: str, value: ArrayLike) -> None:
    """Set joint ``name``'s velocities (6 for a free joint, 3 for a ball, 1 for a hinge or slide)."""
    span = _span(model, name, velocity=True)
    data.qvel[span] = _checked(name, span, value)


def get_joint_qpos(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> NDArray[np.float64]:
    """A copy of joint ``name``'s positions."""
    return data.qpos[_span(model, name, velocity=False)].copy()


def get_joint_qvel(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> NDArray[np.float64]:
    """A copy of joint ``name``'s velocities."""
    return data.qvel[_span(model, name, velocity=True)].copy()
