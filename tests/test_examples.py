"""The examples run and say what they claim (examples/ is user-facing code)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def load(name: str):  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_custom_system_example_is_shielded_and_unshielded_collides(capsys) -> None:
    example = load("custom_system")
    results = example.main(["--episodes", "8", "--steps", "120", "--agents", "5"])
    assert results["unshielded"]["unsafe"] > 0.5
    assert results["MAMPS-shielded"]["unsafe"] == 0.0
    assert results["MAMPS-shielded"]["certified"] == 1.0
    assert 0.0 < results["MAMPS-shielded"]["backup"] < 1.0  # it overrides some, not all
    out = capsys.readouterr().out
    assert "0 of 40 robot-episodes unsafe" in out and "check_system: 3840 agent-states pass" in out


def test_custom_system_backup_stops_within_its_horizon() -> None:
    # The property the shield relies on: from any speed the backup reaches rest (exactly)
    # within recovery_horizon states, and a robot at rest stays there.
    drones = load("custom_system").Drones(n_agents=1)
    v = np.linspace(-drones.max_speed, drones.max_speed, 20_001, dtype=np.float32)
    states = jnp.stack([jnp.zeros_like(v), jnp.zeros_like(v), v, v[::-1]], -1)[:, None]
    step = jax.jit(jax.vmap(lambda s: drones.step(s, drones.backup(s))))
    for _ in range(drones.recovery_horizon - 1):
        states = step(states)
    assert bool(jnp.all(states[..., 2:] == 0))
    assert bool(jnp.all(step(states) == states))


@pytest.mark.slow
def test_check_system_catches_a_backup_that_rounds_short_of_rest() -> None:
    # Braking by u = -v / dt with v + u dt, XLA's fused multiply-add leaves a speed a float32
    # ulp or so away from 0, so the stable set (v == 0) is missed: check_system says so and
    # names the pitfall. The example's own braking (mamps.brake_to_rest) stops exactly at
    # dt = 0.05 too, which is no power of two.
    example = load("custom_system")

    class Fused(example.Drones):  # type: ignore[name-defined,misc]
        def step(self, state: jax.Array, actions: jax.Array) -> jax.Array:
            a = jnp.clip(actions, -self.max_accel, self.max_accel)
            p, v = state[:, :2], state[:, 2:]
            return jnp.concatenate([p + v * self.dt, v + a * self.dt], -1)

        def backup(self, state: jax.Array) -> jax.Array:
            return jnp.clip(-state[:, 2:] / self.dt, -self.max_accel, self.max_accel)

    v = jnp.linspace(-1.0, 1.0, 64)
    moving = jax.vmap(example.Drones().reset)(jax.random.split(jax.random.key(0), 64))
    moving = moving.at[..., 2].set(v[:, None]).at[..., 3].set(-v[:, None])
    with pytest.raises(ValueError, match="neither unsafe nor stable after 19 backup states") as e:
        mamps.check_system(Fused(dt=0.03), moving)
    assert "multiply-add" in str(e.value)
    mamps.check_system(example.Drones(dt=0.03), moving)
    mamps.check_system(example.Drones(dt=0.05), moving)


@pytest.mark.slow
def test_unicycle_swarm_example_prints_one_line_per_method(capsys) -> None:
    example = load("unicycle_swarm")
    argv = ["--agents", "4", "--obstacles", "2", "--area", "2", "--steps", "48"]
    results = example.main([*argv, "--episodes", "2", "--methods", "none,mamps"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[2] for line in lines] == ["method=none", "method=mamps"]
    assert lines[1].startswith("agents=4 obstacles=2 method=mamps backup=swerve pr_safe=1.000 ")
    assert results["mamps"]["pr_safe"] == 1.0 and results["mamps"]["certified"] == 1.0
    assert 0.0 <= results["mamps"]["pr_goal"] <= 1.0
