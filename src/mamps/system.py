"""The protocol a multi-agent system implements to be shielded.

The shield depends on this protocol only. A user shields their own robots (drones, arms,
boats) by writing these few pure functions over a state pytree and per-agent arrays; nothing
here knows about cars.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
from jax import Array

State = Any
"""A pytree holding the whole multi-agent state (agents, goals, obstacles, ...)."""


@runtime_checkable
class MultiAgentSystem(Protocol):
    """A deterministic multi-agent system with per-agent safe and stable sets.

    Every method is pure and traceable by JAX (jit, vmap, scan). Per-agent arrays have the
    agent axis first.

    Non-finite actions are the shield's to handle, in one place: a proposed action holding a
    NaN or inf is irrecoverable under any configuration that keeps it, so the shield gives
    that agent its backup action, and in its checks simulates it with the backup action.
    `step` is only ever given the finite actions the shield returns (or a finite backup), and
    need not handle non-finite ones itself; what it does with them outside the shield
    (unshielded, or under method "none", which hands proposals on unchanged) is the system's
    own choice and no part of the guarantee.

    Exact rest: a stable set such as "at rest" must be reached exactly, so braking must land
    on v == 0 for the system's time step (`mamps.rest.brake_to_rest`, and `check_system`,
    which names the pitfall when it does not).

    The optional methods below are found by name; the functions at the end of this module
    (`step_checks`, `recovers_within`, `recovery_check`) are their one
    lookup, each with the plain protocol's computation as its default.

    Optional: a system may also define `step_checks(state, next_state) -> (ok, ok_stable)`
    returning exactly `(safe_step(state, next_state), safe_step(...) & stable(next_state))`,
    computed more cheaply (a backup rollout needs both at every step). The shield calls it
    through `step_checks` below when it exists.

    Optional: `recovery_check(state, first_actions, horizon) -> (check, complete) | None`.
    `check(b)` must return, for every configuration b (bool[N]), the eta of the shield's
    generic check: per agent, whether it is recoverable (Algorithm 2 over `horizon` states)
    after one step in which agent i takes `first_actions[i]` where b_i and its backup action
    otherwise. The shield calls it once per decision and uses `check` for every configuration
    where `complete` (a bool array) holds, and its generic rollout elsewhere; returning None
    means "no fast check here". The car world's broad phase (`mamps.cars.broad_phase`) is one;
    `check_system` compares it with the generic rollout.

    Optional: `recovers_within(state, steps) -> bool[N]`, an early decision for the backup
    rollout. True for agent i only where, from `state` on, the backup keeps agent i safe on
    every step (`safe_step`) and brings it to its stable set within `steps` more steps, so
    that Algorithm 2, continued from `state`, must find it recoverable (False is always
    allowed: it means "not known yet"). The shield's rollout marks an agent that is safe up
    to `state` and passes it recoverable at once, and stops when every agent is decided, so
    the decisions are unchanged and come sooner. `check_system` compares the rollout with and
    without it.

    Optional: `agent_leaves(state) -> pytree`, the declaration of which arrays of a state
    carry the agent axis: a pytree of the per-agent arrays of `state` (each (N, ...)), for
    example `(state.agents, state.goals)`, and not the obstacles, even where there are N of
    those. `check_system` reads it (through `agent_leaves` below, or its own `agent_leaves`
    argument) to test that an agent in its stable set is at rest: the backup's step leaves
    its rows of these arrays unchanged. Nothing is guessed from shapes.
    """

    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        ...

    @property
    def action_dim(self) -> int:
        """Size of one agent's action."""
        ...

    @property
    def recovery_horizon(self) -> int:
        """Smallest number of states a backup rollout must hold so that any agent can stop.

        A recoverability check that starts at a state s and covers this many states (s and
        the ones after it) sees the slowest-to-stop agent come to rest.
        """
        ...

    def step(self, state: State, actions: Array) -> State:
        """The dynamics f: next state after applying `actions` (N, action_dim)."""
        ...

    def safe(self, state: State) -> Array:
        """bool[N]: agent i is in its safe set X_safe^i at `state`."""
        ...

    def safe_step(self, state: State, next_state: State) -> Array:
        """bool[N]: agent i stays safe on the whole transition state -> next_state.

        A sampled-safety system returns `safe(next_state)`; a continuous-time one also checks
        what happens between the two samples.
        """
        ...

    def stable(self, state: State) -> Array:
        """bool[N]: agent i is in its stable set X_stable^i (a subset of X_safe^i)."""
        ...

    def backup(self, state: State) -> Array:
        """The backup policy's actions (N, action_dim): recover, and keep stable agents stable."""
        ...


def step_checks(system: MultiAgentSystem, state: State, next_state: State) -> tuple[Array, Array]:
    """(ok, ok & stable(next_state)) with ok = `system.safe_step(state, next_state)`.

    Uses the system's own `step_checks` when it defines one (a fused, cheaper computation of
    the same two arrays), else the two protocol calls.
    """
    fused = getattr(system, "step_checks", None)
    if fused is not None:
        ok, ok_stable = fused(state, next_state)
        return ok, ok_stable
    ok = system.safe_step(state, next_state)
    return ok, ok & system.stable(next_state)


def has_early_decision(system: MultiAgentSystem) -> bool:
    """Whether the system defines the optional early decision `recovers_within`."""
    return getattr(system, "recovers_within", None) is not None


def recovery_check(
    system: MultiAgentSystem, state: State, first_actions: Array, horizon: int
) -> tuple[Callable[[Array], Array], Array] | None:
    """The system's own `recovery_check(state, first_actions, horizon)`, or None.

    None where the system defines no such method, or where its method returns None: the
    shield then runs its generic rollout for every configuration.
    """
    fast = getattr(system, "recovery_check", None)
    if fast is None:
        return None
    made: tuple[Callable[[Array], Array], Array] | None = fast(state, first_actions, horizon)
    return made


def recovers_within(system: MultiAgentSystem, state: State, steps: Array) -> Array | None:
    """The system's early decision `recovers_within(state, steps)` (bool[N]), or None.

    None where the system defines no such method: the rollout then decides every agent by
    simulating it to its stable set or its first unsafe step.
    """
    early = getattr(system, "recovers_within", None)
    if early is None:
        return None
    sure: Array = early(state, steps)
    return sure


def agent_leaves(
    system: MultiAgentSystem, state: State, declared: Callable[[State], Any] | None = None
) -> list[Array] | None:
    """The per-agent arrays of `state` (each with the agent axis first), or None if undeclared.

    `declared` (a function of the state) where given, else the system's optional
    `agent_leaves(state)`; None where neither declares them. Raises ValueError where a
    declared array does not have N rows.
    """
    select = declared if declared is not None else getattr(system, "agent_leaves", None)
    if select is None:
        return None
    leaves: list[Array] = jax.tree.leaves(select(state))
    n = system.n_agents
    for k, leaf in enumerate(leaves):
        if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != n:
            raise ValueError(
                f"agent_leaves declares an array of shape {jnp.shape(leaf)} (leaf {k}); "
                f"every per-agent array must have the agent axis first ({n} rows)."
            )
    return leaves
