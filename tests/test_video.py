"""record_video on a tiny trained MuJoCo run: decode the MP4 and check what it shows."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import pytest

import td3
from td3.envs.make import make_env
from td3.errors import ConfigError, EnvError, RenderError, TD3Error
from td3.use.video import record_video, write_video

# HalfCheetah never terminates, so max_steps (not a fall) decides the length and the frame count.
ENV = "HalfCheetah-v5"
W, H, MAX_STEPS, EPISODES = 160, 120, 30, 2

# imageio starts ffmpeg by fork+exec; JAX warns about every fork in a process that has imported it.
pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = td3.TD3Config(
        hidden_sizes=(16, 16), start_steps=200, batch_size=32, eval_every=500, eval_episodes=2
    )
    out = tmp_path_factory.mktemp("video") / "run"
    td3.train(ENV, config, steps=500, seed=0, out=out, progress=False)
    return out


def decode(path: Path) -> np.ndarray:
    """Every frame of an MP4, (frames, height, width, 3) uint8."""
    with imageio.get_reader(path, format="FFMPEG") as reader:
        frames = []
        for i in range(reader.count_frames()):
            frames.append(reader.get_data(i))
    return np.stack(frames)


def episode_lengths(run: Path, episodes: int, seed: int, max_steps: int) -> list[int]:
    """The same episodes without rendering: an independent count of the steps recorded."""
    policy = td3.load(run).policy
    env = make_env(ENV)
    lengths = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        n = 0
        while n < max_steps:
            obs, _, terminated, truncated, _ = env.step(policy.normalized(obs))
            n += 1
            if terminated or truncated:
                break
        lengths.append(n)
    env.close()
    return lengths


def decode_png(path: Path) -> np.ndarray:
    import imageio.v2 as imageio

    return np.asarray(imageio.imread(path))


@pytest.mark.needs_render
def test_video_frames(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "clips" / "cheetah.mp4"
    info = write_video(run_dir, out, episodes=EPISODES, width=W, height=H, seed=7, max_steps=MAX_STEPS)
    assert info.path == out and out.is_file() and info.size_bytes == out.stat().st_size > 0
    assert not list(out.parent.glob(".*tmp*")), "the temp file must be renamed away"

    lengths = episode_lengths(run_dir, EPISODES, seed=7, max_steps=MAX_STEPS)
    assert list(info.lengths) == lengths == [MAX_STEPS] * EPISODES
    assert info.frames == sum(n + 1 for n in lengths)  # the reset frame plus one per step
    assert (info.width, info.height) == (W, H)
    plain = gym.make(ENV)
    assert info.fps == plain.metadata["render_fps"]
    plain.close()

    frames = decode(out)
    assert frames.shape == (info.frames, H, W, 3)
    assert frames.dtype == np.uint8
    stds = frames.reshape(len(frames), -1).std(axis=1)
    assert stds.min() > 10, f"blank frames: pixel std {stds.min():.1f}"
    first, last = frames[0].astype(np.float64), frames[MAX_STEPS].astype(np.float64)  # episode 0
    assert np.abs(first - last).mean() > 0.5, "the scene does not move"

    from td3.use.video import frame_strip

    strip = decode_png(frame_strip(out, tmp_path / "strip.png", frames=4))
    assert strip.shape == (H, 4 * W, 3)  # four frames side by side


@pytest.mark.needs_render
def test_record_video_default_path_and_summary(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = record_video(run_dir, width=W, height=H, max_steps=5)
    assert path == run_dir / "video.mp4" and path.is_file()
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"wrote {path}: 6 frames, {W}x{H} at ") and "KiB" in line
    assert decode(path).shape == (6, H, W, 3)


def test_bad_backend_is_one_line(run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(RenderError, match=r"MUJOCO_GL=no-such-backend.*apt-get install libosmesa6") as err:
        record_video(run_dir, tmp_path / "fail.mp4", width=W, height=H, max_steps=2, quiet=True)
    assert isinstance(err.value, TD3Error) and "\n" not in str(err.value)
    assert not list(tmp_path.iterdir()), "nothing may be left behind"


def _break_renderer(monkeypatch: pytest.MonkeyPatch, library_present: bool) -> None:
    """MuJoCo's renderer raises what it raises without libOSMesa; the library looks present or not."""
    from gymnasium.envs.mujoco import mujoco_rendering

    import td3.use.video

    def no_osmesa(self: object, *args: object, **kwargs: object) -> None:
        raise ImportError("Unable to load OpenGL library\nlibOSMesa.so: cannot open shared object file")

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(mujoco_rendering.MujocoRenderer, "render", no_osmesa)
    monkeypatch.setattr(td3.use.video, "_loadable", lambda short: library_present)


