"""``record_video(DIR)``: an MP4 of a trained policy's deterministic episodes, rendered headless.

MuJoCo renders offscreen; without a display that needs OSMesa (CPU) or EGL (GPU). When the user has
not chosen a backend (``MUJOCO_GL`` unset), this module picks OSMesa, which works on any machine with
``apt-get install libosmesa6 libgl1``. Set ``MUJOCO_GL=egl`` (or ``glfw`` with a display) to override.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from td3.errors import ConfigError, EnvError, RenderError, TD3Error, write_error
from td3.store import rundir

BACKENDS = ("osmesa", "egl", "glfw")
INSTALL_OSMESA = "apt-get install libosmesa6 libgl1 (Debian/Ubuntu)"


@dataclass(frozen=True)
class VideoInfo:
    """What ``write_video`` wrote."""

    path: Path
    frames: int
    width: int
    height: int
    fps: float
    episodes: int
    returns: tuple[float, ...]
    lengths: tuple[int, ...]
    size_bytes: int

    def summary(self) -> str:
        """One line: path, frames, size and the episodes' returns."""
        rets = ", ".join(f"{r:.1f}" for r in self.returns)
        return (
            f"wrote {self.path}: {self.frames} frames, {self.width}x{self.height} at {self.fps:g} fps "
            f"({self.frames / self.fps:.1f} s), {self.size_bytes / 1024:.0f} KiB; "
            f"{self.episodes} episode(s), return {rets}"
        )


def configure_headless() -> None:
    """Default to OSMesa offscreen rendering when the user has not set ``MUJOCO_GL``.

    Must run before MuJoCo's OpenGL context is first made (PyOpenGL fixes its platform on import).
    """
    if not os.environ.get("MUJOCO_GL"):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # pygame (classic-control envs) draws rgb_array frames offscreen either way; without a display
        # SDL's default video driver only prints "XDG_RUNTIME_DIR is invalid" to stderr.
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


# Shared-library names each headless backend loads (PyOpenGL tries the bare .so name, then versions).
_BACKEND_LIBRARIES = {"osmesa": "OSMesa", "egl": "EGL"}


def _loadable(short: str) -> bool:
    """Whether the dynamic loader can open lib<short> (``ctypes``, as PyOpenGL does; nothing is kept)."""
    import ctypes
    import ctypes.util

    names = [f"lib{short}.so", *(f"lib{short}.so.{v}" for v in (8, 6, 1, 0)), ctypes.util.find_library(short)]
    for name in filter(None, names):
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return True
    return False


def renderer_problem() -> str | None:
    """Why this machine cannot render MuJoCo frames headless, with what to install; None when it can.

    Checks only that the backend's system library (or display) is there, not that rendering works, so
    a broken renderer still fails loudly where it is used. Reads ``MUJOCO_GL`` as ``configure_headless``
    leaves it (OSMesa when unset).
    """
    backend = os.environ.get("MUJOCO_GL") or "osmesa"
    if backend not in BACKENDS:
        return f"MUJOCO_GL={backend} is not a MuJoCo rendering backend (use {', '.join(BACKENDS)})"
    if backend == "glfw":
        return None if os.environ.get("DISPLAY") else "MUJOCO_GL=glfw needs a display (DISPLAY is unset)"
    if not _loadable(_BACKEND_LIBRARIES[backend]):
        if backend == "osmesa":
            return f"headless rendering needs the OSMesa library, which is not installed: {INSTALL_OSMESA}"
        return f"MUJOCO_GL=egl needs libEGL (a GPU driver), which is not installed; for CPU: {INSTALL_OSMESA}"
    return None


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def _pyopengl_platform() -> str | None:
    """The platform PyOpenGL already committed to in this process (None if not imported yet)."""
    platform = sys.modules.get("OpenGL.platform")
    loaded = getattr(platform, "PLATFORM", None)
    return type(loaded).__name__ if loaded is not None else None


