"""Weights & Biases as a mirror of a run's logs: ``td3 train --logger wandb`` (the extra ``.[wandb]``).

The run directory stays the record (eval.csv, episodes.csv, TensorBoard, checkpoints); W&B gets a copy
of every scalar, the run's config.json as its config, and at the end the learning curve and the video.
W&B's own settings come from its environment variables: ``WANDB_MODE=offline`` keeps everything in
DIR/wandb/ for a later ``wandb sync`` (no account, no network), ``WANDB_ENTITY`` picks the team.

The x-axis of every chart is ``env_step``, not W&B's own step counter: a resumed run continues the same
W&B run (its id is kept in DIR/wandb.json) and logs again the steps between the checkpoint and the
interruption, which W&B would refuse under its own counter; such steps then appear twice in W&B (the
run directory keeps one copy, as TensorBoard does).
"""

from __future__ import annotations

import json
import secrets
import sys
from pathlib import Path
from typing import Any

from td3.errors import ConfigError, RunDirError
from td3.store import rundir

ID_FILE = "wandb.json"
INSTALL = 'pip install -e ".[wandb]"'


def _import_wandb() -> Any:
    try:
        import wandb
    except ImportError:
        raise ConfigError(f"--logger wandb needs the wandb package: {INSTALL}") from None
    return wandb


class WandbMirror:
    """A td3.store.logs.Mirror that logs to one W&B run per run directory; ``finish`` closes it.

    ``project`` (default "td3") and ``entity`` (default: W&B's, or WANDB_ENTITY) name where the run goes.
    """

    def __init__(self, project: str = "td3", entity: str | None = None) -> None:
        self.wandb = _import_wandb()  # a missing extra is one line before anything starts
        self.project, self.entity = project, entity
        self.run: Any = None
        self.run_dir: Path | None = None
        self.last_step = 0

    def start(self, run_dir: Path, record: dict[str, Any], resume_step: int | None) -> None:
        """Open the run directory's W&B run: a new one, or on resume the one its wandb.json names."""
        wandb = self.wandb
        ids = run_dir / ID_FILE
        run_id = None
        if ids.is_file():
            try:
                run_id = json.loads(rundir.read_small(ids, 4096))["id"]
            except (RunDirError, OSError, ValueError, KeyError, TypeError):
                run_id = None
            if not (isinstance(run_id, str) and run_id.isalnum() and len(run_id) <= 64):
                run_id = None  # a damaged file: a new W&B run rather than a wrong one
        if run_id is None:
            run_id = secrets.token_hex(4)
            rundir.write_json_atomic(ids, {"id": run_id, "project": self.project})
        self.run = wandb.init(
            project=self.project,
            entity=self.entity,
            id=run_id,
            name=run_dir.name,
            group=str(record.get("env_name")),
            job_type=str(record.get("config", {}).get("algorithm", "td3")),
            config=record,
            dir=str(run_dir),
            resume="allow",
            settings=wandb.Settings(console="off", silent=True),
        )
        self.run.define_metric("env_step")
        self.run.define_metric("*", step_metric="env_step")
        self.run_dir = run_dir
        if resume_step is not None:
            self.run.log({"env_step": resume_step, "resumed_at": resume_step})

    def log(self, step: int, values: dict[str, float]) -> None:
        """The scalars of env step ``step``, with ``env_step`` as their x-axis."""
        if self.run is not None and values:
            self.run.log({"env_step": step, **values})
            self.last_step = step

    def finish(self, exit_code: int = 0) -> None:
        """Add DIR's curve.png and video.mp4 where they exist, then close the W&B run (once)."""
        if self.run is None:
            return
        run, self.run = self.run, None
        try:
            if exit_code == 0 and self.run_dir is not None:
                media: dict[str, Any] = {}
                curve, video = self.run_dir / "curve.png", self.run_dir / "video.mp4"
                if curve.is_file():
                    media["curve"] = self.wandb.Image(str(curve))
                if video.is_file():
                    media["video"] = self.wandb.Video(str(video), format="mp4")
                if media:
                    run.log({"env_step": self.last_step, **media})
        except Exception as err:  # the media are a copy too: the run's own files are complete
            print(f"td3: note: W&B did not take the curve or video ({err})", file=sys.stderr, flush=True)
        finally:
            run.finish(exit_code=exit_code)