@pytest.mark.needs_render
def test_render_failure_says_what_to_install(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A renderer that is installed but fails: its error, in one line, with what to install."""
    _break_renderer(monkeypatch, library_present=True)
    out = tmp_path / "new_dir" / "fail.mp4"
    with pytest.raises(RenderError, match=r"needs OSMesa: apt-get install libosmesa6 libgl1") as err:
        record_video(run_dir, out, width=W, height=H, max_steps=2, quiet=True)
    assert "\n" not in str(err.value) and "libOSMesa.so" in str(err.value)
    assert not list(tmp_path.iterdir()), "nothing may be left behind"


def test_missing_renderer_is_named_with_its_install(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without libOSMesa the error says it is missing and how to install it, not what broke inside."""
    _break_renderer(monkeypatch, library_present=False)
    with pytest.raises(RenderError) as err:
        record_video(run_dir, tmp_path / "fail.mp4", width=W, height=H, max_steps=2, quiet=True)
    assert str(err.value) == (
        f"cannot render {ENV}: headless rendering needs the OSMesa library, which is not installed: "
        "apt-get install libosmesa6 libgl1 (Debian/Ubuntu)"
    )
    assert not list(tmp_path.iterdir()), "nothing may be left behind"


def test_train_without_renderer_finishes_with_one_note(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """td3 train on a machine that cannot render: exit 0, checkpoint, eval.csv and curve.png; one note."""
    from typer.testing import CliRunner

    from td3.cli import app

    _break_renderer(monkeypatch, library_present=False)
    out = tmp_path / "run"
    sets = ["--set", "hidden_sizes=16,16", "--set", "start_steps=100", "--set", "batch_size=32"]
    sets += ["--set", "eval_every=150", "--set", "eval_episodes=1"]
    result = CliRunner().invoke(app, ["train", ENV, "--steps", "300", "--out", str(out), *sets])
    assert result.exit_code == 0, result.output
    assert (out / "curve.png").is_file() and (out / "checkpoints" / "latest").is_file()
    assert [r.split(",")[0] for r in (out / "eval.csv").read_text().splitlines()] == [
        "step",
        "0",
        "150",
        "300",
    ]
    assert json.loads((out / "status.json").read_text())["status"] == "complete"
    assert not (out / "video.mp4").exists() and not list(out.glob(".*tmp*"))
    notes = [line for line in result.stderr.splitlines() if line.startswith("td3: note:")]
    assert notes == [
        f"td3: note: no video made: cannot render {ENV}: headless rendering needs the OSMesa library, "
        f"which is not installed: apt-get install libosmesa6 libgl1 (Debian/Ubuntu); then: td3 video {out}"
    ]


def test_custom_env_and_bad_sizes(run_dir: Path, tmp_path: Path) -> None:
    custom = tmp_path / "custom"
    custom.mkdir()
    record = json.loads((run_dir / "config.json").read_text())
    (custom / "config.json").write_text(json.dumps({**record, "env_id": None, "env_name": "MyEnv"}))
    with pytest.raises(EnvError, match="custom env") as err:
        record_video(custom)
    assert "\n" not in str(err.value)

    with pytest.raises(ConfigError, match="even"):
        record_video(run_dir, tmp_path / "odd.mp4", width=161, height=120)
    with pytest.raises(ConfigError, match="max_steps"):
        record_video(run_dir, tmp_path / "zero.mp4", max_steps=0)
    assert not (tmp_path / "odd.mp4").exists()


def test_make_env_kwargs() -> None:
    env = make_env(ENV, make_kwargs={"width": 64, "height": 48, "render_mode": "rgb_array"})
    assert (env.unwrapped.width, env.unwrapped.height) == (64, 48)
    env.close()
    with pytest.raises(EnvError, match="make_kwargs only apply to an env id"):
        make_env(gym.make("Pendulum-v1"), make_kwargs={"width": 64})


def test_missing_run_dir(tmp_path: Path) -> None:
    with pytest.raises(td3.RunDirError, match="does not exist"):
        record_video(tmp_path / "nope")


@pytest.mark.needs_render
def test_video_command_with_strip(run_dir: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from td3.cli import app

    out, strip = tmp_path / "v.mp4", tmp_path / "s.png"
    args = ["video", str(run_dir), "--width", "160", "--height", "120", "--max-steps", "9"]
    result = CliRunner().invoke(app, [*args, "--out", str(out), "--strip", str(strip)])
    assert result.exit_code == 0, result.output
    assert decode(out).shape == (10, 120, 160, 3)
    assert decode_png(strip).shape == (120, 6 * 160, 3)