def _render_error(env_id: str, err: BaseException) -> RenderError:
    backend = os.environ.get("MUJOCO_GL", "")
    if type(err).__name__ == "DependencyNotInstalled":  # e.g. pygame for classic-control envs
        return RenderError(f"cannot render {env_id}: {_one_line(err)}")
    problem = renderer_problem()
    if problem is not None:  # the backend's library or display is missing: say so, not what it broke
        return RenderError(f"cannot render {env_id}: {problem}")
    if backend == "osmesa":
        fix = f"headless CPU rendering needs OSMesa: {INSTALL_OSMESA}"
        platform = _pyopengl_platform() or os.environ.get("PYOPENGL_PLATFORM", "osmesa")
        if platform not in ("osmesa", "OSMesaPlatform"):
            fix += (
                f"; PyOpenGL is set up for another platform ({platform}): "
                "start Python with MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa"
            )
    elif backend == "egl":
        fix = f"MUJOCO_GL=egl needs a GPU driver with EGL; for CPU: {INSTALL_OSMESA}, MUJOCO_GL=osmesa"
    else:
        fix = f"MUJOCO_GL={backend} needs a display; for headless CPU rendering unset it and {INSTALL_OSMESA}"
    return RenderError(
        f"cannot render {env_id} (MUJOCO_GL={backend or 'unset'}): {type(err).__name__}: "
        f"{_one_line(err)}; {fix}"
    )


@contextlib.contextmanager
def _rendering(env_id: str) -> Iterator[None]:
    """Turn any failure while making a frame into one RenderError line that says what to install."""
    try:
        yield
    except TD3Error:
        raise
    except Exception as err:
        raise _render_error(env_id, err) from err


def _frame(env: Any, env_id: str) -> np.ndarray:
    with _rendering(env_id):
        frame = env.render()
    if frame is None:
        raise RenderError(f"{env_id} returned no frame from render(); it may not support rgb_array")
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] not in (3, 4):
        raise RenderError(f"{env_id} rendered an array of shape {frame.shape}, not an RGB image")
    frame = frame[..., :3]
    if frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame)


def _make_render_env(env_id: str, width: int, height: int) -> Any:
    from td3.envs.make import make_env

    with _rendering(env_id):
        try:
            env = make_env(env_id, render_mode="rgb_array", make_kwargs={"width": width, "height": height})
        except TypeError as err:  # an env without width/height arguments (e.g. classic control)
            if "width" not in str(err) and "height" not in str(err):
                raise
            env = make_env(env_id, render_mode="rgb_array")
    _follow_the_body(env)
    return env


def _follow_the_body(env: Any) -> None:
    """Render through the model's tracking camera, so a walking agent stays in the frame.

    Gymnasium's MuJoCo models (Ant, HalfCheetah, Hopper, Walker2d, Humanoid) define a camera named
    "track" (mode trackcom); their default free camera stays put while the agent walks out of view.
    """
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    if renderer is None:
        return
    import mujoco

    # mujoco's compiled bindings ship no type stubs, so pyright cannot see these two names
    camera = mujoco.mj_name2id(env.unwrapped.model, mujoco.mjtObj.mjOBJ_CAMERA, "track")  # pyright: ignore[reportAttributeAccessIssue]
    if camera >= 0:
        renderer.camera_id = camera


