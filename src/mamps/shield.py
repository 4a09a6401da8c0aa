"""Multi-agent model predictive shielding: Algorithms 1-3 and equation (1) of the paper.

The shield sees a `MultiAgentSystem` only (step, safe, safe_step, stable, backup). It decides,
per agent, whether the proposed (learned) action is kept or replaced by the backup action, by
simulating the system's own `step` under the backup policy. Every function here is pure and
traceable: jit it, vmap it over states, scan it over an episode.

Departures from the paper where it is silent (see docs/shield.md):

- The shield's own step is checked with `safe_step(state, next_state)`, so under swept
  safety a contact during the executed step is seen too (sampled: `safe(next_state)`, the
  paper).
- The rollout checks each step with `safe_step`, and stops early once every agent is decided;
  the result equals the full-length check.
- MAMPS returns after at most N + 1 checks: if the all-backup configuration fails, it returns
  the backup for every agent with `certified=False` (the literal Algorithm 1 loops forever).
- A non-finite proposed action makes its agent irrecoverable; it is simulated as the backup.
  This is the one place non-finite actions are handled (`mamps.system`): the actions of
  `naive`, `mamps` and `exact` are finite wherever the backup's are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.system import (
    MultiAgentSystem,
    State,
    has_early_decision,
    recovers_within,
    recovery_check,
    step_checks,
)

METHODS: tuple[str, ...] = ("none", "naive", "mamps", "exact")
"""Shield methods by name (see `Shield`)."""
EARLY_EVERY = 8
"""Backup steps between two early decisions (`recovers_within`) in a rollout."""
EXACT_MAX_AGENTS = 12
"""Largest N for `exact`: it checks all 2^N configurations at once (4096 rollouts at N=12)."""


class ShieldInfo(NamedTuple):
    """What the shield decided and why, for one state.

    A NamedTuple, not a `mamps.records.record`: a jitted shield's info is rebuilt from its
    output arrays on every call, and JAX builds a NamedTuple (`tuple.__new__`) faster than a
    dataclass through its `__init__` (a trivial jitted call returning the shield's outputs:
    16.0 us against 17.9, `benchmarks/call_overhead.py`). Update one with `_replace` or
    `eqx.tree_at`.
    """

    use_learned: Array  # (N,) bool: the configuration b; agent i keeps its proposed action
    recoverable: Array  # (N,) bool: eta of the last check (per-agent recoverability)
    certified: Array  # () bool: the returned actions were verified to lead to a recoverable state
    iterations: Array  # () int32: recoverability checks spent


class _Rollout(eqx.Module):
    """Loop state of Algorithm 2 (one backup rollout)."""

    state: State  # x_t, the rollout's current state
    safe: Array  # (N,) bool: eta_safe, agent i was safe at every state and step up to x_t
    recoverable: Array  # (N,) bool: eta_rec, agent i reached its stable set while safe
    t: Array  # () int32: index t of `state` in the rollout x_0 .. x_{horizon-1}


class _Search(eqx.Module):
    """Loop state of the configuration search (Algorithms 1 and 3)."""

    use_learned: Array  # (N,) bool: b, the configuration checked next (or last, once done)
    recoverable: Array  # (N,) bool: eta of the last check
    certified: Array  # () bool: the last check found every agent recoverable
    done: Array  # () bool: the search has returned
    iterations: Array  # () int32: checks spent


# --------------------------------------------------------------------------- Algorithm 2


def _rollout(
    system: MultiAgentSystem, state: State, safe0: Array, stable0: Array, horizon: int
) -> Array:
    """The eta_rec of Algorithm 2 from x_0 = `state`.

    `safe0` is eta_safe at x_0 and `stable0` is safe0 & stable(x_0).

    The loop stops as soon as every agent is decided (recoverable already, or unsafe already:
    neither can change later), so the result equals the full-length check over
    x_0 .. x_{horizon-1}.
    """
    return backup_rollout(system, state, safe0, stable0, horizon).recoverable


def backup_rollout(
    system: MultiAgentSystem,
    state: State,
    safe0: Array,
    stable0: Array,
    horizon: int,
    early: bool = True,
) -> _Rollout:
    """`_rollout`'s final loop state (agents with safe & ~recoverable were never decided).

    With `early`, an agent that is safe so far and that the system's `recovers_within`
    (where it has one) guarantees to recover within the states left is recoverable at once:
    the loop then ends sooner with the same result.
    """

    def sure(r: _Rollout) -> Array | bool:
        if not early:
            return False
        found = recovers_within(system, r.state, jnp.asarray(horizon - 1, jnp.int32) - r.t)
        return False if found is None else r.safe & found

    def cond(r: _Rollout) -> Array:
        return (r.t + 1 < horizon) & jnp.any(r.safe & ~r.recoverable)

    def body(r: _Rollout) -> _Rollout:
        nxt = system.step(r.state, system.backup(r.state))
        ok, ok_stable = step_checks(system, r.state, nxt)
        safe = r.safe & ok
        recoverable = r.recoverable | (r.safe & ok_stable)
        return _Rollout(state=nxt, safe=safe, recoverable=recoverable, t=r.t + 1)

    def decide_early(r: _Rollout) -> _Rollout:
        return eqx.tree_at(lambda x: x.recoverable, r, r.recoverable | sure(r))

    def stride(r: _Rollout) -> _Rollout:
        def inner_cond(c: tuple[_Rollout, Array]) -> Array:
            return (c[1] < EARLY_EVERY) & cond(c[0])

        def inner_body(c: tuple[_Rollout, Array]) -> tuple[_Rollout, Array]:
            return body(c[0]), c[1] + 1

        inner = jax.lax.while_loop(inner_cond, inner_body, (r, jnp.asarray(0, jnp.int32)))
        return decide_early(inner[0])

    safe0 = jnp.asarray(safe0, bool)
    start = _Rollout(
        state=state,
        safe=safe0,
        recoverable=safe0 & jnp.asarray(stable0, bool),
        t=jnp.asarray(0, jnp.int32),
    )
    if not early or not has_early_decision(system):
        return jax.lax.while_loop(cond, body, start)
    return jax.lax.while_loop(cond, stride, start)


def is_recoverable(system: MultiAgentSystem, state: State, horizon: int | None = None) -> Array:
    """bool[N]: Algorithm 2, IsRecoverable(x) for x = `state`.

    Agent i is recoverable when, simulating the backup policy over the states x_0 .. x_{T-1}
    (T = `horizon`, default `system.recovery_horizon`), it reaches its stable set while safe
    at x_0 and on every step so far (`system.safe_step`, swept when the system says so).
    """
    horizon = resolve_horizon(system, horizon)
    safe0 = system.safe(state)
    return _rollout(system, state, safe0, safe0 & system.stable(state), horizon)


def check_configuration(
    system: MultiAgentSystem,
    state: State,
    proposed: Array,
    backup: Array,
    finite: Array,
    use_learned: Array,
    horizon: int,
    run: Array | None = None,
) -> Array:
    """The per-agent eta = IsRecoverable(f^(pi_b)(x)) for b = `use_learned`, step included.

    An agent with a non-finite proposed action is simulated with its backup action and, where
    b keeps it learned, reported irrecoverable. With `run` (a bool array) False, the checks
    are skipped and every agent reads irrecoverable: the step and its check are a loop of
    at most one iteration and the rollout then has no undecided agent, so a skipped check
    costs nothing, also where `run` is batched under `vmap` (where `lax.cond` would run
    both branches).
    """
    learned = use_learned & finite
    actions = jnp.where(learned[:, None], proposed, backup)
    if run is None:
        nxt = system.step(state, actions)
        ok, ok_stable = step_checks(system, state, nxt)
    else:
        none = jnp.zeros(system.n_agents, bool)

        def first(c: tuple[Array, State, Array, Array]) -> tuple[Array, State, Array, Array]:
            # the step reads the carry (`state` on the one iteration), not `state` itself:
            # XLA hoists loop-invariant work out of a loop, which would run it unskipped
            stepped = system.step(c[1], actions)
            return (jnp.asarray(True), stepped, *step_checks(system, c[1], stepped))

        _, nxt, ok, ok_stable = jax.lax.while_loop(
            lambda c: run & ~c[0], first, (jnp.asarray(False), state, none, none)
        )
    eta = _rollout(system, nxt, ok, ok_stable, horizon)
    return eta & (finite | ~use_learned)


def configuration_check(
    system: MultiAgentSystem,
    state: State,
    proposed: Array,
    backup: Array,
    finite: Array,
    horizon: int,
) -> Callable[[Array], Array]:
    """`b -> check_configuration(..., b, ...)`, by the system's `recovery_check` where it has one.

    The system's check is used where it reports itself complete for this state; elsewhere,
    and for systems without one, the generic rollout runs (skipped, not merely discarded,
    where the fast check is complete: see `check_configuration`'s `run`).
    """

    def generic(use_learned: Array) -> Array:
        return check_configuration(system, state, proposed, backup, finite, use_learned, horizon)

    made = recovery_check(system, state, jnp.where(finite[:, None], proposed, backup), horizon)
    if made is None:
        return generic
    check, complete = made

    def checked(use_learned: Array) -> Array:
        fallback = check_configuration(
            system, state, proposed, backup, finite, use_learned, horizon, run=~complete
        )
        eta = jnp.where(complete, check(use_learned) & (finite | ~use_learned), fallback)
        return eta

    return checked


# --------------------------------------------------------------------------- methods


def _prepare(
    system: MultiAgentSystem, state: State, proposed: Array, horizon: int | None
) -> tuple[Array, Array, Array, int]:
    """(proposed, backup, finite, horizon) with shapes and the horizon validated."""
    shape = (system.n_agents, system.action_dim)
    if jnp.shape(proposed) != shape:
        raise ValueError(f"proposed has shape {jnp.shape(proposed)}; this system needs {shape}.")
    backup = jnp.asarray(system.backup(state))
    proposed = jnp.asarray(proposed, backup.dtype)
    finite = jnp.all(jnp.isfinite(proposed), axis=-1)
    return proposed, backup, finite, resolve_horizon(system, horizon)


def _finish(proposed: Array, backup: Array, search: _Search) -> tuple[Array, ShieldInfo]:
    actions = jnp.where(search.use_learned[:, None], proposed, backup)
    return actions, ShieldInfo(
        use_learned=search.use_learned,
        recoverable=search.recoverable,
        certified=search.certified,
        iterations=search.iterations,
    )


def _search(
    system: MultiAgentSystem,
    state: State,
    proposed: Array,
    horizon: int | None,
    refine: Callable[[Array, Array], Array],
) -> tuple[Array, ShieldInfo]:
    """Check b = all-true, then `refine(b, eta)` until a check certifies or all-backup fails.

    `refine` must return a configuration that is all-false or strictly smaller than b, so the
    loop ends after at most N + 1 checks.
    """
    proposed, backup, finite, horizon = _prepare(system, state, proposed, horizon)
    check = configuration_check(system, state, proposed, backup, finite, horizon)
    n = system.n_agents

    def cond(s: _Search) -> Array:
        return ~s.done & (s.iterations <= n)  # the bound is implied; it is kept as a guard

    def body(s: _Search) -> _Search:
        eta = check(s.use_learned)
        certified = jnp.all(eta)
        done = certified | ~jnp.any(s.use_learned)
        b = jnp.where(done, s.use_learned, refine(s.use_learned, eta))
        return _Search(
            use_learned=b,
            recoverable=eta,
            certified=certified,
            done=done,
            iterations=s.iterations + 1,
        )

    start = _Search(
        use_learned=jnp.ones(n, bool),
        recoverable=jnp.zeros(n, bool),
        certified=jnp.asarray(False),
        done=jnp.asarray(False),
        iterations=jnp.asarray(0, jnp.int32),
    )
    search = jax.lax.while_loop(cond, body, start)
    # The guard can only bite if `refine` broke its contract; never return unverified actions.
    search = eqx.tree_at(lambda s: s.use_learned, search, search.use_learned & search.certified)
    return _finish(proposed, backup, search)


def _mamps_refine(b: Array, eta: Array) -> Array:
    """Algorithm 1, lines 7-12: b' = b AND eta; if b' = b then all-false."""
    b_next = b & eta
    return jnp.where(jnp.all(b_next == b), jnp.zeros_like(b), b_next)


def _naive_refine(b: Array, eta: Array) -> Array:
    """Algorithm 3: any irrecoverable agent sends everyone to the backup."""
    del eta
    return jnp.zeros_like(b)


def mamps(
    system: MultiAgentSystem, state: State, proposed: Array, horizon: int | None = None
) -> tuple[Array, ShieldInfo]:
    """Algorithm 1: greedy iterative switching of irrecoverable agents to the backup.

    Returns after at most N + 1 checks; if even the all-backup configuration is not
    recoverable, every agent gets the backup and `certified` is False.
    """
    return _search(system, state, proposed, horizon, _mamps_refine)


def naive(
    system: MultiAgentSystem, state: State, proposed: Array, horizon: int | None = None
) -> tuple[Array, ShieldInfo]:
    """Algorithm 3: single-agent MPS over the joint system (all learned, or all backup).

    The all-backup fallback is checked too (a second check), only to report `certified`.
    """
    return _search(system, state, proposed, horizon, _naive_refine)


def none(
    system: MultiAgentSystem, state: State, proposed: Array, horizon: int | None = None
) -> tuple[Array, ShieldInfo]:
    """No shield: the proposed actions unchanged; `info` reports what one check would say."""
    proposed, backup, finite, horizon = _prepare(system, state, proposed, horizon)
    use_learned = jnp.ones(system.n_agents, bool)
    eta = configuration_check(system, state, proposed, backup, finite, horizon)(use_learned)
    return proposed, ShieldInfo(
        use_learned=use_learned,
        recoverable=eta,
        certified=jnp.all(eta),
        iterations=jnp.asarray(1, jnp.int32),
    )


def exact_configurations(n_agents: int) -> np.ndarray:
    """(2^N, N) bool: every configuration b, in the order `exact` prefers them.

    Larger ||b||_1 first; ties broken lexicographically with agent 0 most significant and
    learned before backup (so lower-indexed agents keep their learned action first).
    """
    _refuse_exact(n_agents)
    codes = np.arange(2**n_agents)
    bits = (codes[:, None] >> np.arange(n_agents - 1, -1, -1)[None]) & 1  # agent 0 = MSB
    order = np.lexsort((-codes, -bits.sum(axis=1)))
    return bits[order].astype(bool)


def exact(
    system: MultiAgentSystem, state: State, proposed: Array, horizon: int | None = None
) -> tuple[Array, ShieldInfo]:
    """Equation (1): a configuration with the largest ||b||_1 whose next state is recoverable.

    All 2^N configurations are checked in one vmapped call; ties follow
    `exact_configurations`. If none is recoverable (not even all-backup), every agent gets
    the backup and `certified` is False. Refuses N > `EXACT_MAX_AGENTS`.
    """
    configs = jnp.asarray(exact_configurations(system.n_agents))
    proposed, backup, finite, horizon = _prepare(system, state, proposed, horizon)
    etas = jax.vmap(configuration_check(system, state, proposed, backup, finite, horizon))(configs)
    ok = jnp.all(etas, axis=1)
    best = jnp.argmax(ok)  # the first certified configuration; the last one is all-backup
    certified = ok[best]
    chosen = jnp.where(certified, best, len(configs) - 1)
    search = _Search(
        use_learned=configs[chosen] & certified,
        recoverable=etas[chosen],
        certified=certified,
        done=jnp.asarray(True),
        iterations=jnp.asarray(len(configs), jnp.int32),
    )
    return _finish(proposed, backup, search)


_METHODS: dict[str, Callable[..., tuple[Array, ShieldInfo]]] = {
    "none": none,
    "naive": naive,
    "mamps": mamps,
    "exact": exact,
}


# --------------------------------------------------------------------------- the shield


class Shield(eqx.Module):
    """A shield for a multi-agent system: `actions, info = shield(state, proposed)`.

    Frozen and pure: jit it, vmap it over a batch of states, scan it inside an episode.

    Attributes:
        system: The `MultiAgentSystem` to shield (static; it must be hashable).
        method: "none", "naive" (Algorithm 3), "mamps" (Algorithm 1) or "exact" (equation (1)).
        horizon: States in each backup rollout (Algorithm 2's T_max); the default is the
            system's `recovery_horizon`, the fewest that let an agent at full speed come to rest
            (121 for the paper's cars; the paper's 120 stays selectable).
    """

    system: MultiAgentSystem = eqx.field(static=True)
    method: str = eqx.field(static=True)
    horizon: int = eqx.field(static=True)

    def __init__(
        self, system: MultiAgentSystem, method: str = "mamps", horizon: int | None = None
    ) -> None:
        if not isinstance(system, MultiAgentSystem):
            raise ValueError(f"system={system!r} does not implement mamps.MultiAgentSystem.")
        if method not in METHODS:
            raise ValueError(f"method={method!r} is unknown; choose one of {', '.join(METHODS)}.")
        if method == "exact":
            _refuse_exact(system.n_agents)
        self.system = system
        self.method = method
        self.horizon = resolve_horizon(system, horizon)

    def __call__(self, state: State, proposed: Array) -> tuple[Array, ShieldInfo]:
        """The shielded actions (N, action_dim) for `proposed` at `state`, and why."""
        return _METHODS[self.method](self.system, state, proposed, self.horizon)

    def actions(self, state: State, proposed: Array) -> Array:
        """The shielded actions alone: `self(state, proposed)[0]`, the same decision.

        For a control loop that executes the actions and does not read `ShieldInfo`: jitted,
        a call returns one array instead of five, about 11 us less at batch 1 (the README
        loop: 48 against 59 us per call, benchmarks/shield.py).
        """
        return self(state, proposed)[0]


def make_shield(
    system: MultiAgentSystem, method: str | None, horizon: int | None = None
) -> Shield | None:
    """The shield of `system` for a method name (one of `METHODS`), or None for None.

    None means no shield and no check at all (the episode program then executes the
    proposals as they are); "none" is a shield that executes them and reports one check.
    Every caller that makes a shield from a name (the command line, the evaluation, the
    trainer, the environment adapters) makes it here.
    """
    if method is None:
        return None
    return Shield(system, method=method, horizon=horizon)


def resolve_horizon(system: MultiAgentSystem, horizon: int | None) -> int:
    """The rollout length to use: `horizon`, or the system's `recovery_horizon` for None."""
    if horizon is None:
        horizon = system.recovery_horizon
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(
            f"horizon={horizon!r} is invalid: it must be an integer >= 1 (the "
            "number of states in a backup rollout), or None for the default."
        )
    return int(horizon)


def _refuse_exact(n_agents: int) -> None:
    if n_agents > EXACT_MAX_AGENTS:
        raise ValueError(
            f"method='exact' checks all 2^N configurations and supports N <= "
            f"{EXACT_MAX_AGENTS}; this system has N={n_agents}. Use method='mamps'."
        )
