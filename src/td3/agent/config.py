"""TD3Config, the presets, and validation whose errors say the fix.

Field defaults are the `fujimoto` preset: the authors' current public code. Every field is documented
in its ``metadata["help"]``; ``td3 train --help`` prints those lines, so they are the CLI's documentation.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from td3.errors import ConfigError

MATMUL_DTYPES = ("float32", "bfloat16", "auto")
_MAY_BE_EMPTY = ("actor_hidden_sizes", "critic_hidden_sizes")  # empty = hidden_sizes


def _f(default: Any, help: str) -> Any:
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class TD3Config:
    """Every setting of a TD3 run. Frozen; validated on construction."""

    hidden_sizes: tuple[int, ...] = _f((256, 256), "hidden layer widths of actor and critics (ReLU)")
    actor_lr: float = _f(3e-4, "Adam learning rate of the actor")
    critic_lr: float = _f(3e-4, "Adam learning rate of the critics")
    batch_size: int = _f(256, "mini-batch size sampled uniformly from replay (step 4)")
    buffer_size: int = _f(1_000_000, "replay capacity in transitions (step 1)")
    start_steps: int = _f(25_000, "initial steps of uniform random actions; updates start after them")
    expl_noise: float = _f(0.1, "std of Gaussian exploration noise, in [-1, 1] action units")
    policy_noise: float = _f(0.2, "std of target policy smoothing noise (step 6); 0 disables smoothing")
    noise_clip: float = _f(0.5, "clip of the target smoothing noise (step 6)")
    num_critics: int = _f(2, "critics trained and min-ed in the target (step 8); 1 = no clipped double-Q")
    policy_delay: int = _f(2, "critic updates per actor and target update (steps 13-15); 1 = no delay")
    tau: float = _f(0.005, "Polyak rate of the target networks (steps 14-15), in (0, 1]")
    gamma: float = _f(0.99, "discount factor (step 9), in [0, 1]")
    eval_every: int = _f(5_000, "env steps between deterministic evaluations")
    eval_episodes: int = _f(10, "episodes per evaluation")
    checkpoint_every: int = _f(50_000, "env steps between checkpoints (0 = only at the end and on stop)")
    log_every: int = _f(1_000, "env steps between TensorBoard scalars and plain log lines")
    matmul_dtype: str = _f(
        "float32",
        "matmul input precision: float32, bfloat16 (mixed precision; params and sums stay float32), or "
        "auto (bfloat16 on a GPU or a CPU with bfloat16 matrix instructions, else float32; config.json "
        "records the one used)",
    )
    update_every: int = _f(
        1,
        "updates in rounds: every N env steps, N updates in one call (Spinning Up's update_every); "
        "1 = the paper's update after each step",
    )
    overlap_updates: bool = _f(
        False,
        "with update_every > 1: collect the next round's steps while this round's updates run, "
        "exploring with the actor one round older",
    )
    num_envs: int = _f(
        1, "envs stepped in parallel by the vectorized loop (playground:TASK); the classic loop takes 1"
    )
    updates_per_step: int = _f(
        1, "vectorized loop: updates after each step of all num_envs envs (FastTD3 uses 2)"
    )
    n_step: int = _f(
        1,
        "vectorized loop: n-step returns that stop at episode ends, bootstrapping with gamma^k for the "
        "true k; 1 = the paper's one-step target",
    )
    actor_hidden_sizes: tuple[int, ...] = _f(
        (), "the actor's hidden widths, e.g. 512x256x128; empty = hidden_sizes"
    )
    critic_hidden_sizes: tuple[int, ...] = _f(
        (), "each critic's hidden widths, e.g. 1024x512x256; empty = hidden_sizes"
    )
    weight_decay: float = _f(
        0.0, "decoupled weight decay of actor and critics (AdamW); 0 = Adam, as in the paper"
    )
    critic_atoms: int = _f(
        0,
        "0 = scalar critics (the paper); N >= 2 = distributional critics (C51) with N atoms evenly "
        "on [v_min, v_max], as in FastTD3",
    )
    v_min: float = _f(-10.0, "C51 critics: the lowest return on the support")
    v_max: float = _f(10.0, "C51 critics: the highest return on the support")
    expl_noise_max: float = _f(
        0.0,
        "vectorized loop: > 0 gives each env its own exploration std, drawn uniformly from "
        "[expl_noise, expl_noise_max] and redrawn when its episode ends (FastTD3); 0 = expl_noise for all",
    )
    normalize_obs: bool = _f(
        False,
        "feed actor and critics observations standardized by running statistics of every observation "
        "collected (saved in checkpoints and used by evaluation, td3 eval, video and export)",
    )
    obs_clip: float = _f(
        0.0,
        "with normalize_obs: clip each standardized observation to [-obs_clip, obs_clip] "
        "(Plappert et al. 2018: 5); 0 = no clip",
    )
    her_strategy: str = _f(
        "none",
        "Hindsight Experience Replay on a goal env (Andrychowicz et al. 2017): future, final or episode "
        "relabels sampled transitions with a goal achieved later in / at the end of / anywhere in their "
        "episode, the reward recomputed by the env's compute_reward; none = plain replay",
    )
    her_k: int = _f(
        4, "HER: relabeled goals per real one; k / (k + 1) of every mini-batch is relabeled (4: 80%)"
    )
    random_action_prob: float = _f(
        0.0,
        "after start_steps: probability that an env step takes a uniform random action instead of the "
        "noisy actor's (Plappert et al. 2018: 0.3); 0 = the paper's exploration",
    )
    action_l2: float = _f(
        0.0,
        "step 13: the actor's loss adds action_l2 * mean(pi(s)^2), a penalty on actions in [-1, 1] "
        "(Plappert et al. 2018: 1.0); 0 = the paper's loss",
    )
    clip_target: bool = _f(
        False,
        "step 9: clip the Bellman target to [-1/(1-gamma), 0], the returns that rewards in [-1, 0] "
        "allow (Plappert et al. 2018, for sparse -1/0 rewards)",
    )
    updates_per_round: int = _f(
        0,
        "with update_every > 1: updates in each round (Plappert et al. 2018: 40 every 2 episodes of 50 "
        "steps); 0 = update_every, one update per env step",
    )
    algorithm: str = _f(
        "td3", "the learner: td3, or td7 (TD3 plus SALE, LAP, hard target copies, policy checkpoints)"
    )
    sale: bool = _f(True, "td7: SALE, the state and state-action embeddings that actor and critics read")
    lap: bool = _f(True, "td7: LAP, prioritized replay with its Huber loss; false = uniform replay, MSE")
    value_clip: bool = _f(
        True, "td7: clip the target's bootstrap value to the range of targets seen up to the last copy"
    )
    policy_checkpoints: bool = _f(
        True,
        "td7: train in a burst at each episode's end and act, evaluate and export with the checkpoint "
        "policy, the one with the best minimum return over its assessment episodes",
    )
    target_update_rate: int = _f(
        250, "td7: updates between hard copies of the targets (actor, critics, encoders)"
    )
    zs_dim: int = _f(256, "td7: width of the embeddings z_s and z_sa")
    encoder_hidden: int = _f(256, "td7: hidden width of the encoders f and g (ELU)")
    encoder_lr: float = _f(3e-4, "td7: Adam learning rate of the encoder")
    lap_alpha: float = _f(0.4, "td7: LAP's exponent: priority = max(|TD error|, min_priority)^alpha")
    lap_min_priority: float = _f(1.0, "td7: LAP's floor of the priority and the Huber loss's threshold")
    checkpoint_episodes: int = _f(
        20, "td7: assessment episodes of each policy once checkpoint_after updates are done (1 before)"
    )
    checkpoint_after: int = _f(
        750_000, "td7: updates after which assessments use checkpoint_episodes episodes"
    )
    checkpoint_reset_weight: float = _f(
        0.9, "td7: the best minimum return is scaled by this once checkpoint_after updates are done"
    )

    def __post_init__(self) -> None:
        _check_types(self)
        _check_ranges(self)

    @property
    def actor_sizes(self) -> tuple[int, ...]:
        """The actor's hidden widths in use."""
        return self.actor_hidden_sizes or self.hidden_sizes

    @property
    def critic_sizes(self) -> tuple[int, ...]:
        """Each critic's hidden widths in use."""
        return self.critic_hidden_sizes or self.hidden_sizes

    def replace(self, **changes: Any) -> TD3Config:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def round_updates(self) -> int:
        """Updates in each round of update_every env steps."""
        return self.updates_per_round or self.update_every

    def resolved(self) -> TD3Config:
        """This config as a run uses it: ``matmul_dtype="auto"`` replaced by the dtype this machine gets."""
        if self.matmul_dtype != "auto":
            return self
        from td3.agent.networks import auto_matmul_dtype  # imports JAX: only when asked

        return self.replace(matmul_dtype=auto_matmul_dtype())

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-ready values (layer sizes as lists), as config.json records them."""
        out = dataclasses.asdict(self)
        for name in ("hidden_sizes", *_MAY_BE_EMPTY):
            out[name] = list(getattr(self, name))
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TD3Config:
        """The config ``to_dict`` gave (config.json's), validated; ConfigError names any unknown field."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown config field(s) {unknown}; known fields: {sorted(names)}")
        data = dict(data)
        for name in ("hidden_sizes", *_MAY_BE_EMPTY):
            if name in data and isinstance(data[name], list):
                data[name] = tuple(data[name])
        return cls(**data)


def _type_name(tp: Any) -> str:
    """How an error message names a field's type; the only other field type is tuple[int, ...]."""
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    return names.get(tp, "a comma-separated list of integers")


def _check_types(cfg: TD3Config) -> None:
    hints = typing.get_type_hints(TD3Config)
    for f in dataclasses.fields(cfg):
        value, tp = getattr(cfg, f.name), hints[f.name]
        if tp is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if ok:
                try:
                    object.__setattr__(cfg, f.name, float(value))
                except OverflowError:  # an integer beyond any float (config.json can hold one)
                    ok = False
        elif tp is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif tp is str:
            ok = isinstance(value, str)
        elif tp is bool:
            ok = isinstance(value, bool)
        elif typing.get_origin(tp) is tuple:
            ok = (
                isinstance(value, tuple)
                and (len(value) > 0 or f.name in _MAY_BE_EMPTY)
                and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
            )
        else:  # pragma: no cover - every field is covered above
            ok = True
        if not ok:
            raise ConfigError(f"{f.name} must be {_type_name(tp)}, got {value!r}")


ALGORITHMS = ("td3", "td7")
# TD7's fields, with the values a td3 run must leave them at (their defaults: TD7's own settings).
TD7_FIELDS = (
    "sale",
    "lap",
    "value_clip",
    "policy_checkpoints",
    "target_update_rate",
    "zs_dim",
    "encoder_hidden",
    "encoder_lr",
    "lap_alpha",
    "lap_min_priority",
    "checkpoint_episodes",
    "checkpoint_after",
    "checkpoint_reset_weight",
)


def _check_ranges(c: TD3Config) -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(msg)

    need(c.algorithm in ALGORITHMS, f"algorithm must be one of {', '.join(ALGORITHMS)}, got {c.algorithm!r}")
    if c.algorithm == "td3":
        defaults = {f.name: f.default for f in dataclasses.fields(TD3Config)}
        changed = [k for k in TD7_FIELDS if getattr(c, k) != defaults[k]]
        need(not changed, f"{', '.join(changed)} is a td7 setting: add --set algorithm=td7 (or --preset td7)")
    else:
        _check_td7(c, need)

    for name in ("actor_lr", "critic_lr", "tau", "gamma", "expl_noise", "policy_noise", "noise_clip"):
        need(math.isfinite(getattr(c, name)), f"{name} must be a finite number, got {getattr(c, name)}")
    need(all(h >= 1 for h in c.hidden_sizes), f"hidden_sizes must be positive, got {c.hidden_sizes}")
    need(c.actor_lr > 0, f"actor_lr must be > 0, got {c.actor_lr}")
    need(c.critic_lr > 0, f"critic_lr must be > 0, got {c.critic_lr}")
    need(c.batch_size >= 1, f"batch_size must be >= 1, got {c.batch_size}")
    need(c.buffer_size >= 1, f"buffer_size must be >= 1, got {c.buffer_size}")
    need(
        c.batch_size <= c.buffer_size,
        f"batch_size ({c.batch_size}) must be <= buffer_size ({c.buffer_size}); "
        "lower batch_size or raise buffer_size",
    )
    need(c.start_steps >= 0, f"start_steps must be >= 0, got {c.start_steps}")
    need(c.expl_noise >= 0, f"expl_noise must be >= 0, got {c.expl_noise}")
    need(c.policy_noise >= 0, f"policy_noise must be >= 0, got {c.policy_noise}")
    need(c.noise_clip >= 0, f"noise_clip must be >= 0, got {c.noise_clip}")
    need(c.num_critics in (1, 2), f"num_critics must be 1 or 2, got {c.num_critics}")
    need(c.policy_delay >= 1, f"policy_delay must be >= 1, got {c.policy_delay}")
    need(0 < c.tau <= 1, f"tau must be in (0, 1], got {c.tau}")
    need(0 <= c.gamma <= 1, f"gamma must be in [0, 1], got {c.gamma}")
    need(c.eval_every >= 1, f"eval_every must be >= 1, got {c.eval_every}")
    need(c.eval_episodes >= 1, f"eval_episodes must be >= 1, got {c.eval_episodes}")
    need(c.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {c.checkpoint_every}")
    need(c.log_every >= 1, f"log_every must be >= 1, got {c.log_every}")
    need(
        c.matmul_dtype in MATMUL_DTYPES,
        f"matmul_dtype must be one of {', '.join(MATMUL_DTYPES)}, got {c.matmul_dtype!r}",
    )
    need(c.update_every >= 1, f"update_every must be >= 1, got {c.update_every}")
    need(
        c.update_every > 1 or not c.overlap_updates,
        "overlap_updates needs rounds of updates to overlap: set update_every > 1 too (e.g. 10)",
    )
    need(c.num_envs >= 1, f"num_envs must be >= 1, got {c.num_envs}")
    need(
        c.num_envs <= c.buffer_size,
        f"num_envs ({c.num_envs}) must be <= buffer_size ({c.buffer_size}): one step of all envs fills "
        "num_envs rows; raise buffer_size",
    )
    need(c.updates_per_step >= 1, f"updates_per_step must be >= 1, got {c.updates_per_step}")
    need(c.n_step >= 1, f"n_step must be >= 1, got {c.n_step}")
    _check_goal_recipe(c, need)
    for name in ("actor_hidden_sizes", "critic_hidden_sizes"):
        need(all(h >= 1 for h in getattr(c, name)), f"{name} must be positive, got {getattr(c, name)}")
    for name in ("weight_decay", "v_min", "v_max", "expl_noise_max"):
        need(math.isfinite(getattr(c, name)), f"{name} must be a finite number, got {getattr(c, name)}")
    need(c.weight_decay >= 0, f"weight_decay must be >= 0, got {c.weight_decay}")
    need(
        c.critic_atoms == 0 or c.critic_atoms >= 2,
        f"critic_atoms must be 0 (scalar critics) or >= 2, got {c.critic_atoms}",
    )
    need(c.v_min < c.v_max, f"v_min ({c.v_min}) must be below v_max ({c.v_max})")
    need(
        c.expl_noise_max == 0 or c.expl_noise_max >= c.expl_noise,
        f"expl_noise_max ({c.expl_noise_max}) must be 0 or >= expl_noise ({c.expl_noise}): "
        "each env's std is drawn from [expl_noise, expl_noise_max]",
    )


HER_STRATEGIES = ("none", "future", "final", "episode")


def _check_goal_recipe(c: TD3Config, need: Any) -> None:
    """The settings of goal-conditioned tasks (HER, Plappert et al.'s recipe): each in range."""
    need(
        c.her_strategy in HER_STRATEGIES,
        f"her_strategy must be one of {', '.join(HER_STRATEGIES)}, got {c.her_strategy!r}",
    )
    need(c.her_k >= 1, f"her_k must be >= 1 (relabeled goals per real one), got {c.her_k}")
    for name in ("obs_clip", "random_action_prob", "action_l2"):
        need(math.isfinite(getattr(c, name)), f"{name} must be a finite number, got {getattr(c, name)}")
    need(c.obs_clip >= 0, f"obs_clip must be >= 0 (0 = no clip), got {c.obs_clip}")
    need(
        c.obs_clip == 0 or c.normalize_obs, "obs_clip clips standardized observations: set normalize_obs=true"
    )
    need(0 <= c.random_action_prob <= 1, f"random_action_prob must be in [0, 1], got {c.random_action_prob}")
    need(c.action_l2 >= 0, f"action_l2 must be >= 0, got {c.action_l2}")
    need(
        not c.clip_target or c.gamma < 1,
        "clip_target clips to [-1/(1-gamma), 0], which needs gamma < 1",
    )
    need(
        not (c.clip_target and c.critic_atoms),
        "clip_target is for scalar critics; C51 critics (critic_atoms) clip to [v_min, v_max] already",
    )
    need(c.updates_per_round >= 0, f"updates_per_round must be >= 0, got {c.updates_per_round}")
    need(
        c.updates_per_round == 0 or c.update_every > 1,
        "updates_per_round sets the updates of a round of update_every env steps: set update_every > 1 "
        "too (the her preset: update_every=100, updates_per_round=40)",
    )


def _check_td7(c: TD3Config, need: Any) -> None:
    """What TD7 (algorithm=td7) takes: its own fields in range, and none of the recipes it does not have."""
    for name in ("encoder_lr", "lap_alpha", "lap_min_priority", "checkpoint_reset_weight"):
        need(math.isfinite(getattr(c, name)), f"{name} must be a finite number, got {getattr(c, name)}")
    need(c.encoder_lr > 0, f"encoder_lr must be > 0, got {c.encoder_lr}")
    need(c.target_update_rate >= 1, f"target_update_rate must be >= 1, got {c.target_update_rate}")
    need(c.zs_dim >= 1 and c.encoder_hidden >= 1, "zs_dim and encoder_hidden must be >= 1")
    need(c.lap_alpha >= 0, f"lap_alpha must be >= 0, got {c.lap_alpha}")
    need(c.lap_min_priority > 0, f"lap_min_priority must be > 0, got {c.lap_min_priority}")
    need(c.checkpoint_episodes >= 1, f"checkpoint_episodes must be >= 1, got {c.checkpoint_episodes}")
    need(c.checkpoint_after >= 0, f"checkpoint_after must be >= 0, got {c.checkpoint_after}")
    need(
        0 < c.checkpoint_reset_weight <= 1,
        f"checkpoint_reset_weight must be in (0, 1], got {c.checkpoint_reset_weight}",
    )
    # TD7's actor and critics each read one width (the authors' actor_hdim and critic_hdim): two hidden
    # layers of it. Other shapes would be built as that width twice, so they are refused.
    for name, sizes in (
        ("hidden_sizes", c.hidden_sizes),
        ("actor_hidden_sizes", c.actor_sizes),
        ("critic_hidden_sizes", c.critic_sizes),
    ):
        need(
            len(sizes) == 2 and sizes[0] == sizes[1],
            "td7's actor and critics each have two hidden layers of one width (TD7's architecture): "
            f"{name}=W,W such as 256,256, got {','.join(map(str, sizes))}",
        )
    unsupported = {
        "num_critics": 2,
        "update_every": 1,
        "overlap_updates": False,
        "critic_atoms": 0,
        "weight_decay": 0.0,
        "normalize_obs": False,
        "num_envs": 1,
        "updates_per_step": 1,
        "n_step": 1,
        "expl_noise_max": 0.0,
        "her_strategy": "none",
        "random_action_prob": 0.0,
        "action_l2": 0.0,
        "clip_target": False,
        "updates_per_round": 0,
    }
    used = [f"{k}={getattr(c, k)}" for k, off in unsupported.items() if getattr(c, k) != off]
    need(not used, f"{', '.join(used)} is not part of td7; leave it at its default with algorithm=td7")


# The paper uses 1,000 random steps on these three small tasks (Fujimoto et al. 2018, appendix).
_PAPER_SHORT_START = ("InvertedPendulum", "InvertedDoublePendulum", "Reacher")
# Classic-control tasks (not in the paper) learn within ~20k steps, less than the 25k random steps of the
# MuJoCo presets; every preset starts learning on them after 1,000 random steps instead.
_CLASSIC_SHORT_START = ("Pendulum", "MountainCarContinuous")

# Reaching tasks: an epoch of Plappert et al.'s schedule is 10 cycles there (1,000 steps of one worker).
_REACH_TASKS = ("FetchReach", "PandaReach")

# fast-cpu: FastTD3's recipe at 1/32 of its envs and batch and half its widths, so that one update
# takes tens of milliseconds on one laptop core. It keeps FastTD3's ratio of sampled rows per env step
# (updates_per_step * batch_size / num_envs = 64) and its replay of 10240 steps per env.
FAST_CPU_ENVS, FAST_CPU_UPDATES, FAST_CPU_BATCH = 32, 2, 1024
FAST_CPU_ACTOR, FAST_CPU_CRITIC = (256, 128, 64), (512, 256, 128)

# FastTD3's recipe, shared by the fast presets (which differ in scale only).
_FAST_RECIPE: dict[str, Any] = dict(
    start_steps=0,
    critic_atoms=101,
    v_min=-500.0,
    v_max=500.0,
    n_step=3,
    gamma=0.97,
    tau=0.1,
    weight_decay=0.1,
    expl_noise=0.1,
    expl_noise_max=0.4,
    policy_noise=0.1,
    normalize_obs=True,
)

# Plappert et al. 2018 (arXiv 1802.09464, "Multi-Goal Reinforcement Learning"), the recipe of its
# DDPG + HER on the Fetch tasks (openai/baselines her/), on TD3's update and its 15 steps unchanged; the data
# is HER's. One worker: their 19 MPI workers' epoch of 95,000 env steps is 5,000 steps here (1,000 on
# FetchReach), so evaluations come every single-worker epoch. Sources per setting in docs/her.md.
_HER_RECIPE: dict[str, Any] = dict(
    hidden_sizes=(256, 256, 256),  # 3 x 256, ReLU
    actor_lr=1e-3,
    critic_lr=1e-3,
    batch_size=256,
    buffer_size=1_000_000,
    gamma=0.98,  # 1 - 1/T for 50-step episodes
    # Their polyak 0.95 once per cycle of 40 updates, spread over TD3's 20 delayed updates (steps 14-15)
    # of a cycle: 1 - 0.95 ** (1 / 20). The targets trail by as many env steps as theirs do.
    tau=0.00256,
    action_l2=1.0,
    clip_target=True,  # the target in [-1/(1-gamma), 0]
    expl_noise=0.2,
    random_action_prob=0.3,
    start_steps=0,  # no random warm-up: random_action_prob explores from the first step
    update_every=100,  # a cycle: 2 episodes of 50 steps, then 40 updates
    updates_per_round=40,
    normalize_obs=True,  # running mean and std, clipped at 5
    obs_clip=5.0,
    her_strategy="future",
    her_k=4,
    eval_every=5_000,
    eval_episodes=10,
)

_PRESETS: dict[str, dict[str, Any]] = {
    # The authors' current code: 256-256, lr 3e-4, batch 256, 25k random steps.
    "fujimoto": {},
    # The 2018 paper (and the course the project's source follows): 400-300, lr 1e-3, batch 100.
    "paper": dict(hidden_sizes=(400, 300), actor_lr=1e-3, critic_lr=1e-3, batch_size=100, start_steps=10_000),
    # The paper's re-tuned DDPG ("OurDDPG"): one critic, no smoothing, no delay.
    "ddpg": dict(num_critics=1, policy_noise=0.0, policy_delay=1),
    # The paper's ablations (Table 2): TD3 minus one change each.
    "no-cdq": dict(num_critics=1),
    "no-tps": dict(policy_noise=0.0),
    "no-dp": dict(policy_delay=1),
    # TD7 (Fujimoto et al. 2023) with its authors' hyperparameters (sfujim/TD7): TD3's, plus SALE, LAP,
    # hard target copies every 250 updates, value clipping and policy checkpoints (the td7 fields' defaults).
    "td7": dict(algorithm="td7"),
    # Goal-conditioned tasks with sparse rewards (Fetch, Panda): TD3 + HER with Plappert et al.'s recipe.
    "her": dict(_HER_RECIPE),
    # Plappert et al.'s own algorithm, DDPG + HER: the same recipe with td3's DDPG switches.
    # Without the delay the targets move at all 40 updates of a cycle: tau = 1 - 0.95 ** (1 / 40).
    "her-ddpg": dict(_HER_RECIPE, num_critics=1, policy_noise=0.0, policy_delay=1, tau=0.00128),
    # FastTD3 (Seo et al. 2025) on MuJoCo Playground's DM Control Suite tasks, its published settings
    # (its CheetahRun config, which its authors give for DM Control tasks in general): 1024 envs, 2
    # updates per step of all envs, batch 32768, C51 critics with 101 atoms on [-500, 500], 3-step
    # returns, gamma 0.97, tau 0.1, AdamW with weight decay 0.1, per-env exploration stds in
    # [0.1, 0.4], target smoothing 0.1, running observation normalization, a replay of 10240 steps
    # per env. Departures: updates start once the buffer holds a batch (FastTD3: after 10 steps of all
    # envs), and the networks keep td3's PyTorch-style initialisation (FastTD3 draws the actor's last
    # layer from N(0, 0.01)). For a GPU.
    "fast": dict(
        **_FAST_RECIPE,
        num_envs=1024,
        updates_per_step=2,
        batch_size=32_768,
        buffer_size=1024 * 10_240,
        actor_hidden_sizes=(512, 256, 128),
        critic_hidden_sizes=(1024, 512, 256),
        eval_every=512_000,
        log_every=51_200,
        checkpoint_every=10_240_000,
    ),
    # The same recipe scaled to a laptop CPU (see FAST_CPU_ENVS above).
    "fast-cpu": dict(
        **_FAST_RECIPE,
        num_envs=FAST_CPU_ENVS,
        updates_per_step=FAST_CPU_UPDATES,
        batch_size=FAST_CPU_BATCH,
        buffer_size=FAST_CPU_ENVS * 10_240,
        actor_hidden_sizes=FAST_CPU_ACTOR,
        critic_hidden_sizes=FAST_CPU_CRITIC,
        eval_every=50_000,
        log_every=FAST_CPU_ENVS * 50,
        checkpoint_every=250_000,
    ),
}

PRESETS: tuple[str, ...] = tuple(_PRESETS)
"""The names ``preset`` (and ``td3 train --preset``) takes."""


def preset(name: str, env_id: str | None = None, **overrides: Any) -> TD3Config:
    """The named preset's config, adjusted for ``env_id`` where the paper does, with overrides.

    >>> preset("paper", "Ant-v5").hidden_sizes
    (400, 300)
    """
    if name not in _PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    values = dict(_PRESETS[name])
    # Gymnasium ids only (``module:EnvId`` counts): Playground's tasks are DM Control's, not these.
    task = env_id.split(":")[-1] if env_id and not env_id.startswith("playground") else ""
    if task.startswith(_CLASSIC_SHORT_START) or (name == "paper" and task.startswith(_PAPER_SHORT_START)):
        values["start_steps"] = 1_000
    if name.startswith("her") and task.startswith(_REACH_TASKS):
        values["eval_every"] = 1_000  # Plappert et al.'s FetchReach epoch: 10 cycles, not 50
    values.update(overrides)
    return TD3Config.from_dict(values)


def parse_overrides(pairs: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Parse ``field=value`` strings (the CLI's ``--set``) into typed values, or raise ConfigError."""
    hints = typing.get_type_hints(TD3Config)
    out: dict[str, Any] = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        name, raw = name.strip(), raw.strip()
        if not sep or not name:
            raise ConfigError(f"--set expects field=value, got {pair!r}")
        if name not in hints:
            import difflib

            close = difflib.get_close_matches(name, list(hints), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; fields: {', '.join(hints)}"
            raise ConfigError(f"unknown config field {name!r}{hint}")
        out[name] = _parse_value(name, hints[name], raw)
    return out


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _parse_value(name: str, tp: Any, raw: str) -> Any:
    try:
        if tp is int:
            return int(raw.replace("_", ""))
        if tp is float:
            return float(raw)
        if tp is str:
            return raw
        if tp is bool and raw.lower() in _BOOLS:
            return _BOOLS[raw.lower()]
        if typing.get_origin(tp) is tuple or isinstance(tp, types.GenericAlias):
            return tuple(int(v) for v in raw.replace("x", ",").split(",") if v.strip())
    except ValueError:
        pass
    raise ConfigError(f"{name} must be {_type_name(tp)}, got {raw!r}")


def field_help() -> list[tuple[str, str, str]]:
    """(name, default, help) of every field, for ``--help``."""
    rows = []
    for f in dataclasses.fields(TD3Config):
        default = f.default
        if isinstance(default, tuple):
            shown = ",".join(map(str, default)) or "(empty)"
        else:
            shown = str(default).lower() if isinstance(default, bool) else repr(default)
        rows.append((f.name, shown, f.metadata["help"]))
    return rows
