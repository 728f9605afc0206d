"""Drawing episodes with matplotlib: live frames (``render``) and trajectory PNGs.

Every picture shows, per robot (one colour each): the true trail (solid) and the belief-mean
trail (dotted), the true robot sphere now (filled disc), the belief mean (``x``) with its
2-sigma covariance ellipse (the set ``(p - mu)^T Sigma^-1 (p - mu) <= 4``), and the goal
(star); obstacles as their true disc (grey) and the 2-sigma ellipse of their believed centre
(dashed). A collided robot is drawn with a red edge. Unicycles get one x-y panel; quadrotors a
top (x-y) and a side (x-z) view, as in the paper's Fig. 3.

Frames use the Agg canvas, so ``rgb_array`` works without a display; ``human`` uses pyplot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse

from pcc_envs.history import EpisodeHistory
from pcc_envs.models import kinematics

_VIEWS = (("x", "y"), ("x", "z"))  # top view, then side view (Kinematics.view_panels of them)
_AXIS = {"x": 0, "y": 1, "z": 2}
_PANEL_INCHES = 5.0
_DPI = 80


def plot_trajectories(
    history: EpisodeHistory,
    path: str | Path,
    ellipse_every: int = 10,
    title: str | None = None,
) -> Path:
    """Save a PNG of a (finished) episode's trajectories and return its path.

    Args:
        history: the episode, from ``env.unwrapped.history()`` (:class:`EpisodeHistory`).
        path: output file (``.png``); parent directories are created.
        ellipse_every: also draw belief 2-sigma ellipses every this many steps (0: last only).
        title: figure title (default: model, number of robots and duration).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure = _figure(history.model, dpi=120)
    draw_episode(figure, history, ellipse_every=ellipse_every, title=title)
    figure.savefig(path)
    return path


def draw_episode(
    figure: Figure,
    history: EpisodeHistory,
    ellipse_every: int = 0,
    title: str | None = None,
) -> None:
    """Draw ``history`` on ``figure`` (cleared first), one panel per view."""
    figure.clear()
    panels = _panels(history.model)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(len(history.names))]
    if title is None:
        title = (
            f"{history.model}, {len(history.names)} robot(s), "
            f"t = {history.steps * history.dt:.1f} s"
        )
    figure.suptitle(title)
    for ax, (horizontal, vertical) in zip(axes, panels, strict=True):
        view = [_AXIS[horizontal], _AXIS[vertical]]
        _draw_view(ax, history, view, colours, ellipse_every)
        ax.set_xlabel(f"{horizontal} [m]")
        ax.set_ylabel(f"{vertical} [m]")


class Renderer:
    """Live frames of an environment: ``rgb_array`` (returns arrays) or ``human`` (a window)."""

    def __init__(self, model: str, mode: str, fps: float = 10.0):
        self.mode = mode
        self._fps = fps
        if mode == "human":
            import matplotlib.pyplot as plt

            self._plt = plt
            plt.ion()
            self._figure = plt.figure(figsize=_figsize(model), dpi=_DPI, layout="constrained")
        else:
            self._figure = _figure(model)
            FigureCanvasAgg(self._figure)

    def render(self, history: EpisodeHistory) -> np.ndarray | None:
        """Draw the current state; an ``(H, W, 3)`` uint8 array in ``rgb_array`` mode."""
        draw_episode(self._figure, history)
        if self.mode == "human":
            self._figure.canvas.draw_idle()
            self._plt.pause(1.0 / self._fps)
            return None
        canvas = self._figure.canvas
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self.mode == "human":
            self._plt.close(self._figure)


def _figsize(model: str) -> tuple[float, float]:
    return _PANEL_INCHES * len(_panels(model)), _PANEL_INCHES + 0.4


def _panels(model: str) -> tuple[tuple[str, str], ...]:
    return _VIEWS[: kinematics(model).view_panels]


def _figure(model: str, dpi: int = _DPI) -> Figure:
    return Figure(figsize=_figsize(model), dpi=dpi, layout="constrained")


def _draw_view(
    ax: Axes, history: EpisodeHistory, view: list[int], colours: list[str], ellipse_every: int
) -> None:
    r = history.robot_radius
    for true, mean, cov, radius in zip(
        history.obstacle_true[:, view],
        history.obstacle_means[:, view],
        history.obstacle_covs[:, view][:, :, view],
        history.obstacle_radii,
        strict=True,
    ):
        ax.add_patch(Circle(true, radius, color="0.6", alpha=0.8))
        ax.add_patch(_ellipse(mean, cov, edgecolor="0.3", linestyle="--"))
    true = history.true_positions[:, :, view]
    means = history.belief_means[:, :, view]
    covs = history.belief_covs[:, :, view][:, :, :, view]
    last = len(true) - 1
    steps = sorted(set(range(0, last, ellipse_every)) | {last}) if ellipse_every else [last]
    for i, colour in enumerate(colours):
        ax.plot(true[:, i, 0], true[:, i, 1], "-", color=colour, lw=1.2)
        ax.plot(means[:, i, 0], means[:, i, 1], ":", color=colour, lw=1.0)
        edge = "red" if history.collided[i] else colour
        ax.add_patch(Circle(true[-1, i], r, facecolor=colour, edgecolor=edge, alpha=0.5, lw=2))
        ax.plot(*means[-1, i], "x", color=colour)
        ax.plot(*history.goals[i, view], "*", color=colour, markersize=12)
        for k in steps:
            ax.add_patch(_ellipse(means[k, i], covs[k, i], edgecolor=colour, linestyle="-"))
    points = np.concatenate(
        [true.reshape(-1, 2), history.goals[:, view], history.obstacle_true[:, view]]
    )
    low, high = points.min(axis=0) - 0.6, points.max(axis=0) + 0.6
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)


def _ellipse(mean: np.ndarray, cov: np.ndarray, **style) -> Ellipse:
    """The 2-sigma ellipse of a 2D Gaussian."""
    values, vectors = np.linalg.eigh(cov)
    width, height = 2 * 2 * np.sqrt(np.maximum(values[::-1], 0.0))
    angle = np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1]))
    return Ellipse(mean, width, height, angle=angle, fill=False, lw=1.0, **style)
