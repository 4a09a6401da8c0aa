"""The one shielded step, and the episode program built on it.

`shielded_step` is the only place where a proposed action meets the shield and the world:
the evaluation's episodes, the trainer's collection and the interop environments all call it.
It takes the world that is stepped and the shield (which holds the system it simulates) as
two arguments, so a shield may simulate another model than the world it protects.

Below the evaluation and the trainer; it imports neither.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from mamps.cars import CarState, CarWorld
from mamps.disturbances import Disturb

Policy = Callable[[CarState, Array], Array]
"""A policy of the library: `policy(state, key) -> actions (N, action_dim)`."""
Actor = Callable[[Array], Array]
"""A decentralised joint actor: `observations (N, obs_dim) -> actions (N, action_dim)`;
`mamps.baselines.observation_policy(world, actor)` makes it a `Policy`."""
DISTURBANCE_STREAM = 0x5117
"""`fold_in` tag of an episode key's disturbance stream (apart from its reset and policy
keys, so that disturbing an episode changes nothing else about it)."""
STUCK_STEPS = 100
"""An agent that never reached its goal and was at rest for this many final steps is stuck."""


class StepInfo(eqx.Module):
    """What the shield did on one step."""

    actions: Array  # (N, 2) float32: the actions handed to world.step (the shield's output)
    use_learned: Array  # (N,) bool: agent i kept its proposed action
    certified: Array  # () bool: the shield verified the actions lead to a recoverable state
    iterations: Array  # () int32: recoverability checks spent (0 without a shield)


def shielded_step(
    world: CarWorld,
    shield: Any,
    state: CarState,
    proposed: Array,
    disturbance: Array | None = None,
) -> tuple[CarState, StepInfo]:
    """Shield `proposed` at `state` and step `world` with the result.

    `shield` is a `mamps.Shield` (it simulates its own `shield.system`) or None: then the
    proposals are executed as they are, with no check (`iterations` 0, `certified` False).
    `disturbance` (N, 2) is the slip the world's step applies (see `CarWorld.step`).
    """
    if shield is None:
        actions = jnp.asarray(proposed, jnp.float32)
        use_learned = jnp.ones(world.n_agents, bool)
        certified, iterations = jnp.asarray(False), jnp.asarray(0, jnp.int32)
    else:
        actions, info = shield(state, proposed)
        use_learned, certified, iterations = info.use_learned, info.certified, info.iterations
    info = StepInfo(
        actions=actions,
        use_learned=use_learned,
        certified=jnp.asarray(certified, bool),
        iterations=jnp.asarray(iterations, jnp.int32),
    )
    return world.step(state, actions, disturbance), info


def auto_reset(world: CarWorld, state: CarState, key: Array) -> tuple[CarState, Array]:
    """`(state, False)`, or `(world.reset(key), True)` once `state` is truncated."""
    done = world.truncated(state)
    fresh = world.reset(key)
    return jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, state), done


# --------------------------------------------------------------------------- episodes


class StepRecord(eqx.Module):
    """What one shielded step did, per agent (a time axis is added by the scan)."""

    agents: Array  # (N, 4) state after the step: x, y, v, theta
    actions: Array  # (N, 2) actions handed to world.step (the shield's output)
    use_learned: Array  # (N,) bool: agent kept its proposed action
    safe: Array  # (N,) bool: safe over the whole step (swept closest approach)
    safe_sampled: Array  # (N,) bool: safe at the reached sample (the paper's check)
    reached: Array  # (N,) bool: at its goal after the step
    reward: Array  # (N,) reward of the step
    iterations: Array  # () int: recoverability checks the shield spent
    certified: Array  # () bool: the shield verified the action leads to a recoverable state
    steer: Array | None = None  # (N,) the state's steering memory after the step (committed)


class Episode(eqx.Module):
    """A batch of episodes (leading episode axis) or one episode: start and per-step records."""

    start: CarState  # the start state
    start_safe: Array  # (N,) bool: safe at the start
    start_reached: Array  # (N,) bool: at its goal at the start
    steps: StepRecord  # per-step records with a time axis


def episode_fn(
    world: CarWorld, policy: Policy, shield: Any, steps: int, disturb: Disturb | None = None
) -> Callable[[Array], Episode]:
    """`run(key) -> Episode` for one episode of `steps` shielded steps.

    `shield=None` runs the policy without a shield and without any recoverability check
    (`iterations` 0, `certified` False); method "none" instead reports what a check would say.
    `disturb` draws each step's slips (`mamps.disturbances`), from a key of its own, so the
    start states and the policy's randomness are those of the undisturbed episodes.
    Safety is judged on the states the world reached, swept, with the bare clearances.
    """
    judge = dataclasses.replace(world, safety="swept", disturbance=0.0)

    def run(key: Array) -> Episode:
        key_reset, key_policy = jax.random.split(key)
        key_disturb = jax.random.fold_in(key, DISTURBANCE_STREAM)
        start = world.reset(key_reset)

        def body(state: CarState, t: Array) -> tuple[CarState, StepRecord]:
            proposed = policy(state, jax.random.fold_in(key_policy, t))
            w = None if disturb is None else disturb(state, jax.random.fold_in(key_disturb, t))
            nxt, info = shielded_step(world, shield, state, proposed, w)
            record = StepRecord(
                agents=nxt.agents,
                actions=info.actions,
                use_learned=info.use_learned,
                safe=judge.safe_step(state, nxt),
                safe_sampled=judge.safe(nxt),
                reached=world.reached(nxt),
                reward=world.reward(state, info.actions, nxt),
                iterations=info.iterations,
                certified=info.certified,
                steer=nxt.steer,
            )
            return nxt, record

        _, records = jax.lax.scan(body, start, jnp.arange(steps))
        return Episode(
            start=start,
            start_safe=judge.safe(start),
            start_reached=world.reached(start),
            steps=records,
        )

    return run


def episode_keys(seed: int, episodes: int) -> Array:
    """The reset and policy keys of `episodes` paired episodes (the same for every method)."""
    return jax.random.split(jax.random.key(seed), episodes)


def run_episodes(
    world: CarWorld,
    policy: Policy,
    shield: Any,
    keys: Array,
    steps: int | None = None,
    disturb: Disturb | None = None,
) -> Episode:
    """Run a batch of episodes as one jit-compiled program; results as NumPy arrays.

    The compiled program is kept per (world, shield, steps, disturb) and policy: calling
    again with the same policy function (not a new closure of it) compiles nothing, and a
    policy that is an equinox Module (`mamps.baselines.observation_policy` of a network) is
    traced, so new weights reuse the program too.
    With several devices the episodes are split across them with `shard_map`, each shard
    running its own loops. (Two CPU cores split into two JAX devices run slower than one
    device: 6.1 s against 4.2 s for 128 4A4O MAMPS episodes, so the command keeps JAX's
    single CPU device.)
    """
    steps = steps or world.episode_steps
    devices = len(jax.local_devices())
    count = keys.shape[0]
    devices = devices if devices > 1 and count >= devices else 1
    try:
        program = _episodes_program(world, shield, steps, disturb, devices)
    except TypeError:  # an argument that cannot be a cache key: compile for this call only
        program = _episodes_program.__wrapped__(world, shield, steps, disturb, devices)
    if devices > 1:
        padded = -(-count // devices) * devices
        keys = jnp.concatenate([keys, keys[: padded - count]])
    episodes = jax.device_get(program(policy, keys))
    return jax.tree.map(lambda a: a[:count], episodes)


@functools.lru_cache(maxsize=32)
def _episodes_program(
    world: CarWorld,
    shield: Any,
    steps: int,
    disturb: Disturb | None,
    devices: int,
) -> Callable[[Policy, Array], Episode]:
    """`(policy, keys) -> episodes`, jitted and vmapped over the keys.

    The policy's arrays are traced, the rest of it is static; with `devices` > 1 the
    episodes are split over that many devices.
    """

    def run(policy: Policy, keys: Array) -> Episode:
        batch = jax.vmap(episode_fn(world, policy, shield, steps, disturb))
        if devices == 1:
            return batch(keys)
        mesh = Mesh(np.asarray(jax.local_devices()[:devices]), ("episodes",))
        sharded = jax.shard_map(
            batch, mesh=mesh, in_specs=P("episodes"), out_specs=P("episodes"), check_vma=False
        )
        return sharded(keys)

    return eqx.filter_jit(run)


# --------------------------------------------------------------------------- outcomes


class Outcomes(eqx.Module):
    """Per-agent-episode outcomes of one episode or a batch (leading axes ..., then N)."""

    reached: Array  # (..., N) bool: reached its goal at the start or at some step
    safe: Array  # (..., N) bool: safe at the start and on every (swept) step
    safe_sampled: Array  # (..., N) bool: safe at the start and at every sample
    returns: Array  # (..., N) float32: undiscounted return
    stuck: Array  # (..., N) bool: never reached, and at rest for the last STUCK_STEPS steps
    steps_to_goal: Array  # (..., N) int32: steps until first reached (0 at the start; -1 never)
    backup_steps: Array  # (..., N) int32: steps on the backup
    n_steps: int = eqx.field(static=True)  # steps per episode

    @property
    def pr_goal(self) -> float:
        """Fraction of agent-episodes that reached the goal."""
        return float(jnp.mean(self.reached))

    @property
    def pr_safe(self) -> float:
        """Fraction of agent-episodes never unsafe (swept)."""
        return float(jnp.mean(self.safe))

    @property
    def pr_stuck(self) -> float:
        """Fraction of agent-episodes stuck (see `stuck`)."""
        return float(jnp.mean(self.stuck))

    @property
    def mean_return(self) -> float:
        """Mean over episodes and agents of the undiscounted return."""
        return float(jnp.mean(self.returns))

    @property
    def intervention_rate(self) -> float:
        """Fraction of agent-steps on the backup (needs the step count: see `outcomes`)."""
        return float(jnp.mean(self.backup_steps)) / self.n_steps

    @property
    def mean_steps_to_goal(self) -> float:
        """Mean steps to the goal over the agent-episodes that reached it (nan if none)."""
        hit = self.steps_to_goal >= 0
        count = int(jnp.sum(hit))
        return float(jnp.sum(jnp.where(hit, self.steps_to_goal, 0))) / count if count else np.nan


def outcomes(episodes: Episode) -> Outcomes:
    """Per-agent outcomes of one episode or a batch of them (time axis second to last)."""
    steps = episodes.steps
    n_steps = steps.reached.shape[-2]
    first = jnp.argmax(steps.reached, axis=-2).astype(jnp.int32) + 1
    ever = jnp.any(steps.reached, axis=-2)
    reached = episodes.start_reached | ever
    steps_to_goal = jnp.where(episodes.start_reached, 0, jnp.where(ever, first, -1))
    tail = min(STUCK_STEPS, n_steps)
    at_rest = jnp.all(steps.agents[..., -tail:, :, 2] == 0, axis=-2)
    return Outcomes(
        reached=reached,
        safe=episodes.start_safe & jnp.all(steps.safe, axis=-2),
        safe_sampled=episodes.start_safe & jnp.all(steps.safe_sampled, axis=-2),
        returns=jnp.sum(steps.reward, axis=-2),
        stuck=~reached & at_rest & (n_steps >= STUCK_STEPS),
        steps_to_goal=steps_to_goal.astype(jnp.int32),
        backup_steps=jnp.sum(~steps.use_learned, axis=-2).astype(jnp.int32),
        n_steps=int(n_steps),
    )
