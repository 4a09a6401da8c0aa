"""The shared local policy as a pure function, its files, and the shipped `local` policy.

A local policy acts on each car's local observation only, so it runs in a world of any
number of cars and obstacles and any arena: only the fields that shape the observation and
the car (`LOCAL_FIELDS`) must match its training world.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

import equinox as eqx

from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.episode import Actor, Policy
from mamps.ppo.config import PPOConfig
from mamps.ppo.networks import ActorCritic

FORMAT = "mamps-ppo"
"""The checkpoint format name of PPO runs (`mamps.checkpoint` with this name)."""
POLICY_FILE = "policy.eqx"
SHIPPED = "local"
"""Folder of the shipped local policy under `mamps/policies/`."""
LOCAL_FREE_FIELDS = (*ckpt.POLICY_FREE_FIELDS, "n_agents", "n_obstacles", "arena_half_width")
"""World fields a local policy may differ in from its training world: those no policy reads,
and the world's size (a local observation has the same shape at every N)."""


def read(path: Path) -> tuple[ckpt.Header, bytes]:
    """The header and verified payload of a PPO checkpoint."""
    return ckpt.read_header(Path(path), fmt=FORMAT, train_class=PPOConfig)


def observing_world(file_world: CarWorld, world: CarWorld) -> CarWorld:
    """`world` observed as the policy of `file_world` observes it.

    A world with observation="full" gets the file's local observation options; a local
    world must have the file's (`observed_neighbours`, `sensing_radius`); every other field
    a policy reads (`observation_frame`, radii, limits, ...) must match too.
    """
    if world.observation == "full":
        world = dataclasses.replace(
            world,
            observation="local",
            observed_neighbours=file_world.observed_neighbours,
            sensing_radius=file_world.sensing_radius,
        )
    have = dataclasses.asdict(file_world)
    want = dataclasses.asdict(world)
    for name in LOCAL_FREE_FIELDS:
        have.pop(name)
        want.pop(name)
    diff = ckpt.differences("world", have, want)
    if diff:
        raise ValueError(
            "this local policy was trained with other observation or car options: "
            + "; ".join(diff)
        )
    return world


def load_net(path: Path) -> tuple[ActorCritic, CarWorld]:
    """The actor-critic in a PPO `policy` or `train` checkpoint, and its training world."""
    from mamps.ppo.train import init_state

    path = Path(path)
    header, data = read(path)
    world, cfg = header.world_config(), PPOConfig(**header.train)
    cfg = dataclasses.replace(cfg, init_policy=None)  # the shapes only: not the start's file
    state_like = eqx.filter_eval_shape(init_state, world, cfg)
    if header.kind == "policy":
        return ckpt.load(path, state_like.net, header, data), world
    return ckpt.load(path, state_like, header, data).net, world


def local_actor(net: ActorCritic) -> Actor:
    """The deterministic shared actor: local observations (N, D) -> actions (N, 2), any N."""
    return eqx.Partial(ActorCritic.act, net)


def local_policy_file(path: Path, world: CarWorld) -> Policy:
    """The `Policy` of a PPO checkpoint in `world` (any size; see `observing_world`)."""
    from mamps.baselines import observation_policy

    net, file_world = load_net(path)
    return observation_policy(observing_world(file_world, world), local_actor(net))


def shipped_local_path() -> Path:
    """Where the shipped local policy lives inside the package."""
    return Path(str(resources.files("mamps") / "policies" / SHIPPED)) / POLICY_FILE


def shipped_local_world() -> CarWorld:
    """The world the shipped local policy was trained in."""
    return read(_shipped())[0].world_config()


def load_local_policy() -> Actor:
    """The shipped local policy: local observations (N, D) -> actions (N, 2), jit-able.

    Observe with `CarWorld(observation="local", ...)` (the options of
    `shipped_local_world()`); `mamps.named.make_policy("local", world)` does it for any world.
    """
    return local_actor(load_net(_shipped())[0])


def is_ppo_file(path: Path) -> bool:
    """Whether `path` is a PPO checkpoint (by its header's format name)."""
    import json

    try:
        with open(path, "rb") as f:
            meta = json.loads(f.readline())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


def _shipped() -> Path:
    path = shipped_local_path()
    if not path.is_file():
        raise ValueError(
            f"the shipped local policy is missing ({path}); train one with "
            "`mamps train --algorithm ppo --agents 8 --obstacles 8 --arena-half-width 1.414 "
            "--out runs/local` and use `mamps.ppo.policy.local_policy_file`."
        )
    return path
