"""`record`: frozen dataclasses that JAX flattens in C++, for the types on a call's hot path.

`jax.jit` flattens every argument and unflattens every output on each call. An
`equinox.Module` is flattened through Python callbacks; a dataclass registered with
`jax.tree_util.register_dataclass` through JAX's C++ dataclass node (both are rebuilt
through Python). At batch 1 that is a measurable share of a shield decision: flattening a
`CarState` takes 3.0 us as a Module and 1.2 us as a record (benchmarks/shield.py), and the
README's shielding loop spends about 4 us less per call with `CarState` and `ShieldInfo` as
records (docs/benchmarks.md). Use `record` for the types passed into a jitted call at
every step (the world's state); `equinox.Module` elsewhere (networks, loop carries,
configurations). A type only returned, with no defaults to compute, is rebuilt fastest as a
`typing.NamedTuple` (`tuple.__new__`, no `__init__`), which is why `ShieldInfo` is one
(0.8 us to rebuild against a record's 1.7; benchmarks/call_overhead.py).

A record is frozen and compares by identity (`==` on two records of arrays has no single
truth value); update it with `dataclasses.replace` or `eqx.tree_at`. JAX rebuilds a record
through its `__init__`, passing every field by keyword; in place of an array it may pass a
placeholder or None. A custom `__init__` must therefore store what it is given, and compute
defaults only for the arguments left out (as `CarState`'s slip does).
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar, dataclass_transform

import jax

T = TypeVar("T")


@dataclass_transform(frozen_default=True, eq_default=False)
def record(cls: type[T]) -> type[T]:
    """`cls` as a frozen dataclass (its own `__init__` kept) and a JAX pytree of all fields."""
    own_init = "__init__" in cls.__dict__
    cls = dataclasses.dataclass(frozen=True, eq=False, init=not own_init)(cls)
    return jax.tree_util.register_dataclass(cls)
