"""TD7 (Fujimoto, Chang, Smith, Hashemi and Meger, NeurIPS 2023): TD3 plus SALE, LAP, hard target copies
with value clipping, and policy checkpoints, composed from td3.agent.sale and td3.agent.lap.

``TD7.update(state, batch) -> (state, metrics, priority)`` is one ``train()`` of the authors' code
(sfujim/TD7, TD7.py), in its order:

1. encoder: one Adam step on SALE's loss (g(f(s), a) regresses f(s'), td3.agent.sale);
2. critic: the target reads the *fixed target* encoder and the target actor and critics,
   ``y = r + gamma (1 - terminated) clip(min(Q'_1, Q'_2), target_min, target_max)`` (TD3's smoothing
   noise on a'), and the critics read the *fixed* encoder's z_s, z_sa; one Adam step on LAP's Huber loss
   of |Q - y|; the range of every y seen is tracked for the next clip;
3. the batch's new LAP priorities (returned; the host buffer stores them);
4. every ``policy_delay``-th update: the actor, on ``-mean`` over both critics of Q(s, pi(s)) with the
   fixed encoder's embeddings of s and (s, pi(s));
5. every ``target_update_rate``-th update: hard copies, target actor <- actor, target critics <- critics,
   fixed target encoder <- fixed encoder, fixed encoder <- encoder, and the clip's range <- the range
   tracked so far. (The host resets LAP's max priority then.)

The checkpoint policy (``checkpoint_actor`` and ``checkpoint_encoder``) is a copy made by the loop
(``TD7.checkpoint``) between training bursts; see td3.training.td7 for when. The switches ``sale``, ``lap``,
``value_clip`` and ``policy_checkpoints`` are the paper's ablations (its Table 3): without SALE the actor and
critics keep their AvgL1Norm-ed first layer and read no embeddings (the encoder is not trained); without LAP
the loss is TD3's (the sum of the critics' mean squared errors) and replay is uniform; without the clip the
target is unclipped. Departures from the authors' code are listed in docs/td7.md.
"""

from __future__ import annotations

from typing import Any, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from td3.agent import lap
from td3.agent.config import TD3Config
from td3.agent.networks import Linear, ensemble
from td3.agent.normalize import ObsNorm
from td3.agent.sale import Encoder, avg_l1_norm, elu, encoder_loss
from td3.agent.update import Batch

Params = Any
_NO_VALUE = 1e8  # the authors' initial range trackers: max = -1e8, min = 1e8 (nothing seen yet)


def act_on_host(params: Params, obs: np.ndarray) -> np.ndarray:
    """``TD7.act`` in numpy float32 from the host copies of {"actor": ..., "encoder": ...}: the encoder's
    f(s) (ELU, ELU, AvgL1Norm) where the actor reads z_s, then the actor (AvgL1Norm-ed first layer, the
    concatenation with z_s, ReLU, ReLU, tanh). Matches ``TD7.act`` to float32 rounding; an export reads it."""

    def dense(layer: dict, x: np.ndarray) -> np.ndarray:
        return x @ np.asarray(layer["kernel"]) + np.asarray(layer["bias"])

    def elu(x: np.ndarray) -> np.ndarray:
        return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))

    def norm(x: np.ndarray) -> np.ndarray:
        return x / np.maximum(np.mean(np.abs(x), axis=-1, keepdims=True), np.float32(1e-8))

    obs = np.asarray(obs, np.float32)
    actor = params["actor"]["params"]
    x = norm(dense(actor["Linear_0"], obs))
    if params.get("encoder") is not None:
        enc = params["encoder"]["params"]
        zs = norm(dense(enc["zs3"], elu(dense(enc["zs2"], elu(dense(enc["zs1"], obs))))))
        x = np.concatenate([x, zs], -1)
    x = np.maximum(dense(actor["Linear_1"], x), 0)
    x = np.maximum(dense(actor["Linear_2"], x), 0)
    return np.tanh(dense(actor["Linear_3"], x)).astype(np.float32)


