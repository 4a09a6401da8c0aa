"""The jitted PPO iteration: a shielded rollout of vmapped worlds, GAE, minibatch epochs.

Every step of every world goes through `mamps.episode.shielded_step`. The cars are the
batch: a world of N cars gives N samples per step, all for the same shared actor-critic.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.cars.task import squared_distances
from mamps.episode import shielded_step
from mamps.ppo import losses
from mamps.ppo.config import PPOConfig
from mamps.ppo.networks import ActorCritic, gaussian_log_prob


class TrainState(eqx.Module):
    """Everything a PPO run needs to continue bit for bit."""

    net: ActorCritic
    opt_state: Any  # optax adam state of the net's arrays
    envs: CarState  # the n_envs worlds' current states (leading axis n_envs)
    reached: Array  # (n_envs, N) bool: car reached its goal in the current episode
    returns: Array  # (n_envs, N) float32: the world's reward summed over the current episode
    key: Array  # (2,) uint32 PRNG key of the next iteration
    env_steps: Array  # () int32: environment steps taken (summed over the worlds)
    updates: Array  # () int32: gradient updates taken


class Metrics(eqx.Module):
    """What one iteration did (sums over the episodes that ended in it)."""

    finished: Array  # () int32: episodes that ended
    return_sum: Array  # () float32: sum over ended episodes of the per-car mean return
    reached_sum: Array  # () float32: sum over ended episodes of the fraction of cars that reached
    intervention: Array  # () float32: fraction of the car-steps the backup replaced
    policy_loss: Array  # () float32: mean clipped surrogate loss
    value_loss: Array  # () float32: mean value loss
    non_finite: Array  # () bool: a loss or a weight became non-finite


class _Worlds(eqx.Module):
    """The rollout's loop state: the worlds and their running episode tallies."""

    envs: CarState
    reached: Array  # (E, N) bool
    returns: Array  # (E, N) float32


class _Sample(eqx.Module):
    """One step of the rollout for every car of every world (leading axes T, E, N)."""

    obs: Array
    unit: Array  # the sampled action in units of the limits (the proposal)
    log_prob: Array
    value: Array
    reward: Array
    done: Array


def start_worlds(state: TrainState) -> _Worlds:
    """The worlds and episode tallies of `state`, where its next collection starts."""
    return _Worlds(envs=state.envs, reached=state.reached, returns=state.returns)


def check_world(world: CarWorld, cfg: PPOConfig) -> None:
    """Refuse a world the trainer cannot use, before anything compiles."""
    if world.observation != "local":
        raise ValueError(
            f"the PPO trainer needs a world with observation='local' (this one observes "
            f"{world.observation!r}); pass CarWorld(observation='local', ...)."
        )
    samples = cfg.steps_per_iter * world.n_agents
    if samples % cfg.minibatches:
        raise ValueError(
            f"minibatches={cfg.minibatches} must divide the {samples} samples of an iteration "
            f"(n_envs x rollout_steps x n_agents)."
        )
    if world.disturbance > 0:
        raise ValueError("the PPO trainer runs in the exact world (disturbance=0).")


