"""A PettingZoo `ParallelEnv` over the car world: the numpy dict API for other MARL libraries.

Dicts keyed by agent name exist only here. Underneath, `env.step` is one call of one
jit-compiled program per world and shield (`mamps.episode.shielded_step`, the trainer's and
the evaluation's shielded step, then observations, rewards and infos) and one transfer of a
single float32 buffer back to the host, which holds the next state too and is handed back
to the next call.
PettingZoo and Gymnasium are an optional extra (`pip install 'mamps[interop]'`) and are
imported only when an environment is made.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NoReturn

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.interop._transition import Transition, adapter_class, make_shield, start, transition

if TYPE_CHECKING:
    from pettingzoo import ParallelEnv

RENDER_MODES = ("rgb_array",)


class _Layout:
    """Where a step's results lie in the one float32 buffer fetched to the host per step.

    The buffer is the next state (agents, goals, obstacles, t, invalid_action, and the
    steering memory where the world keeps one), then observations, rewards and the per-agent
    flags, then the two scalar flags. Every value is exact in float32 (positions and
    steerings are float32, t < 2**24, flags 0 or 1), so the state travels through the buffer
    unchanged: the next step reads it back.
    """

    def __init__(self, world: CarWorld) -> None:
        if world.episode_steps >= 2**24:
            raise ValueError(
                f"episode_steps={world.episode_steps} does not fit the env's float32 buffer; "
                "use episode_steps < 2**24."
            )
        n, m = world.n_agents, world.n_obstacles
        self.n, self.m, self.obs_dim = n, m, world.obs_dim
        self.memory = world.initial_steer() is not None
        sizes = {
            "agents": 4 * n,
            "goals": 2 * n,
            "obstacles": 2 * m,
            "t": 1,
            "last_invalid": n,
            "steer": n if self.memory else 0,
            "obs": n * world.obs_dim,
            "flags": 5 * n,  # reward, reached, safe, invalid_action, use_learned
            "scalars": 2,  # certified, truncated
        }
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, size in sizes.items():
            self.slices[name] = slice(offset, offset + size)
            offset += size

    def pack(self, tr: Transition) -> Array:
        """The buffer of `tr` (inside jit)."""
        s = tr.state
        f32 = jnp.float32
        flags = jnp.stack(
            [tr.reward, tr.reached, tr.safe, tr.invalid_action, tr.use_learned], axis=1
        ).astype(f32)
        parts = [
            s.agents,
            s.goals,
            s.obstacles,
            s.t,
            s.invalid_action,
            *([] if s.steer is None else [s.steer]),
            tr.obs,
            flags,
            jnp.stack([tr.certified, tr.truncated]),
        ]
        return jnp.concatenate([jnp.ravel(p).astype(f32) for p in parts])

    def state(self, buf: Any) -> CarState:
        """The state held in `buf` (a jax array inside jit, or the fetched numpy array)."""
        n, m, sl = self.n, self.m, self.slices
        return CarState(
            agents=buf[sl["agents"]].reshape(n, 4),
            goals=buf[sl["goals"]].reshape(n, 2),
            obstacles=buf[sl["obstacles"]].reshape(m, 2),
            t=buf[sl["t"]][0].astype(np.int32),
            invalid_action=buf[sl["last_invalid"]] != 0,
            steer=buf[sl["steer"]] if self.memory else None,
        )


@functools.cache
def _compiled(world: CarWorld, method: str | None) -> tuple[Callable[..., Any], ...]:
    """jit-compiled reset and step for one world and shield method (cached across envs).

    `reset(key) -> (next key, buffer)` and `step(buffer, proposed) -> buffer`, the buffer laid
    out by `_Layout`: one device call and one transfer per env step.
    """
    shield = make_shield(world, method)
    layout = _Layout(world)

    def reset(key: Array) -> tuple[Array, Array]:
        key, key_reset = jax.random.split(key)
        return key, layout.pack(start(world, world.reset(key_reset)))

    def step(buf: Array, proposed: Array) -> Array:
        return layout.pack(transition(world, shield, layout.state(buf), proposed))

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
        self._layout = _Layout(world)
        self._reset_fn, self._step_fn = _compiled(world, shield)
        self._key = _seed_key(seed)
        self._buf: np.ndarray | None = None  # the last step's buffer (see `_Layout`)
        self._missing = np.full(2, np.nan, np.float32)  # a missing action: the backup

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
        self._key, buf = self._reset_fn(self._key)
        self._buf = np.asarray(buf)
        self.agents = list(self.possible_agents)
        obs, _, infos, _ = self._unpack(self._buf, with_shield=False)
        return obs, infos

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
        if self._buf is None or not self.agents:
            raise RuntimeError(
                "step() called before reset() or after the episode ended; call reset() first."
            )
        # The fetched buffer (under 1 KB) goes back in as the state, so `world_state`,
        # `state()` and `render()` read the same copy without another transfer.
        buf = np.array(self._step_fn(self._buf, self._actions_array(actions)))
        self._buf = buf
        obs, rewards, infos, truncated = self._unpack(buf, with_shield=self.shield is not None)
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, truncated)
        if truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """An RGB image (H, W, 3) of the current state (render_mode "rgb_array")."""
        buf = self._buf
        if self.render_mode is None or buf is None:
            return None
        from mamps.render import rgb_array

        highlight = None
        if self.shield is not None:
            highlight = buf[self._layout.slices["flags"]].reshape(-1, 5)[:, 4] == 0
        return rgb_array(self.world, self._layout.state(buf), highlight=highlight)

    def state(self) -> np.ndarray:
        """Global state: every agent's (x, y, v, theta), then goals, then obstacles."""
        if self._buf is None:
            raise RuntimeError("state() called before reset(); call reset() first.")
        sl = self._layout.slices
        return self._buf[sl["agents"].start : sl["obstacles"].stop].copy()

    def close(self) -> None:
        """Nothing to release."""

    @property
    def world_state(self) -> CarState | None:
        """The current `CarState` (numpy leaves), for policies written against the world."""
        if self._buf is None:
            return None
        return jax.tree.map(np.copy, self._layout.state(self._buf))

    # ----------------------------------------------------------------------------- helpers

    def _unpack(
        self, host: np.ndarray, with_shield: bool
    ) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, dict[str, Any]], bool]:
        """Observations, rewards, infos and the truncation flag of a buffer."""
        sl, n = self._layout.slices, self._layout.n
        obs_rows = host[sl["obs"]].reshape(n, self._layout.obs_dim)
        flags = host[sl["flags"]].reshape(n, 5).tolist()
        certified, truncated = host[sl["scalars"]].tolist()
        obs, rewards, infos = {}, {}, {}
        for i, agent in enumerate(self.possible_agents):
            reward, reached, safe, invalid, use_learned = flags[i]
            obs[agent] = obs_rows[i]
            rewards[agent] = reward
            info = {"reached": reached != 0, "safe": safe != 0, "invalid_action": invalid != 0}
            if with_shield:
                info["intervened"] = use_learned == 0
                info["certified"] = certified != 0
            infos[agent] = info
        return obs, rewards, infos, truncated != 0

    def _actions_array(self, actions: dict[str, Any]) -> np.ndarray:
        missing = self._missing
        try:  # the common case: one (2,) action per agent, stacked without a Python check each
            out = np.array([actions.get(a, missing) for a in self.possible_agents], np.float32)
        except (TypeError, ValueError):
            out = None
        if out is None or out.shape != (self.world.n_agents, 2) or actions.keys() - self.agents:
            self._check_actions(actions)
        return out  # type: ignore[return-value]  # _check_actions raised otherwise

    def _check_actions(self, actions: dict[str, Any]) -> NoReturn:
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(
                f"actions for unknown or finished agents {sorted(unknown)}; "
                f"live agents are {self.agents}."
            )
        for a, act in actions.items():
            shape = np.shape(act)
            if shape != (2,):
                raise ValueError(
                    f"action of {a} has shape {shape}; it must be (2,) [acceleration, steering]."
                )
        raise ValueError(f"actions {actions!r} are not numbers; each must be (2,) float32.")


def _seed_key(seed: int | None) -> Array:
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    return jax.random.key(seed)


def _parallel_env() -> type:
    from pettingzoo import ParallelEnv

    base: type = ParallelEnv
    return base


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
            `backup_policy` (`backup_name`) is the shield's backup.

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
    make_shield(world, shield)  # validates the method before anything is compiled
    cls = adapter_class(
        _CarParallelEnv, "CarParallelEnv", _parallel_env, "pettingzoo_env", "pettingzoo, gymnasium"
    )
    env: ParallelEnv = cls(world, shield, seed, render_mode)
    return env