class TD7Actor(nn.Module):
    """pi(s, z_s): AvgL1Norm(l0(s)) concatenated with z_s, two ReLU layers, tanh."""

    hidden: int
    act_dim: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, zs: jax.Array | None) -> jax.Array:
        x = avg_l1_norm(Linear(self.hidden, self.matmul_dtype)(obs))
        if zs is not None:
            x = jnp.concatenate([x, zs], -1)
        x = nn.relu(Linear(self.hidden, self.matmul_dtype)(x))
        x = nn.relu(Linear(self.hidden, self.matmul_dtype)(x))
        return jnp.tanh(Linear(self.act_dim, self.matmul_dtype)(x))


class TD7Critic(nn.Module):
    """Q(s, a, z_sa, z_s): AvgL1Norm(q0(concat(s, a))) concatenated with z_sa and z_s, two ELU layers."""

    hidden: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, zsa: jax.Array | None, zs: jax.Array | None):
        x = avg_l1_norm(Linear(self.hidden, self.matmul_dtype)(jnp.concatenate([obs, action], -1)))
        if zs is not None:
            assert zsa is not None  # z_sa comes with z_s: both are SALE's
            x = jnp.concatenate([x, zsa, zs], -1)
        x = elu(Linear(self.hidden, self.matmul_dtype)(x))
        x = elu(Linear(self.hidden, self.matmul_dtype)(x))
        return Linear(1, self.matmul_dtype)(x)[..., 0]


class TD7Critics(nn.Module):
    """The two critics as one batched module; output (2, batch)."""

    hidden: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, zsa: jax.Array | None, zs: jax.Array | None):
        return ensemble(TD7Critic, 2)(self.hidden, self.matmul_dtype)(obs, action, zsa, zs)


class TD7State(struct.PyTreeNode):
    """Everything TD7's update reads and writes (the names TD3's TrainState shares mean the same)."""

    actor: Params
    critic: Params
    actor_target: Params
    critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array  # updates done (int32): the authors' training_steps
    key: jax.Array  # PRNG key for the target smoothing noise
    encoder: Params
    encoder_opt: optax.OptState
    fixed_encoder: Params  # what actor and critics read; <- encoder at each hard copy
    fixed_encoder_target: Params  # what the target reads; <- fixed_encoder at each hard copy
    checkpoint_actor: Params  # the checkpoint policy (TD7.checkpoint)
    checkpoint_encoder: Params
    value_max: jax.Array  # the highest and lowest target y seen so far (float32)
    value_min: jax.Array
    target_max: jax.Array  # the clip of the bootstrap value, set at each hard copy (0 and 0 at first)
    target_min: jax.Array
    obs_norm: None = None  # td7 does not normalize observations (TrainState's field, always None here)


