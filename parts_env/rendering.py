"""pygame drawing of the scene on an off-screen surface (``rgb_array``) or a window (``human``).

Draws the workspace, the goals (outlines), the parts, the robot with its gripper heading, the
held part highlighted, and optionally an estimate overlay: the robot mean with its 2-σ
position covariance ellipse, the particles if present, and the part means. The overlay is
duck-typed (attributes ``robot_mean`` (3,), ``robot_cov`` (3, 3), ``parts_mean`` (p, 2) and
optionally ``particles`` (N, ≥2)), so any estimator's result can be shown.

``SDL_VIDEODRIVER=dummy`` is set when no display is available (CI, servers).
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from parts_env.task import Task

__all__ = ["Renderer"]

_BG = (245, 245, 240)
_WALL = (40, 40, 40)
_PART = (70, 110, 200)
_HELD = (230, 140, 30)
_GOAL = (40, 160, 70)
_ROBOT = (200, 60, 60)
_GRIP = (20, 20, 20)
_EST = (120, 40, 160)
_PARTICLE = (160, 120, 200)


def _ensure_headless() -> None:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


class Renderer:
    """Draws one frame per call; owns the pygame surface and (for ``human``) the window.

    Parameters
    ----------
    task : Task
        Workspace and radii (goals are taken per frame from the episode's task).
    size : int
        Pixels along the longer workspace side.
    fps : int
        Frame rate of the ``human`` window clock.
    """

    def __init__(self, task: Task, size: int = 512, fps: int = 10) -> None:
        _ensure_headless()
        import pygame

        self._pg = pygame
        xmin, ymin, xmax, ymax = task.workspace
        margin = 0.03 * max(xmax - xmin, ymax - ymin)
        self._x0, self._y0 = xmin - margin, ymin - margin
        span = max(xmax - xmin, ymax - ymin) + 2 * margin
        self._scale = size / span
        self.width = round((xmax - xmin + 2 * margin) * self._scale)
        self.height = round((ymax - ymin + 2 * margin) * self._scale)
        self.fps = fps
        self._surface = pygame.Surface((self.width, self.height))
        self._window: Any = None
        self._clock: Any = None

    def _px(self, x: float, y: float) -> tuple[int, int]:
        return (
            round((x - self._x0) * self._scale),
            round(self.height - (y - self._y0) * self._scale),
        )

    def _len(self, d: float) -> int:
        return max(1, round(d * self._scale))

    def draw(self, task: Task, state: Any, overlay: Any = None) -> Any:
        """Draw the scene for ``state`` (a ``TrueState``) and return the surface."""
        pg = self._pg
        s = self._surface
        s.fill(_BG)
        xmin, ymin, xmax, ymax = task.workspace
        tl = self._px(xmin, ymax)
        br = self._px(xmax, ymin)
        pg.draw.rect(s, _WALL, pg.Rect(tl[0], tl[1], br[0] - tl[0], br[1] - tl[1]), width=3)
        radii = task.radii
        if task.goals is not None:
            for j, g in enumerate(task.goals_array):
                pg.draw.circle(s, _GOAL, self._px(*g), self._len(radii[j]), width=2)
        for j, b in enumerate(state.parts):
            colour = _HELD if state.held == j else _PART
            pg.draw.circle(s, colour, self._px(*b), self._len(radii[j]))
            if state.held == j:
                pg.draw.circle(s, _GRIP, self._px(*b), self._len(radii[j]), width=2)
        x, y, th = (float(v) for v in state.robot)
        centre = self._px(x, y)
        rr = task.robot_radius
        pg.draw.circle(s, _ROBOT, centre, self._len(rr))
        tip = self._px(x + rr * np.cos(th), y + rr * np.sin(th))
        pg.draw.line(s, _GRIP, centre, tip, width=3 if state.gripper_closed else 1)
        for sign in (-1.0, 1.0):
            a = th + sign * task.grasp_half_angle
            end = self._px(
                x + (rr + task.grasp_reach) * np.cos(a), y + (rr + task.grasp_reach) * np.sin(a)
            )
            pg.draw.line(s, _GRIP, tip, end, width=1)
        if overlay is not None:
            self._draw_overlay(overlay, task)
        return s

    def _draw_overlay(self, est: Any, task: Task) -> None:
        pg = self._pg
        s = self._surface
        particles = getattr(est, "particles", None)
        if particles is not None:
            for q in np.asarray(particles, dtype=float)[:, :2]:
                pg.draw.circle(s, _PARTICLE, self._px(*q), 2)
        mean = getattr(est, "robot_mean", None)
        if mean is not None:
            m = np.asarray(mean, dtype=float)
            pg.draw.circle(s, _EST, self._px(m[0], m[1]), 4)
            cov = getattr(est, "robot_cov", None)
            if cov is not None:
                c = np.asarray(cov, dtype=float)[:2, :2]
                vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
                vals = np.sqrt(np.clip(vals, 0.0, None)) * 2.0
                t = np.linspace(0.0, 2 * np.pi, 48)
                pts = m[:2, None] + vecs @ (vals[:, None] * np.stack([np.cos(t), np.sin(t)]))
                pg.draw.lines(s, _EST, True, [self._px(px, py) for px, py in pts.T], width=1)
        pm = getattr(est, "parts_mean", None)
        if pm is not None:
            for b in np.asarray(pm, dtype=float).reshape(-1, 2):
                c0 = self._px(*b)
                d = 5
                pg.draw.line(s, _EST, (c0[0] - d, c0[1] - d), (c0[0] + d, c0[1] + d), width=2)
                pg.draw.line(s, _EST, (c0[0] - d, c0[1] + d), (c0[0] + d, c0[1] - d), width=2)

    def to_array(self, surface: Any) -> NDArray[np.uint8]:
        """``(H, W, 3)`` uint8 copy of ``surface``."""
        arr = self._pg.surfarray.array3d(surface)
        return np.ascontiguousarray(np.transpose(arr, (1, 0, 2)), dtype=np.uint8)

    def show(self, surface: Any) -> None:
        """Blit to the (lazily opened) window and tick the clock at ``fps``."""
        pg = self._pg
        if self._window is None:
            pg.display.init()
            pg.display.set_caption("PartsRearrange-v2")
            self._window = pg.display.set_mode((self.width, self.height))
            self._clock = pg.time.Clock()
        pg.event.pump()
        self._window.blit(surface, (0, 0))
        pg.display.flip()
        self._clock.tick(self.fps)

    def close(self) -> None:
        """Close the window if one is open (idempotent)."""
        if self._window is not None:
            self._pg.display.quit()
            self._window = None
            self._clock = None
