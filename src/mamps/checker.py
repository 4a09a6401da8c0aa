"""`check_system`: test a system against the assumptions of Theorem 1 on sample states.

The shield's guarantee rests on properties of the system that it cannot see by itself
(stable within safe, a sound `safe_step`, a backup that reaches the stable set within the
horizon, optional fast paths equal to the plain protocol). This module checks them on given
states, as Gymnasium's `env_checker` checks an environment; it uses the shield's own
rollout and configuration check, so it tests what the shield will compute.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps import system as protocol
from mamps.shield import backup_rollout, check_configuration, configuration_check, resolve_horizon
from mamps.system import MultiAgentSystem, State, step_checks

EXACT_REST_HINT = (
    "a backup that brakes with u = -v / dt does not reach v == 0 exactly: XLA fuses "
    "v + u * dt into one multiply-add, so v + (-v / dt) * dt is not 0 for most dt; brake with "
    "a select instead (mamps.rest.brake_to_rest), not a weaker stable set such as |v| <= eps"
)
"""The exact-rest pitfall, named in `check_system`'s messages where rest is not reached."""


def check_system(
    system: MultiAgentSystem,
    states: State,
    horizon: int | None = None,
    agent_leaves: Callable[[State], Any] | None = None,
) -> dict[str, int]:
    """Test the assumptions of Theorem 1 on a batch of sample `states` of `system`.

    The shield's guarantee rests on properties of the system that it cannot see by itself;
    this function checks them where it can, on the given states (a pytree of states with one
    leading batch axis, for example `jax.vmap(world.reset)(keys)` plus states in motion, and
    states at the speed limits, from where braking takes longest):

    - the shapes: `safe`, `stable`, `safe_step` return bool[N], `backup` returns finite
      (N, action_dim) actions, `step` returns a state of the same structure;
    - the stable set lies in the safe set: `stable(x) <= safe(x)`;
    - a safe step ends safe: `safe_step(x, x') <= safe(x')` on the backup's step;
    - `step_checks`, if defined, equals `(safe_step, safe_step & stable(next))`;
    - `recovers_within`, if defined, changes no decision of the backup rollout from x;
    - `recovery_check`, if defined, decides as the generic rollout where it says it is
      complete (checked for the all-backup configuration and for the one that keeps the
      backup's own actions as first actions);
    - the backup keeps a stable system stable: all stable at x, all stable after its step;
    - the horizon is long enough: from every state, under the backup, every agent either
      becomes unsafe or reaches its stable set, exactly, within `horizon` states (default
      `system.recovery_horizon`), as Algorithm 2 asks;
    - where the per-agent arrays are declared (`agent_leaves`, a function of a state
      returning them, else the system's optional `agent_leaves` method): a stable agent is at
      rest, its rows of those arrays unchanged by the backup's step. Undeclared, this check
      is skipped; shapes are never used to guess which arrays are per-agent.

    A failure to reach or keep rest names the usual cause (`EXACT_REST_HINT`).

    Returns the number of states and agent-states checked; raises ValueError naming every
    violated property with how often it failed and the first (state, agent) where it did.
    Passing is evidence, not proof: it covers the states given.
    """
    horizon = resolve_horizon(system, horizon)
    n, dims = system.n_agents, system.action_dim
    leaves = jax.tree.leaves(states)
    sizes = {int(np.shape(leaf)[0]) if np.ndim(leaf) else -1 for leaf in leaves}
    if not leaves or len(sizes) != 1 or -1 in sizes:
        raise ValueError(
            "states must be a batch of states: a pytree whose leaves all share one leading "
            f"axis (got leading sizes {sorted(sizes)}; -1: a scalar leaf)."
        )
    count = sizes.pop()
    first = jax.tree.map(lambda a: a[0], states)
    declared = agent_leaves

    def rows(x: State) -> list[Array] | None:
        return protocol.agent_leaves(system, x, declared)

    def shape_of(name: str, fn: Callable[[State], Any]) -> Any:
        try:
            return jax.eval_shape(fn, first)
        except Exception as e:  # a state of the wrong kind, or a broken method
            raise ValueError(
                f"{type(system).__name__}.{name} failed on the first of the given states "
                f"({type(e).__name__}: {e}); states must be a batch (one leading axis) of "
                "this system's states."
            ) from e

    wrong = []
    for name, fn, want in (
        ("safe", system.safe, f"bool[{n}]"),
        ("stable", system.stable, f"bool[{n}]"),
        ("backup", system.backup, f"a float ({n}, {dims}) array"),
    ):
        out = shape_of(name, fn)
        shape, kinds = ((n, dims), "fiu") if name == "backup" else ((n,), "b")
        if getattr(out, "shape", None) != shape or out.dtype.kind not in kinds:
            got = f"{out.dtype}{list(out.shape)}" if hasattr(out, "shape") else type(out).__name__
            wrong.append(f"{name} returned {got}; it must be {want}")
    if not wrong:
        next_s = shape_of("step", lambda x: system.step(x, system.backup(x)))
        structure: Any = jax.tree.structure(next_s)  # (PyTreeDef's == is untyped)
        same = structure == jax.tree.structure(first) and all(
            a.shape == np.shape(b)
            for a, b in zip(jax.tree.leaves(next_s), jax.tree.leaves(first), strict=True)
        )
        if not same:
            wrong.append("step returned a state of another structure or shape than its input")
    if not wrong:
        step_s = shape_of(
            "safe_step", lambda x: system.safe_step(x, system.step(x, system.backup(x)))
        )
        if step_s.shape != (n,) or step_s.dtype.kind != "b":
            wrong.append(
                f"safe_step returned {step_s.dtype}{list(step_s.shape)}; it must be bool[{n}]"
            )
    if wrong:
        raise ValueError(
            f"{type(system).__name__} does not follow the protocol: " + "; ".join(wrong) + "."
        )
    jax.eval_shape(rows, first)  # a declaration of the wrong shape raises here, uncompiled

    def one(x: State) -> dict[str, Array]:
        safe, stable = system.safe(x), system.stable(x)
        actions = system.backup(x)
        nxt = system.step(x, actions)
        ok = system.safe_step(x, nxt)
        fused_ok, fused_stable = step_checks(system, x, nxt)
        end = backup_rollout(system, x, safe, safe & stable, horizon, early=False)
        sooner = backup_rollout(system, x, safe, safe & stable, horizon)
        all_stable = jnp.all(stable)
        finite = jnp.all(jnp.isfinite(actions), axis=-1)
        generic = check_configuration(
            system, x, actions, actions, finite, jnp.ones(n, bool), horizon
        )
        fast = configuration_check(system, x, actions, actions, finite, horizon)
        configs = jnp.stack([jnp.ones(n, bool), jnp.zeros(n, bool)])
        before, after = rows(x), rows(nxt)
        moved = jnp.zeros(n, bool)
        for a, b in zip(before or [], after or [], strict=True):
            moved = moved | jnp.any((a != b).reshape(n, -1), axis=1)
        return {
            "stable but not safe": stable & ~safe,
            "safe_step true but the next state unsafe": ok & ~system.safe(nxt),
            "step_checks differs from (safe_step, safe_step & stable(next))": (fused_ok != ok)
            | (fused_stable != (ok & system.stable(nxt))),
            "non-finite backup action": ~finite,
            "the rollout with recovers_within decides otherwise than without": sooner.recoverable
            != end.recoverable,
            "recovery_check differs from the generic rollout": jnp.any(
                jax.vmap(fast)(configs) != generic[None], axis=0
            ),
            "all stable, but not after the backup's step": jnp.broadcast_to(
                all_stable & ~jnp.all(system.stable(nxt)), (n,)
            ),
            f"neither unsafe nor stable after {horizon} backup states (horizon too short, "
            "or the backup does not reach the stable set; if the stable set asks for rest: "
            f"{EXACT_REST_HINT})": end.safe & ~end.recoverable,
            "stable, but not at rest: the backup's step changes its per-agent arrays "
            f"({EXACT_REST_HINT})": stable & moved,
        }

    failed = jax.device_get(jax.jit(jax.vmap(one))(states))
    problems = []
    for name, bad in failed.items():
        bad = np.asarray(bad, bool)
        if bad.any():
            k, i = np.argwhere(bad)[0]
            problems.append(
                f"{name}: {int(bad.sum())} of {bad.size} agent-states (first: state {k}, agent {i})"
            )
    if problems:
        raise ValueError(
            f"{type(system).__name__} fails the shield's assumptions on the given states:\n- "
            + "\n- ".join(problems)
        )
    return {"states": count, "agent_states": count * n}
