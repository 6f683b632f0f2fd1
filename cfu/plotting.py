"""Figures (matplotlib, headless). Imported only by jobs that write plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def grid_extent(geometry) -> list[float]:
    x0, x1, y0, y1 = geometry.extent_m
    return [x0, x1, y0, y1]


def plot_environment(env, path: str | Path) -> None:
    """The map (obstacles black), its tasks (start arrow, goal star) and, for BARN, the A* path."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 5 * env.grid.occupied.shape[0] / max(env.grid.occupied.shape[1], 1) + 0.5))
    ax.imshow(env.grid.occupied, cmap="Greys", extent=grid_extent(env.grid.geometry), origin="upper", interpolation="nearest")
    for task in env.tasks:
        x, y, th = task.start
        ax.arrow(x, y, 0.3 * np.cos(th), 0.3 * np.sin(th), width=0.03, color="tab:blue")
        ax.plot(*task.goal, marker="*", color="tab:orange", markersize=12)
    ax.set_title(env.name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
