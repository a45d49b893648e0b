"""Drawing the chain envs with pygame (the optional ``render`` extra).

``pygame`` is imported only here, and only when a :class:`ChainRenderer` is built, so the envs
run without it until ``render_mode`` is set. Install it with ``pip install "particle-gym[render]"``.

The picture (one frame per env of a :class:`~particle_gym.envs.batch.ChainBatch`):

* the box's walls, a dark frame drawn just *outside* the box, so the white interior is exactly
  ``[box_lower, box_upper]``;
* the springs (``model.spring_ij``) as lines between the particles they join;
* the particles as discs (the tail, particle n - 1, in its own colour: it is the one the reach
  task scores);
* the task's markers, drawn by its ``draw(canvas, env)`` through a :class:`Canvas` (ChainReach:
  the target as a filled disc inside a circle of radius ``success_radius``; ChainBounce: a dashed
  horizontal line at ``target_height`` and a cross at the chain's centre of mass).

Geometry. World x maps to the right and world y *up* (the floor is at the bottom of the frame).
The scale is ``s = (FRAME_SIZE - 2 MARGIN) / max(w, h)`` px/m for a box of width w and height h,
so the box's longer side spans 448 px and the frame is ``(round(h s) + 2 MARGIN,
round(w s) + 2 MARGIN)`` pixels (H, W): 480 x 480 for the default 2 m x 2 m box. A world point
(x, y) lands on pixel column ``MARGIN + (x - x_lower) s`` and row ``MARGIN + (y_upper - y) s``.
For ``dim=3`` the scene is projected orthographically onto the x-y plane (looking along -z: z is
dropped); particles are painted in increasing z, so nearer ones (larger z) cover farther ones.
"""

from __future__ import annotations

import os

import numpy as np
from gymnasium.error import DependencyNotInstalled

from particle_gym.envs.batch import RENDER_MODES, Batch
from particle_gym.envs.params import integer

FRAME_SIZE = 480
"""Pixels along the box's longer side, margins included."""
MARGIN = 16
"""Pixels between the box and the frame's edge (the walls are drawn in it)."""
WALL_WIDTH = 5
"""Pixels, the thickness of the wall frame around the box."""

# RGB colours, uint8 (public so tests and users can find things in a frame)
BACKGROUND_COLOUR = (255, 255, 255)
OUTSIDE_COLOUR = (235, 235, 235)
WALL_COLOUR = (60, 60, 60)
SPRING_COLOUR = (70, 110, 190)
PARTICLE_COLOUR = (230, 120, 30)
TAIL_COLOUR = (170, 40, 40)
TARGET_COLOUR = (40, 170, 70)
COM_COLOUR = (120, 60, 160)