def write_video(
    run_dir: str | Path,
    out_path: str | Path | None = None,
    episodes: int = 1,
    width: int = 640,
    height: int = 480,
    seed: int = 1000,
    max_steps: int | None = None,
) -> VideoInfo:
    """Like ``record_video`` but returns what was written (frames, size, returns) and prints nothing."""
    import imageio.v2 as imageio

    from td3.envs.ids import gym_env_id
    from td3.use.policy import load

    for name, value in (("episodes", episodes), ("width", width), ("height", height)):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    if width % 2 or height % 2:
        raise ConfigError(f"width and height must be even for H.264 video, got {width}x{height}")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps <= 0):
        raise ConfigError(f"max_steps must be a positive integer or None, got {max_steps!r}")

    run_dir = Path(run_dir)
    record = rundir.read_config(run_dir)
    env_id = record.get("env_id")
    if env_id is None:
        raise EnvError(
            f"{run_dir} was trained on a custom env ({record.get('env_name', '?')}), so it cannot be "
            "remade by id; render it from Python with td3.load(DIR).policy and your own env"
        )
    configure_headless()
    backend = os.environ["MUJOCO_GL"]
    if backend not in BACKENDS:
        raise RenderError(
            f"MUJOCO_GL={backend} is not a MuJoCo rendering backend; set it to {', '.join(BACKENDS)} "
            f"(glfw needs a display), or unset it for OSMesa ({INSTALL_OSMESA})"
        )
    loaded = load(run_dir)
    out = Path(out_path) if out_path is not None else run_dir / "video.mp4"
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.mp4")  # ffmpeg picks the container by suffix
    env = _make_render_env(gym_env_id(env_id), width, height)  # a vectorized run's task: one env
    fps = float(env.metadata.get("render_fps") or 30)
    writer = None
    frames = 0
    shape: tuple[int, ...] | None = None
    returns: list[float] = []
    lengths: list[int] = []
    try:
        for i in range(episodes):
            with _rendering(env_id):
                obs, _ = env.reset(seed=seed + i)
            ret, length, done = 0.0, 0, False
            while True:
                frame = _frame(env, env_id)
                if writer is None:
                    shape = frame.shape
                    out.parent.mkdir(parents=True, exist_ok=True)
                    writer = imageio.get_writer(
                        tmp,
                        format="FFMPEG",
                        mode="I",
                        fps=fps,
                        codec="libx264",
                        pixelformat="yuv420p",
                        quality=8,
                        macro_block_size=2,
                        ffmpeg_log_level="error",
                    )
                elif frame.shape != shape:
                    raise RenderError(f"{env_id} changed its frame size from {shape} to {frame.shape}")
                with warnings.catch_warnings():  # ffmpeg starts by fork+exec; JAX warns about any fork
                    warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
                    writer.append_data(frame)
                frames += 1
                if done or (max_steps is not None and length >= max_steps):
                    break
                obs, reward, terminated, truncated, _ = env.step(loaded.policy.normalized(obs))
                ret += float(reward)
                length += 1
                done = bool(terminated or truncated)
            returns.append(ret)
            lengths.append(length)
        if writer is not None:
            writer.close()
            writer = None
        os.replace(tmp, out)
    except OSError as err:  # no space, a read-only directory (ffmpeg's broken pipe included)
        raise write_error(err, out) from None
    finally:
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()
        with contextlib.suppress(Exception):
            env.close()
        tmp.unlink(missing_ok=True)
    assert shape is not None
    return VideoInfo(
        path=out,
        frames=frames,
        width=int(shape[1]),
        height=int(shape[0]),
        fps=fps,
        episodes=episodes,
        returns=tuple(returns),
        lengths=tuple(lengths),
        size_bytes=out.stat().st_size,
    )


def record_video(
    run_dir: str | Path,
    out_path: str | Path | None = None,
    episodes: int = 1,
    width: int = 640,
    height: int = 480,
    seed: int = 1000,
    max_steps: int | None = None,
    quiet: bool = False,
) -> Path:
    """Write an MP4 of ``episodes`` deterministic episodes of the run's policy; return its path.

    Episode i starts from ``reset(seed=seed + i)``, as ``td3 eval`` does; ``max_steps`` caps the env
    steps shown per episode (each episode gives its steps + 1 frames). ``out_path`` defaults to
    ``<run_dir>/video.mp4`` and is replaced atomically. Prints one summary line unless ``quiet``.
    """
    info = write_video(run_dir, out_path, episodes, width, height, seed, max_steps)
    if not quiet:
        print(info.summary(), flush=True)
    return info.path


def frame_strip(video_path: str | Path, out_path: str | Path, frames: int = 6) -> Path:
    """A PNG of ``frames`` evenly spaced frames of an MP4, side by side (for READMEs and reports)."""
    import imageio.v2 as imageio

    try:
        with warnings.catch_warnings():  # ffmpeg starts by fork+exec; JAX warns about any fork
            warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
            # imageio leaves memtest unannotated (typed str by its default "256MB"); it documents and takes
            # a bool, an int, a float or a str
            video = imageio.mimread(str(video_path), memtest=False)  # pyright: ignore[reportArgumentType]
    except (OSError, ValueError) as err:
        raise RenderError(f"cannot read {video_path}: {err}") from None
    if not video:
        raise RenderError(f"{video_path} holds no frames")
    picks = np.linspace(0, len(video) - 1, min(frames, len(video))).round().astype(int)
    strip = np.concatenate([np.asarray(video[i])[..., :3] for i in picks], axis=1)
    out = Path(out_path)
    tmp = out.with_name(out.name + ".tmp.png")
    imageio.imwrite(tmp, strip)
    os.replace(tmp, out)
    return out
