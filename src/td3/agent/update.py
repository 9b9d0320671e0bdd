"""The learner's state and the pure TD3 update: the paper's 15 steps on one screen.

``TD3.update(state, batch) -> (state, metrics)`` is a pure function of one pytree; jit it once.
DDPG and the ablations are the same update with switches (``num_critics``, ``policy_noise``,
``policy_delay``). The policy delay is data: ``state.step`` decides, inside ``lax.cond``, whether
the actor and targets move, so changing step never recompiles.

FastTD3's additions are switches of the same update, each off by default: distributional critics
(``critic_atoms``: C51 on a fixed support, the target distribution projected onto it), AdamW
(``weight_decay``), separate actor and critic widths, and observations standardized by running
statistics held in the state (``TrainState.obs_norm``; the loop updates them, the update only reads).
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import jax
import jax.numpy as jnp
import optax
from flax import struct

from td3.agent.config import TD3Config
from td3.agent.networks import Actor, Critics
from td3.agent.normalize import ObsNorm
from td3.agent.normalize import apply as normalize

Params = Any


class Batch(NamedTuple):
    """A mini-batch of transitions (s, a, r, s', terminated); actions in [-1, 1].

    ``discount``, where given, replaces gamma per row in the target (n-step returns: gamma^k with the
    k steps actually summed into ``reward``); None (the classic loop) is the paper's gamma.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    discount: jax.Array | None = None


class TrainState(struct.PyTreeNode):
    """Everything the update reads and writes."""

    actor: Params
    critic: Params
    actor_target: Params
    critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array  # number of critic updates done so far (int32)
    key: jax.Array  # PRNG key for the target smoothing noise
    obs_norm: ObsNorm | None = None  # running observation statistics (normalize_obs), else None


class TD3(struct.PyTreeNode):
    """Networks and optimizers for one config and one pair of space sizes; methods are pure."""

    config: TD3Config = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def actor_net(self) -> Actor:
        return Actor(self.config.actor_sizes, self.act_dim, self.config.matmul_dtype)

    def critic_net(self, num_critics: int | None = None) -> Critics:
        c = self.config
        return Critics(c.critic_sizes, num_critics or c.num_critics, c.matmul_dtype, max(c.critic_atoms, 1))

    def _optimizer(self, lr: float) -> optax.GradientTransformation:
        wd = self.config.weight_decay
        return optax.adamw(lr, weight_decay=wd) if wd > 0 else optax.adam(lr)

    @property
    def actor_tx(self) -> optax.GradientTransformation:
        return self._optimizer(self.config.actor_lr)

    @property
    def critic_tx(self) -> optax.GradientTransformation:
        return self._optimizer(self.config.critic_lr)

    @property
    def support(self) -> jax.Array:
        """The C51 atoms z_0 < ... < z_{N-1}, evenly spaced on [v_min, v_max]."""
        c = self.config
        return jnp.linspace(c.v_min, c.v_max, c.critic_atoms, dtype=jnp.float32)

    def values(self, out: jax.Array) -> jax.Array:
        """Q values from the critics' outputs: the scalars themselves, or each distribution's mean."""
        if not self.config.critic_atoms:
            return out
        return jnp.sum(jax.nn.softmax(out, axis=-1) * self.support, axis=-1)

    def init(self, key: jax.Array) -> TrainState:
        """Step 2 and 3: actor, critics, and target copies of each."""
        # --8<-- [start:init]
        actor_key, critic_key, noise_key = jax.random.split(key, 3)
        obs = jnp.zeros((1, self.obs_dim), jnp.float32)
        act = jnp.zeros((1, self.act_dim), jnp.float32)
        actor = self.actor_net.init(actor_key, obs)
        critic = self.critic_net().init(critic_key, obs, act)
        return TrainState(
            actor=actor,
            critic=critic,
            actor_target=jax.tree.map(jnp.copy, actor),
            critic_target=jax.tree.map(jnp.copy, critic),
            actor_opt=self.actor_tx.init(actor),
            critic_opt=self.critic_tx.init(critic),
            step=jnp.zeros((), jnp.int32),
            key=noise_key,
            obs_norm=ObsNorm.create(self.obs_dim, self.config.obs_clip)
            if self.config.normalize_obs
            else None,
        )
        # --8<-- [end:init]

    def act(self, actor: Params, obs: jax.Array) -> jax.Array:
        """The deterministic policy pi_phi(s), in [-1, 1], of observations as the networks see them."""
        return cast(jax.Array, self.actor_net.apply(actor, obs))  # flax types it Any | (output, state)

    def policy(self, actor: Params, obs_norm: ObsNorm | None, obs: jax.Array) -> jax.Array:
        """pi_phi(s) of raw observations: standardized first where the run normalizes them."""
        return self.act(actor, normalize(obs_norm, obs))

    def exploring(self, state: TrainState) -> Params:
        """The actor that collects data (TD7's learner reads an encoder too: td3.agent.td7)."""
        return state.actor

    def deployed(self, state: TrainState) -> Params:
        """The actor that evaluation, td3 eval, video and export use."""
        return state.actor

    def q1(self, critic: Params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Q_theta1 alone: the first member of the critic ensemble (a C51 critic's mean)."""
        first = jax.tree.map(lambda p: p[:1], critic)
        return self.values(cast(jax.Array, self.critic_net(1).apply(first, obs, action)))[0]

    def project(self, reward: jax.Array, discount: jax.Array, probs: jax.Array) -> jax.Array:
        """C51's target (Bellemare et al. 2017): the distribution of r + discount * Z, Z ~ ``probs`` on the
        support, with each shifted atom clipped to [v_min, v_max] and its mass split between the two
        nearest atoms in proportion to closeness. ``discount`` is 0 where the episode terminated.

        Written as ``sum_j p_j * max(0, 1 - |b_j - i|)`` (b_j: the shifted atom's position in atom units),
        which is the usual floor/ceil split, including b_j on an atom, with no scatter: deterministic.
        """
        c, z = self.config, self.support
        dz = (c.v_max - c.v_min) / (c.critic_atoms - 1)
        shifted = jnp.clip(reward[:, None] + discount[:, None] * z[None, :], c.v_min, c.v_max)
        b = (shifted - c.v_min) / dz  # [batch, atoms_j] in [0, N-1]
        atoms = jnp.arange(c.critic_atoms, dtype=jnp.float32)
        weight = jnp.maximum(0.0, 1.0 - jnp.abs(b[:, None, :] - atoms[None, :, None]))  # [batch, i, j]
        return jnp.einsum("bij,bj->bi", weight, probs)

    def target(self, state: TrainState, batch: Batch, noise_key: jax.Array) -> jax.Array:
        """Steps 5-9: the Bellman target y for every row of the batch (no gradient flows through it)."""
        c = self.config
        # --8<-- [start:target]
        next_action = self.act(state.actor_target, batch.next_obs)  # step 5: a' = pi_phi'(s')
        noise = c.policy_noise * jax.random.normal(noise_key, next_action.shape)  # step 6: per row and dim
        noise = jnp.clip(noise, -c.noise_clip, c.noise_clip)
        next_action = jnp.clip(next_action + noise, -1.0, 1.0)
        # step 7: the target critics at (s', a')
        next_out = cast(jax.Array, self.critic_net().apply(state.critic_target, batch.next_obs, next_action))
        discount = c.gamma if batch.discount is None else batch.discount  # gamma^k for k-step returns
        if c.critic_atoms:
            # Step 8 for distributions: the target critic whose distribution has the lower mean, per row.
            probs = jax.nn.softmax(next_out, axis=-1)  # [critics, batch, atoms]
            lower = jnp.argmin(self.values(next_out), axis=0)  # [batch]
            probs = jnp.take_along_axis(probs, lower[None, :, None], axis=0)[0]
            bootstrap = jnp.broadcast_to(discount * (1.0 - batch.terminated), batch.reward.shape)
            return jax.lax.stop_gradient(self.project(batch.reward, bootstrap, probs))  # step 9
        y_next = jnp.min(next_out, axis=0)  # step 8: clipped double-Q (a no-op with one critic)
        y = batch.reward + discount * (1.0 - batch.terminated) * y_next  # step 9: truncation bootstraps
        if c.clip_target:  # rewards in [-1, 0]: no return lies outside [-1/(1-gamma), 0] (Plappert et al.)
            y = jnp.clip(y, -1.0 / (1.0 - c.gamma), 0.0)
        return jax.lax.stop_gradient(y)
        # --8<-- [end:target]

    def update(self, state: TrainState, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        """One critic update, and on every policy_delay-th call one actor and target update."""
        c = self.config
        if state.obs_norm is not None:
            batch = batch._replace(obs=state.obs_norm(batch.obs), next_obs=state.obs_norm(batch.next_obs))
        key, noise_key = jax.random.split(state.key)
        y = self.target(state, batch, noise_key)  # steps 5-9

        # --8<-- [start:critic]
        def critic_loss(critic: Params) -> tuple[jax.Array, jax.Array]:
            out = cast(jax.Array, self.critic_net().apply(critic, batch.obs, batch.action))  # step 10
            if c.critic_atoms:  # the sum of the critics' cross-entropies to the projected target
                cross_entropy = -jnp.sum(y * jax.nn.log_softmax(out, axis=-1), axis=-1)
                return jnp.sum(jnp.mean(cross_entropy, axis=1)), self.values(out)
            return jnp.sum(jnp.mean((out - y) ** 2, axis=1)), out  # step 11: sum of the critics' MSEs

        (loss_q, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        updates, critic_opt = self.critic_tx.update(grads, state.critic_opt, state.critic)  # step 12
        critic = optax.apply_updates(state.critic, updates)
        step = state.step + 1
        # --8<-- [end:critic]

        # --8<-- [start:delayed]
        def delayed(_: None) -> tuple[Params, optax.OptState, Params, Params, jax.Array]:
            def actor_loss(actor: Params) -> jax.Array:
                action = self.act(actor, batch.obs)
                loss = -jnp.mean(self.q1(critic, batch.obs, action))  # step 13
                if c.action_l2:  # Plappert et al.'s penalty on the actions, in [-1, 1] units
                    loss = loss + c.action_l2 * jnp.mean(jnp.square(action))
                return loss

            loss_pi, grads = jax.value_and_grad(actor_loss)(state.actor)
            updates, actor_opt = self.actor_tx.update(grads, state.actor_opt, state.actor)  # step 13
            actor = optax.apply_updates(state.actor, updates)
            actor_target = optax.incremental_update(actor, state.actor_target, c.tau)  # step 14
            critic_target = optax.incremental_update(critic, state.critic_target, c.tau)  # step 15
            return actor, actor_opt, actor_target, critic_target, loss_pi

        def hold(_: None) -> tuple[Params, optax.OptState, Params, Params, jax.Array]:
            nan = jnp.full((), jnp.nan, jnp.float32)
            return state.actor, state.actor_opt, state.actor_target, state.critic_target, nan

        actor, actor_opt, actor_target, critic_target, loss_pi = jax.lax.cond(
            step % c.policy_delay == 0, delayed, hold, None
        )
        # --8<-- [end:delayed]
        new_state = state.replace(
            actor=actor,
            critic=critic,
            actor_target=actor_target,
            critic_target=critic_target,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            step=step,
            key=key,
        )
        metrics = {"critic_loss": loss_q, "actor_loss": loss_pi, "q_mean": jnp.mean(q)}
        return new_state, metrics
