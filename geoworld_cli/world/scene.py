"""Where the slots are in a frame (:class:`Geometry`) and how one video looks (:class:`Look`:
background, palette, lid and hand colours, lighting; everything that is nuisance, not state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geoworld_cli.world.presets import DifficultyParams
from geoworld_cli.world.world import COLOURS, slot_grid

BASE_PALETTE = np.array(
    [
        (0.88, 0.88, 0.86),  # grey (fresh objects)
        (0.90, 0.14, 0.12),  # red
        (0.12, 0.72, 0.22),  # green
        (0.14, 0.30, 0.95),  # blue
        (0.96, 0.84, 0.10),  # yellow
        (0.66, 0.20, 0.86),  # purple
        (1.00, 0.52, 0.04),  # orange
    ],
    dtype=np.float32,
)
assert len(BASE_PALETTE) == len(COLOURS)


@dataclass(frozen=True)
class Geometry:
    """Where slots are in a ``size`` x ``size`` frame (pixels)."""

    size: int
    centres: np.ndarray  # (n_slots, 2) x, y
    cell: tuple[float, float]  # cell width, height
    radius: float  # object radius
    margin: int  # background border for camera jitter

    @property
    def lift(self) -> float:
        return 0.6 * self.radius


def make_geometry(n_slots: int, size: int, jitter: float) -> Geometry:
    rows, cols, _ = slot_grid(n_slots)
    x0, x1, y0, y1 = 0.05 * size, 0.95 * size, 0.14 * size, 0.94 * size
    cw, ch = (x1 - x0) / cols, (y1 - y0) / rows
    centres = np.zeros((n_slots, 2), dtype=np.float32)
    for i in range(n_slots):
        row, col = divmod(i, cols)
        centres[i] = (x0 + (col + 0.5) * cw, y1 - (row + 0.5) * ch)  # row 0 = front = bottom
    margin = int(math.ceil(jitter * size / 64.0)) + 1
    return Geometry(size, centres, (cw, ch), 0.3 * min(cw, ch), margin)


@dataclass(frozen=True)
class Look:
    """Per-video appearance (everything that is nuisance, not state)."""

    background: np.ndarray  # (size + 2m, size + 2m, 3)
    palette: np.ndarray  # (len(COLOURS), 3)
    lid: np.ndarray
    lid_dark: np.ndarray
    hand: np.ndarray
    brightness: float


def make_look(geo: Geometry, params: DifficultyParams, rng: np.random.Generator) -> Look:
    n = geo.size + 2 * geo.margin
    hue = rng.random()
    sat = rng.uniform(0.08, 0.28)
    val = rng.uniform(0.32, 0.55)
    base = np.array(_hsv_to_rgb(hue, sat, val), dtype=np.float32)
    yy = np.linspace(-1.0, 1.0, n, dtype=np.float32)[:, None, None]
    grad = rng.uniform(0.03, 0.09) * yy
    bg = np.broadcast_to(base, (n, n, 3)) + grad
    bg = bg + params.texture * _smooth_noise(n, rng)
    mat = np.array(_hsv_to_rgb(hue, sat * 0.7, val * rng.uniform(0.62, 0.78)), np.float32)
    xs = np.arange(n, dtype=np.float32) + 0.5 - geo.margin
    hw, hh = 0.43 * geo.cell[0], 0.43 * geo.cell[1]
    for cx, cy in geo.centres:
        d = np.maximum(np.abs(xs[None, :] - cx) - hw, np.abs(xs[:, None] - cy) - hh)
        a = np.clip(0.5 - d, 0.0, 1.0)[..., None]
        bg = bg * (1 - a) + mat * a
    palette = BASE_PALETTE + rng.uniform(-1, 1, BASE_PALETTE.shape).astype(np.float32) * (
        params.palette_jitter
    )
    lid = np.array((0.50, 0.33, 0.18), np.float32) + rng.uniform(-0.05, 0.05, 3).astype(np.float32)
    hand = np.array((0.96, 0.80, 0.66), np.float32) + rng.uniform(-0.06, 0.04, 3).astype(np.float32)
    return Look(
        background=np.clip(bg, 0, 1).astype(np.float32),
        palette=np.clip(palette, 0, 1),
        lid=np.clip(lid, 0, 1),
        lid_dark=np.clip(lid * 0.6, 0, 1),
        hand=np.clip(hand, 0, 1),
        brightness=float(1.0 + rng.uniform(-1, 1) * params.brightness),
    )


def _hsv_to_rgb(h: float, s: float, v: float) -> tuple[float, float, float]:
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def _smooth_noise(n: int, rng: np.random.Generator, cells: int = 6) -> np.ndarray:
    """Low-frequency noise (n, n, 3) in about [-1, 1]: bilinear upsampling of a coarse grid."""
    coarse = rng.standard_normal((cells, cells, 3)).astype(np.float32)
    pos = np.linspace(0, cells - 1, n, dtype=np.float32)
    i0 = np.floor(pos).astype(int).clip(0, cells - 2)
    w = (pos - i0)[:, None]
    rows = coarse[i0] * (1 - w[..., None]) + coarse[i0 + 1] * w[..., None]  # (n, cells, 3)
    cols = rows[:, i0] * (1 - w[None, :, :]) + rows[:, i0 + 1] * w[None, :, :]
    return np.clip(cols * 0.5, -1.0, 1.0)
