"""IPPO on the MAMPS-shielded car world, written against JaxMARL's API.

A PureJaxRL-style independent PPO (one Gaussian actor and one critic shared by the agents,
each agent learning from its own observation, reward and value; equinox + optax) that only
talks to the environment through JaxMARL's interface: `env.reset(key)`, `env.step(key,
state, actions)` with agent-name dicts, wrapped in JaxMARL's `LogWrapper`, vmapped over
`--num-envs` worlds. The env is `mamps.interop.jaxmarl.jaxmarl_env(..., shield="mamps")`:
every proposed action passes the MAMPS shield, which replaces it by the backup when the
next state would not be recoverable. One update (a `--num-steps` rollout and the PPO
epochs) is one jitted program; the Python loop around it prints progress.

After training, the deterministic policy (the Gaussian's mean) is evaluated on
`--eval-episodes` fresh episodes, with the training shield and without a shield:
Pr(goal) (agent-episodes that reached their goal) and Pr(safe) (agent-episodes never unsafe,
`CarWorld.safe_step` over every step), and the shield's intervention rate.

Run: `.venv/bin/python examples/ippo_jaxmarl.py` (3A3O, MAMPS, 500k env steps; see
docs/interop.md for the time and results); `--help` lists the options. With `--checkpoint
FOLDER` the training state is saved every `--save-every` updates; a killed run continues with
the same command plus `--resume`, to the same result as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from jax import Array

from mamps.interop.jaxmarl import jaxmarl_env


@dataclasses.dataclass(frozen=True)
class Config:
    """IPPO on the (shielded) car world."""

    agents: int = 3
    """Number of cars."""
    obstacles: int = 3
    """Number of obstacles."""
    shield: Literal["none", "naive", "mamps"] = "mamps"
    """Shield applied inside the environment during training ("none": no shield)."""
    episode_steps: int = 300
    """Steps per episode (the world's time limit)."""
    total_steps: int = 500_000
    """Environment steps to train for (summed over the vmapped worlds)."""
    num_envs: int = 32
    """Worlds stepped in parallel (vmapped)."""
    num_steps: int = 64
    """Rollout length per update."""
    update_epochs: int = 8
    """PPO epochs per rollout."""
    num_minibatches: int = 8
    """Minibatches per epoch."""
    lr: float = 1e-3
    """Adam learning rate (linearly annealed to 0)."""
    reward_scale: float = 0.1
    """Factor on the env's rewards before learning (keeps value targets near 1)."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """PPO clipping."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Gradient clipping by global norm."""
    hidden: int = 128
    """Width of the two hidden layers of actor and critic."""
    seed: int = 0
    """Seed of the networks, the worlds and the sampling."""
    eval_episodes: int = 100
    """Episodes of the final evaluation (each for both shielded and unshielded)."""
    log_every: int = 20
    """Updates between progress lines."""
    checkpoint: str | None = None
    """Folder to save the training state in every `save_every` updates and at the end
    (`runner.npz`, and `progress.json` with the config and the updates done); none: no saving."""
    save_every: int = 20
    """Updates between two saves of the training state (with `checkpoint`)."""
    resume: bool = False
    """Continue from the state saved in `checkpoint` (the same config is required); the
    result equals an uninterrupted run's."""
    stop_after: int | None = None
    """Stop after this many updates of this run (saved first; continue with --resume)."""

    @property
    def num_updates(self) -> int:
        """Updates that fit in `total_steps`."""
        return max(1, self.total_steps // (self.num_envs * self.num_steps))


# --------------------------------------------------------------------------- networks


class MLP(eqx.Module):
    """tanh hidden layers; only arrays as leaves, so it can be a scan's carry."""

    layers: list[eqx.nn.Linear]

    def __init__(self, sizes: Sequence[int | Literal["scalar"]], key: Array) -> None:
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = [
            eqx.nn.Linear(i, o, key=k) for i, o, k in zip(sizes[:-1], sizes[1:], keys, strict=True)
        ]

    def __call__(self, x: Array) -> Array:
        """The network's output for one input."""
        for layer in self.layers[:-1]:
            x = jnp.tanh(layer(x))
        return self.layers[-1](x)


class ActorCritic(eqx.Module):
    """A Gaussian actor and a critic over one agent's observation (shared by the agents)."""

    actor: MLP
    critic: MLP
    log_std: Array  # (2,) log standard deviation, in units of the action bounds
    high: tuple[float, float] = eqx.field(static=True)  # action bounds [max_accel, max_steer]

    def __init__(self, obs_dim: int, high: tuple[float, float], hidden: int, key: Array) -> None:
        k_actor, k_critic = jax.random.split(key)
        self.actor = MLP([obs_dim, hidden, hidden, 2], k_actor)
        self.critic = MLP([obs_dim, hidden, hidden, "scalar"], k_critic)
        self.log_std = jnp.full(2, -0.5, jnp.float32)  # not weak-typed: no retrace
        self.high = high

    def __call__(self, obs: Array) -> tuple[Array, Array, Array]:
        """(mean (2,), std (2,), value ()) for one observation."""
        high = jnp.asarray(self.high)
        mean = jnp.tanh(self.actor(obs)) * high
        std = jnp.exp(self.log_std) * high
        return mean, std, self.critic(obs)


def gaussian_log_prob(x: Array, mean: Array, std: Array) -> Array:
    """The log-density log N(x; mean, diag(std^2)), summed over the last axis."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z * z - jnp.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(std: Array) -> Array:
    """Entropy of N(., diag(std^2)), summed over the last axis."""
    return jnp.sum(jnp.log(std) + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


# --------------------------------------------------------------------------- training


class Batch(eqx.Module):
    """One rollout, per step, world and agent (leading axes T, B, N)."""

    obs: Array  # (T, B, N, obs_dim)
    action: Array  # (T, B, N, 2) the proposed (sampled) action
    log_prob: Array  # (T, B, N)
    value: Array  # (T, B, N)
    reward: Array  # (T, B, N)
    done: Array  # (T, B) the episode ended with this step
    intervened: Array  # (T, B, N) the shield replaced the action
    returned: Array  # (T, B) mean over agents of the return of the last finished episode


class Runner(eqx.Module):
    """Training state between updates."""

    net: ActorCritic
    opt_state: optax.OptState
    env_state: Any  # LogEnvState, batched over worlds
    obs: Array  # (B, N, obs_dim) the last observations
    key: Array


def stack_agents(d: dict[str, Array], agents: Sequence[str]) -> Array:
    """A dict of per-agent arrays (B, ...) as one array (B, N, ...) (JaxMARL's batchify)."""
    return jnp.stack([d[a] for a in agents], axis=1)


def per_agent(x: Array, agents: Sequence[str]) -> dict[str, Array]:
    """The inverse of `stack_agents` (JaxMARL's unbatchify)."""
    return {a: x[:, i] for i, a in enumerate(agents)}


def gae(batch: Batch, last_value: Array, cfg: Config) -> tuple[Array, Array]:
    """Generalised advantage estimates and value targets (Schulman et al. 2016, eq. 16)."""
    not_done = 1.0 - batch.done[..., None].astype(jnp.float32)

    def body(carry: tuple[Array, Array], t: tuple[Array, ...]) -> tuple[tuple[Array, Array], Array]:
        advantage, next_value = carry
        reward, value, live = t
        delta = reward + cfg.gamma * next_value * live - value
        advantage = delta + cfg.gamma * cfg.gae_lambda * live * advantage
        return (advantage, value), advantage

    xs = (batch.reward, batch.value, not_done)
    _, advantages = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), xs, reverse=True)
    return advantages, advantages + batch.value


def ppo_loss(
    net: ActorCritic,
    obs: Array,
    action: Array,
    old_log_prob: Array,
    adv: Array,
    target: Array,
    cfg: Config,
) -> tuple[Array, dict[str, Array]]:
    """The clipped surrogate objective, value loss and entropy (Schulman et al. 2017, eq. 9)."""
    mean, std, value = jax.vmap(net)(obs)
    log_prob = gaussian_log_prob(action, mean, std)
    ratio = jnp.exp(log_prob - old_log_prob)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
    value_loss = 0.5 * jnp.mean((value - target) ** 2)
    entropy = jnp.mean(gaussian_entropy(std))
    loss = -jnp.mean(surrogate) + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
    return loss, {"value_loss": value_loss, "entropy": entropy}


def make_train(cfg: Config) -> tuple[Any, Any, Any]:
    """(env, init(key) -> Runner, update(Runner) -> (Runner, metrics)), PureJaxRL style."""
    from jaxmarl.wrappers.baselines import LogWrapper

    shield = None if cfg.shield == "none" else cfg.shield
    env = LogWrapper(
        jaxmarl_env(cfg.agents, cfg.obstacles, shield=shield, episode_steps=cfg.episode_steps)
    )
    agents = env.agents
    obs_dim = env.observation_space(agents[0]).shape[0]
    high = tuple(float(h) for h in env.action_space(agents[0]).high)
    schedule = optax.linear_schedule(
        cfg.lr, 0.0, cfg.num_updates * cfg.update_epochs * cfg.num_minibatches
    )
    optimiser = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(schedule, eps=1e-5)
    )

    def init(key: Array) -> Runner:
        key, k_net, k_env = jax.random.split(key, 3)
        net = ActorCritic(obs_dim, high, cfg.hidden, k_net)
        obs, env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
        opt_state = optimiser.init(eqx.filter(net, eqx.is_inexact_array))
        return Runner(net, opt_state, env_state, stack_agents(obs, agents), key)

    def env_step(runner: Runner, _: Any) -> tuple[Runner, Batch]:
        key, k_act, k_env = jax.random.split(runner.key, 3)
        mean, std, value = jax.vmap(jax.vmap(runner.net))(runner.obs)
        action = mean + std * jax.random.normal(k_act, mean.shape)
        obs, env_state, reward, done, info = jax.vmap(env.step)(
            jax.random.split(k_env, cfg.num_envs), runner.env_state, per_agent(action, agents)
        )
        intervened = info.get("intervened", jnp.zeros(action.shape[:2], bool))
        step = Batch(
            obs=runner.obs,
            action=action,
            log_prob=gaussian_log_prob(action, mean, std),
            value=value,
            reward=cfg.reward_scale * stack_agents(reward, agents),
            done=done["__all__"],
            intervened=intervened,
            returned=info["returned_episode_returns"].mean(-1),
        )
        nxt = dataclasses.replace(runner, env_state=env_state, obs=stack_agents(obs, agents))
        return dataclasses.replace(nxt, key=key), step

    def update(runner: Runner) -> tuple[Runner, dict[str, Array]]:
        runner, batch = jax.lax.scan(env_step, runner, None, cfg.num_steps)
        _, _, last_value = jax.vmap(jax.vmap(runner.net))(runner.obs)
        advantages, targets = gae(batch, last_value, cfg)
        flat = jax.tree.map(
            lambda x: x.reshape(-1, *x.shape[3:]),
            (batch.obs, batch.action, batch.log_prob, advantages, targets),
        )
        size = flat[0].shape[0]

        def epoch(carry: tuple[Any, ...], key: Array) -> tuple[tuple[Any, ...], dict[str, Array]]:
            perm = jax.random.permutation(key, size).reshape(cfg.num_minibatches, -1)

            def minibatch(carry: tuple[Any, ...], idx: Array) -> tuple[tuple[Any, ...], Any]:
                net, opt_state = carry
                mb = jax.tree.map(lambda x: x[idx], flat)
                grads, aux = eqx.filter_grad(ppo_loss, has_aux=True)(net, *mb, cfg)
                updates, opt_state = optimiser.update(
                    grads, opt_state, eqx.filter(net, eqx.is_inexact_array)
                )
                return (eqx.apply_updates(net, updates), opt_state), aux

            return jax.lax.scan(minibatch, carry, perm)

        key, k_epochs = jax.random.split(runner.key)
        (net, opt_state), aux = jax.lax.scan(
            epoch,
            (runner.net, runner.opt_state),
            jax.random.split(k_epochs, cfg.update_epochs),
        )
        metrics = {
            "episode_return": batch.returned[-1].mean(),  # the last finished episodes
            "intervention": batch.intervened.mean(),
        } | jax.tree.map(jnp.mean, aux)
        runner = dataclasses.replace(runner, net=net, opt_state=opt_state, key=key)
        return runner, metrics

    return env, init, update


