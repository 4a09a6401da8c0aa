"""Tests of mamps.render: PNG frames, RGB arrays and episode GIFs."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.colors import to_rgba
from PIL import Image

from mamps import CarState, CarWorld, render

RED = np.array([214, 39, 40])  # render.HIGHLIGHT


def has_highlight_red(rgb: np.ndarray) -> bool:
    # A thick red ring has hundreds of such pixels; stray anti-aliased ones are few.
    return int(np.sum(np.all(np.abs(rgb[..., :3].astype(int) - RED) <= 12, axis=-1))) > 100


@pytest.fixture(scope="module")
def world() -> CarWorld:
    return CarWorld(n_agents=4, n_obstacles=3, episode_steps=40)


@pytest.fixture(scope="module")
def episode(world: CarWorld) -> CarState:
    """41 states of a fixed-action rollout, numpy leaves."""
    state = world.reset(jax.random.key(0))
    actions = jnp.tile(jnp.array([1.0, 0.4]), (40, world.n_agents, 1))
    _, states = jax.lax.scan(lambda s, a: (world.step(s, a), world.step(s, a)), state, actions)
    return jax.tree.map(
        lambda a, b: np.concatenate([np.asarray(a)[None], np.asarray(b)]), state, states
    )


def test_draw_state_artists(world: CarWorld) -> None:
    state = world.reset(jax.random.key(1))
    highlight = np.array([False, True, False, True])
    ax = render.draw_state(world, state, highlight=highlight, title="hello")
    colls = ax.collections
    assert len(colls) == 4  # obstacles, goals, agents, headings
    obstacles, goals, agents, headings = colls
    np.testing.assert_allclose(agents.get_offsets(), np.asarray(state.positions), atol=1e-6)
    np.testing.assert_allclose(goals.get_offsets(), np.asarray(state.goals), atol=1e-6)
    np.testing.assert_allclose(obstacles.get_offsets(), np.asarray(state.obstacles), atol=1e-6)
    # Agent i and goal i share a colour; colours differ between agents.
    face = agents.get_facecolors()
    np.testing.assert_allclose(goals.get_edgecolors()[:, :3], face[:, :3])
    assert len({tuple(c) for c in face}) == world.n_agents
    # Highlighted agents have a thick red edge, the others a thin black one.
    edges, widths = agents.get_edgecolors(), agents.get_linewidths()
    for i, on in enumerate(highlight):
        assert tuple(edges[i]) == to_rgba(render.HIGHLIGHT if on else "black")
        assert widths[i] == (3.0 if on else 1.0)
    # Heading lines start at the centre and point along theta.
    seg = np.asarray(headings.get_segments())
    direction = seg[:, 1] - seg[:, 0]
    theta = np.asarray(state.headings)
    np.testing.assert_allclose(
        direction, world.robot_radius * np.stack([np.cos(theta), np.sin(theta)], -1), atol=1e-6
    )
    assert ax.get_title() == "hello   t = 0"
    assert len(ax.patches) == 1  # the arena square


def test_draw_state_on_given_axes(world: CarWorld) -> None:
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(1, 2, 2)
    assert render.draw_state(world, world.reset(jax.random.key(2)), ax=ax) is ax


def test_state_png_and_highlight_colour(world: CarWorld, tmp_path: Path) -> None:
    state = world.reset(jax.random.key(3))
    plain = render.state_png(world, state, tmp_path / "plain.png")
    marked = render.state_png(
        world,
        state,
        tmp_path / "marked.png",
        highlight=np.array([True, False, False, False]),
        title="backup",
    )
    assert plain == tmp_path / "plain.png"
    with Image.open(plain) as a, Image.open(marked) as b:
        assert a.format == "PNG" and a.size == (400, 400)
        assert not has_highlight_red(np.asarray(a)) and has_highlight_red(np.asarray(b))
    rgb = render.rgb_array(world, state)
    assert rgb.shape == (400, 400, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 0


def test_wrong_highlight_shape(world: CarWorld, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"highlight has shape \(3,\)"):
        render.draw_state(world, world.reset(jax.random.key(0)), highlight=np.ones(3, bool))


@pytest.mark.parametrize(("every", "frames"), [(1, 41), (7, 7), (40, 2), (100, 2)])
def test_episode_gif_frames(
    world: CarWorld, episode: CarState, tmp_path: Path, every: int, frames: int
) -> None:
    path = render.episode_gif(world, episode, tmp_path / "ep.gif", every=every, fps=10)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == frames
        assert im.info["duration"] == 100 and im.info["loop"] == 0


def test_episode_gif_highlight_per_step_and_per_state(
    world: CarWorld, episode: CarState, tmp_path: Path
) -> None:
    per_step = np.zeros((40, 4), bool)
    per_step[20:, 2] = True
    per_state = np.concatenate([per_step, per_step[-1:]])
    for name, mark in (("step", per_step), ("state", per_state)):
        path = render.episode_gif(world, episode, tmp_path / f"{name}.gif", highlight=mark)
        with Image.open(path) as im:
            im.seek(10)
            assert not has_highlight_red(np.asarray(im.convert("RGB")))
            im.seek(30)
            assert has_highlight_red(np.asarray(im.convert("RGB")))
            im.seek(40)
            assert has_highlight_red(np.asarray(im.convert("RGB")))


def test_episode_gif_frames_match_single_drawings(
    world: CarWorld, episode: CarState, tmp_path: Path
) -> None:
    # Blitted frames (static goals and obstacles) equal fully redrawn ones: a sub-pixel move
    # of one goal in the last state turns blitting off.
    nudged = CarState(
        agents=episode.agents,
        goals=episode.goals.copy(),
        obstacles=episode.obstacles,
        t=episode.t,
        invalid_action=episode.invalid_action,
    )
    nudged.goals[-1, 0, 0] += 1e-6
    mark = np.zeros((41, 4), bool)
    mark[20:, 1] = True
    frames = []
    for name, states in (("blit", episode), ("full", nudged)):
        path = render.episode_gif(
            world, states, tmp_path / f"{name}.gif", highlight=mark, title="run"
        )
        with Image.open(path) as im:
            frames.append([])
            for t in (0, 25, 40):
                im.seek(t)
                frames[-1].append(np.asarray(im.convert("RGB")).astype(int))
    for blit, full in zip(*frames, strict=True):
        assert np.mean(np.abs(blit - full).max(axis=-1) > 40) < 0.001


def test_episode_gif_accepts_jax_leaves_and_moving_goals(
    world: CarWorld, episode: CarState, tmp_path: Path
) -> None:
    moved = jax.tree.map(jnp.asarray, episode)
    moved = CarState(
        agents=moved.agents,
        goals=moved.goals + jnp.linspace(0, 0.3, 41)[:, None, None],
        obstacles=moved.obstacles,
        t=moved.t,
        invalid_action=moved.invalid_action,
    )
    path = render.episode_gif(world, moved, tmp_path / "moving.gif", every=10)
    with Image.open(path) as im:
        assert im.n_frames == 5


def test_episode_gif_errors(world: CarWorld, episode: CarState, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"highlight has shape \(5, 4\)"):
        render.episode_gif(world, episode, tmp_path / "x.gif", highlight=np.ones((5, 4), bool))
    one = jax.tree.map(lambda a: a[0], episode)
    with pytest.raises(ValueError, match=r"states.agents has shape \(4, 4\)"):
        render.episode_gif(world, one, tmp_path / "x.gif")
    with pytest.raises(ValueError, match="fps=0"):
        render.episode_gif(world, episode, tmp_path / "x.gif", fps=0)
