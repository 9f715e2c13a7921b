"""pygame drawing of the scene on an off-screen surface (``rgb_array``) or a window (``human``).

Draws the workspace, the goals (outlines, numbered), the parts (numbered: part ``i`` belongs
on goal ``i``), the robot with its gripper heading, the held part highlighted, and
optionally an estimate overlay: the robot mean with its 2-σ position covariance ellipse,
the particles if present, and each part's mean with its 2-σ ellipse. The overlay is
duck-typed (attributes ``robot_mean`` (3,), ``robot_cov`` (3, 3), ``parts_mean`` (p, 2),
optionally ``parts_cov`` (p, 2, 2) and ``particles`` (N, ≥2)), so any estimator's result can
be shown. A strip below the scene holds the legend and a caption (e.g. the step and the
controller's phase).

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
_TEXT = (20, 20, 20)
#: Height (px) of the strip below the scene with the legend and the caption.
STRIP = 36
#: (label, colour, kind) of the legend.
_LEGEND = (
    ("part", _PART, "disk"),
    ("held", _HELD, "disk"),
    ("goal", _GOAL, "ring"),
    ("robot", _ROBOT, "disk"),
    ("estimate (2σ)", _EST, "ring"),
    ("particles", _PARTICLE, "dot"),
)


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
        self.scene_height = round((ymax - ymin + 2 * margin) * self._scale)
        self.height = self.scene_height + STRIP
        self.fps = fps
        self._surface = pygame.Surface((self.width, self.height))
        pygame.font.init()
        self._font = pygame.font.Font(None, 16)  # pygame's bundled font: no system fonts
        self._window: Any = None
        self._clock: Any = None

    def _px(self, x: float, y: float) -> tuple[int, int]:
        return (
            round((x - self._x0) * self._scale),
            round(self.scene_height - (y - self._y0) * self._scale),
        )

    def _len(self, d: float) -> int:
        return max(1, round(d * self._scale))

    def draw(self, task: Task, state: Any, overlay: Any = None, caption: str | None = None) -> Any:
        """Draw the scene for ``state`` (a ``TrueState``), the ``overlay`` estimate if any,
        the legend and ``caption``; return the surface."""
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
                self._label(str(j), self._px(g[0], g[1] - radii[j]), _GOAL, below=True)
        for j, b in enumerate(state.parts):
            colour = _HELD if state.held == j else _PART
            pg.draw.circle(s, colour, self._px(*b), self._len(radii[j]))
            if state.held == j:
                pg.draw.circle(s, _GRIP, self._px(*b), self._len(radii[j]), width=2)
            self._label(str(j), self._px(*b), (255, 255, 255))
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
        self._draw_strip(caption)
        return s

    def _label(
        self, text: str, at: tuple[int, int], colour: tuple[int, int, int], below: bool = False
    ) -> None:
        """``text`` centred on ``at`` (or just below it)."""
        img = self._font.render(text, True, colour)
        rect = img.get_rect(center=at)
        if below:
            rect.top = at[1] + 1
        self._surface.blit(img, rect)

    def _draw_strip(self, caption: str | None) -> None:
        """The legend and the caption below the scene."""
        pg, s = self._pg, self._surface
        top = self.scene_height
        pg.draw.rect(s, (230, 230, 225), pg.Rect(0, top, self.width, STRIP))
        x, y = 6, top + 9
        for label, colour, kind in _LEGEND:
            if kind == "disk":
                pg.draw.circle(s, colour, (x + 5, y), 5)
            elif kind == "ring":
                pg.draw.circle(s, colour, (x + 5, y), 5, width=2)
            else:
                pg.draw.circle(s, colour, (x + 5, y), 2)
            img = self._font.render(label, True, _TEXT)
            s.blit(img, (x + 13, y - img.get_height() // 2))
            x += 13 + img.get_width() + 10
        if caption:
            img = self._font.render(caption, True, _TEXT)
            s.blit(img, (6, top + STRIP - img.get_height() - 3))

    def _ellipse(self, mean: NDArray[np.float64], cov: NDArray[np.float64]) -> None:
        """The 2-σ ellipse of a 2-D Gaussian."""
        c = np.asarray(cov, dtype=float)[:2, :2]
        vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
        vals = np.sqrt(np.clip(vals, 0.0, None)) * 2.0
        t = np.linspace(0.0, 2 * np.pi, 48)
        pts = mean[:2, None] + vecs @ (vals[:, None] * np.stack([np.cos(t), np.sin(t)]))
        self._pg.draw.lines(
            self._surface, _EST, True, [self._px(px, py) for px, py in pts.T], width=1
        )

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
                self._ellipse(m, np.asarray(cov, dtype=float))
        pm = getattr(est, "parts_mean", None)
        if pm is not None:
            means = np.asarray(pm, dtype=float).reshape(-1, 2)
            pc = getattr(est, "parts_cov", None)
            covs = None if pc is None else np.asarray(pc, dtype=float).reshape(-1, 2, 2)
            for j, b in enumerate(means):
                c0 = self._px(*b)
                d = 5
                pg.draw.line(s, _EST, (c0[0] - d, c0[1] - d), (c0[0] + d, c0[1] + d), width=2)
                pg.draw.line(s, _EST, (c0[0] - d, c0[1] + d), (c0[0] + d, c0[1] - d), width=2)
                if covs is not None and j < len(covs):
                    self._ellipse(b, covs[j])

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