class Renderer:
    """Draw the envs of a :class:`~particle_gym.envs.batch.Batch`.

    Args:
        batch: the batch to draw; it is read (never changed) on every ``render`` call.
        render_mode: ``"rgb_array"`` (``render`` returns a frame, drawn off-screen: no window, no
            display needed) or ``"human"`` (``render`` draws into a pygame window, opened here,
            and waits to keep ``fps``).
        fps: frames per second for ``"human"`` (> 0); the envs pass ``1 / ctrl_dt``.

    Raises:
        gymnasium.error.DependencyNotInstalled: pygame is not installed.
        ValueError: an unknown ``render_mode`` or a non-positive ``fps``.

    Attributes:
        scale: px per m.
        frame_shape: (H, W, 3) of a frame.
        particle_radius: px.

    pygame has one display, so at most one ``"human"`` renderer should be open at a time; ``close``
    closes the window (``pygame.display.quit``). A renderer pickles as its arguments: unpickling
    builds a new one (and, for ``"human"``, opens a window in the new process).
    """

    def __init__(self, batch: Batch, render_mode: str, fps: float):
        if render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode must be one of {list(RENDER_MODES)}, got {render_mode!r}")
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        # pygame prints a banner on import unless this is set; a default only, the user's value wins
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
            import pygame.gfxdraw
        except ImportError as exc:
            raise DependencyNotInstalled(
                'pygame is not installed; rendering the particle_gym envs needs it: '
                'run `pip install "particle-gym[render]"`') from exc
        self._pygame = pygame
        self.batch = batch
        self.render_mode = render_mode
        self.fps = fps

        self.lower = np.asarray(batch.scene.lower, dtype=np.float64)[:2]
        self.upper = np.asarray(batch.scene.upper, dtype=np.float64)[:2]
        size = self.upper - self.lower
        self.scale = (FRAME_SIZE - 2 * MARGIN) / float(size.max())
        box_px = np.maximum(np.rint(size * self.scale).astype(int), 1)
        self._box_px = box_px
        width, height = int(box_px[0]) + 2 * MARGIN, int(box_px[1]) + 2 * MARGIN
        self.frame_shape = (height, width, 3)
        # discs 0.6 rest lengths across, so a relaxed spring shows between them, within 3..12 px
        size = float(batch.scene.particle_size)
        self.particle_radius = int(np.clip(round(0.3 * size * self.scale), 3, 12))
        self.spring_width = max(2, self.particle_radius // 3)

        self._surface = pygame.Surface((width, height))
        self._window = None
        self._clock = None
        if render_mode == "human":
            pygame.display.init()
            self._window = pygame.display.set_mode((width, height))
            pygame.display.set_caption(f"particle_gym: {type(batch.task).__name__}")
            self._clock = pygame.time.Clock()

    def __reduce__(self):
        # pygame surfaces and modules do not pickle: a copy is a new renderer of the (copied) batch,
        # so an env that has rendered still pickles (subprocess vector envs, deepcopy)
        return (type(self), (self.batch, self.render_mode, self.fps))

    # --- geometry -------------------------------------------------------------------------------

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """World points (..., d) m -> pixel (column, row) (..., 2) float; z, if any, is dropped.

        column = MARGIN + (x - x_lower) s, row = MARGIN + (y_upper - y) s  (y up on screen).
        """
        p = np.asarray(points, dtype=np.float64)
        col = MARGIN + (p[..., 0] - self.lower[0]) * self.scale
        row = MARGIN + (self.upper[1] - p[..., 1]) * self.scale
        return np.stack([col, row], axis=-1)

    # --- drawing --------------------------------------------------------------------------------

    def render(self, env_index: int = 0) -> np.ndarray | None:
        """Draw env ``env_index``.

        Returns:
            ``"rgb_array"``: the frame, a new (H, W, 3) uint8 array. ``"human"``: None (the frame
            is shown in the window, after waiting to keep ``fps``).
        """
        integer("env_index", env_index, 0, self.batch.num_envs - 1)
        if self._surface is None:
            raise RuntimeError("render() was called on a closed ChainRenderer")
        self._draw(self._surface, int(env_index))
        pygame = self._pygame
        if self.render_mode == "human":
            self._window.blit(self._surface, (0, 0))
            pygame.event.pump()
            self._clock.tick(self.fps)
            pygame.display.flip()
            return None
        # surfarray is indexed (column, row); a frame is (row, column)
        return np.ascontiguousarray(pygame.surfarray.array3d(self._surface).transpose(1, 0, 2))

    def _draw(self, surface, env_index: int) -> None:
        pygame = self._pygame
        batch = self.batch
        surface.fill(OUTSIDE_COLOUR)
        bw, bh = (int(v) for v in self._box_px)
        pygame.draw.rect(surface, BACKGROUND_COLOUR, (MARGIN, MARGIN, bw, bh))
        t = WALL_WIDTH
        pygame.draw.rect(surface, WALL_COLOUR, (MARGIN - t, MARGIN - t, bw + 2 * t, bh + 2 * t), t)

        x = batch.system.x[env_index]
        canvas = Canvas(self, surface, x)
        batch.task.draw(canvas, env_index)  # markers under the chain; overlays are deferred
        px = np.rint(self.to_pixels(x)).astype(int)
        for i, j in batch.scene.model.spring_ij:
            pygame.draw.line(surface, SPRING_COLOUR, tuple(px[i]), tuple(px[j]), self.spring_width)
        n = len(x)
        # painter's order: farther (smaller z) first; in 2-D the index order
        order = np.argsort(x[:, 2], kind="stable") if x.shape[1] == 3 else range(n)
        r = self.particle_radius
        for i in order:
            colour = TAIL_COLOUR if i == n - 1 else PARTICLE_COLOUR
            c, w = int(px[i, 0]), int(px[i, 1])
            pygame.gfxdraw.filled_circle(surface, c, w, r, colour)
            pygame.gfxdraw.aacircle(surface, c, w, r, colour)
        for overlay in canvas.overlays:
            overlay()

    def render_tiled(self, max_envs: int = 16) -> None:
        """``"human"`` for a vector env: the first ``max_envs`` envs tiled in one window."""
        pygame = self._pygame
        count = min(self.batch.num_envs, max_envs)
        cols = int(np.ceil(np.sqrt(count)))
        rows = -(-count // cols)
        h, w, _ = self.frame_shape
        if self._window is None or self._window.get_size() != (cols * w, rows * h):
            self._window = pygame.display.set_mode((cols * w, rows * h))
        for k in range(count):
            self._draw(self._surface, k)
            self._window.blit(self._surface, ((k % cols) * w, (k // cols) * h))
        pygame.event.pump()
        self._clock.tick(self.fps)
        pygame.display.flip()

    def close(self) -> None:
        """Close the window (``"human"``) and drop the surfaces; ``render`` then raises."""
        if self._window is not None:
            self._pygame.display.quit()
            self._window = None
        self._surface = None


class Canvas:
    """What a task draws its markers with (``Task.draw(canvas, env)``): world coordinates (m),
    the renderer's scale and colours. ``positions`` is the env's (n, d) particle positions.
    Markers are painted under the chain, overlays (``cross``) over it."""

    def __init__(self, renderer: Renderer, surface, positions: np.ndarray):
        self._renderer = renderer
        self._surface = surface
        self.positions = positions
        self.overlays: list = []

    def _pixel(self, point) -> tuple[int, int]:
        c, w = (int(v) for v in np.rint(self._renderer.to_pixels(np.asarray(point))))
        return c, w

    def target(self, center, radius: float, colour=TARGET_COLOUR) -> None:
        """A filled disc at ``center`` (m) inside a circle of ``radius`` (m)."""
        gfx = self._renderer._pygame.gfxdraw
        c, w = self._pixel(center)
        ring = int(round(radius * self._renderer.scale))
        if ring > 0:
            gfx.aacircle(self._surface, c, w, ring, colour)
        dot = max(3, self._renderer.particle_radius // 2)
        gfx.filled_circle(self._surface, c, w, dot, colour)
        gfx.aacircle(self._surface, c, w, dot, colour)

    def height_line(self, height: float, colour=TARGET_COLOUR) -> None:
        """A dashed horizontal line across the box at world height ``height`` (m)."""
        r = self._renderer
        row = int(round(float(r.to_pixels(np.array([r.lower[0], height]))[1])))
        left, right = MARGIN, MARGIN + int(r._box_px[0])
        dash, gap = 12, 6
        for start in range(left, right, dash + gap):
            r._pygame.draw.line(self._surface, colour, (start, row),
                                (min(start + dash, right) - 1, row), 3)

    def cross(self, point, colour=COM_COLOUR) -> None:
        """A cross at ``point`` (m), drawn over the chain."""
        def draw():
            c, w = self._pixel(point)
            arm = max(4, self._renderer.particle_radius // 2)
            line = self._renderer._pygame.draw.line
            line(self._surface, colour, (c - arm, w), (c + arm, w), 2)
            line(self._surface, colour, (c, w - arm), (c, w + arm), 2)
        self.overlays.append(draw)


__all__ = [
    "BACKGROUND_COLOUR", "COM_COLOUR", "FRAME_SIZE", "MARGIN", "OUTSIDE_COLOUR", "PARTICLE_COLOUR",
    "SPRING_COLOUR", "TAIL_COLOUR", "TARGET_COLOUR", "WALL_COLOUR", "WALL_WIDTH", "Canvas",
    "Renderer",
]