def optimiser(cfg: PPOConfig) -> optax.GradientTransformation:
    """Adam after global-norm clipping."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def init_state(world: CarWorld, cfg: PPOConfig) -> TrainState:
    """Fresh networks, optimiser and worlds for `cfg.seed`."""
    check_world(world, cfg)
    key = jax.random.PRNGKey(cfg.seed)
    k_net, k_envs, k_next = jax.random.split(key, 3)
    net = ActorCritic(world, cfg.hidden_width, cfg.log_std_init, k_net)
    if cfg.init_policy is not None:
        net = _initial_net(world, net, cfg.init_policy)
    envs = jax.vmap(world.reset)(jax.random.split(k_envs, cfg.n_envs))
    shape = (cfg.n_envs, world.n_agents)
    return TrainState(
        net=net,
        opt_state=optimiser(cfg).init(eqx.filter(net, eqx.is_array)),
        envs=envs,
        reached=jnp.zeros(shape, bool),
        returns=jnp.zeros(shape, jnp.float32),
        key=k_next,
        env_steps=jnp.asarray(0, jnp.int32),
        updates=jnp.asarray(0, jnp.int32),
    )


Collect = Callable[[ActorCritic, _Worlds, Array], tuple[_Worlds, _Sample, Any]]
"""`collect(net, worlds, key) -> (worlds, samples (T, E, N), tallies (T,))`: the rollout."""


def make_collect(world: CarWorld, cfg: PPOConfig) -> Collect:
    """The shielded rollout of one iteration: `rollout_steps` steps of `n_envs` worlds."""
    from mamps.shield import make_shield

    shield = make_shield(world, None if cfg.shield == "none" else cfg.shield)
    n_cars = world.n_agents

    def step(state: _Worlds, net: ActorCritic, key: Array) -> tuple[_Worlds, Any]:
        k_act, k_reset = jax.random.split(key)
        obs = jax.vmap(world.observe)(state.envs)  # (E, N, D)
        mean = jax.vmap(jax.vmap(net.mean))(obs)
        value = jax.vmap(jax.vmap(net.value))(obs)
        unit = mean + jnp.exp(net.log_std) * jax.random.normal(k_act, mean.shape)
        proposed = net.to_actions(unit)
        nxt, info = jax.vmap(lambda s, a: shielded_step(world, shield, s, a))(state.envs, proposed)
        world_reward = jax.vmap(world.reward)(state.envs, info.actions, nxt)
        overridden = (~info.use_learned).astype(jnp.float32)
        reached_now = jax.vmap(world.reached)(nxt)
        first = (reached_now & ~state.reached).astype(jnp.float32)
        progress = _goal_distance(state.envs) - cfg.gamma * _goal_distance(nxt)
        reward = (
            cfg.reward_scale * world_reward
            - cfg.intervention_weight * overridden
            + cfg.progress_weight * progress
            + cfg.reach_bonus * first
        )
        if cfg.clearance_weight > 0:
            near = jnp.maximum(0.0, 1.0 - jax.vmap(_nearest_distance)(nxt) / cfg.clearance_radius)
            reward = reward - cfg.clearance_weight * near
        reached = state.reached | reached_now
        returns = state.returns + world_reward
        done = jax.vmap(world.truncated)(nxt)  # (E,)
        envs = jax.lax.cond(
            jnp.any(done),
            lambda: _reset_where(world, done, nxt, jax.random.split(k_reset, cfg.n_envs)),
            lambda: nxt,
        )
        ended = done.astype(jnp.float32)
        tally = (
            jnp.sum(done.astype(jnp.int32)),
            jnp.sum(ended * jnp.mean(returns, axis=1)),
            jnp.sum(ended * jnp.mean(reached.astype(jnp.float32), axis=1)),
            jnp.mean(overridden),
        )
        sample = _Sample(
            obs=obs,
            unit=unit,
            log_prob=gaussian_log_prob(unit, mean, net.log_std),
            value=value,
            reward=reward,
            done=jnp.broadcast_to(done[:, None], (cfg.n_envs, n_cars)),
        )
        worlds = _Worlds(
            envs=envs,
            reached=reached & ~done[:, None],
            returns=jnp.where(done[:, None], 0.0, returns),
        )
        return worlds, (sample, tally)

    def collect(net: ActorCritic, start: _Worlds, key: Array) -> tuple[_Worlds, _Sample, Any]:
        def body(w: _Worlds, k: Array) -> tuple[_Worlds, Any]:
            return step(w, net, k)

        worlds, (samples, tally) = jax.lax.scan(
            body, start, jax.random.split(key, cfg.rollout_steps)
        )
        return worlds, samples, tally

    return collect


Update = Callable[[ActorCritic, Any, _Sample, Array, Array], tuple[ActorCritic, Any, Array, Array]]
"""`update(net, opt_state, samples, last_value, key) -> (net, opt_state, pg, vl)`."""


def make_update(cfg: PPOConfig) -> Update:
    """GAE over one rollout, then `epochs` x `minibatches` clipped-objective Adam steps."""
    opt = optimiser(cfg)

    def loss_fn(net: ActorCritic, batch: tuple[Array, ...]) -> tuple[Array, tuple[Array, Array]]:
        obs, unit, old_log_prob, advantages, targets = batch
        mean = jax.vmap(net.mean)(obs)
        log_prob = gaussian_log_prob(unit, mean, net.log_std)
        pg = losses.clipped_surrogate(log_prob, old_log_prob, advantages, cfg.clip_eps)
        vl = losses.value_loss(jax.vmap(net.value)(obs), targets)
        entropy = losses.gaussian_entropy(net.log_std)
        return pg + cfg.vf_coef * vl - cfg.ent_coef * entropy, (pg, vl)

    def update(
        net: ActorCritic, opt_state: Any, samples: _Sample, last_value: Array, key: Array
    ) -> tuple[ActorCritic, Any, Array, Array]:
        advantages, targets = losses.gae(
            samples.reward, samples.value, samples.done, last_value, cfg.gamma, cfg.gae_lambda
        )
        flat = tuple(
            a.reshape(-1, *a.shape[3:])
            for a in (samples.obs, samples.unit, samples.log_prob, advantages, targets)
        )
        size = flat[0].shape[0]
        params, static = eqx.partition(net, eqx.is_array)

        def minibatch(c: tuple[Any, Any], batch: tuple[Array, ...]) -> tuple[Any, Any]:
            (_, (pg, vl)), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(
                eqx.combine(c[0], static), batch
            )
            updates, opt_state = opt.update(grads, c[1], c[0])
            return (eqx.apply_updates(c[0], updates), opt_state), (pg, vl)

        def epoch(c: tuple[Any, Any], k: Array) -> tuple[Any, tuple[Array, Array]]:
            order = jax.random.permutation(k, size).reshape(cfg.minibatches, -1)
            return jax.lax.scan(minibatch, c, tuple(a[order] for a in flat))

        (params, opt_state), (pg, vl) = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, cfg.epochs)
        )
        return eqx.combine(params, static), opt_state, pg, vl

    return update


def make_iteration(
    world: CarWorld, cfg: PPOConfig
) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
    """`iteration(state) -> (state, metrics)`: collect `rollout_steps`, then update, jitted."""
    check_world(world, cfg)
    collect, update = make_collect(world, cfg), make_update(cfg)

    def iteration(state: TrainState) -> tuple[TrainState, Metrics]:
        key, k_roll, k_epochs = jax.random.split(state.key, 3)
        worlds, samples, tally = collect(state.net, start_worlds(state), k_roll)
        last_obs = jax.vmap(world.observe)(worlds.envs)
        last_value = jax.vmap(jax.vmap(state.net.value))(last_obs)
        net, opt_state, pg, vl = update(state.net, state.opt_state, samples, last_value, k_epochs)
        leaves = jax.tree.leaves(eqx.filter(net, eqx.is_array))
        finite = jnp.all(jnp.isfinite(pg)) & jnp.all(jnp.isfinite(vl))
        finite = finite & jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
        finished, return_sum, reached_sum, intervention = tally
        metrics = Metrics(
            finished=jnp.sum(finished),
            return_sum=jnp.sum(return_sum),
            reached_sum=jnp.sum(reached_sum),
            intervention=jnp.mean(intervention),
            policy_loss=jnp.mean(pg),
            value_loss=jnp.mean(vl),
            non_finite=~finite,
        )
        state = eqx.tree_at(
            lambda s: (
                s.net,
                s.opt_state,
                s.envs,
                s.reached,
                s.returns,
                s.key,
                s.env_steps,
                s.updates,
            ),
            state,
            (
                net,
                opt_state,
                worlds.envs,
                worlds.reached,
                worlds.returns,
                key,
                state.env_steps + cfg.steps_per_iter,
                state.updates + cfg.epochs * cfg.minibatches,
            ),
        )
        return state, metrics

    return eqx.filter_jit(iteration)


def _initial_net(world: CarWorld, fresh: ActorCritic, path: str) -> ActorCritic:
    """The actor-critic of the PPO file `path`, which must fit `world` and `fresh`'s shapes."""
    from mamps.ppo.policy import load_net, observing_world

    net, file_world = load_net(Path(path))
    observing_world(file_world, world)
    shapes = [x.shape for x in jax.tree.leaves(eqx.filter(fresh, eqx.is_array))]
    if [x.shape for x in jax.tree.leaves(eqx.filter(net, eqx.is_array))] != shapes:
        raise ValueError(
            f"init_policy={path!r} holds a network of another hidden width than "
            f"hidden_width; set hidden_width to the file's."
        )
    return net


def _nearest_distance(state: CarState) -> Array:
    """(N,) each car's distance to the nearest other car's or obstacle's centre."""
    cars = squared_distances(state.positions, state.positions)
    cars = jnp.where(jnp.eye(cars.shape[0], dtype=bool), jnp.inf, cars)
    d_sq = jnp.min(cars, axis=1)
    if state.obstacles.shape[0]:
        d_sq = jnp.minimum(d_sq, jnp.min(squared_distances(state.positions, state.obstacles), 1))
    return jnp.sqrt(d_sq)


def _goal_distance(states: CarState) -> Array:
    """(E, N) each car's distance to its goal."""
    return jnp.linalg.norm(states.positions - states.goals, axis=-1)


def _reset_where(world: CarWorld, done: Array, states: CarState, keys: Array) -> CarState:
    """`states` with the worlds where `done` replaced by fresh starts."""
    fresh = jax.vmap(world.reset)(keys)

    def pick(a: Array, b: Array) -> Array:
        return jnp.where(done.reshape(-1, *([1] * (a.ndim - 1))), a, b)

    return jax.tree.map(pick, fresh, states)
