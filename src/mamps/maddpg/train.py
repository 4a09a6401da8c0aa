"""One MADDPG training iteration as one XLA program (PureJaxRL style).

`make_iteration(world, cfg)` returns a jitted `TrainState -> (TrainState, IterMetrics)` that
1) steps `n_envs` vmapped worlds for `rollout_steps` scanned steps with exploration noise,
   resetting each world when its episode is truncated, 2) pushes the transitions into the
   replay buffer, 3) runs `updates_per_iter` scanned gradient updates (critic, actor, soft
   target update) once the warm-up is over.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.disturbances import Disturb, make_disturbance
from mamps.episode import DISTURBANCE_STREAM, auto_reset, shielded_step
from mamps.maddpg import buffer as rb
from mamps.maddpg.buffer import ReplayBuffer, Transitions
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.losses import actor_loss, critic_loss, critic_targets, soft_update
from mamps.maddpg.networks import act, action_scale, init_actors, init_critics

TRAIN_STREAM, EVAL_STREAM = 0, 1
"""fold_in tags that keep the training worlds and the held-out evaluation worlds apart."""


class Networks(eqx.Module):
    """Online and target actors and critics (each an N-stacked ensemble)."""

    actors: eqx.nn.MLP
    critics: eqx.nn.MLP
    target_actors: eqx.nn.MLP
    target_critics: eqx.nn.MLP


class TrainState(eqx.Module):
    """Everything a training run carries from one iteration to the next (and checkpoints)."""

    nets: Networks
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    buffer: ReplayBuffer
    worlds: CarState  # leaves with leading axis n_envs: the worlds being collected from
    episode_return: Array  # (n_envs,) float32: mean-over-agents return so far this episode
    episode_reached: Array  # (n_envs, N) bool: agent reached its goal this episode
    key: Array  # PRNG key (raw uint32[2])
    env_steps: Array  # () int32: environment steps taken so far
    updates: Array  # () int32: gradient updates taken so far


class IterMetrics(eqx.Module):
    """Per-iteration summaries returned by the jitted iteration."""

    critic_loss: Array  # () mean critic loss over this iteration's updates (nan if none)
    actor_loss: Array  # () mean actor loss over this iteration's updates (nan if none)
    q_mean: Array  # () mean critic target over this iteration's updates
    finished: Array  # () episodes that ended this iteration
    return_sum: Array  # () sum of the finished episodes' mean-over-agents returns
    reached_sum: Array  # () sum over finished episodes of the fraction of agents that reached
    non_finite: Array  # () bool: a loss or a parameter became non-finite


def optimisers(cfg: TrainConfig) -> tuple[optax.GradientTransformation, ...]:
    """(actor optimiser, critic optimiser)."""
    return optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)


@eqx.filter_jit
def init_state(world: CarWorld, cfg: TrainConfig) -> TrainState:
    """A fresh training state for `cfg.seed`.

    Compiled as one program (about 2 s less than running its random initialisers one by
    one); the world and the config are static, so it compiles once per (world, config).
    """
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), TRAIN_STREAM)
    k_actor, k_critic, k_worlds, key = jax.random.split(key, 4)
    actors, critics = init_actors(k_actor, world, cfg), init_critics(k_critic, world, cfg)
    actor_tx, critic_tx = optimisers(cfg)
    nets = Networks(actors=actors, critics=critics, target_actors=actors, target_critics=critics)
    return TrainState(
        nets=nets,
        actor_opt=actor_tx.init(eqx.filter(actors, eqx.is_array)),
        critic_opt=critic_tx.init(eqx.filter(critics, eqx.is_array)),
        buffer=rb.empty_buffer(cfg.buffer_size, world.n_agents, world.obs_dim),
        worlds=jax.vmap(world.reset)(jax.random.split(k_worlds, cfg.n_envs)),
        episode_return=jnp.zeros(cfg.n_envs),
        episode_reached=jnp.zeros((cfg.n_envs, world.n_agents), bool),
        key=key,
        env_steps=jnp.asarray(0, jnp.int32),
        updates=jnp.asarray(0, jnp.int32),
    )


def explore(
    nets: Networks, world: CarWorld, cfg: TrainConfig, obs: Array, key: Array, random_phase: Array
) -> Array:
    """Exploration actions for one world: mu(o) + Gaussian noise, or uniform during warm-up."""
    scale = action_scale(world)
    k_noise, k_uniform = jax.random.split(key)
    noisy = act(nets.actors, world, obs) + cfg.noise_std * scale * jax.random.normal(
        k_noise, obs.shape[:1] + (2,)
    )
    uniform = jax.random.uniform(k_uniform, obs.shape[:1] + (2,), minval=-1, maxval=1) * scale
    return jnp.clip(jnp.where(random_phase, uniform, noisy), -scale, scale)


class _Collect(eqx.Module):
    worlds: CarState
    episode_return: Array
    episode_reached: Array
    finished: Array
    return_sum: Array
    reached_sum: Array


def training_shield(world: CarWorld, cfg: TrainConfig) -> Any:
    """The shield a run collects and evaluates under (None for `shield="none"`)."""
    from mamps.shield import make_shield

    return make_shield(world, None if cfg.shield == "none" else cfg.shield)


def training_disturbance(world: CarWorld, cfg: TrainConfig) -> Disturb | None:
    """The slips a run's collection and held-out evaluations draw (None in an exact world)."""
    return make_disturbance(world, cfg.disturbance_mode)


