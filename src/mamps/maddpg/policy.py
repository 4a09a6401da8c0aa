"""Trained policies as pure functions, and the policies shipped with the package."""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path

import equinox as eqx
import jax

from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.episode import Actor
from mamps.maddpg.networks import act, init_actors

POLICY_FILE = "policy.eqx"


def setting_name(n_agents: int, n_obstacles: int) -> str:
    """Folder name of a setting, e.g. "3a3o"."""
    return f"{n_agents}a{n_obstacles}o"


def policy_from_actors(actors: eqx.nn.MLP, world: CarWorld) -> Actor:
    """The deterministic joint policy of stacked actors: (N, obs_dim) -> (N, 2), jit-able."""
    return functools.partial(act, actors, world)


def load_policy_file(path: Path, world: CarWorld | None = None) -> Actor:
    """The policy in a `policy` or `train` checkpoint; if `world` is given it must match."""
    header, data = ckpt.read_header(Path(path))
    file_world, cfg = header.world_config(), header.train_config()
    if world is not None:
        ckpt.check_world(Path(path), header, world)
    if header.kind == "policy":
        like = eqx.filter_eval_shape(init_actors, jax.random.PRNGKey(0), file_world, cfg)
        actors = ckpt.load(Path(path), like, header, data)
    else:
        from mamps.maddpg.train import init_state

        state = ckpt.load(
            Path(path), eqx.filter_eval_shape(init_state, file_world, cfg), header, data
        )
        actors = state.nets.actors
    return policy_from_actors(actors, file_world)


def shipped_policy_path(n_agents: int, n_obstacles: int, shielded: bool = False) -> Path:
    """Where the shipped checkpoint of a setting lives inside the package.

    `shielded=True`: the policy trained under the MAMPS shield (folder "3a3o_shielded").
    """
    name = setting_name(n_agents, n_obstacles) + ("_shielded" if shielded else "")
    root = resources.files("mamps") / "policies" / name
    return Path(str(root)) / POLICY_FILE


def shipped_world(n_agents: int, n_obstacles: int, shielded: bool = False) -> CarWorld:
    """The world a shipped policy was trained in (its checkpoint's, backup included)."""
    path = _shipped(n_agents, n_obstacles, shielded)
    return ckpt.read_header(path)[0].world_config()


def load_policy(
    n_agents: int | str, n_obstacles: int | None = None, shielded: bool = False
) -> Actor:
    """The shipped MADDPG policy for N agents and M obstacles in the default CarWorld.

    `shielded=False`: trained without a shield (the paper's recipe); `shielded=True`: trained
    under the MAMPS shield (see docs/training.md). Returns a pure, jit-able function
    `observations (N, obs_dim) -> actions (N, 2)`.

    `load_policy("local")`: the shipped shared local policy (`mamps.ppo.policy`), for the
    local observations of a world of any size (docs/local_policy.md).
    """
    if n_agents == "local":
        if n_obstacles is not None or shielded:
            raise ValueError('load_policy("local") takes no setting: it runs at any N and M.')
        from mamps.ppo.policy import load_local_policy

        return load_local_policy()
    if not isinstance(n_agents, int) or isinstance(n_agents, bool) or n_obstacles is None:
        raise ValueError(
            f"load_policy({n_agents!r}, {n_obstacles!r}): give the setting as two integers "
            '(agents, obstacles), or "local" for the shared local policy.'
        )
    path = _shipped(n_agents, n_obstacles, shielded)
    return load_policy_file(path, CarWorld(n_agents=n_agents, n_obstacles=n_obstacles))


def _shipped(n_agents: int, n_obstacles: int, shielded: bool) -> Path:
    path = shipped_policy_path(n_agents, n_obstacles, shielded)
    if not path.is_file():
        kind = "shield-trained policy" if shielded else "policy"
        raise ValueError(
            f"no shipped {kind} for {n_agents} agents and {n_obstacles} obstacles "
            f"({path} is missing); shipped settings: 3a3o, 3a4o, 4a3o, 4a4o. Train "
            f"one with `mamps train --agents {n_agents} --obstacles {n_obstacles} "
            f"--out runs/NAME` and use load_policy_file."
        )
    return path
