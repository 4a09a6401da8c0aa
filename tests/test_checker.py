"""Exact rest (`mamps.rest`) and `check_system`'s rest checks on declared per-agent arrays.

A small non-car system: N carts on a line among M blinking lights, so that a state has a
per-agent array (the carts) and another one with M rows that changes at every step (the
lights' phases), and M == N can be tested. One program per system class is compiled.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps
from mamps.checker import EXACT_REST_HINT, check_system
from mamps.rest import brake_to_rest, rest_steps

DT = 0.03
MAX_ACCEL = 3.0
MAX_SPEED = 0.8


@dataclasses.dataclass(frozen=True)
class Carts:
    """N carts on a line, state {"carts": (N, 2) [x, v], "lights": (M,) phases}.

    Safe: 0.5 from every other cart. Stable: at rest (v == 0) and safe. Backup: full
    braking through `mamps.brake_to_rest`, which ends exactly at rest. The lights only
    count steps: they carry no agent axis, even where M == N.
    """

    n_agents: int = 3
    n_lights: int = 3

    action_dim = 1

    @property
    def recovery_horizon(self) -> int:
        return rest_steps(MAX_SPEED, MAX_ACCEL, DT) + 1

    def speed(self, v: jax.Array, a: jax.Array) -> jax.Array:
        return brake_to_rest(v, a, DT)

    def step(self, state: dict[str, jax.Array], actions: jax.Array) -> dict[str, jax.Array]:
        x, v = state["carts"][:, 0], state["carts"][:, 1]
        a = jnp.clip(actions[:, 0], -MAX_ACCEL, MAX_ACCEL)
        v_next = jnp.clip(self.speed(v, a), -MAX_SPEED, MAX_SPEED)
        return {"carts": jnp.stack([x + v * DT, v_next], -1), "lights": state["lights"] + 1}

    def safe(self, state: dict[str, jax.Array]) -> jax.Array:
        x = state["carts"][:, 0]
        d = jnp.abs(x[:, None] - x[None]) + 9 * jnp.eye(self.n_agents)
        return jnp.all(d >= 0.5, axis=1)

    def safe_step(self, state: dict[str, jax.Array], next_state: dict[str, jax.Array]) -> jax.Array:
        return self.safe(next_state)  # sampled: enough for these tests

    def stable(self, state: dict[str, jax.Array]) -> jax.Array:
        return (state["carts"][:, 1] == 0) & self.safe(state)

    def backup(self, state: dict[str, jax.Array]) -> jax.Array:
        return -MAX_ACCEL * jnp.sign(state["carts"][:, 1:])

    def agent_leaves(self, state: dict[str, jax.Array]) -> jax.Array:
        return state["carts"]


class FusedCarts(Carts):
    """Brakes by u = -v / dt and integrates v + u dt: XLA fuses it, and rest is missed."""

    def speed(self, v: jax.Array, a: jax.Array) -> jax.Array:
        return v + a * DT

    def backup(self, state: dict[str, jax.Array]) -> jax.Array:
        return jnp.clip(-state["carts"][:, 1:] / DT, -MAX_ACCEL, MAX_ACCEL)


class LooseCarts(FusedCarts):
    """FusedCarts with the usual patch, a stable set |v| <= 1e-6: it lets stable carts drift."""

    def stable(self, state: dict[str, jax.Array]) -> jax.Array:
        return (jnp.abs(state["carts"][:, 1]) <= 1e-6) & self.safe(state)


class Undeclared(Carts):
    agent_leaves = None  # type: ignore[assignment]


def cart_states(n: int, m: int, count: int = 64) -> dict[str, jax.Array]:
    """Carts 1 apart, at the speed limits, at random speeds and at rest; lights at any phase."""
    rng = np.random.default_rng(0)
    x = np.broadcast_to(np.arange(n, dtype=np.float32) * 1.0, (count, n))
    v = rng.uniform(-MAX_SPEED, MAX_SPEED, (count, n)).astype(np.float32)
    v[: count // 4] = MAX_SPEED * np.sign(v[: count // 4])  # at the limits
    v[-count // 4 :] = 0  # at rest
    v[-count // 4 :, 0] = rng.uniform(-1e-6, 1e-6, count // 4)  # all but nearly at rest
    carts = np.stack([x, v], -1)
    return {"carts": jnp.asarray(carts), "lights": jnp.asarray(rng.uniform(0, 9, (count, m)))}


def test_brake_to_rest_lands_on_zero_and_stays() -> None:
    v = jnp.asarray([0.8, -0.8, 0.08, -0.05, 1e-9, 0.0, 0.3, -0.3], jnp.float32)
    a = -MAX_ACCEL * jnp.sign(v)
    once = jax.jit(lambda v, a: brake_to_rest(v, a, DT))(v, a)
    want = np.asarray([0.8 - 0.09, -0.8 + 0.09, 0, 0, 0, 0, 0.3 - 0.09, -0.3 + 0.09])
    np.testing.assert_allclose(np.asarray(once), want, atol=1e-6)
    assert np.all(np.asarray(once)[2:6] == 0)  # exactly
    # accelerating from rest, or along v, is plain Euler
    np.testing.assert_allclose(brake_to_rest(jnp.float32(0.0), 3.0, DT), 0.09, rtol=1e-6)
    np.testing.assert_allclose(brake_to_rest(jnp.float32(0.2), 1.0, DT), 0.23, rtol=1e-6)
    # from every speed, full braking reaches exactly 0 within rest_steps and stays there
    speeds = jnp.linspace(-MAX_SPEED, MAX_SPEED, 100_001, dtype=jnp.float32)
    brake = jax.jit(lambda v: brake_to_rest(v, -MAX_ACCEL * jnp.sign(v), DT))
    for _ in range(rest_steps(MAX_SPEED, MAX_ACCEL, DT)):
        speeds = brake(speeds)
    assert bool(jnp.all(speeds == 0))
    assert rest_steps(MAX_SPEED, MAX_ACCEL, DT) == 10  # 9 steps of 0.09, one to spare
    with pytest.raises(ValueError, match="dt=0"):
        rest_steps(1.0, 1.0, 0)


@pytest.mark.slow
def test_check_system_passes_exact_rest_and_names_the_fused_multiply_add() -> None:
    states = cart_states(3, 3)
    assert check_system(Carts(), states) == {"states": 64, "agent_states": 192}
    with pytest.raises(ValueError, match="neither unsafe nor stable after 11 backup states") as e:
        check_system(FusedCarts(), states)
    assert EXACT_REST_HINT in str(e.value) and "multiply-add" in str(e.value)
    # weakening the stable set hides the missed rest, but a stable cart still moves
    with pytest.raises(ValueError, match="stable, but not at rest") as e:
        check_system(LooseCarts(), states)
    assert "brake_to_rest" in str(e.value)


@pytest.mark.slow
def test_check_system_reads_declared_per_agent_arrays_with_as_many_lights_as_carts() -> None:
    # M == N: the lights have N rows and change at every step; they are not the agents'
    states = cart_states(3, 3)
    check_system(Undeclared(), states)  # nothing declared: the rest check is skipped
    check_system(Undeclared(), states, agent_leaves=lambda s: s["carts"])
    with pytest.raises(ValueError, match="stable, but not at rest: the backup's step changes"):
        check_system(Undeclared(), states, agent_leaves=lambda s: (s["carts"], s["lights"]))
    with pytest.raises(ValueError, match=r"declares an array of shape \(4,\)"):
        check_system(Carts(n_lights=4), cart_states(3, 4), agent_leaves=lambda s: s["lights"])
    assert mamps.brake_to_rest is brake_to_rest and mamps.rest_steps is rest_steps


@pytest.mark.slow
@pytest.mark.parametrize("backup", ["brake", "swerve"])
def test_the_car_worlds_braking_reaches_exact_rest(backup: str) -> None:
    # The car world clips its speed to [0, max_speed] in the Euler step, so braking lands on
    # v == 0 exactly at its dt = 0.025 (no power of two), from every speed up to the limit.
    world = mamps.CarWorld(n_agents=2, n_obstacles=1, backup_policy=backup)
    starts = jax.vmap(world.reset)(jax.random.split(jax.random.key(0), 33))
    v = jnp.linspace(0.0, world.max_speed, 33, dtype=jnp.float32)
    states = dataclasses.replace(starts, agents=starts.agents.at[..., 2].set(v[:, None]))
    step = jax.jit(jax.vmap(lambda s: world.step(s, world.backup(s))))
    for _ in range(world.recovery_horizon - 1):
        states = step(states)
    assert bool(jnp.all(states.agents[..., 2] == 0))


@pytest.mark.slow
def test_the_shield_is_the_one_place_for_non_finite_actions() -> None:
    # Carts.step does nothing about NaN or inf (a NaN action would make a NaN state): the
    # shield gives those carts their backup action, for every method that shields.
    system = Carts()
    state = {"carts": jnp.asarray([[0.0, 0.3], [1.0, -0.2], [2.0, 0.0]]), "lights": jnp.zeros(3)}
    proposed = jnp.asarray([[jnp.nan], [0.5], [jnp.inf]])
    backup = system.backup(state)
    for method in ("naive", "mamps", "exact"):
        actions, info = jax.jit(mamps.Shield(system, method))(state, proposed)
        assert bool(jnp.all(jnp.isfinite(actions))) and bool(info.certified), method
        np.testing.assert_array_equal(actions[jnp.asarray([0, 2])], backup[jnp.asarray([0, 2])])
        assert not info.use_learned[0] and not info.use_learned[2], method
    assert bool(mamps.Shield(system, "mamps")(state, proposed)[1].use_learned[1])
