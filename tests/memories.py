"""The tests' steering memories for a committed world (`CarState.steer`), drawn one way."""

from __future__ import annotations

import numpy as np

from mamps import CarWorld


def steering_memory(
    world: CarWorld, shape: tuple[int, ...], seed: int, between: bool = False
) -> np.ndarray | None:
    """float32 memories of `shape` (..., N) for `world`, or None where it keeps none.

    Each car's last steering is full lock either way or 0 (the swerve decides), equally
    likely; with `between`, also a value drawn inside the lock (the swerve decides too), a
    quarter each.
    """
    if world.initial_steer() is None:
        return None
    lock = np.float32(world.max_steer)
    rng = np.random.default_rng(seed)
    choices = [lock, -lock, np.float32(0)]
    if between:
        choices.append(rng.uniform(-lock, lock, shape).astype(np.float32))
    return np.choose(rng.integers(0, len(choices), shape), choices).astype(np.float32)
