"""The paper's Fig. 2 for one environment: every planner's path, and the DQN's greedy-action quiver."""

from __future__ import annotations

import math
from pathlib import Path

from qnav.bench.tables.config import TablesConfig
from qnav.bench.tables.policy import make_act
from qnav.bench.tables.store import write_file


def _draw_world(ax, world_map, env: dict, ball_radius: float, goal_radius: float) -> None:
    from qnav.sim import render

    render.draw_map(ax, world_map, env["balls"], ball_radius, ticks=False)
    render.draw_goal(ax, env["goal"], goal_radius)
    ax.plot(*env["start"], "o", color=render.PATH_COLOR, markersize=5)


def _save_png(fig, path: Path) -> None:
    from qnav.sim import render

    write_file(path, render.png_bytes(fig, tight=True))


def draw_figures(report: dict, out: Path, cfg: TablesConfig) -> list[Path]:
    """Fig. 2 style: every planner's path on one environment, and the DQN's greedy-action quiver."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from qnav.core import model
    from qnav.core.maps import load_map

    fig_env = report["figure_env"]
    env = {k: np.asarray(v) for k, v in fig_env["env"].items()}
    world_map = load_map(cfg.map)
    dqn = report["dqn_label"]
    panels = [(k, np.asarray(v)) for k, v in fig_env["paths"].items() if len(v)]
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, (key, path) in zip(axes.flat, panels, strict=False):
        ax.set_visible(True)
        _draw_world(ax, world_map, env, model.BALL_RADIUS, model.GOAL_RADIUS)
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:red", linewidth=1.5)
        table, _, name = key.partition(":")
        title = (name or table).replace("DQN", dqn)
        ax.set_title(f"T{table} {title}" if name else title, fontsize=8)
    fig.suptitle(
        f"Paths on environment {fig_env['env_index']} (T1: static, T2: noise, T3: moving balls + noise; "
        "balls drawn at t = 0)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    written = [out / "fig2_paths.png"]
    _save_png(fig, written[0])
    plt.close(fig)
    written.append(out / "fig2_quiver.png")
    _save_png(_quiver_figure(cfg, env, world_map, dqn), written[-1])
    return written


def _quiver_figure(cfg: TablesConfig, env: dict, world_map, dqn_label: str):
    """Greedy action of the policy at grid points (goal and balls of the figure environment); colour = max Q
    when the policy has ``q_values``."""
    import matplotlib.pyplot as plt
    import numpy as np
    from qnav.core import model
    from qnav.core import state as state_layout
    from qnav.sim import geometry, raycast

    act, q_fn, _ = make_act(cfg)
    xs = np.arange(15.0, world_map.width, 30.0)
    ys = np.arange(15.0, world_map.height, 30.0)
    grid = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).reshape(-1, 2)
    polys = geometry.PolygonSet.from_map(world_map)
    balls = np.asarray(env["balls"], dtype=np.float64)
    free = ~geometry.segments_hit_static(grid, grid, polys, world_map.width, world_map.height, balls, model.BALL_RADIUS)
    pts = grid[free]
    caster = raycast.RayCaster(polys, world_map.width, world_map.height, model.SENSOR_DIRECTIONS, model.D_MAX)
    ball_rep = np.broadcast_to(balls, (len(pts), *balls.shape))
    ranges = caster.cast(pts, ball_rep, model.BALL_RADIUS)
    goals = np.broadcast_to(np.asarray(env["goal"], dtype=np.float64), pts.shape)
    states = state_layout.build_states(pts, ranges, ball_rep, goals)
    actions = np.asarray(act(states)).reshape(-1)
    colour = None
    if q_fn is not None:
        colour = np.asarray(q_fn(states)).max(axis=1)
    d = model.ACTIONS[actions] / np.linalg.norm(model.ACTIONS[actions], axis=1, keepdims=True)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    _draw_world(ax, world_map, env, model.BALL_RADIUS, model.GOAL_RADIUS)
    if colour is not None:
        qv = ax.quiver(
            pts[:, 0],
            pts[:, 1],
            d[:, 0],
            d[:, 1],
            colour,
            cmap="viridis",
            angles="xy",
            scale_units="xy",
            scale=0.05,
            width=0.004,
        )
        fig.colorbar(qv, ax=ax, shrink=0.7, label="max Q")
    else:
        ax.quiver(
            pts[:, 0],
            pts[:, 1],
            d[:, 0],
            d[:, 1],
            color="tab:blue",
            angles="xy",
            scale_units="xy",
            scale=0.05,
            width=0.004,
        )
    ax.set_title(f"{dqn_label}: greedy action per position (figure environment)", fontsize=9)
    return fig