def _collect(
    state: TrainState, world: CarWorld, cfg: TrainConfig, key: Array
) -> tuple[_Collect, Transitions]:
    """Step every world `rollout_steps` times; returns the carry and (K*B) transitions.

    Each step goes through `shielded_step`: under a shield the world executes the shielded
    actions, and the transition stores the executed or the proposed action (`learn_from`),
    with `intervention_weight` charged for each replaced proposal. In a disturbed world
    (D > 0) every step slips by `cfg.disturbance_mode`'s draw, from a key of its own (so
    the exploration and reset draws are those of the same run in the exact world).
    """
    random_phase = state.env_steps < cfg.warmup_steps
    shield = training_shield(world, cfg)
    disturb = training_disturbance(world, cfg)

    def one_world(s: CarState, k: Array) -> tuple[CarState, Transitions, Array, Array]:
        k_act, k_reset = jax.random.split(k)
        obs = world.observe(s)
        proposed = explore(state.nets, world, cfg, obs, k_act, random_phase)
        slip = None if disturb is None else disturb(s, jax.random.fold_in(k, DISTURBANCE_STREAM))
        nxt, info = shielded_step(world, shield, s, proposed, slip)
        rewards = world.reward(s, info.actions, nxt)
        stored = info.actions
        if shield is not None:
            rewards = rewards - cfg.intervention_weight * (~info.use_learned)
            stored = proposed if cfg.learn_from == "proposed" else info.actions
        trans = Transitions(obs=obs, actions=stored, rewards=rewards, next_obs=world.observe(nxt))
        after, done = auto_reset(world, nxt, k_reset)
        return after, trans, world.reached(nxt), done

    def body(c: _Collect, k: Array) -> tuple[_Collect, Transitions]:
        after, trans, reached, done = jax.vmap(one_world)(c.worlds, jax.random.split(k, cfg.n_envs))
        ep_ret = c.episode_return + jnp.mean(trans.rewards, axis=-1)
        ep_reached = c.episode_reached | reached
        new = _Collect(
            worlds=after,
            episode_return=jnp.where(done, 0.0, ep_ret),
            episode_reached=jnp.where(done[:, None], False, ep_reached),
            finished=c.finished + jnp.sum(done),
            return_sum=c.return_sum + jnp.sum(jnp.where(done, ep_ret, 0.0)),
            reached_sum=c.reached_sum + jnp.sum(jnp.where(done, jnp.mean(ep_reached, -1), 0.0)),
        )
        return new, trans

    zero = jnp.asarray(0.0)
    carry = _Collect(
        worlds=state.worlds,
        episode_return=state.episode_return,
        episode_reached=state.episode_reached,
        finished=jnp.asarray(0),
        return_sum=zero,
        reached_sum=zero,
    )
    carry, trans = jax.lax.scan(body, carry, jax.random.split(key, cfg.rollout_steps))
    flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), trans)
    return carry, flat