# --------------------------------------------------------------------------- evaluation


def evaluate(cfg: Config, net: ActorCritic, shield: str | None, key: Array) -> dict[str, float]:
    """Pr(goal), Pr(safe) and the intervention rate of the mean policy over fresh episodes."""
    env = jaxmarl_env(cfg.agents, cfg.obstacles, shield=shield, episode_steps=cfg.episode_steps)
    agents = env.agents

    def episode(key: Array) -> tuple[Array, Array, Array]:
        key_reset, key_steps = jax.random.split(key)
        obs, state = env.reset(key_reset)

        def body(carry: tuple[Any, Any], k: Array) -> tuple[tuple[Any, Any], tuple[Array, ...]]:
            obs, state = carry
            mean, _, _ = jax.vmap(net)(jnp.stack([obs[a] for a in agents]))
            actions = {a: mean[i] for i, a in enumerate(agents)}
            obs, state, _, _, info = env.step(k, state, actions)
            intervened = info.get("intervened", jnp.zeros(len(agents), bool))
            return (obs, state), (info["reached"], info["safe"], intervened)

        keys = jax.random.split(key_steps, cfg.episode_steps)  # the last step resets
        _, (reached, safe, intervened) = jax.lax.scan(body, (obs, state), keys)
        return reached.any(0), safe.all(0), intervened.mean(0)

    reached, safe, intervened = jax.jit(jax.vmap(episode))(jax.random.split(key, cfg.eval_episodes))
    return {
        "pr_goal": float(reached.mean()),
        "pr_safe": float(safe.mean()),
        "intervention": float(intervened.mean()),
    }


