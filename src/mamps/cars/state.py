"""The state of a car world (`CarState`) and the world's float type."""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from jax import Array

from mamps.records import record

F32 = jnp.float32
_OMITTED: Any = object()  # CarState's slip, not given


@record
class CarState:
    """The state of a car world. Frozen; update with `eqx.tree_at` or `CarWorld` methods.

    `slip` is zero for a state that is known (a reset, a stepped real world); a disturbed
    world's prediction (`CarWorld.step` without a disturbance, what the shield simulates)
    grows it to the radius around each (x, y) within which the car's true position lies.
    """

    agents: Array  # (N, 4) float32: x, y, v, theta
    goals: Array  # (N, 2) float32: goal of agent i
    obstacles: Array  # (M, 2) float32: obstacle centres
    t: Array  # () int32: steps taken since reset
    invalid_action: Array  # (N,) bool: agent i sent a non-finite action on the last step
    slip: Array  # (N,) float32: bound on the distance of car i from (x, y) (0: known exactly)
    steer: Array | None  # (N,) float32: the backup's memory, kept only by a world whose
    # backup reads it, else None. "committed": car i's steering on its last step where that
    # step executed the backup's action, else 0 (and after a reset); "planned": car i's plan
    # (-max_steer, 0 or +max_steer; 0 after a reset)

    def __init__(
        self,
        agents: Array,
        goals: Array,
        obstacles: Array,
        t: Array,
        invalid_action: Array,
        slip: Array = _OMITTED,
        steer: Array | None = None,
    ) -> None:
        """All fields by name; `slip` omitted is zeros (a known state), `steer` None.

        None: no steering memory (`CarWorld.reset` and `make_state` give a committed world's
        states zeros). Any other value is kept as given (JAX rebuilds states through here).
        """
        if slip is _OMITTED:
            slip = jnp.zeros(jnp.shape(agents)[:-1], F32)
        self.__dict__.update(  # frozen: set once, here
            agents=agents,
            goals=goals,
            obstacles=obstacles,
            t=t,
            invalid_action=invalid_action,
            slip=slip,
            steer=steer,
        )

    @property
    def positions(self) -> Array:
        """(..., N, 2) agent positions (works on batched states too)."""
        return self.agents[..., :2]

    @property
    def speeds(self) -> Array:
        """(..., N) agent speeds."""
        return self.agents[..., 2]

    @property
    def headings(self) -> Array:
        """(..., N) agent headings in radians."""
        return self.agents[..., 3]
