"""A literal NumPy transcription of the paper's Algorithms 1-3, equation (1) and the car world.

Independent of `mamps` on purpose (it imports neither mamps.cars nor mamps.shield): the tests and
the benchmark compare the JAX shield with it decision for decision.

- The car world (Section II, Appendix): Euler kinematic bicycle in float32, actions clipped,
  a non-finite action executed as the brake; safety with a margin, either at the samples or
  swept along each straight Euler segment (closed-form closest approach). The backup is the
  paper's (full braking, straight) or, with `backup_policy="swerve"`, our extension: steering
  fully away from the nearest robot or obstacle ahead while braking, fully, or at
  `swerve_decel_fraction` of max_accel while it steers at or below `swerve_slow_speed`; or
  `backup_policy="committed"`: the swerve, except that a car whose last step executed the
  backup's action at full lock steers so again; or `backup_policy="planned"`: the swerve's
  rule (within `plan_radius`) applied by `step` to the state before it, held while the car
  executes the backup. Their states carry the memory as a fifth column (x, y, v, theta, and
  the committed backup's last steering where that step was the backup's, else 0, or the
  planned backup's plan), which `step` writes.
- `is_recoverable`: Algorithm 2 line by line, with a leading batch axis so that many checks
  run at once. The safety test of step t is step safety (the segment from the previous state;
  for t = 0 the segment from the shield's current state), which is the paper's check at the
  samples when `swept` is False.
- `mamps`, `naive`, `exact`: Algorithm 1, Algorithm 3 and equation (1) for one state each,
  written as generators that yield the (current, next) state pairs to check and receive eta,
  so that `decide` can batch the checks of many states. Nothing else is batched.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Generator, Iterable
from typing import Any

import numpy as np

F32 = np.float32
DIVERGES = "diverges"
"""What the literal Algorithm 1 does when even the all-backup configuration fails."""


@dataclasses.dataclass(frozen=True)
class Cars:
    """The paper's car world, transcribed (defaults: the Appendix and our documented choices)."""

    n_agents: int
    n_obstacles: int
    swept: bool = True
    dt: float = 0.025
    wheelbase: float = 0.1
    max_accel: float = 1.0
    max_steer: float = math.pi / 4
    max_speed: float = 3.0
    robot_radius: float = 0.1
    obstacle_radius: float = 0.1
    margin: float = 0.02
    backup_policy: str = "brake"
    swerve_slow_speed: float = 1.0
    swerve_decel_fraction: float = 0.25
    plan_radius: float = 1.0

    # ---------------------------------------------------------------- dynamics f

    def step(
        self, agents: np.ndarray, actions: np.ndarray, obstacles: np.ndarray | None = None
    ) -> np.ndarray:
        """agents (..., N, 4) [x, y, v, theta] (committed: (..., N, 5), the memory fifth),
        actions (..., N, 2) [accel, steer]; `obstacles` (..., M, 2): committed only."""
        actions = np.asarray(actions, F32)
        bad = ~np.all(np.isfinite(actions), axis=-1, keepdims=True)
        brake = np.array([-self.max_accel, 0.0], F32)
        actions = np.where(bad, brake, actions)
        a = np.clip(actions[..., 0], F32(-self.max_accel), F32(self.max_accel))
        steer = np.clip(actions[..., 1], F32(-self.max_steer), F32(self.max_steer))
        x, y, v, th = (agents[..., k] for k in range(4))
        dt = F32(self.dt)
        out = np.empty_like(agents)
        out[..., 0] = x + v * np.cos(th) * dt
        out[..., 1] = y + v * np.sin(th) * dt
        out[..., 2] = np.clip(v + a * dt, F32(0), F32(self.max_speed))
        out[..., 3] = th + (v / F32(self.wheelbase)) * np.tan(steer) * dt
        if self.backup_policy in ("committed", "planned"):
            backup = self.backup(agents, obstacles)
            on_backup = (a == backup[..., 0]) & (steer == backup[..., 1])
            if self.backup_policy == "committed":  # the executed steering, the backup's
                out[..., 4] = np.where(on_backup, steer, F32(0))
            else:  # the plan kept on the backup, else planned from the state before the step
                assert obstacles is not None
                plan = self.steer_away(agents, obstacles, self.plan_radius)
                out[..., 4] = np.where(on_backup, agents[..., 4], plan)
        return out

    def backup(self, agents: np.ndarray, obstacles: np.ndarray | None = None) -> np.ndarray:
        """pi_backup (..., N, 2): full braking, straight ("brake"), swerving ("swerve") or
        swerving with the last full-lock steering held ("committed").

        The swerve steers at -max_steer if the nearest robot or obstacle centre with a positive
        forward component in the car's frame (x ahead, y left) lies to its left, at +max_steer
        if it lies to its right or dead ahead, and straight if nothing is ahead. It brakes at
        max_accel, except while it steers at a speed <= swerve_slow_speed, where it brakes at
        swerve_decel_fraction * max_accel. The committed backup steers as the swerve, except
        that a car whose last steering (the state's fifth column) is +-max_steer keeps it; it
        brakes by the same rule. All keep a car at rest at rest. `obstacles` (..., M, 2) is
        needed for the swerve and the committed backup only.
        """
        shape = agents.shape[:-1] + (2,)
        brake = np.broadcast_to(np.array([-self.max_accel, 0.0], F32), shape)
        if self.backup_policy == "brake":
            return brake
        if self.backup_policy == "planned":  # the plan in the fifth column, within the lock
            plan = np.where(np.isfinite(agents[..., 4]), agents[..., 4], F32(0))
            steer = np.clip(plan, F32(-self.max_steer), F32(self.max_steer)).astype(F32)
        else:
            assert self.backup_policy in ("swerve", "committed") and obstacles is not None
            steer = self.steer_away(agents, obstacles, None)
        if self.backup_policy == "committed":
            last = agents[..., 4]
            steer = np.where(np.abs(last) == F32(self.max_steer), last, steer).astype(F32)
        slow = agents[..., 2] <= F32(self.swerve_slow_speed)
        gentle = F32(-self.max_accel * self.swerve_decel_fraction)
        accel = np.where((steer != 0) & slow, gentle, F32(-self.max_accel))
        return np.stack([accel, steer], axis=-1)

    def steer_away(
        self, agents: np.ndarray, obstacles: np.ndarray, radius: float | None
    ) -> np.ndarray:
        """The swerve's steering (..., N): away from the nearest object ahead (within
        `radius`; None: at any distance), straight where there is none."""
        p, th = agents[..., :2], agents[..., 3]
        n = p.shape[-2]
        others = np.concatenate([p, obstacles], axis=-2)  # (..., N + M, 2)
        rel = others[..., None, :, :] - p[..., :, None, :]  # (..., N, N + M, 2): j - i
        cos, sin = np.cos(th)[..., None], np.sin(th)[..., None]
        ahead = cos * rel[..., 0] + sin * rel[..., 1]
        left = -sin * rel[..., 0] + cos * rel[..., 1]
        itself = np.eye(n, others.shape[-2], dtype=bool)
        candidate = (ahead > 0) & ~itself
        if radius is not None:
            candidate &= _sq(rel) <= F32(radius) ** 2
        d_sq = np.where(candidate, _sq(rel), np.inf)
        nearest = np.argmin(d_sq, axis=-1)[..., None]
        side = np.take_along_axis(left, nearest, axis=-1)[..., 0]
        away = np.where(side > 0, F32(-self.max_steer), F32(self.max_steer))
        return np.where(candidate.any(axis=-1), away, F32(0)).astype(F32)

    # ---------------------------------------------------------------- sets

    def _clear_sq(self) -> tuple[Any, Any]:
        aa = F32(2 * self.robot_radius + self.margin) ** 2
        ao = F32(self.robot_radius + self.obstacle_radius + self.margin) ** 2
        return aa, ao

    def safe(self, agents: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """(..., N) bool: x in X_safe^i, d >= 2 r + m to agents, r + r_obs + m to obstacles."""
        aa, ao = self._clear_sq()
        p = agents[..., :2]
        n = p.shape[-2]
        d_aa = _sq(p[..., :, None, :] - p[..., None, :, :])
        d_ao = _sq(p[..., :, None, :] - obstacles[..., None, :, :])
        hit_aa = (d_aa < aa) & ~np.eye(n, dtype=bool)
        return ~(hit_aa.any(-1) | (d_ao < ao).any(-1))

    def safe_step(self, before: np.ndarray, after: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """(..., N) bool: agent i is safe on the step before -> after (sampled: at `after`)."""
        if not self.swept:
            return self.safe(after, obstacles)
        aa, ao = self._clear_sq()
        p0, p1 = before[..., :2], after[..., :2]
        n = p0.shape[-2]
        rel0 = p0[..., :, None, :] - p0[..., None, :, :]
        rel1 = p1[..., :, None, :] - p1[..., None, :, :]
        hit_aa = (_closest_sq(rel0, rel1) < aa) & ~np.eye(n, dtype=bool)
        z = obstacles[..., None, :, :]
        hit_ao = _closest_sq(p0[..., :, None, :] - z, p1[..., :, None, :] - z) < ao
        return ~(hit_aa.any(-1) | hit_ao.any(-1))

    def stable(self, agents: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """(..., N) bool: x in X_stable^i, agent i at rest and safe."""
        return (agents[..., 2] == 0) & self.safe(agents, obstacles)


def _sq(d: np.ndarray) -> np.ndarray:
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]


def _closest_sq(rel0: np.ndarray, rel1: np.ndarray) -> np.ndarray:
    """min over s in [0, 1] of |rel0 + s (rel1 - rel0)|^2 (the endpoints included exactly)."""
    d = rel1 - rel0
    dd = _sq(d)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = -(rel0[..., 0] * d[..., 0] + rel0[..., 1] * d[..., 1]) / np.where(dd > 0, dd, F32(1))
    s = np.clip(s, F32(0), F32(1))
    closest = rel0 + s[..., None] * d
    return np.minimum(_sq(closest), np.minimum(_sq(rel0), _sq(rel1)))


# -------------------------------------------------------------------- Algorithm 2


def is_recoverable(
    world: Cars, before: np.ndarray, agents: np.ndarray, obstacles: np.ndarray, horizon: int
) -> np.ndarray:
    """Algorithm 2 for a batch: (B, N) eta_rec of IsRecoverable(x) for x = `agents` (B, N, 4).

    `before` (B, N, 4) is the state the shield's step starts from (its segment is the safety
    test of t = 0); pass `agents` itself for the paper's plain IsRecoverable(x).
    """
    n = agents.shape[-2]
    eta_safe = np.ones(agents.shape[:-2] + (n,), bool)
    eta_rec = np.zeros_like(eta_safe)
    x, prev = agents, before
    for _t in range(horizon):
        eta_safe = eta_safe & world.safe_step(prev, x, obstacles)
        eta_rec = eta_rec | (eta_safe & world.stable(x, obstacles))
        prev, x = x, world.step(x, world.backup(x, obstacles), obstacles)
    return eta_rec


# -------------------------------------------------------------------- Algorithms 1, 3, eq. (1)

Request = list[tuple[np.ndarray, np.ndarray]]  # (current agents, next agents) pairs to check
Decision = Generator[Request, list[np.ndarray], Any]


def _pi_b(
    world: Cars, x: np.ndarray, u_hat: np.ndarray, b: list[bool], z: np.ndarray | None = None
) -> np.ndarray:
    """pi_b(x): the learned action for b_i, the backup otherwise (z: the obstacles)."""
    backup = world.backup(x, z)
    return np.array([u_hat[i] if b[i] else backup[i] for i in range(len(b))], F32)


def _simulated(
    world: Cars, x: np.ndarray, u_hat: np.ndarray, b: list[bool], z: np.ndarray | None = None
) -> np.ndarray:
    """f^(pi_b)(x), with a non-finite learned action simulated as the backup."""
    finite = [bool(np.all(np.isfinite(u_hat[i]))) for i in range(len(b))]
    kept = [b[i] and finite[i] for i in range(len(b))]
    return world.step(x, _pi_b(world, x, u_hat, kept, z), z)


def _eta(
    world: Cars, x: np.ndarray, u_hat: np.ndarray, b: list[bool], z: np.ndarray | None = None
) -> Decision:
    """eta_rec <- IsRecoverable(f^(pi_b)(x)); a non-finite learned action is irrecoverable."""
    (eta,) = yield [(x, _simulated(world, x, u_hat, b, z))]
    finite = [bool(np.all(np.isfinite(u_hat[i]))) for i in range(len(b))]
    return [bool(eta[i]) and (finite[i] or not b[i]) for i in range(len(b))]


def mamps(world: Cars, x: np.ndarray, u_hat: np.ndarray, z: np.ndarray | None = None) -> Decision:
    """Algorithm 1. Returns (b, actions, checks), or DIVERGES where the literal loop never ends.

    `z` (M, 2): the state's obstacles, which the swerve backup needs (as do naive and exact).
    """
    n = len(x)
    checks = 0
    b = [True] * n  # line 1
    while True:  # line 2
        eta = yield from _eta(world, x, u_hat, b, z)  # line 3
        checks += 1
        if all(eta):  # line 4
            return b, _pi_b(world, x, u_hat, b, z), checks  # line 5
        b_new = [b[i] and eta[i] for i in range(n)]  # lines 7-9
        if b_new == b:  # line 10
            if not any(b):
                return DIVERGES  # line 11 would set b to what it is: the loop never ends
            b = [False] * n  # line 11
        else:
            b = b_new  # line 13


def naive(world: Cars, x: np.ndarray, u_hat: np.ndarray, z: np.ndarray | None = None) -> Decision:
    """Algorithm 3. Returns (b, actions, certified), certified by checking the backup too."""
    n = len(x)
    eta = yield from _eta(world, x, u_hat, [True] * n, z)
    if all(eta):
        return [True] * n, np.asarray(u_hat, F32), True
    eta_backup = yield from _eta(world, x, u_hat, [False] * n, z)
    return [False] * n, _pi_b(world, x, u_hat, [False] * n, z), all(eta_backup)


def exact_order(n: int) -> list[list[bool]]:
    """Every b, larger ||b||_1 first, ties lexicographic with agent 0 first and learned first."""
    configs = [list(c) for c in itertools.product([True, False], repeat=n)]
    return sorted(configs, key=lambda c: -sum(c))  # stable sort keeps the product's order


def exact(world: Cars, x: np.ndarray, u_hat: np.ndarray, z: np.ndarray | None = None) -> Decision:
    """Equation (1). Returns (b, actions, certified); all-backup if nothing is recoverable."""
    configs = exact_order(len(x))
    etas = yield [(x, _simulated(world, x, u_hat, b, z)) for b in configs]
    finite = [bool(np.all(np.isfinite(r))) for r in u_hat]
    for b, eta in zip(configs, etas, strict=True):
        if all(bool(e) and (f or not bi) for e, f, bi in zip(eta, finite, b, strict=True)):
            return b, _pi_b(world, x, u_hat, b, z), True
    return [False] * len(x), _pi_b(world, x, u_hat, [False] * len(x), z), False


def decide(
    world: Cars,
    decisions: Iterable[Decision],
    obstacles: np.ndarray,
    horizon: int,
) -> list[Any]:
    """Run generator decisions to their end, batching every round of checks into one call.

    `obstacles` (B, M, 2) belongs to decision k at row k.
    """
    gens = list(decisions)
    results: list[Any] = [None] * len(gens)
    pending: dict[int, Request] = {}
    for k, gen in enumerate(gens):
        try:
            pending[k] = next(gen)
        except StopIteration as stop:
            results[k] = stop.value
    while pending:
        owners = [k for k, req in pending.items() for _ in req]
        before = np.stack([pair[0] for req in pending.values() for pair in req])
        after = np.stack([pair[1] for req in pending.values() for pair in req])
        etas = is_recoverable(world, before, after, obstacles[owners], horizon)
        offset, still = 0, {}
        for k, req in pending.items():
            answer = list(etas[offset : offset + len(req)])
            offset += len(req)
            try:
                still[k] = gens[k].send(answer)
            except StopIteration as stop:
                results[k] = stop.value
        pending = still
    return results
