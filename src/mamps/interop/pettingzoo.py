"""A PettingZoo `ParallelEnv` over the car world: the numpy dict API for other MARL libraries.

Dicts keyed by agent name exist only here; underneath, one jit-compiled function per world
(and shield) takes the same shielded step (`mamps.episode.shielded_step`) as the trainer and
the evaluation.
PettingZoo and Gymnasium are an optional extra (`pip install 'mamps[interop]'`) and are
imported only when an environment is made.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.episode import shielded_step

if TYPE_CHECKING:
    from pettingzoo import ParallelEnv

RENDER_MODES = ("rgb_array",)


class _Transition(eqx.Module):
    """What one env step computes on the device, fetched to the host in one transfer."""

    state: CarState  # the next state
    obs: Array  # (N, obs_dim) float32
    reward: Array  # (N,) float32
    reached: Array  # (N,) bool
    safe: Array  # (N,) bool: world.safe_step over the transition
    invalid_action: Array  # (N,) bool: the proposed action was not finite
    use_learned: Array  # (N,) bool: the shield kept the proposed action (True without one)
    certified: Array  # () bool: the shield verified the result is recoverable (False without one)
    truncated: Array  # () bool


@functools.cache
def _compiled(world: CarWorld, shield: str | None) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """jit-compiled reset and step for one world and shield method (cached across envs)."""
    guard = None
    if shield is not None:
        from mamps.shield import Shield

        guard = Shield(world, method=shield)

    def reset(key: Array) -> tuple[CarState, Array, Array, Array]:
        state = world.reset(key)
        return state, world.observe(state), world.reached(state), world.safe(state)

    def step(state: CarState, proposed: Array) -> _Transition:
        nxt, info = shielded_step(world, guard, state, proposed)
        return _Transition(
            state=nxt,
            obs=world.observe(nxt),
            reward=world.reward(state, info.actions, nxt),
            reached=world.reached(nxt),
            safe=world.safe_step(state, nxt),
            invalid_action=nxt.invalid_action | ~jnp.all(jnp.isfinite(proposed), axis=-1),
            use_learned=info.use_learned,
            certified=info.certified,
            truncated=world.truncated(nxt),
        )

    return jax.jit(reset), jax.jit(step)


class _CarParallelEnv:
    """The car world as a PettingZoo parallel environment (mixed into `ParallelEnv`).

    Agents are "agent_0" ... "agent_{N-1}". Observations are float32 Box(obs_dim,) rows of
    `CarWorld.observe`; actions Box([-max_accel, -max_steer], [max_accel, max_steer]) (values
    outside are clipped by the world; a missing or non-finite action is replaced by straight
    braking, or first by the world's backup (`CarWorld.backup_policy`) under a shield other
    than "none", and reported in `infos[agent]["invalid_action"]`). Rewards are
    `CarWorld.reward`; nothing terminates; every agent is truncated after `episode_steps`.
    """

    metadata: dict[str, Any] = {
        "name": "mamps_cars_v0",
        "render_modes": list(RENDER_MODES),
        "is_parallelizable": True,
    }

    def __init__(
        self, world: CarWorld, shield: str | None, seed: int | None, render_mode: str | None
    ) -> None:
        from gymnasium import spaces

        self.world = world
        self.metadata = {**self.metadata, "render_fps": round(1 / world.dt)}
        self.shield = shield
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(world.n_agents)]
        self.agents = list(self.possible_agents)
        high = np.array([world.max_accel, world.max_steer], np.float32)
        self.observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (world.obs_dim,), np.float32)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-high, high, (2,), np.float32) for a in self.possible_agents
        }
        state_dim = 6 * world.n_agents + 2 * world.n_obstacles
        self.state_space = spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        self._reset_fn, self._step_fn = _compiled(world, shield)
        self._key = _seed_key(seed)
        self._state: CarState | None = None
        self._highlight = np.zeros(world.n_agents, bool)

    # ----------------------------------------------------------------------------- API

    def observation_space(self, agent: str) -> Any:
        """The (shared, cached) observation space of `agent`."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Any:
        """The (shared, cached) action space of `agent`."""
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; `seed` restarts the env's key stream (None continues it)."""
        del options  # no options
        if seed is not None:
            self._key = _seed_key(seed)
        self._key, key = jax.random.split(self._key)
        state, obs, reached, safe = jax.device_get(self._reset_fn(key))
        self._state = state
        self._highlight = np.zeros(self.world.n_agents, bool)
        self.agents = list(self.possible_agents)
        infos = {
            a: {"reached": bool(reached[i]), "safe": bool(safe[i]), "invalid_action": False}
            for i, a in enumerate(self.agents)
        }
        return self._per_agent(obs), infos

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Advance every agent one step; returns obs, rewards, terminations, truncations, infos."""
        if self._state is None or not self.agents:
            raise RuntimeError(
                "step() called before reset() or after the episode ended; call reset() first."
            )
        proposed = self._actions_array(actions)
        out: _Transition = jax.device_get(self._step_fn(self._state, proposed))
        self._state = out.state
        truncated = bool(out.truncated)
        self._highlight = ~np.asarray(out.use_learned)
        infos: dict[str, dict[str, Any]] = {}
        for i, a in enumerate(self.agents):
            info = {
                "reached": bool(out.reached[i]),
                "safe": bool(out.safe[i]),
                "invalid_action": bool(out.invalid_action[i]),
            }
            if self.shield is not None:
                info["intervened"] = bool(not out.use_learned[i])
                info["certified"] = bool(out.certified)
            infos[a] = info
        obs = self._per_agent(out.obs)
        rewards = {a: float(out.reward[i]) for i, a in enumerate(self.agents)}
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, truncated)
        if truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """An RGB image (H, W, 3) of the current state (render_mode "rgb_array")."""
        if self.render_mode is None or self._state is None:
            return None
        from mamps.render import rgb_array

        return rgb_array(
            self.world, self._state, highlight=self._highlight if self.shield is not None else None
        )

    def state(self) -> np.ndarray:
        """Global state: every agent's (x, y, v, theta), then goals, then obstacles."""
        if self._state is None:
            raise RuntimeError("state() called before reset(); call reset() first.")
        s = self._state
        return np.concatenate(
            [np.ravel(s.agents), np.ravel(s.goals), np.ravel(s.obstacles)]
        ).astype(np.float32)

    def close(self) -> None:
        """Nothing to release."""

    @property
    def world_state(self) -> CarState | None:
        """The current `CarState` (numpy leaves), for policies written against the world."""
        return self._state

    # ----------------------------------------------------------------------------- helpers

    def _per_agent(self, rows: Any) -> dict[str, np.ndarray]:
        rows = np.asarray(rows, np.float32)
        return {a: rows[i] for i, a in enumerate(self.possible_agents) if a in self.agents}

    def _actions_array(self, actions: dict[str, Any]) -> np.ndarray:
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(
                f"actions for unknown or finished agents {sorted(unknown)}; "
                f"live agents are {self.agents}."
            )
        out = np.full((self.world.n_agents, 2), np.nan, np.float32)  # missing: the backup
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act = np.asarray(actions[a], np.float32)
                if act.shape != (2,):
                    raise ValueError(
                        f"action of {a} has shape {act.shape}; it must be (2,) "
                        "[acceleration, steering]."
                    )
                out[i] = act
        return out


