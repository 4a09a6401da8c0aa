"""Shield your own robots: a unicycle swarm among rotated rectangles, under MAMPS.

A second world written from its equations against the `mamps.MultiAgentSystem` protocol
alone (the unicycle benchmark of GCBF+): agent i has state (x, y, theta, v) and action
(u_omega, u_a) in [-3, 3]^2, with

    x' = v cos(theta),   y' = v sin(theta),   theta' = 20 u_omega,   v' = u_a,

integrated by explicit Euler at dt = 0.03 with v kept in [-0.8, 0.8] (the robots may
reverse), and braking that reaches or passes v = 0 within a step ending exactly at rest
(`mamps.brake_to_rest`). Robots have radius 0.05: two collide closer than 0.1, and a robot
collides with a rectangle closer than 0.05 to it. A goal is reached within 0.1; the
go-to-goal controller holds a robot within 0.025 of its goal at rest.

Safety is judged in continuous time: over one Euler step a robot moves on a straight
segment (its heading changes only at the sample), so the closest approach of two robots
and the distance of a segment to a rectangle have closed forms.

The backup (the swerve) brakes and, while it brakes, turns the heading so that the robot
moves away from the nearest robot or rectangle ahead of it: along its tangent, keeping it on
the robot's right, and `away_angle` (1 rad) further out. While it turns it brakes at a
quarter of full braking, so it keeps moving along its new heading for a few steps. A robot
that the shield lets creep towards an obstacle then stops turned away from it, and slides
around it instead of stopping face-on; at rest the backup does nothing, so a stopped robot
stays exactly where it is. `swerve=False` is the straight brake.

Run: `python examples/unicycle_swarm.py --agents 16 --obstacles 8 --area 4 --steps 512
--episodes 32 --seed 0`: one line per method with Pr(safe) (the fraction of robot-episodes
without a collision, in continuous time) and Pr(goal) (the fraction that reached the goal).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

import mamps

F32 = jnp.float32


class SwarmState(eqx.Module):
    """One state of the swarm."""

    agents: Array  # (N, 4) x, y, theta, v
    goals: Array  # (N, 2) x, y
    obstacles: Array  # (M, 5) centre x, y, half-length, half-width, angle (rad)


@dataclasses.dataclass(frozen=True)
class UnicycleSwarm:
    """N unicycles among M rotated rectangles in an `area` x `area` square."""

    n_agents: int = 16
    """Number of robots N."""
    n_obstacles: int = 8
    """Number of rectangles M."""
    area: float = 4.0
    """Side of the square the robots, goals and rectangles are placed in."""
    dt: float = 0.03
    """Euler time step."""
    max_speed: float = 0.8
    """Speed limit: v stays in [-max_speed, max_speed]."""
    max_action: float = 3.0
    """Action limit: (u_omega, u_a) in [-max_action, max_action]^2."""
    turn_gain: float = 20.0
    """theta' = turn_gain u_omega."""
    radius: float = 0.05
    """Robot radius: robots collide closer than 2 radius, a robot and a rectangle closer
    than radius."""
    goal_radius: float = 0.1
    """A robot within this distance of its goal has reached it."""
    hold_radius: float = 0.025
    """The go-to-goal controller holds a robot within this distance of its goal at rest."""
    obstacle_sides: tuple[float, float] = (0.1, 0.5)
    """Range of the rectangles' side lengths (uniform)."""
    swerve: bool = True
    """The backup turns while it brakes (the swerve); False: it brakes straight."""
    sense_radius: float = 0.3
    """The swerve turns away from robots and rectangles closer than this (surface distance)."""
    away_angle: float = 1.0
    """The swerve's motion points this far (rad) beyond the tangent, away from the thing."""
    turn_braking: float = 0.25
    """Fraction of full braking while the swerve turns (it keeps moving along its turn)."""
    heading_gain: float = 1.0
    """The go-to-goal controller's u_omega = clip(heading_gain * heading error)."""

    action_dim = 2

    def __post_init__(self) -> None:
        if self.n_agents < 1 or self.n_obstacles < 0:
            raise ValueError(
                f"n_agents={self.n_agents}, n_obstacles={self.n_obstacles}: "
                "need at least one robot and no negative count of rectangles."
            )
        free = self.area**2 - self.n_obstacles * self.obstacle_sides[1] ** 2
        if free < 8 * self.n_agents * (4 * self.radius) ** 2:
            raise ValueError(
                f"area={self.area} is too small for {self.n_agents} robots and "
                f"{self.n_obstacles} rectangles: use a larger area or fewer of them."
            )

    # ------------------------------------------------------------------ the protocol

    @property
    def recovery_horizon(self) -> int:
        """States a backup rollout holds: its slowest braking from max_speed, plus the start.

        The swerve's slowest is `turn_braking` of full braking all the way, the straight
        brake's full braking; `mamps.rest_steps` counts the float32 steps (one to spare).
        """
        fraction = self.turn_braking if self.swerve else 1.0
        return mamps.rest_steps(self.max_speed, self.max_action * fraction, self.dt) + 1

    def step(self, state: SwarmState, actions: Array) -> SwarmState:
        """One explicit Euler step; braking to or past v = 0 ends exactly at rest."""
        # 1) clip the actions
        u = jnp.clip(jnp.asarray(actions, F32), -self.max_action, self.max_action)
        # 2) integrate: the position moves along the heading at the start of the step
        x, y, theta, v = (state.agents[:, k] for k in range(4))
        v_next = jnp.clip(mamps.brake_to_rest(v, u[:, 1], self.dt), -self.max_speed, self.max_speed)
        agents = jnp.stack(
            [
                x + v * jnp.cos(theta) * self.dt,
                y + v * jnp.sin(theta) * self.dt,
                theta + self.turn_gain * u[:, 0] * self.dt,
                v_next,
            ],
            axis=-1,
        )
        return SwarmState(agents=agents, goals=state.goals, obstacles=state.obstacles)

    def safe(self, state: SwarmState) -> Array:
        """bool[N]: robot i is clear of every other robot and every rectangle."""
        p = state.agents[:, :2]
        return self._clear(state, p, p)

    def safe_step(self, state: SwarmState, next_state: SwarmState) -> Array:
        """bool[N]: robot i stays clear during the whole step (continuous time)."""
        return self._clear(state, state.agents[:, :2], next_state.agents[:, :2])

    def stable(self, state: SwarmState) -> Array:
        """bool[N]: robot i is at rest (v == 0 exactly) and safe."""
        return (state.agents[:, 3] == 0) & self.safe(state)

    def backup(self, state: SwarmState) -> Array:
        """The swerve (N, 2): braking, the motion turned away from the nearest thing ahead.

        A robot at rest gets (0, 0) and stays exactly where it is; with `swerve` False, or
        nothing within `sense_radius` ahead, a moving robot brakes straight at full power.
        """
        theta, v = state.agents[:, 2], state.agents[:, 3]
        moving = v != 0
        direction = jnp.where(v < 0, -1.0, 1.0)
        motion = direction[:, None] * jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
        towards, found = self._nearest_ahead(state, motion)
        c, s = math.cos(math.pi / 2 + self.away_angle), math.sin(math.pi / 2 + self.away_angle)
        tangent = jnp.stack(  # it stays on the right
            [c * towards[:, 0] - s * towards[:, 1], s * towards[:, 0] + c * towards[:, 1]], -1
        )
        target = jnp.arctan2(direction * tangent[:, 1], direction * tangent[:, 0])
        turn = wrap(target - theta) / (self.turn_gain * self.dt)
        turning = moving & found & self.swerve
        u_omega = jnp.where(turning, jnp.clip(turn, -self.max_action, self.max_action), 0)
        u_a = -self.max_action * jnp.sign(v) * jnp.where(turning, self.turn_braking, 1.0)
        return jnp.stack([u_omega, u_a], -1).astype(F32)

    def agent_leaves(self, state: SwarmState) -> tuple[Array, Array]:
        """The per-agent arrays (for `check_system`): robots and goals, not the rectangles."""
        return state.agents, state.goals

    # ------------------------------------------------------------------ geometry

    def _clear(self, state: SwarmState, p0: Array, p1: Array) -> Array:
        """bool[N]: robot i, moving on the segment p0[i] -> p1[i], keeps its clearances."""
        n = self.n_agents
        r0 = p0[None] - p0[:, None]  # (N, N, 2): j relative to i at the start
        d = (p1[None] - p1[:, None]) - r0
        closest = segment_point_distance(jnp.zeros_like(r0), d, r0)  # relative motion
        others = ~jnp.eye(n, dtype=bool)
        robots = jnp.all((closest >= 2 * self.radius) | ~others, axis=1)
        if self.n_obstacles == 0:
            return robots
        a0, a1 = (to_local(state.obstacles[None], q[:, None]) for q in (p0, p1))  # (N, M, 2)
        gap = segment_box_distance(a0, a1, state.obstacles[None, :, 2:4])
        return robots & jnp.all(gap >= self.radius, axis=1)

    def _nearest_ahead(self, state: SwarmState, motion: Array) -> tuple[Array, Array]:
        """Unit vectors (N, 2) to the nearest robot or rectangle point ahead, and bool[N] found.

        Ahead: in the half-plane the robot moves into; within `sense_radius` of its surface.
        """
        p = state.agents[:, :2]
        n = self.n_agents
        rel = p[None] - p[:, None]  # (N, N, 2): j relative to i
        dist = jnp.linalg.norm(rel, axis=-1) - 2 * self.radius
        dist = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, dist)
        if self.n_obstacles:
            local = to_local(state.obstacles[None], p[:, None])
            half = state.obstacles[None, :, 2:4]
            nearest = from_local(state.obstacles[None], jnp.clip(local, -half, half))
            rel_o = nearest - p[:, None]  # (N, M, 2)
            dist_o = jnp.linalg.norm(rel_o, axis=-1) - self.radius
            rel = jnp.concatenate([rel, rel_o], axis=1)
            dist = jnp.concatenate([dist, dist_o], axis=1)
        ahead = jnp.sum(rel * motion[:, None], -1) > 0
        length = jnp.linalg.norm(rel, axis=-1)
        near = jnp.where(ahead & (dist < self.sense_radius) & (length > 0), dist, jnp.inf)
        k = jnp.argmin(near, axis=1)
        picked = jnp.take_along_axis(rel, k[:, None, None], axis=1)[:, 0]
        unit = picked / jnp.maximum(jnp.linalg.norm(picked, axis=-1, keepdims=True), 1e-12)
        return unit, jnp.isfinite(jnp.min(near, axis=1))

    # ------------------------------------------------------------------ the task

    def reset(self, key: Array) -> SwarmState:
        """A random stable start: robots at rest, clear of each other and of the rectangles.

        Rectangles first (centres uniform in the area, sides uniform in `obstacle_sides`,
        any angle), then robots and goals by rejection sampling against what is placed.
        """
        k_obs, k_agents, k_goals, k_heading = jax.random.split(key, 4)
        ko = jax.random.split(k_obs, 3)
        m = self.n_obstacles
        lo, hi = self.obstacle_sides
        obstacles = jnp.concatenate(
            [
                jax.random.uniform(ko[0], (m, 2), minval=0.0, maxval=self.area),
                jax.random.uniform(ko[1], (m, 2), minval=lo / 2, maxval=hi / 2),
                jax.random.uniform(ko[2], (m, 1), minval=0.0, maxval=math.pi),
            ],
            axis=1,
        ).astype(F32)
        agents = self._place(k_agents, obstacles, 4 * self.radius)
        goals = self._place(k_goals, obstacles, 4 * self.radius)
        theta = jax.random.uniform(k_heading, (self.n_agents,), minval=-math.pi, maxval=math.pi)
        zeros = jnp.zeros(self.n_agents, F32)
        return SwarmState(
            agents=jnp.stack([agents[:, 0], agents[:, 1], theta, zeros], -1),
            goals=goals,
            obstacles=obstacles,
        )

    def _place(self, key: Array, obstacles: Array, spacing: float) -> Array:
        """(N, 2) points `spacing` apart and 2 radius clear of every rectangle."""
        margin = self.radius

        def fits(points: Array, count: Array, q: Array) -> Array:
            apart = jnp.linalg.norm(points - q, axis=-1) >= spacing
            ok = jnp.all(apart | (jnp.arange(self.n_agents) >= count))
            if self.n_obstacles:
                local = to_local(obstacles, q[None])
                gap = segment_box_distance(local, local, obstacles[:, 2:4])
                ok = ok & jnp.all(gap >= 2 * self.radius)
            return ok

        def one(points: Array, i: Array) -> tuple[Array, None]:
            def cond(c: tuple[Array, Array, Array]) -> Array:
                return ~fits(points, i, c[1]) & (c[2] < 10_000)

            def body(c: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
                k, sub = jax.random.split(c[0])
                q = jax.random.uniform(sub, (2,), minval=margin, maxval=self.area - margin)
                return k, q, c[2] + 1

            k0 = jax.random.fold_in(key, i)
            start = (k0, jnp.full(2, -10.0 * self.area, F32), jnp.asarray(0))
            _, q, _ = jax.lax.while_loop(cond, body, start)
            return points.at[i].set(q), None

        points = jnp.full((self.n_agents, 2), -10.0 * self.area, F32)
        points, _ = jax.lax.scan(one, points, jnp.arange(self.n_agents))
        return points

    def go_to_goal(self, state: SwarmState) -> Array:
        """The nominal controller's actions (N, 2), towards the goals.

        Proportional heading control, u_omega = clip(heading error), and
        u_a = -2.5 v + 2.3 min(distance, 0.5); within `hold_radius` of its goal a robot is
        held there: it brakes to rest and does not turn.
        """
        theta, v = state.agents[:, 2], state.agents[:, 3]
        to_goal = state.goals - state.agents[:, :2]
        distance = jnp.linalg.norm(to_goal, axis=-1)
        error = wrap(jnp.arctan2(to_goal[:, 1], to_goal[:, 0]) - theta)
        u_omega = jnp.clip(self.heading_gain * error, -self.max_action, self.max_action)
        u_a = -2.5 * v + 2.3 * jnp.minimum(distance, 0.5)
        held = distance < self.hold_radius
        u_omega = jnp.where(held, 0.0, u_omega)
        u_a = jnp.where(held, -self.max_action * jnp.sign(v), u_a)
        return jnp.stack([u_omega, u_a], -1).astype(F32)

    def reached(self, state: SwarmState) -> Array:
        """bool[N]: robot i is within `goal_radius` of its goal."""
        return jnp.linalg.norm(state.goals - state.agents[:, :2], axis=-1) < self.goal_radius


# ---------------------------------------------------------------------- closed forms


def wrap(angle: Array) -> Array:
    """The angle in [-pi, pi)."""
    return jnp.mod(angle + math.pi, 2 * math.pi) - math.pi


def to_local(boxes: Array, p: Array) -> Array:
    """Points p (..., 2) in the frames of rectangles `boxes` (..., 5), broadcast."""
    c, s = jnp.cos(boxes[..., 4]), jnp.sin(boxes[..., 4])
    q = p - boxes[..., :2]
    return jnp.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]], -1)


