"""td3 train --logger wandb, in W&B's offline mode: what the run's offline files hold, read back.

W&B keeps an offline run in one binary file, DIR/wandb/offline-run-*/run-<id>.wandb: LevelDB's log
format (32 KiB blocks of records with a CRC-32, length and type; full, or first/middle/last pieces)
behind a 7-byte header, each record one ``wandb_internal_pb2.Record`` protobuf. wandb ships no Python
reader of it any more, so ``records`` below reads it, checking every CRC, with wandb's own protobuf
classes; a format change in wandb shows here as a failed CRC or header check, not as silence.
"""

from __future__ import annotations

import csv
import json
import os
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tiny_pendulum import FIELDS, STEPS, eval_rows

import td3
from td3.training.lifecycle import Hooks

pytestmark = pytest.mark.needs_module("wandb", 'the extra: pip install -e ".[wandb]"')

SETS = [
    x
    for k, v in FIELDS.items()
    for x in ("--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}")
]


def records(wandb_file: Path) -> list[Any]:
    """Every record of an offline .wandb file, in order (wandb_internal_pb2.Record)."""
    from wandb.proto import wandb_internal_pb2

    data = wandb_file.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic, version) == (b":W&B", 0xBEE1, 0), "not the .wandb format this reader knows"
    block, pos, pieces, out = 32768, 7, b"", []
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a record header is zero padding
            pos += left
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if (crc, length, kind) == (0, 0, 0):
            pos += left
            continue
        chunk = data[pos + 7 : pos + 7 + length]
        assert zlib.crc32(chunk, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF == crc, f"bad CRC at byte {pos}"
        pos += 7 + length
        pieces = chunk if kind in (1, 2) else pieces + chunk  # 1 full, 2 first, 3 middle, 4 last
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pieces)
            out.append(record)
    return out


def _key(item: Any) -> str:
    return item.key or "/".join(item.nested_key)


def offline_runs(run_dir: Path) -> list[Path]:
    return sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb"))


def complete_records(wandb_file: Path, wait_s: float = 120.0) -> list[Any]:
    """The records once the file ends with the run's exit record. wandb's own process writes the file,
    and may still be writing it when ``finish()`` has returned (seen in CI under load: the media's
    history record not yet there)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            found = records(wandb_file)
        except (AssertionError, struct.error):  # a record half written: its CRC does not match yet
            found = []
        if found and found[-1].WhichOneof("record_type") == "exit":
            return found
        assert time.monotonic() < deadline, f"{wandb_file} has no exit record after {wait_s} s"
        time.sleep(0.2)


def read_offline(wandb_file: Path) -> dict[str, Any]:
    """The run's config (from its run record), its history rows and its summary, decoded from JSON."""
    config: dict[str, Any] = {}
    history: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    for r in complete_records(wandb_file):
        kind = r.WhichOneof("record_type")
        if kind == "run":
            config.update({_key(i): json.loads(i.value_json) for i in r.run.config.update})
        elif kind == "config":
            config.update({_key(i): json.loads(i.value_json) for i in r.config.update})
        elif kind == "history":
            history.append({_key(i): json.loads(i.value_json) for i in r.history.item})
        elif kind == "summary":
            summary.update({_key(i): json.loads(i.value_json) for i in r.summary.update})
    return {"config": config, "history": history, "summary": summary}