def _seed_key(seed: int | None) -> Array:
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    return jax.random.key(seed)


@functools.cache
def _env_class() -> type:
    from pettingzoo import ParallelEnv

    return type(
        "CarParallelEnv",
        (_CarParallelEnv, ParallelEnv),
        {"__module__": __name__, "__doc__": _CarParallelEnv.__doc__},
    )


def pettingzoo_env(
    n_agents: int = 3,
    n_obstacles: int = 3,
    *,
    shield: str | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    **world_kwargs: Any,
) -> ParallelEnv:
    """A PettingZoo `ParallelEnv` over `CarWorld(n_agents, n_obstacles, **world_kwargs)`.

    Args:
        n_agents: Number of agents ("agent_0" ...).
        n_obstacles: Number of obstacles.
        shield: None, or a `mamps.Shield` method ("none", "naive", "mamps", "exact") applied
            to the proposed actions inside every step; infos then report "intervened" (the
            agent's action was replaced by the backup) and "certified".
        seed: Seed of the env's key stream (`reset(seed=...)` restarts it); None draws one.
        render_mode: None or "rgb_array".
        **world_kwargs: Any other `CarWorld` field (episode_steps, safety, dt, ...);
            `backup_policy` ("swerve" or "brake") is the shield's backup.

    Raises:
        ValueError: For an invalid world, shield method or render mode.
        ImportError: When the interop extra (pettingzoo, gymnasium) is not installed.
    """
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode={render_mode!r} is not supported; use None or "
            f"{', '.join(map(repr, RENDER_MODES))}."
        )
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise ValueError(f"seed={seed!r} must be an integer or None.")
    world = CarWorld(n_agents=n_agents, n_obstacles=n_obstacles, **world_kwargs)
    if shield is not None:
        from mamps.shield import Shield

        Shield(world, method=shield)  # validates the method before anything is compiled
    try:
        cls = _env_class()
    except ImportError as err:
        raise ImportError(
            "pettingzoo_env needs the interop extra: "
            "pip install 'mamps[interop]' (pettingzoo, gymnasium)."
        ) from err
    env: ParallelEnv = cls(world, shield, seed, render_mode)
    return env
