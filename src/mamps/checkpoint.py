"""Checkpoint files: one JSON header line, then the equinox-serialised leaves.

The header holds the format name and version, the kind (`train`: the whole resumable
training state; `policy`: the actors only), the world and trainer configurations, progress
counters and a SHA-256 of the payload. Every failure to load raises a ValueError that names
the file and what is wrong.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import equinox as eqx

from mamps.cars import CarWorld

FORMAT = "mamps-maddpg"
VERSION = 1
KINDS = ("train", "policy")
T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Header:
    """What a checkpoint says about itself."""

    kind: str
    """"train" (resumable state) or "policy" (actors only)."""
    world: dict[str, Any]
    """dataclasses.asdict of the CarWorld trained on."""
    train: dict[str, Any]
    """dataclasses.asdict of the TrainConfig used."""
    env_steps: int
    """Environment steps taken when the file was written."""
    updates: int
    """Gradient updates taken when the file was written."""

    def world_config(self) -> CarWorld:
        """The CarWorld of this checkpoint."""
        return CarWorld(**self.world)

    def train_config(self) -> Any:
        """The MADDPG `TrainConfig` of this checkpoint (of format `FORMAT`)."""
        from mamps.maddpg.config import TrainConfig

        return TrainConfig(**self.train)


def save(path: Path, tree: Any, header: Header, fmt: str = FORMAT) -> Path:
    """Write `tree` with `header` to `path` atomically (a temporary file, then a rename).

    `fmt` names the trainer whose file this is (`FORMAT`: MADDPG's; `mamps.ppo` writes its
    own, with its own trainer config in `header.train`).
    """
    if header.kind not in KINDS:
        raise ValueError(f"checkpoint kind {header.kind!r} is not one of {KINDS}.")
    payload = io.BytesIO()
    eqx.tree_serialise_leaves(payload, tree)
    data = payload.getvalue()
    meta = {
        "format": fmt,
        "version": VERSION,
        **dataclasses.asdict(header),
        "payload_bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(json.dumps(meta, sort_keys=True).encode() + b"\n")
        f.write(data)
    os.replace(tmp, path)
    return path


def read_header(
    path: Path, fmt: str = FORMAT, train_class: Callable[..., Any] | None = None
) -> tuple[Header, bytes]:
    """The header and the verified payload of a checkpoint file of format `fmt`.

    `train_class(**header.train)` validates the trainer config (default: MADDPG's
    `TrainConfig`, the config of `FORMAT`).
    """
    if train_class is None:
        from mamps.maddpg.config import TrainConfig

        train_class = TrainConfig
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist.")
    raw = path.read_bytes()
    line, _, data = raw.partition(b"\n")
    try:
        meta = json.loads(line)
        if not isinstance(meta, dict):
            raise TypeError("header is not a JSON object")
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as err:
        raise ValueError(
            f"checkpoint {path} is corrupted or not a mamps checkpoint: its "
            f"header is unreadable ({err})."
        ) from None
    if meta.get("format") != fmt:
        raise ValueError(
            f"checkpoint {path} is not a {fmt} checkpoint (format={meta.get('format')!r})."
        )
    if meta.get("version") != VERSION:
        raise ValueError(
            f"checkpoint {path} has format version {meta.get('version')!r}; this "
            f"mamps reads version {VERSION} only."
        )
    if len(data) != meta.get("payload_bytes") or hashlib.sha256(data).hexdigest() != meta.get(
        "sha256"
    ):
        raise ValueError(
            f"checkpoint {path} is corrupted: its payload ({len(data)} bytes) does "
            f"not match the checksum in its header."
        )
    try:
        header = Header(
            kind=meta["kind"],
            world=meta["world"],
            train=meta["train"],
            env_steps=int(meta["env_steps"]),
            updates=int(meta["updates"]),
        )
        header.world_config()
        train_class(**header.train)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"checkpoint {path} has an invalid header: {err}.") from None
    if header.kind not in KINDS:
        raise ValueError(f"checkpoint {path} has unknown kind {header.kind!r}.")
    return header, data


def differences(name: str, have: dict[str, Any], want: dict[str, Any]) -> list[str]:
    """Readable `name.field: file has X, expected Y` lines for every differing field."""
    keys = sorted(set(have) | set(want))
    return [
        f"{name}.{k}: file has {have.get(k)!r}, expected {want.get(k)!r}"
        for k in keys
        if have.get(k) != want.get(k)
    ]


POLICY_FREE_FIELDS = (
    "backup_policy",
    "swerve_slow_speed",
    "swerve_decel_fraction",
    "safety",
    "margin",
    "broad_phase",
    "pair_capacity",
    "disturbance",
    "episode_steps",
)
"""World fields that a policy never reads (its observations do not depend on them): the
shield's backup and its parameters, the safety check and its margin, how the shield computes
its checks, the disturbance bound and the episode length.
A policy may be evaluated in a world that differs in them; a resumed training run may not.
The observation's fields (`observation`, `observed_neighbours`, `sensing_radius`,
`observation_frame`) are read by every policy and are compared; a local policy may differ in
the world's size too (`mamps.ppo.policy.LOCAL_FREE_FIELDS`)."""


def check_world(
    path: Path, header: Header, world: CarWorld, may_differ: Sequence[str] = POLICY_FREE_FIELDS
) -> None:
    """Raise if the checkpoint was trained on a different world configuration.

    Fields in `may_differ` (default `POLICY_FREE_FIELDS`: any policy can be evaluated with
    any backup and safety check) are not compared. Fields a file predates count as their
    defaults.
    """
    have = dataclasses.asdict(header.world_config())
    want = dataclasses.asdict(world)
    for name in may_differ:
        have.pop(name, None)
        want.pop(name, None)
    diff = differences("world", have, want)
    if diff:
        raise ValueError(f"checkpoint {path} is for a different setting: " + "; ".join(diff))


def load(path: Path, like: T, header: Header, data: bytes) -> T:
    """Deserialise a verified payload into the structure of `like`."""
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(data), like)
    except Exception as err:  # equinox/numpy raise assorted errors on a shape mismatch
        raise ValueError(
            f"checkpoint {path} ({header.kind}) does not match the expected "
            f"network structure: {err}"
        ) from None