def make_update(world: CarWorld, cfg: TrainConfig) -> Callable[..., tuple]:
    """One gradient update of every critic, then every actor, then the targets."""
    actor_tx, critic_tx = optimisers(cfg)

    def update(
        nets: Networks, actor_opt: optax.OptState, critic_opt: optax.OptState, batch: Transitions
    ) -> tuple[Networks, optax.OptState, optax.OptState, Array]:
        y = critic_targets(
            nets.target_actors, nets.target_critics, world, batch, cfg.gamma, cfg.reward_scale
        )
        c_loss, c_grad = eqx.filter_value_and_grad(critic_loss)(nets.critics, y, world, batch)
        c_upd, critic_opt = critic_tx.update(c_grad, critic_opt)
        critics = eqx.apply_updates(nets.critics, c_upd)
        a_loss, a_grad = eqx.filter_value_and_grad(actor_loss)(nets.actors, critics, world, batch)
        a_upd, actor_opt = actor_tx.update(a_grad, actor_opt)
        actors = eqx.apply_updates(nets.actors, a_upd)
        nets = Networks(
            actors=actors,
            critics=critics,
            target_actors=soft_update(nets.target_actors, actors, cfg.tau),
            target_critics=soft_update(nets.target_critics, critics, cfg.tau),
        )
        return nets, actor_opt, critic_opt, jnp.stack([c_loss, a_loss, jnp.mean(y)])

    return update


def _all_finite(tree: eqx.Module) -> Array:
    leaves = jax.tree.leaves(eqx.filter(tree, eqx.is_inexact_array))
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def make_iteration(
    world: CarWorld, cfg: TrainConfig
) -> Callable[[TrainState], tuple[TrainState, IterMetrics]]:
    """The jitted collect-and-update iteration for this world and configuration."""
    update = make_update(world, cfg)

    def learn(
        state: TrainState, key: Array
    ) -> tuple[Networks, optax.OptState, optax.OptState, Array]:
        # scan and cond carry arrays only: split off the networks' static parts (activations)
        dyn, static = eqx.partition((state.nets, state.actor_opt, state.critic_opt), eqx.is_array)

        def body(d: tuple, k: Array) -> tuple[tuple, Array]:
            nets, a_opt, c_opt = eqx.combine(d, static)
            nets, a_opt, c_opt, losses = update(
                nets, a_opt, c_opt, rb.sample(state.buffer, k, cfg.batch_size)
            )
            return eqx.filter((nets, a_opt, c_opt), eqx.is_array), losses

        dyn, losses = jax.lax.scan(body, dyn, jax.random.split(key, cfg.updates_per_iter))
        nets, a_opt, c_opt = eqx.combine(dyn, static)
        return nets, a_opt, c_opt, jnp.mean(losses, axis=0)

    @eqx.filter_jit
    def iteration(state: TrainState) -> tuple[TrainState, IterMetrics]:
        key, k_collect, k_learn = jax.random.split(state.key, 3)
        carry, trans = _collect(state, world, cfg, k_collect)
        buffer = rb.push(state.buffer, trans)
        env_steps = state.env_steps + cfg.steps_per_iter
        state = eqx.tree_at(lambda s: (s.buffer, s.env_steps), state, (buffer, env_steps))
        learning = (env_steps >= cfg.warmup_steps) & (buffer.size >= cfg.batch_size)
        dyn, static = eqx.partition((state.nets, state.actor_opt, state.critic_opt), eqx.is_array)

        def learn_dyn(key: Array) -> tuple:
            out = learn(state, key)
            return eqx.filter(out[:3], eqx.is_array), out[3]

        def skip_dyn(key: Array) -> tuple:
            del key
            return dyn, jnp.full(3, jnp.nan)

        dyn, losses = jax.lax.cond(learning, learn_dyn, skip_dyn, k_learn)
        nets, a_opt, c_opt = eqx.combine(dyn, static)
        non_finite = ~_all_finite(nets) | (learning & ~jnp.all(jnp.isfinite(losses)))
        new = TrainState(
            nets=nets,
            actor_opt=a_opt,
            critic_opt=c_opt,
            buffer=buffer,
            worlds=carry.worlds,
            episode_return=carry.episode_return,
            episode_reached=carry.episode_reached,
            key=key,
            env_steps=env_steps,
            updates=state.updates + jnp.where(learning, cfg.updates_per_iter, 0),
        )
        metrics = IterMetrics(
            critic_loss=losses[0],
            actor_loss=losses[1],
            q_mean=losses[2],
            finished=carry.finished,
            return_sum=carry.return_sum,
            reached_sum=carry.reached_sum,
            non_finite=non_finite,
        )
        return new, metrics

    return iteration