def td3_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    return subprocess.run(
        [sys.executable, "-m", "td3.cli", "train", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def evals(run_dir: Path) -> list[tuple[int, float]]:
    with open(run_dir / "eval.csv", newline="") as f:
        return [(int(r["step"]), float(r["return_mean"])) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def logged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Pendulum-v1 run to 900 steps with --logger wandb, then resumed to 1200 with it again."""
    run = tmp_path_factory.mktemp("wandb") / "run"
    done = td3_cli(
        "Pendulum-v1", *SETS, "--steps", "900", "--out", str(run), "--logger", "wandb", "--no-video", "-q"
    )
    assert done.returncode == 0, done.stderr
    more = td3_cli("--resume", str(run), "--steps", str(STEPS), "--logger", "wandb", "--no-video", "-q")
    assert more.returncode == 0, more.stderr
    return run


def test_the_offline_files_hold_the_config_every_evaluation_and_the_final_one(logged: Path) -> None:
    first, second = (read_offline(f) for f in offline_runs(logged))
    record = json.loads((logged / "config.json").read_text())
    # The config: config.json as it is (the settings, seed, env, versions).
    assert first["config"]["config"] == record["config"] and first["config"]["seed"] == 0
    assert first["config"]["env_id"] == "Pendulum-v1" and first["config"]["steps"] == 900
    # Every evaluation, at its env step, equal to eval.csv's (which keeps 6 significant digits).
    logged_evals = [
        (h["env_step"], h["eval/return_mean"])
        for run in (first, second)
        for h in run["history"]
        if "eval/return_mean" in h
    ]
    assert [s for s, _ in logged_evals] == [s for s, _ in evals(logged)] == [0, 300, 600, 900, 1200]
    for (_, mean), (_, in_csv) in zip(logged_evals, evals(logged), strict=True):
        assert mean == pytest.approx(in_csv, rel=1e-5, abs=1e-4)
    # The final evaluation is the summary of the resumed W&B run, the same run: one id, kept in wandb.json.
    assert second["summary"]["eval/return_mean"] == pytest.approx(evals(logged)[-1][1], rel=1e-5)
    assert second["summary"]["env_step"] == STEPS and second["summary"]["resumed_at"] == 900
    run_id = json.loads((logged / "wandb.json").read_text())["id"]
    assert [f.name for f in offline_runs(logged)] == [f"run-{run_id}.wandb"] * 2
    # The same training scalars as TensorBoard's, every log_every (losses once updates have begun).
    logs = [h for run in (first, second) for h in run["history"]]
    assert [h["env_step"] for h in logs if "perf/steps_per_s" in h] == [300, 600, 900, 1200]
    assert [h["env_step"] for h in logs if "losses/critic_loss" in h] == [600, 900, 1200]
    assert [h["env_step"] for h in logs if "train/episode_return" in h] == list(range(200, 1201, 200))
    curves = [h for h in second["history"] if "curve/_type" in h]  # a media entry's fields, flattened
    assert len(curves) == 1 and curves[0]["curve/_type"] == "image-file" and curves[0]["env_step"] == STEPS
    assert list(logged.glob("wandb/offline-run-*/files/media/images/curve_*.png"))


def test_the_run_directory_is_the_same_with_and_without_wandb(logged: Path, tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    td3.train("Pendulum-v1", td3.TD3Config(**FIELDS), steps=900, seed=0, out=plain, progress=False)
    td3.resume(plain, steps=STEPS, progress=False)
    assert eval_rows(plain) == eval_rows(logged)


def test_the_video_goes_to_wandb_with_the_curve(tmp_path: Path) -> None:
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from td3.store.wandb_log import WandbMirror

    os.environ.setdefault("WANDB_MODE", "offline")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    plt.plot([0, 1]), plt.savefig(run_dir / "curve.png"), plt.close()
    frames = np.zeros((8, 64, 64, 3), np.uint8) + np.arange(8, dtype=np.uint8)[:, None, None, None] * 30
    imageio.mimwrite(run_dir / "video.mp4", list(frames), fps=8)
    mirror = WandbMirror(project="td3-test")
    mirror.start(run_dir, {"env_name": "Toy", "config": {"algorithm": "td3"}, "seed": 3}, None)
    mirror.log(10, {"eval/return_mean": -1.5})
    mirror.finish()
    (wandb_file,) = offline_runs(run_dir)
    run = read_offline(wandb_file)
    media = [h for h in run["history"] if "video/_type" in h]
    assert len(media) == 1 and media[0]["video/_type"] == "video-file" and media[0]["env_step"] == 10
    assert media[0]["curve/_type"] == "image-file"
    assert list(run_dir.glob("wandb/offline-run-*/files/media/videos/video_*.mp4"))
    assert run["config"]["seed"] == 3 and run["summary"]["eval/return_mean"] == -1.5


def test_a_mirror_that_fails_is_dropped_with_one_line_and_the_run_goes_on(tmp_path: Path, capsys) -> None:
    class Broken:
        def __init__(self) -> None:
            self.calls = 0

        def start(self, run_dir: Path, record: dict[str, Any], resume_step: int | None) -> None:
            pass

        def log(self, step: int, values: dict[str, float]) -> None:
            self.calls += 1
            raise ConnectionError("the network went away\nmore lines")

    class Refused(Broken):
        def start(self, run_dir: Path, record: dict[str, Any], resume_step: int | None) -> None:
            raise PermissionError("api_key not configured")

    broken, refused = Broken(), Refused()
    run = tmp_path / "run"
    config = td3.TD3Config(**{**FIELDS, "checkpoint_every": 0})
    td3.train(
        "Pendulum-v1",
        config,
        steps=600,
        seed=0,
        out=run,
        progress=False,
        hooks=Hooks(mirrors=(broken, refused)),
    )
    plain = tmp_path / "plain"
    td3.train("Pendulum-v1", config, steps=600, seed=0, out=plain, progress=False)
    assert (
        eval_rows(run) == eval_rows(plain)
        and json.loads((run / "status.json").read_text())["status"] == "complete"
    )
    assert broken.calls == 1 and refused.calls == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("td3: note:")]
    then = "; the run goes on and its files are complete"
    assert notes == [
        f"td3: note: Refused stopped (PermissionError: api_key not configured){then}",
        f"td3: note: Broken stopped (ConnectionError: the network went away){then}",
    ]


def test_bad_logger_and_missing_extra_are_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = td3_cli("Pendulum-v1", "--steps", "10", "--out", str(tmp_path / "r"), "--logger", "mlflow")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines() == [
        "td3: error: --logger must be one of tensorboard, wandb, got 'mlflow'"
    ]
    assert not (tmp_path / "r").exists()
    from td3.errors import ConfigError
    from td3.store import wandb_log

    monkeypatch.setitem(sys.modules, "wandb", None)
    with pytest.raises(
        ConfigError, match=r'--logger wandb needs the wandb package: pip install -e "\.\[wandb\]"'
    ):
        wandb_log.WandbMirror()
