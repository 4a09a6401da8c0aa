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
    assert "0 of 40 robot-episodes unsafe" in out and "check_system: 2560 agent-states pass" in out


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
    # With dt = 0.05 (not a power of two) braking ends a float32 ulp or so away from v = 0,
    # so some agents need more steps than recovery_horizon to stop: check_system says so.
    example = load("custom_system")
    drones = example.Drones(dt=0.05)
    v = jnp.linspace(-drones.max_speed, drones.max_speed, 64)
    moving = jax.vmap(drones.reset)(jax.random.split(jax.random.key(0), 64))
    moving = moving.at[..., 2].set(v[:, None]).at[..., 3].set(-v[:, None])
    with pytest.raises(ValueError, match="neither unsafe nor stable after 11 backup states"):
        mamps.check_system(drones, moving)
    mamps.check_system(example.Drones(), moving)  # dt = 1/32 stops exactly
