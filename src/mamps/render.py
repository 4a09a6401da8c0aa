"""Pictures of the car world: a state as a PNG or an RGB array, an episode as a GIF.

Agents are discs with a heading line, each in the colour of its goal (a smaller, paler disc);
obstacles are grey discs; the arena square is dashed. Highlighted agents (for example those
on the backup policy) get a thick red edge. Drawing uses matplotlib's Agg canvas directly
(no pyplot, no global backend switch) and GIFs are written with Pillow.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.text import Text
from numpy.typing import ArrayLike
from PIL import Image

from mamps.cars import CarState, CarWorld

HIGHLIGHT = "#d62728"
"""Edge colour of highlighted agents."""
FIGSIZE = 4.0
"""Figure side in inches (at DPI dots per inch)."""
DPI = 100


def agent_colours(n: int) -> np.ndarray:
    """(n, 4) RGBA colours, one per agent (its goal shares it)."""
    if n <= 10:
        base = [to_rgba(f"C{i}") for i in range(n)]
        # C3 is red, the highlight colour: swap it for a colour the palette does not use.
        return np.array([to_rgba("#17becf") if i == 3 else c for i, c in enumerate(base)])
    from matplotlib import colormaps

    return np.asarray(colormaps["viridis"](np.linspace(0.0, 0.9, n)))


@dataclass
class _Scene:
    """The artists of one drawing, updated in place from frame to frame."""

    world: CarWorld
    ax: Axes
    agents: EllipseCollection
    goals: EllipseCollection
    obstacles: EllipseCollection
    headings: LineCollection
    title: Text
    prefix: str | None

    @classmethod
    def create(cls, world: CarWorld, ax: Axes, extent: float, prefix: str | None) -> _Scene:
        n = world.n_agents
        colours = agent_colours(n)
        empty = np.zeros((0, 2))

        def discs(radius: float, **kwargs: object) -> EllipseCollection:
            coll = EllipseCollection(
                2 * radius,
                2 * radius,
                0.0,
                units="xy",
                offsets=empty,
                offset_transform=ax.transData,
                **kwargs,
            )
            ax.add_collection(coll)
            return coll

        pale = colours.copy()
        pale[:, 3] = 0.45
        w = world.arena_half_width
        ax.add_patch(
            Rectangle(
                (-w, -w), 2 * w, 2 * w, fill=False, linestyle="--", edgecolor="0.5", linewidth=1.0
            )
        )
        scene = cls(
            world=world,
            ax=ax,
            obstacles=discs(
                world.obstacle_radius, facecolors="0.45", edgecolors="0.2", linewidths=1.0, zorder=2
            ),
            goals=discs(
                world.goal_radius, facecolors=pale, edgecolors=colours, linewidths=1.5, zorder=3
            ),
            agents=discs(
                world.robot_radius, facecolors=colours, edgecolors="black", linewidths=1.0, zorder=4
            ),
            headings=LineCollection([], colors="black", linewidths=1.5, zorder=5),
            title=ax.set_title("", fontsize=9),
            prefix=prefix,
        )
        ax.add_collection(scene.headings)
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        return scene

    def update(self, state: CarState, highlight: np.ndarray | None) -> None:
        """Move the artists to `state` (numpy leaves, no batch axis)."""
        agents = np.asarray(state.agents, np.float64)
        p, theta = agents[:, :2], agents[:, 3]
        self.agents.set_offsets(p)
        self.goals.set_offsets(np.asarray(state.goals, np.float64))
        self.obstacles.set_offsets(np.asarray(state.obstacles, np.float64).reshape(-1, 2))
        tip = p + self.world.robot_radius * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        self.headings.set_segments(list(np.stack([p, tip], axis=1)))
        mark = np.zeros(len(p), bool) if highlight is None else highlight
        self.agents.set_edgecolor([HIGHLIGHT if m else "black" for m in mark])
        self.agents.set_linewidth([3.0 if m else 1.0 for m in mark])
        step = f"t = {int(np.asarray(state.t))}"
        self.title.set_text(step if self.prefix is None else f"{self.prefix}   {step}")

    @property
    def moving(self) -> tuple[EllipseCollection, LineCollection, Text]:
        """The artists that change when only the agents move."""
        return self.agents, self.headings, self.title


def _extent(world: CarWorld, *arrays: ArrayLike) -> float:
    """Half-width of a square view holding the arena and every point in `arrays`."""
    far = max(
        [float(np.max(np.abs(a))) for a in map(np.asarray, arrays) if a.size]
        + [world.arena_half_width]
    )
    return 1.05 * (far + max(world.robot_radius, world.obstacle_radius))


def _as_numpy(state: CarState) -> CarState:
    return jax.tree.map(np.asarray, state)


def _check_highlight(
    highlight: object, shape: tuple[int, ...] | list[tuple[int, ...]]
) -> np.ndarray | None:
    if highlight is None:
        return None
    arr = np.asarray(highlight, bool)
    shapes = shape if isinstance(shape, list) else [shape]
    if arr.shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"highlight has shape {arr.shape}; it must be {want}.")
    return arr


def _palette(images: list[Image.Image]) -> Image.Image:
    """A 128-colour palette image covering every colour in `images`."""
    sheet = np.concatenate([np.asarray(im) for im in images], axis=0)
    return Image.fromarray(sheet).quantize(colors=128, method=Image.Quantize.MEDIANCUT)


def _new_figure() -> tuple[Figure, Axes]:
    fig = Figure(figsize=(FIGSIZE, FIGSIZE), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
    return fig, ax


def draw_state(
    world: CarWorld,
    state: CarState,
    ax: Axes | None = None,
    highlight: np.ndarray | None = None,
    title: str | None = None,
) -> Axes:
    """Draw one state on `ax` (a new Agg figure if None) and return the axes.

    Args:
        world: The world the state belongs to (radii, arena).
        state: One state (no batch axis), numpy or JAX leaves.
        ax: Axes to draw on; a new figure is made when None.
        highlight: Optional bool[N]; True agents get a thick red edge.
        title: Optional text before the step counter in the title.
    """
    state = _as_numpy(state)
    mark = _check_highlight(highlight, (world.n_agents,))
    if ax is None:
        ax = _new_figure()[1]
    extent = _extent(world, state.agents[:, :2], state.goals, state.obstacles)
    _Scene.create(world, ax, extent, title).update(state, mark)
    return ax


def rgb_array(
    world: CarWorld, state: CarState, highlight: np.ndarray | None = None, title: str | None = None
) -> np.ndarray:
    """The drawing of one state as a (H, W, 3) uint8 image."""
    fig, ax = _new_figure()
    draw_state(world, state, ax=ax, highlight=highlight, title=title)
    canvas = fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]


def state_png(
    world: CarWorld,
    state: CarState,
    path: str | Path,
    highlight: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """Draw one state to a PNG file and return its path."""
    path = Path(path)
    fig, ax = _new_figure()
    draw_state(world, state, ax=ax, highlight=highlight, title=title)
    fig.savefig(path, dpi=DPI)
    return path


def episode_gif(
    world: CarWorld,
    states: CarState,
    path: str | Path,
    highlight: np.ndarray | None = None,
    fps: int = 20,
    every: int = 1,
    title: str | None = None,
) -> Path:
    """Draw an episode to an animated GIF (looping) and return its path.

    Args:
        world: The world the states belong to.
        states: States with a leading time axis (T+1, ...) on every leaf, numpy or JAX.
        path: Output file.
        highlight: Optional bool (T+1, N) per state, or (T, N) per step; a per-step row t is
            shown on state t (where the decision was taken) and the last row again on the
            final state.
        fps: Frames per second of the GIF.
        every: Draw every `every`-th state (the final state is always drawn).
        title: Optional text before the step counter in the title.
    """
    states = _as_numpy(states)
    if states.agents.ndim != 3 or states.agents.shape[1:] != (world.n_agents, 4):
        raise ValueError(
            f"states.agents has shape {states.agents.shape}; an episode of this "
            f"world needs (T+1, {world.n_agents}, 4)."
        )
    if fps < 1 or every < 1:
        raise ValueError(f"fps={fps} and every={every} must both be integers >= 1.")
    count, n = states.agents.shape[0], world.n_agents
    mark = _check_highlight(highlight, [(count, n), (count - 1, n)])
    if mark is not None and len(mark) == count - 1:
        mark = np.concatenate([mark, mark[-1:]]) if len(mark) else np.zeros((count, n), bool)
    frames = sorted(set(range(0, count, every)) | {count - 1})

    fig, ax = _new_figure()
    extent = _extent(world, states.agents[..., :2], states.goals, states.obstacles)
    scene = _Scene.create(world, ax, extent, title)
    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)

    def render(t: int, highlight: np.ndarray | None) -> Image.Image:
        scene.update(jax.tree.map(lambda a: a[t], states), highlight)
        if blit:
            canvas.restore_region(background)
            for artist in scene.moving:
                fig.draw_artist(artist)
        else:
            canvas.draw()
        return Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])

    # One palette for the whole GIF, from the first frame drawn plain and all-highlighted.
    blit = False
    palette = _palette([render(0, None), render(0, np.ones(n, bool))])
    # Goals and obstacles do not move in an episode of this world: draw them once and redraw
    # only the agents (blitting), unless a caller passes states where they do.
    blit = all(np.array_equal(a, a[:1].repeat(len(a), 0)) for a in (states.goals, states.obstacles))
    if blit:
        for artist in scene.moving:
            artist.set_animated(True)
        canvas.draw()
        background = canvas.copy_from_bbox(fig.bbox)
    images = [
        render(t, None if mark is None else mark[t]).quantize(
            palette=palette, dither=Image.Dither.NONE
        )
        for t in frames
    ]
    path = Path(path)
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        loop=0,
        duration=max(20, round(1000 / fps)),
        optimize=False,
        disposal=1,
    )
    return path
