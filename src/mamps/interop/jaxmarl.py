"""A JaxMARL `MultiAgentEnv` over the car world, optionally shielded: the JAX dict API.

JaxMARL's convention (`reset(key) -> (obs, state)`, `step(key, state, actions) -> (obs,
state, rewards, dones, infos)`, agent-name dicts, auto-reset inside `step`) over the same
`CarWorld`; every step goes through `mamps.episode.shielded_step`, the shielded step of the
trainer and the evaluation. Everything is pure JAX: jit it, vmap it over environments, scan
it over time. JaxMARL is part of the interop extra (`pip install 'mamps[interop]'`) and is
imported only when an environment is made.
"""

from __future__ import annotations

import functools
import sys
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.interop._transition import adapter_class, make_shield, transition

if TYPE_CHECKING:
    from jaxmarl.environments.multi_agent_env import MultiAgentEnv

Obs = dict[str, Array]


class _CarMultiAgentEnv:
    """The car world as a JaxMARL environment (mixed into `MultiAgentEnv`).

    Agents are "agent_0" ... "agent_{N-1}"; the state is a `mamps.CarState`. Observations
    are float32 Box(obs_dim,) rows of `CarWorld.observe`; actions float32
    Box([-max_accel, -max_steer], [max_accel, max_steer]) (the world clips values outside; a
    non-finite action is replaced by braking, or first by the shield's backup, and reported
    in `infos["invalid_action"]`). Rewards are `CarWorld.reward`. Nothing terminates: every
    agent is done after `episode_steps` (a time limit), and `step` then resets.

    Infos are (N,) arrays in agent order (JaxMARL's convention for per-agent values):
    "reached", "safe" (over the step, `CarWorld.safe_step`), "invalid_action" and, under a
    shield, "intervened" (the agent's action was replaced by the backup) and "certified" (the
    shield verified that the next state is recoverable; the same for every agent).
    """

    world: CarWorld
    shield: str | None
    agents: list[str]
    observation_spaces: dict[str, Any]
    action_spaces: dict[str, Any]

    def __init__(self, world: CarWorld, shield: str | None) -> None:
        from jaxmarl.environments import spaces

        super().__init__(num_agents=world.n_agents)  # type: ignore[call-arg]
        self.world = world
        self.shield = shield
        self._shield = make_shield(world, shield)
        high = np.array([world.max_accel, world.max_steer], np.float32)
        self.observation_spaces = {
            a: spaces.Box(-jnp.inf, jnp.inf, (world.obs_dim,), jnp.float32) for a in self.agents
        }
        self.action_spaces = {
            a: spaces.Box(jnp.asarray(-high), jnp.asarray(high), (2,), jnp.float32)
            for a in self.agents
        }

    @functools.partial(jax.jit, static_argnums=(0,))
    def reset(self, key: Array) -> tuple[Obs, CarState]:
        """A random stable start (`CarWorld.reset`) and its observations."""
        state = self.world.reset(key)
        return self.get_obs(state), state

    @functools.partial(jax.jit, static_argnums=(0,))
    def step_env(
        self, key: Array, state: CarState, actions: dict[str, Array]
    ) -> tuple[Obs, CarState, dict[str, Array], dict[str, Array], dict[str, Array]]:
        """One shielded step without the reset (JaxMARL's `step` adds it)."""
        del key  # the world and the shield are deterministic
        proposed = jnp.stack([jnp.asarray(actions[a], jnp.float32) for a in self.agents])
        tr = transition(self.world, self._shield, state, proposed)
        done = tr.truncated
        dones = {a: done for a in self.agents} | {"__all__": done}
        rewards = {a: tr.reward[i] for i, a in enumerate(self.agents)}
        infos = {"reached": tr.reached, "safe": tr.safe, "invalid_action": tr.invalid_action}
        if self._shield is not None:
            infos["intervened"] = ~tr.use_learned
            infos["certified"] = jnp.broadcast_to(tr.certified, (self.world.n_agents,))
        obs = {a: tr.obs[i] for i, a in enumerate(self.agents)}
        return obs, tr.state, rewards, dones, infos

    def get_obs(self, state: CarState) -> Obs:
        """Per-agent observations of `state` (`CarWorld.observe`)."""
        rows = self.world.observe(state)
        return {a: rows[i] for i, a in enumerate(self.agents)}

    def get_avail_actions(self, state: CarState) -> dict[str, Array]:
        """Every action is available (continuous actions; a mask over the two components)."""
        del state
        return {a: jnp.ones(2, bool) for a in self.agents}

    @property
    def name(self) -> str:
        """The environment's name."""
        return "mamps_cars"

    @property
    def agent_classes(self) -> dict[str, list[str]]:
        """One class of identical cars."""
        return {"car": list(self.agents)}


def _multi_agent_env() -> type:
    # Importing jaxmarl 0.2.0 imports all its environments; its optional MABrax import points
    # sys.stdout and sys.stderr back at the process's own streams (which would take a
    # notebook's or a test's output away from it), so they are put back afterwards.
    stdout, stderr = sys.stdout, sys.stderr
    try:
        from jaxmarl.environments.multi_agent_env import MultiAgentEnv
    finally:
        sys.stdout, sys.stderr = stdout, stderr
    base: type = MultiAgentEnv
    return base


def jaxmarl_env(
    n_agents: int = 3,
    n_obstacles: int = 3,
    *,
    shield: str | None = None,
    **world_kwargs: Any,
) -> MultiAgentEnv:
    """A JaxMARL `MultiAgentEnv` over `CarWorld(n_agents, n_obstacles, **world_kwargs)`.

    Args:
        n_agents: Number of agents ("agent_0" ...).
        n_obstacles: Number of obstacles.
        shield: None, or a `mamps.Shield` method ("none", "naive", "mamps", "exact") applied
            to the proposed actions inside every step; infos then report "intervened" and
            "certified".
        **world_kwargs: Any other `CarWorld` field (episode_steps, safety, dt, ...);
            `backup_policy` (`backup_name`) is the shield's backup.

    Raises:
        ValueError: For an invalid world or shield method.
        ImportError: When the interop extra (jaxmarl) is not installed.
    """
    world = CarWorld(n_agents=n_agents, n_obstacles=n_obstacles, **world_kwargs)
    make_shield(world, shield)  # validates the method before anything is compiled
    cls = adapter_class(
        _CarMultiAgentEnv, "CarMultiAgentEnv", _multi_agent_env, "jaxmarl_env", "jaxmarl"
    )
    env: MultiAgentEnv = cls(world, shield)
    return env