class TD7(struct.PyTreeNode):
    """Networks and optimizers of TD7 for one config and one pair of space sizes; methods are pure."""

    config: TD3Config = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)

    @property
    def encoder_net(self) -> Encoder:
        c = self.config
        return Encoder(c.zs_dim, c.encoder_hidden, c.matmul_dtype)

    @property
    def actor_net(self) -> TD7Actor:
        return TD7Actor(self.config.actor_sizes[0], self.act_dim, self.config.matmul_dtype)

    @property
    def critic_net(self) -> TD7Critics:
        return TD7Critics(self.config.critic_sizes[0], self.config.matmul_dtype)

    def init(self, key: jax.Array) -> TD7State:
        """Actor, critics, encoder, and their copies, as the authors' Agent.__init__ makes them."""
        c = self.config
        actor_key, critic_key, encoder_key, noise_key = jax.random.split(key, 4)
        obs = jnp.zeros((1, self.obs_dim), jnp.float32)
        act = jnp.zeros((1, self.act_dim), jnp.float32)
        zs = jnp.zeros((1, c.zs_dim), jnp.float32) if c.sale else None
        actor = self.actor_net.init(actor_key, obs, zs)
        critic = self.critic_net.init(critic_key, obs, act, zs, zs)
        encoder = self.encoder_net.init(encoder_key, obs, act)
        tx = optax.adam
        copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731
        return TD7State(
            actor=actor,
            critic=critic,
            actor_target=copy(actor),
            critic_target=copy(critic),
            actor_opt=tx(c.actor_lr).init(actor),
            critic_opt=tx(c.critic_lr).init(critic),
            step=jnp.zeros((), jnp.int32),
            key=noise_key,
            encoder=encoder,
            encoder_opt=tx(c.encoder_lr).init(encoder),
            fixed_encoder=copy(encoder),
            fixed_encoder_target=copy(encoder),
            checkpoint_actor=copy(actor),
            checkpoint_encoder=copy(encoder),
            value_max=jnp.asarray(-_NO_VALUE, jnp.float32),
            value_min=jnp.asarray(_NO_VALUE, jnp.float32),
            target_max=jnp.zeros((), jnp.float32),
            target_min=jnp.zeros((), jnp.float32),
        )

    # -- embeddings and the policy -------------------------------------------------------------

    def zs(self, encoder: Params, obs: jax.Array) -> jax.Array | None:
        # flax types apply's result Any | (output, state); Encoder.zs returns one array
        return (
            cast(jax.Array, self.encoder_net.apply(encoder, obs, method=Encoder.zs))
            if self.config.sale
            else None
        )

    def zsa(self, encoder: Params, zs: jax.Array | None, action: jax.Array) -> jax.Array | None:
        return (
            None
            if zs is None
            else cast(jax.Array, self.encoder_net.apply(encoder, zs, action, method=Encoder.zsa))
        )

    def act(self, params: Params, obs: jax.Array) -> jax.Array:
        """pi(s) in [-1, 1] with ``params`` = {"actor": ..., "encoder": ...} (an actor and the encoder whose
        z_s it reads)."""
        return cast(jax.Array, self.actor_net.apply(params["actor"], obs, self.zs(params["encoder"], obs)))

    def policy(self, params: Params, obs_norm: ObsNorm | None, obs: jax.Array) -> jax.Array:
        """``act`` with TD3.policy's signature (td7 never normalizes observations: obs_norm is None)."""
        return self.act(params, obs)

    def exploring(self, state: TD7State) -> Params:
        """The policy that collects data: the current actor with the fixed encoder."""
        return {"actor": state.actor, "encoder": state.fixed_encoder}

    def deployed(self, state: TD7State) -> Params:
        """The policy that evaluation, td3 eval, video and export use: the checkpoint policy, or the
        current one where ``policy_checkpoints`` is off."""
        if self.config.policy_checkpoints:
            return {"actor": state.checkpoint_actor, "encoder": state.checkpoint_encoder}
        return self.exploring(state)

    def checkpoint(self, state: TD7State) -> TD7State:
        """The checkpoint policy <- the current actor and the fixed encoder it reads."""
        copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731
        return state.replace(checkpoint_actor=copy(state.actor), checkpoint_encoder=copy(state.fixed_encoder))

    # -- the update ----------------------------------------------------------------------------

    def target(self, state: TD7State, batch: Batch, noise_key: jax.Array) -> jax.Array:
        """y = r + gamma (1 - terminated) clip(min(Q'_1, Q'_2)(s', a'), target_min, target_max), every network
        the target's copy (the fixed target encoder for z_s', z_s'a'); a' with TD3's smoothing noise."""
        c = self.config
        zs = self.zs(state.fixed_encoder_target, batch.next_obs)
        next_action = cast(jax.Array, self.actor_net.apply(state.actor_target, batch.next_obs, zs))
        noise = c.policy_noise * jax.random.normal(noise_key, next_action.shape)
        next_action = jnp.clip(next_action + jnp.clip(noise, -c.noise_clip, c.noise_clip), -1.0, 1.0)
        zsa = self.zsa(state.fixed_encoder_target, zs, next_action)
        next_out = self.critic_net.apply(state.critic_target, batch.next_obs, next_action, zsa, zs)
        next_q = jnp.min(cast(jax.Array, next_out), 0)
        if c.value_clip:
            next_q = jnp.clip(next_q, state.target_min, state.target_max)
        return jax.lax.stop_gradient(batch.reward + c.gamma * (1.0 - batch.terminated) * next_q)

    def update(self, state: TD7State, batch: Batch) -> tuple[TD7State, dict[str, jax.Array], jax.Array]:
        """One train() of the authors' code (see the module's docstring); also returns the batch's new
        LAP priorities."""
        c = self.config
        tx = optax.adam
        step = state.step + 1
        key, noise_key = jax.random.split(state.key)

        # 1. the encoder
        if c.sale:
            loss_enc, grads = jax.value_and_grad(
                lambda p: encoder_loss(self.encoder_net, p, batch.obs, batch.action, batch.next_obs)
            )(state.encoder)
            updates, encoder_opt = tx(c.encoder_lr).update(grads, state.encoder_opt, state.encoder)
            encoder = optax.apply_updates(state.encoder, updates)
        else:
            loss_enc, encoder, encoder_opt = jnp.full((), jnp.nan), state.encoder, state.encoder_opt

        # 2. the critics
        y = self.target(state, batch, noise_key)
        value_max = jnp.maximum(state.value_max, jnp.max(y))
        value_min = jnp.minimum(state.value_min, jnp.min(y))
        fixed_zs = self.zs(state.fixed_encoder, batch.obs)
        fixed_zsa = self.zsa(state.fixed_encoder, fixed_zs, batch.action)

        def critic_loss(critic: Params) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
            out = self.critic_net.apply(critic, batch.obs, batch.action, fixed_zsa, fixed_zs)
            q = cast(jax.Array, out)  # (2, batch)
            td_abs = jnp.abs(q - y)
            if c.lap:
                return lap.huber(td_abs, c.lap_min_priority), (q, td_abs)
            return jnp.sum(jnp.mean(td_abs**2, axis=1)), (q, td_abs)

        (loss_q, (q, td_abs)), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        updates, critic_opt = tx(c.critic_lr).update(grads, state.critic_opt, state.critic)
        critic: Params = optax.apply_updates(state.critic, updates)  # as flax takes it (optax: ArrayTree)

        # 3. LAP's priorities of this batch
        prio = lap.priority(jax.lax.stop_gradient(td_abs), c.lap_alpha, c.lap_min_priority)

        # 4. the actor, every policy_delay-th update
        def delayed(_: None) -> tuple[Params, optax.OptState, jax.Array]:
            def actor_loss(actor: Params) -> jax.Array:
                pi = cast(jax.Array, self.actor_net.apply(actor, batch.obs, fixed_zs))
                pi_zsa = self.zsa(state.fixed_encoder, fixed_zs, pi)
                return -jnp.mean(
                    cast(jax.Array, self.critic_net.apply(critic, batch.obs, pi, pi_zsa, fixed_zs))
                )

            loss_pi, grads = jax.value_and_grad(actor_loss)(state.actor)
            updates, actor_opt = tx(c.actor_lr).update(grads, state.actor_opt, state.actor)
            return optax.apply_updates(state.actor, updates), actor_opt, loss_pi

        def hold(_: None) -> tuple[Params, optax.OptState, jax.Array]:
            return state.actor, state.actor_opt, jnp.full((), jnp.nan, jnp.float32)

        actor, actor_opt, loss_pi = jax.lax.cond(step % c.policy_delay == 0, delayed, hold, None)
        new = state.replace(
            actor=actor,
            critic=critic,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            step=step,
            key=key,
            encoder=encoder,
            encoder_opt=encoder_opt,
            value_max=value_max,
            value_min=value_min,
        )

        # 5. hard copies every target_update_rate-th update
        def copy_targets(s: TD7State) -> TD7State:
            copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731
            return s.replace(
                actor_target=copy(s.actor),
                critic_target=copy(s.critic),
                fixed_encoder_target=copy(s.fixed_encoder),
                fixed_encoder=copy(s.encoder),
                target_max=s.value_max,
                target_min=s.value_min,
            )

        new = jax.lax.cond(step % c.target_update_rate == 0, copy_targets, lambda s: s, new)
        metrics = {
            "encoder_loss": loss_enc,
            "critic_loss": loss_q,
            "actor_loss": loss_pi,
            "q_mean": jnp.mean(q),
        }
        return new, metrics, prio
