"""Rollout videos: each frame with the current flow plan's projected tracks drawn in (GIF, no extra deps)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roboflow4d.fileio import atomic_path
from roboflow4d.geometry import project


def _keyframe_colours(k: int) -> list[tuple[int, int, int]]:
    """From blue (now) to yellow (the atomic goal)."""
    return [(int(40 + 215 * u), int(80 + 150 * u), int(220 - 200 * u)) for u in np.linspace(0, 1, k)]


def draw_plan(rgb: np.ndarray, plan: np.ndarray | None, intrinsic: np.ndarray, extrinsic: np.ndarray, *,
              scale: int = 2, caption: str = ""):
    """A PIL image of ``rgb`` (H, W, 3) upscaled by ``scale``, with ``plan`` (N, K, 3) projected on it."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(rgb).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(img)
    if plan is not None:
        uv, z = project(plan.reshape(-1, 3), intrinsic, extrinsic)
        uv = (uv * scale).reshape(*plan.shape[:2], 2)
        ok = (z.reshape(plan.shape[:2]) > 0) & np.isfinite(uv).all(-1)
        colours = _keyframe_colours(plan.shape[1])
        for n in range(plan.shape[0]):
            pts = [tuple(uv[n, k]) for k in range(plan.shape[1]) if ok[n, k]]
            if len(pts) > 1:
                draw.line(pts, fill=(255, 255, 255), width=1)
        for k, colour in enumerate(colours):
            for n in range(plan.shape[0]):
                if ok[n, k]:
                    u, v = uv[n, k]
                    draw.ellipse((u - 1.5, v - 1.5, u + 1.5, v + 1.5), fill=colour)
    if caption:
        draw.text((4, 2), caption, fill=(255, 255, 255))
    return img


def save_gif(frames: list, path: str | Path, fps: int = 10) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return path


def gif_strip(gif: str | Path, out: str | Path, frames: int = 6) -> Path:
    """``frames`` evenly spaced frames of a rollout GIF side by side, as one PNG."""
    from PIL import Image

    with Image.open(gif) as video:
        count = video.n_frames
        picks = np.linspace(0, count - 1, min(frames, count)).round().astype(int)
        images = []
        for i in picks:
            video.seek(int(i))
            images.append(video.convert("RGB"))
    strip = Image.new("RGB", (sum(im.width for im in images), images[0].height))
    x = 0
    for im in images:
        strip.paste(im, (x, 0))
        x += im.width
    out = Path(out)
    with atomic_path(out) as tmp:
        strip.save(tmp, format="PNG")
    return out
