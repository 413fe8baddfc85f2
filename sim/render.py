"""The one picture of the world (matplotlib, imported only when a picture is drawn): the map, balls, goals,
paths, a scale bar in metres and px, and PNGs written atomically. ``qnav plot``, the tables' figures and
``qnav demo``'s ``path.png`` all draw with it."""

from __future__ import annotations

import io
from pathlib import Path

from qnav.core import model
from qnav.core.fileio import atomic_write_bytes
from qnav.core.frames import DEFAULT_SCALE_M_PER_PX

POLYGON_COLOR = "0.35"
BALL_COLOR = "tab:orange"
GOAL_COLOR = "tab:green"
PATH_COLOR = "tab:blue"


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_map(ax, world_map, balls=None, ball_radius: float = model.BALL_RADIUS, ticks: bool = True) -> None:
    """The arena (y down, like the map), its polygons and, optionally, balls (centres (K, 2))."""
    from matplotlib.patches import Circle, Polygon

    ax.set_xlim(0, world_map.width)
    ax.set_ylim(world_map.height, 0)
    ax.set_aspect("equal")
    for poly in world_map.polygons:
        ax.add_patch(Polygon(poly, closed=True, color=POLYGON_COLOR, zorder=2))
    for c in [] if balls is None else balls:
        ax.add_patch(Circle(c, ball_radius, color=BALL_COLOR, alpha=0.8, zorder=3))
    if not ticks:
        ax.set_xticks([])
        ax.set_yticks([])


def draw_goal(ax, goal, goal_radius: float = model.GOAL_RADIUS, color: str = GOAL_COLOR, label: str | None = None):
    """The goal ball and its centre."""
    from matplotlib.patches import Circle

    ax.add_patch(Circle(goal, goal_radius, fill=False, color=color, lw=1.5, zorder=4))
    ax.plot(*goal, "*", color=color, ms=11, zorder=6, label=label)


def scale_bar(ax, world_map, m_per_px: float = DEFAULT_SCALE_M_PER_PX, metres: float = 10.0) -> None:
    """A bar of ``metres`` (and its length in px) in the lower left corner."""
    px = metres / m_per_px
    x0, y0 = 0.04 * world_map.width, 0.95 * world_map.height
    ax.plot([x0, x0 + px], [y0, y0], "-", color="black", lw=3, zorder=7, solid_capstyle="butt")
    ax.text(x0 + px / 2, y0 - 8, f"{metres:g} m = {px:g} px", ha="center", va="bottom", fontsize=8, zorder=7)


def png_bytes(fig, dpi: int = 110, tight: bool = False) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    return buf.getvalue()


def save_png(fig, path: str | Path, dpi: int = 110, tight: bool = False) -> Path:
    """Write the figure as a PNG atomically (parent folders created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = png_bytes(fig, dpi, tight)
    pyplot().close(fig)
    atomic_write_bytes(path, data)
    return path


def episode_frame(world_map, balls, goal, path, ball_radius: float = model.BALL_RADIUS,
                  goal_radius: float = model.GOAL_RADIUS, size_px: int = 480):
    """One picture of an episode as an RGB array (H, W, 3) uint8: the map, the balls where they are now, the
    goal, and the path so far (points (T, 2), the last one the robot). What the Gym env's ``rgb_array`` shows."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    draw_map(ax, world_map, balls, ball_radius, ticks=False)
    draw_goal(ax, goal, goal_radius)
    pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        ax.plot(pts[:, 0], pts[:, 1], ".-", color=PATH_COLOR, lw=1.6, ms=4, zorder=5)
        ax.plot(*pts[-1], "o", color=PATH_COLOR, ms=8, zorder=6)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
