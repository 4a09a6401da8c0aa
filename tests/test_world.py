"""Tests of the car world: validation, reset, dynamics, safety, determinism."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mamps import CarWorld


@pytest.mark.parametrize("shape", [(1, 2), (3, 3), (2,), (4, 2), (3, 2, 1)])
def test_step_rejects_wrong_action_shape(shape: tuple[int, ...]) -> None:
    world = CarWorld()
    state = world.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"actions has shape"):
        world.step(state, jnp.zeros(shape))
