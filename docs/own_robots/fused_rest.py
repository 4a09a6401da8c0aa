"""How often braking by u = -v / dt lands on exactly 0, in XLA and in NumPy (docs/own_robots.md).

Run from the repository root: `.venv/bin/python docs/own_robots/fused_rest.py`. It draws
2,000,000 float32 speeds uniformly in [-0.08, 0.08] (slow enough to stop in one step at
a_max = 3, dt = 0.03), computes v + u dt with u = clip(-v / dt, -3, 3) jitted by XLA and in
NumPy, and with `mamps.brake_to_rest`, and prints how many land on exactly 0 in each.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import mamps

DT, A_MAX, COUNT = 0.03, 3.0, 2_000_000


def main() -> None:
    """Print the three counts."""
    mamps.configure_cpu()
    v = jax.random.uniform(jax.random.key(0), (COUNT,), minval=-0.08, maxval=0.08)
    fused = jax.jit(lambda v: v + jnp.clip(-v / DT, -A_MAX, A_MAX) * DT)(v)
    exact = jax.jit(lambda v: mamps.brake_to_rest(v, -A_MAX * jnp.sign(v), DT))(v)
    vn = np.asarray(v)
    numpy = vn + np.clip(-vn / np.float32(DT), -A_MAX, A_MAX).astype(np.float32) * np.float32(DT)
    for name, out in (("xla u=-v/dt", fused), ("numpy u=-v/dt", numpy), ("brake_to_rest", exact)):
        print(f"{name}: {int(np.sum(np.asarray(out) == 0))} of {COUNT} exactly 0")


if __name__ == "__main__":
    main()
