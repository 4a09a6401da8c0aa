"""Policies by name: the lookup of the command line and the experiments.

Shields by name are `mamps.shield.make_shield`.

Above both the evaluation and the trainer (it loads the trainer's checkpoints), below the
commands.
"""

from __future__ import annotations

import functools
from pathlib import Path

from mamps.baselines import SCRIPTED, observation_policy
from mamps.cars import CarWorld
from mamps.episode import Policy

SETTINGS: tuple[tuple[int, int], ...] = ((3, 3), (3, 4), (4, 3), (4, 4))
"""The paper's settings, (agents, obstacles): those of its experiment and of the shipped
policies."""
POLICIES: tuple[str, ...] = (
    "maddpg",
    "maddpg-shielded",
    "local",
    "random",
    "adversarial",
    "nan",
    "goal",
)
"""Policy names: the shipped MADDPG policies (trained without / with the shield), the shipped
shared local policy (any number of cars; docs/local_policy.md) and the scripted ones of
`mamps.baselines`."""


def policy_file(name: str) -> Path | None:
    """The checkpoint a policy name points to, or None for a named policy.

    A name ending in `.eqx` is a policy (or resumable) checkpoint; a folder is a training run,
    whose `best_policy.eqx` is used (else its `policy.eqx`).
    """
    if name in POLICIES:
        return None
    path = Path(name)
    if path.is_dir():
        for candidate in ("best_policy.eqx", "policy.eqx"):
            if (path / candidate).is_file():
                return path / candidate
        raise ValueError(f"policy={name!r} is a folder without best_policy.eqx or policy.eqx.")
    if name.endswith(".eqx"):
        if not path.is_file():
            raise ValueError(f"policy={name!r}: no such checkpoint file.")
        return path
    raise ValueError(
        f"policy={name!r} is unknown; choose one of {', '.join(POLICIES)}, or give a "
        "checkpoint (.eqx) or a training run folder."
    )


def make_policy(name: str, world: CarWorld) -> Policy:
    """A policy by name, scripted, shipped (`maddpg`, `local`) or from a checkpoint.

    `maddpg` is the shipped checkpoint for this setting (`maddpg-shielded`: the one trained
    under the shield); it and a MADDPG checkpoint path or run folder (see `policy_file`) must
    have been trained in `world` (up to the fields a policy does not read, such as the
    backup). `local` (and a PPO checkpoint or run) runs in a world of any size: it observes
    `world` with its own local observation options (`mamps.ppo.policy.observing_world`).
    """
    from mamps import checkpoint as ckpt
    from mamps.maddpg import load_policy, load_policy_file
    from mamps.maddpg.policy import shipped_policy_path
    from mamps.ppo.policy import is_ppo_file, local_policy_file, shipped_local_path

    path = policy_file(name)
    if path is not None:
        if is_ppo_file(path):
            return local_policy_file(path, world)
        return observation_policy(world, load_policy_file(path, world))
    if name == "local":
        return local_policy_file(shipped_local_path(), world)
    if name in ("maddpg", "maddpg-shielded"):
        shielded = name == "maddpg-shielded"
        policy = load_policy(world.n_agents, world.n_obstacles, shielded=shielded)
        shipped = shipped_policy_path(world.n_agents, world.n_obstacles, shielded)
        ckpt.check_world(shipped, ckpt.read_header(shipped)[0], world)
        return observation_policy(world, policy)
    return SCRIPTED[name](world)


def cached_policy(name: str, world: CarWorld) -> Policy:
    """`make_policy(name, world)`, the same function for the same named policy and world.

    A named policy (scripted or shipped) is built once per world, so that the episode
    program compiled for it is reused; a checkpoint or run folder is read afresh each time.
    """
    if name in POLICIES:
        return _named_policy(name, world)
    return make_policy(name, world)


@functools.lru_cache(maxsize=64)
def _named_policy(name: str, world: CarWorld) -> Policy:
    return make_policy(name, world)
