"""Watch a stored episode: ``riskmpc replay RUN --agent NAME --episode I --out FILE.gif``.

Every frame is the env's own drawing of the state (:class:`~riskmpc.envs.rendering.
CartPoleRenderer`, the view following the cart) with a panel beside it: the prior box of
theta = (m, l), the true theta* (cross), the agent's estimate (dot), its credible box
(blue) and the ambiguity set A_k its planner used (orange), with the step, time and force.
Frame k shows x_k and what the agent knew after acting on x_{k-1}. GIFs are written with
Pillow (the ``report`` extra's matplotlib brings it), MP4s with moviepy (the ``render``
extra); drawing the cart needs pygame (``render``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riskmpc.envs.model import CartPoleModel
from riskmpc.evaluation.results.trajectory import Trajectory

PANEL_WIDTH = 260  # px beside the 600 x 400 cart frame
FORMATS = (".gif", ".mp4")


def _pillow() -> Any:
    try:
        from PIL import Image, ImageDraw
    except ImportError as exc:
        raise ImportError("the replay draws with Pillow: pip install 'riskmpc[report]'") from exc
    return Image, ImageDraw


def frames(traj: Trajectory, model: CartPoleModel, title: str) -> Iterator[NDArray[np.uint8]]:
    """The replay's frames ``(400, 600 + PANEL_WIDTH, 3)`` uint8, one per state x_0 .. x_T."""
    from riskmpc.envs.rendering import CartPoleRenderer

    Image, ImageDraw = _pillow()
    renderer = CartPoleRenderer("rgb_array", fps=round(1 / model.dt))
    low, high = model.prior_low, model.prior_high
    for k, state in enumerate(traj.states):
        cart = renderer.draw(tuple(state.tolist()), float(_theta_at(traj, k)[1]))
        image = Image.new("RGB", (renderer.width + PANEL_WIDTH, renderer.height), "white")
        image.paste(Image.fromarray(cart), (0, 0))
        draw = ImageDraw.Draw(image)
        _panel(draw, renderer.width, renderer.height, low, high, traj, k, model.dt, title)
        yield np.asarray(image)


def _theta_at(traj: Trajectory, k: int) -> NDArray[np.float64]:
    """The true theta ``(2,)`` in force at state x_k (a ``param_schedule`` changes it)."""
    path = traj.theta_path
    return path[min(k, len(path) - 1)] if len(path) else traj.theta_true


def _panel(draw: Any, x0: int, height: int, low: NDArray[np.float64], high: NDArray[np.float64],
           traj: Trajectory, k: int, dt: float, title: str) -> None:
    """The theta panel of frame ``k`` at pixel column ``x0``."""
    left, top, size = x0 + 40, 110, PANEL_WIDTH - 60

    def px(theta: NDArray[np.float64]) -> tuple[float, float]:
        u = (theta - low) / (high - low)
        return left + u[0] * size, top + (1 - u[1]) * size

    def box(lo: NDArray[np.float64], hi: NDArray[np.float64], **style: Any) -> None:
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
            (a, b), (c, d) = px(np.maximum(lo, low)), px(np.minimum(hi, high))
            draw.rectangle([a, d, c, b], **style)

    draw.line([(x0, 0), (x0, height)], fill=(200, 200, 200))
    force = f"u = {traj.actions[k]:+.1f} N" if k < len(traj.actions) else ""
    draw.text((x0 + 10, 8), title, fill="black")
    draw.text((x0 + 10, 26), f"k = {k}, t = {k * dt:.2f} s  {force}", fill="black")
    theta = _theta_at(traj, k)
    draw.text((x0 + 10, 44), f"theta* = ({theta[0]:.3f} kg, {theta[1]:.3f} m)", fill="black")
    box(low, high, outline=(150, 150, 150))
    if k > 0:
        j = k - 1
        box(traj.estimate_low[j], traj.estimate_high[j], fill=(205, 220, 245), outline=(60, 100, 200))
        box(traj.ambiguity_low[j], traj.ambiguity_high[j], outline=(230, 130, 20), width=2)
        est = traj.estimate[j]
        if np.all(np.isfinite(est)):
            ex, ey = px(est)
            draw.ellipse([ex - 3, ey - 3, ex + 3, ey + 3], fill=(30, 60, 180))
            draw.text((x0 + 10, 62), f"estimate = ({est[0]:.3f}, {est[1]:.3f})", fill=(30, 60, 180))
        if math.isfinite(float(traj.radius[j])):
            draw.text((x0 + 10, 80), f"radius = {float(traj.radius[j]):.4f}", fill=(230, 130, 20))
    tx, ty = px(theta)
    draw.line([(tx - 6, ty - 6), (tx + 6, ty + 6)], fill="black", width=2)
    draw.line([(tx - 6, ty + 6), (tx + 6, ty - 6)], fill="black", width=2)
    draw.text((left, top + size + 6), f"m [kg] {low[0]:g} .. {high[0]:g}", fill="black")
    draw.text((x0 + 4, top - 16), f"l [m] {low[1]:g} .. {high[1]:g}", fill="black")
    draw.text((x0 + 10, top + size + 26), "x theta*  . estimate  blue: credible box",
              fill="black")
    draw.text((x0 + 10, top + size + 42), "orange: ambiguity set A_k", fill=(230, 130, 20))


def write(images: Iterator[NDArray[np.uint8]], out: Path, fps: float) -> int:
    """Write ``images`` to ``out`` (``.gif`` with Pillow, ``.mp4`` with moviepy's ffmpeg
    writer) at ``fps`` frames per second, one frame at a time as they come (memory does
    not grow with the episode's length); returns the number of frames."""
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"--out must end in {' or '.join(FORMATS)}, got {out.name!r}")
    if out.suffix.lower() == ".mp4":
        return _write_mp4(images, out, fps)
    return _write_gif(images, out, fps)


def _write_mp4(images: Iterator[NDArray[np.uint8]], out: Path, fps: float) -> int:
    try:
        from moviepy.video.io.ffmpeg_writer import FFMPEG_VideoWriter
    except ImportError as exc:
        raise ImportError("an .mp4 replay needs moviepy: pip install 'riskmpc[render]' "
                          "(or write a .gif)") from exc
    count, writer = 0, None
    try:
        for frame in images:
            if writer is None:
                writer = FFMPEG_VideoWriter(str(out), (frame.shape[1], frame.shape[0]), fps)
            writer.write_frame(frame)
            count += 1
    finally:
        if writer is not None:
            writer.close()
    return count


def _write_gif(images: Iterator[NDArray[np.uint8]], out: Path, fps: float) -> int:
    """A looping GIF, each frame with its own adaptive palette (Pillow's documented
    frame-by-frame writer: ``GifImagePlugin.getheader`` and ``getdata``)."""
    Image, _ = _pillow()
    from PIL import GifImagePlugin

    duration, count = round(1000 / fps), 0
    with open(out, "wb") as fp:
        for frame in images:
            picture = Image.fromarray(frame).convert("P", palette=Image.Palette.ADAPTIVE)
            if count == 0:
                header, _ = GifImagePlugin.getheader(picture, info={"loop": 0,
                                                                   "duration": duration})
                fp.writelines(header)
            fp.writelines(GifImagePlugin.getdata(picture, duration=duration,
                                                 include_color_table=True))
            count += 1
        fp.write(b";")  # the trailer
    return count
