"""pygame drawing of the cart-pole, in the style of Gymnasium's classic-control CartPole."""

from __future__ import annotations

import math

import numpy as np
from gymnasium.error import DependencyNotInstalled
from numpy.typing import NDArray


class CartPoleRenderer:
    """Draws ``x = [p, p_dot, q, q_dot]`` (q = 0 down) in a 600x400 frame showing 4.8 m of
    track, with a tick every metre.

    The view follows the cart: it starts centred on p = 0 (as Gymnasium's CartPole) and
    shifts just enough to keep the cart at least :attr:`margin` from the frame's edges, so
    a cart beyond +-2.4 m stays in the frame (the ticks show how far it went). The
    renderer pickles and deep-copies (an env is copied after ``render()``): its pygame
    surfaces are not copied but made again at the next frame.
    """

    width, height = 600, 400
    world_width = 4.8  # m across the frame (as Gymnasium's CartPole)
    margin = 0.6       # m: the closest the cart centre comes to the frame's edge

    def __init__(self, render_mode: str, fps: int) -> None:
        try:
            import pygame
        except ImportError as exc:
            raise DependencyNotInstalled(
                'pygame is not installed; rendering needs the "render" extra: '
                'pip install "riskmpc[render]"') from exc
        self._pg = pygame
        self.render_mode, self.fps = render_mode, fps
        self.view_centre = 0.0  # m: track position at the frame's centre
        self._open()

    def _open(self) -> None:
        pygame = self._pg
        if self.render_mode == "human":
            pygame.display.init()
            self.screen = pygame.display.set_mode((self.width, self.height))
        else:
            self.screen = pygame.Surface((self.width, self.height))
        self.clock = pygame.time.Clock()

    def __getstate__(self) -> dict[str, object]:
        return {"render_mode": self.render_mode, "fps": self.fps, "view_centre": self.view_centre}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__init__(state["render_mode"], state["fps"])  # type: ignore[misc]
        self.view_centre = float(state["view_centre"])  # type: ignore[arg-type]

    def follow(self, p: float) -> float:
        """Shift the view so that the cart at ``p`` [m] is inside the frame with the
        margin; returns the view's centre [m]."""
        half = self.world_width / 2 - self.margin
        if p > self.view_centre + half:
            self.view_centre = p - half
        elif p < self.view_centre - half:
            self.view_centre = p + half
        return self.view_centre

    def draw(self, state: tuple[float, float, float, float], length: float) -> NDArray[np.uint8] | None:
        """Render one frame; returns ``(400, 600, 3)`` uint8 in "rgb_array" mode."""
        pg = self._pg
        from pygame import gfxdraw

        scale = self.width / self.world_width
        surf = pg.Surface((self.width, self.height))
        surf.fill((255, 255, 255))
        track_y = self.height // 2
        cart_w, cart_h = 50.0, 30.0
        centre = self.follow(float(state[0]))
        cx = (state[0] - centre) * scale + self.width / 2.0
        half_view = self.world_width / 2
        for metre in range(math.ceil(centre - half_view), math.floor(centre + half_view) + 1):
            x_tick = int((metre - centre) * scale + self.width / 2.0)
            gfxdraw.vline(surf, x_tick, track_y - 6, track_y, (0, 0, 0))
        l, r, t, b = -cart_w / 2, cart_w / 2, cart_h / 2, -cart_h / 2
        cart = [(cx + px, track_y + py) for px, py in ((l, b), (l, t), (r, t), (r, b))]
        gfxdraw.aapolygon(surf, cart, (0, 0, 0))
        gfxdraw.filled_polygon(surf, cart, (0, 0, 0))
        q = state[2]
        pole_len = length * scale
        tip = (cx + pole_len * math.sin(q), track_y - pole_len * math.cos(q))
        pg.draw.line(surf, (202, 152, 101), (cx, track_y), tip, 8)
        gfxdraw.aacircle(surf, int(tip[0]), int(tip[1]), 8, (129, 132, 203))
        gfxdraw.filled_circle(surf, int(tip[0]), int(tip[1]), 8, (129, 132, 203))
        gfxdraw.aacircle(surf, int(cx), track_y, 4, (129, 132, 203))
        gfxdraw.filled_circle(surf, int(cx), track_y, 4, (129, 132, 203))
        gfxdraw.hline(surf, 0, self.width, track_y, (0, 0, 0))
        surf = pg.transform.flip(surf, False, True)
        self.screen.blit(surf, (0, 0))
        if self.render_mode == "human":
            pg.event.pump()
            self.clock.tick(self.fps)
            pg.display.flip()
            return None
        return np.transpose(np.array(pg.surfarray.pixels3d(self.screen)), axes=(1, 0, 2))

    def close(self) -> None:
        if self.render_mode == "human":
            self._pg.display.quit()