def from_local(boxes: Array, q: Array) -> Array:
    """Points q (..., 2) of the rectangles' frames back in the world frame."""
    c, s = jnp.cos(boxes[..., 4]), jnp.sin(boxes[..., 4])
    return boxes[..., :2] + jnp.stack(
        [c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1
    )


def segment_point_distance(a: Array, d: Array, q: Array) -> Array:
    """Distance (...) from points q to the segments a -> a + d (all (..., 2))."""
    dd = jnp.sum(d * d, -1)
    s = jnp.clip(jnp.sum((q - a) * d, -1) / jnp.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return jnp.linalg.norm(q - a - s[..., None] * d, axis=-1)


def segment_box_distance(p0: Array, p1: Array, half: Array) -> Array:
    """Distance (...) of the segments p0 -> p1 to the boxes |x| <= half (0 where they meet).

    All in the boxes' frames, (..., 2). Two disjoint convex sets are closest at a vertex of
    one and the boundary of the other: the segment's ends against the box, or a corner of
    the box against the segment; where the segment enters the box (a slab test), 0.
    """
    d = p1 - p0

    def point_box(p: Array) -> Array:
        return jnp.linalg.norm(jnp.maximum(jnp.abs(p) - half, 0.0), axis=-1)

    signs = jnp.asarray([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], F32)
    corners = half[..., None, :] * signs  # (..., 4, 2)
    corner = jnp.min(segment_point_distance(p0[..., None, :], d[..., None, :], corners), -1)
    far = jnp.minimum(jnp.minimum(point_box(p0), point_box(p1)), corner)
    # the slab test: the segment's parameter interval inside the box, per axis
    flat = d == 0
    inside = jnp.abs(p0) <= half
    step = jnp.where(flat, 1.0, d)
    t1, t2 = (-half - p0) / step, (half - p0) / step
    enter = jnp.where(flat, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    leave = jnp.where(flat, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    t_in, t_out = jnp.max(enter, -1), jnp.min(leave, -1)
    meets = (t_in <= t_out) & (t_out >= 0) & (t_in <= 1)
    return jnp.where(meets, 0.0, far)


# ---------------------------------------------------------------------- policies


def go_to_goal(world: UnicycleSwarm, state: SwarmState, key: Array) -> Array:
    """The go-to-goal controller (`UnicycleSwarm.go_to_goal`); `key` is unused."""
    del key
    return world.go_to_goal(state)


def random_policy(world: UnicycleSwarm, state: SwarmState, key: Array) -> Array:
    """Uniform actions over twice the action box (the step clips them)."""
    limit = 2 * world.max_action
    return jax.random.uniform(key, (world.n_agents, 2), minval=-limit, maxval=limit)


def adversarial(world: UnicycleSwarm, state: SwarmState, key: Array) -> Array:
    """Every robot turns towards its nearest neighbour and accelerates at full power."""
    del key
    p, theta = state.agents[:, :2], state.agents[:, 2]
    rel = p[None] - p[:, None]
    dist = jnp.where(jnp.eye(world.n_agents, dtype=bool), jnp.inf, jnp.sum(rel * rel, -1))
    target = jnp.take_along_axis(rel, jnp.argmin(dist, 1)[:, None, None], axis=1)[:, 0]
    error = wrap(jnp.arctan2(target[:, 1], target[:, 0]) - theta)
    u_omega = jnp.clip(error / (world.turn_gain * world.dt), -world.max_action, world.max_action)
    return jnp.stack([u_omega, jnp.full_like(u_omega, world.max_action)], -1)


def broken(world: UnicycleSwarm, state: SwarmState, key: Array) -> Array:
    """The go-to-goal controller with about a third of its actions NaN or inf."""
    k_pick, k_kind = jax.random.split(key)
    actions = world.go_to_goal(state)
    bad = jax.random.uniform(k_pick, actions.shape) < 0.2
    junk = jnp.where(jax.random.uniform(k_kind, actions.shape) < 0.5, jnp.nan, jnp.inf)
    return jnp.where(bad, junk, actions)


POLICIES = {"goal": go_to_goal, "random": random_policy, "adversarial": adversarial, "nan": broken}
"""Policies by name: the task's controller, and the ones that try to break the shield."""


# ---------------------------------------------------------------------- episodes


def episode(
    world: UnicycleSwarm, method: str, policy: str, steps: int
) -> Callable[[Array], dict[str, Array]]:
    """One episode from `world.reset(key)`: `key -> outcomes` (pure; vmap and jit it).

    Outcomes: per robot `unsafe` (some step was not `safe_step`), `reached` (within
    `goal_radius` of its goal at some step) and `backup` (fraction of its steps on the
    backup); per episode `certified` (every shielded decision certified), `start_stable`,
    and the robots' positions at every state, `trail` (steps + 1, N, 2).
    """
    shield = None if method == "none" else mamps.Shield(world, method)
    act = POLICIES[policy]

    def one(key: Array) -> dict[str, Array]:
        def body(
            carry: tuple[SwarmState, Array], k: Array
        ) -> tuple[tuple[SwarmState, Array], dict[str, Array]]:
            state, reached = carry
            proposed = act(world, state, k)
            if shield is None:
                actions, learned = proposed, jnp.ones(world.n_agents, bool)
                certified = jnp.asarray(True)
            else:
                actions, info = shield(state, proposed)
                learned, certified = info.use_learned, info.certified
            nxt = world.step(state, actions)
            out = {
                "unsafe": ~world.safe_step(state, nxt),
                "learned": learned,
                "certified": jnp.asarray(certified),
                "position": nxt.agents[:, :2],
            }
            return (nxt, reached | world.reached(nxt)), out

        k_start, k_run = jax.random.split(key)
        start = world.reset(k_start)
        carry = (start, world.reached(start))
        (_, reached), out = jax.lax.scan(body, carry, jax.random.split(k_run, steps))
        return {
            "unsafe": jnp.any(out["unsafe"], axis=0),
            "reached": reached,
            "backup": 1 - jnp.mean(out["learned"], axis=0),
            "certified": jnp.all(out["certified"]),
            "start_stable": jnp.all(world.stable(start)),
            "trail": jnp.concatenate([start.agents[None, :, :2], out["position"]]),
        }

    return one


def run(
    world: UnicycleSwarm, method: str, policy: str, episodes: int, steps: int, seed: int
) -> tuple[dict[str, np.ndarray], float]:
    """`episodes` vmapped episodes; (outcomes, seconds of the compiled run, compile excluded)."""
    keys = jax.random.split(jax.random.key(seed), episodes)
    program = jax.jit(jax.vmap(episode(world, method, policy, steps))).lower(keys).compile()
    begin = time.perf_counter()
    out = jax.block_until_ready(program(keys))
    return jax.device_get(out), time.perf_counter() - begin


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Print one line per method (Pr(safe), Pr(goal), time per decision) and return them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--obstacles", type=int, default=8)
    parser.add_argument("--area", type=float, default=4.0)
    parser.add_argument("--steps", type=int, default=512)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", default="none,naive,mamps", help="comma-separated")
    parser.add_argument("--policy", default="goal", choices=sorted(POLICIES))
    parser.add_argument("--backup", default="swerve", choices=("swerve", "brake"))
    args = parser.parse_args(argv)
    world = UnicycleSwarm(
        n_agents=args.agents,
        n_obstacles=args.obstacles,
        area=args.area,
        swerve=args.backup == "swerve",
    )
    results = {}
    for method in args.methods.split(","):
        out, seconds = run(world, method, args.policy, args.episodes, args.steps, args.seed)
        if not out["start_stable"].all():
            raise RuntimeError("a reset produced a start that is not stable")
        row = {
            "pr_safe": float(1 - out["unsafe"].mean()),
            "pr_goal": float(out["reached"].mean()),
            "backup": float(out["backup"].mean()),
            "certified": float(out["certified"].mean()),
            "ms_per_step": 1e3 * seconds / (args.episodes * args.steps),
        }
        results[method] = row
        print(
            f"agents={args.agents} obstacles={args.obstacles} method={method} "
            f"backup={args.backup} "
            f"pr_safe={row['pr_safe']:.3f} pr_goal={row['pr_goal']:.3f} "
            f"on_backup={row['backup']:.3f} certified={row['certified']:.3f} "
            f"ms_per_step={row['ms_per_step']:.3f}"
        )
    return results


if __name__ == "__main__":
    main()