# --------------------------------------------------------------------------- checkpoints

RUN_ONLY = ("log_every", "checkpoint", "save_every", "resume", "stop_after", "eval_episodes")
"""Config fields a resumed run may change: they do not change the training."""


def save_runner(folder: Path, runner: Runner, cfg: Config, updates: int) -> None:
    """The training state after `updates` updates, written so that a kill never leaves half."""
    folder.mkdir(parents=True, exist_ok=True)
    leaves = jax.tree.leaves(runner)
    arrays = {
        f"leaf_{i}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
        for i, x in enumerate(leaves)
    }
    tmp = folder / "runner.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, folder / "runner.npz")
    progress = {"updates": updates, "config": dataclasses.asdict(cfg)}
    (folder / "progress.tmp.json").write_text(json.dumps(progress, indent=1))
    os.replace(folder / "progress.tmp.json", folder / "progress.json")


def load_runner(folder: Path, like: Runner, cfg: Config) -> tuple[Runner, int]:
    """(runner, updates done) saved by `save_runner`; refuses another config's checkpoint."""
    path = folder / "progress.json"
    if not path.exists():
        raise ValueError(f"--resume: no checkpoint in {folder} (no progress.json); run without it.")
    progress = json.loads(path.read_text())
    mine, theirs = dataclasses.asdict(cfg), progress["config"]
    differ = [k for k in mine if k not in RUN_ONLY and mine[k] != theirs.get(k)]
    if differ:
        raise ValueError(
            f"--resume: the checkpoint in {folder} was trained with other settings "
            f"({', '.join(f'{k}={theirs.get(k)!r}, not {mine[k]!r}' for k in differ)}); "
            "resume with the same settings or use another --checkpoint folder."
        )
    leaves, tree = jax.tree.flatten(like)
    with np.load(folder / "runner.npz") as saved:
        restored = [
            jax.random.wrap_key_data(jnp.asarray(saved[f"leaf_{i}"]))
            if _is_key(x)
            else jnp.asarray(saved[f"leaf_{i}"], x.dtype)
            for i, x in enumerate(leaves)
        ]
    return jax.tree.unflatten(tree, restored), int(progress["updates"])


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    """Train, evaluate under the training shield and without one, print and return results."""
    cfg = tyro.cli(Config, args=argv)
    wall = time.perf_counter()
    print(
        f"IPPO on {cfg.agents}A{cfg.obstacles}O, shield {cfg.shield}: {cfg.num_updates} updates"
        f" x {cfg.num_envs} worlds x {cfg.num_steps} steps"
        f" = {cfg.num_updates * cfg.num_envs * cfg.num_steps:,} env steps"
    )
    _, init, update = make_train(cfg)
    key_train, key_eval = jax.random.split(jax.random.key(cfg.seed))
    update = eqx.filter_jit(update)
    runner = eqx.filter_jit(init)(key_train)
    folder = None if cfg.checkpoint is None else Path(cfg.checkpoint)
    done = 0
    if cfg.resume:
        if folder is None:
            raise ValueError("--resume needs --checkpoint FOLDER (where the state was saved).")
        runner, done = load_runner(folder, runner, cfg)
        print(f"resumed from {folder} after update {done}")
    last = (
        cfg.num_updates if cfg.stop_after is None else min(cfg.num_updates, done + cfg.stop_after)
    )
    start = time.perf_counter()
    for i in range(done + 1, last + 1):
        runner, metrics = update(runner)
        if folder is not None and (i % cfg.save_every == 0 or i == last):
            save_runner(folder, runner, cfg, i)
        if i % cfg.log_every == 0 or i == cfg.num_updates:
            m = {k: float(v) for k, v in metrics.items()}
            steps = i * cfg.num_envs * cfg.num_steps
            print(
                f"update {i:5d}  steps {steps:9,d}  {time.perf_counter() - start:7.1f} s  "
                f"return {m['episode_return']:8.2f}  intervention {m['intervention']:.3f}  "
                f"value loss {m['value_loss']:.3f}",
                flush=True,
            )
    train_s = time.perf_counter() - start
    if last < cfg.num_updates:
        print(f"stopped after update {last} of {cfg.num_updates}; continue with --resume")
        return {"train_seconds": train_s, "updates": float(last)}
    trained_shield = None if cfg.shield == "none" else cfg.shield
    results = {"train_seconds": train_s}
    for label, shield in (("shielded", trained_shield), ("unshielded", None)):
        if label == "shielded" and shield is None:
            continue
        out = evaluate(cfg, runner.net, shield, key_eval)
        print(
            f"{label:10s} ({shield or 'no shield'}): Pr(goal) {out['pr_goal']:.3f}  "
            f"Pr(safe) {out['pr_safe']:.3f}  intervention {out['intervention']:.3f}  "
            f"over {cfg.eval_episodes} episodes x {cfg.agents} agents",
            flush=True,
        )
        results |= {f"{label}_{k}": v for k, v in out.items()}
    first = "shielded" if trained_shield is not None else "unshielded"
    results |= {"pr_goal": results[f"{first}_pr_goal"], "pr_safe": results[f"{first}_pr_safe"]}
    results["wall_seconds"] = time.perf_counter() - wall
    print(
        f"training took {train_s:.0f} s; {results['wall_seconds']:.0f} s in all "
        "(with compilation and evaluation)"
    )
    return results


if __name__ == "__main__":
    main()
