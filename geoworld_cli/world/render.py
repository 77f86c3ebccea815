"""Render a synthetic video (numpy, float32 in [0, 1], uint8 out).

A video is a :class:`Timeline`: the initial true state and the steps as frame spans. Frame
``f`` of a step spanning frames ``[start, end)`` shows progress ``p = (f - start) / (end -
start - 1)``: the first frame of a step shows the state before it, the last frame the state
after it, so the frame at an annotated start time (``start / fps``) shows the pre-step state and
the last frame before the annotated end time (``end / fps``) the post-step state. Frames
between steps (idle gaps) show the state with only nuisance motion.

What is drawn (scene coordinates; the camera shakes over a larger background):

- a per-video background (muted random colour, vertical gradient, smooth texture) with a mat
  under every slot;
- the state of every slot: a shape (circle/square/triangle/diamond) in one of
  :data:`~geoworld_cli.world.world.COLOURS`, outline (tinted inside) or solid, lifted
  (shifted up, with a shadow) or down; a covered slot is a lid;
- step motion: place grows the object, paint sweeps the new colour across it, fill rises from
  the bottom, lift/lower slide it, move carries it along an arc, remove shrinks it, cover
  drops a lid onto it; a hand travels to the slot of each step and works there;
- nuisance: per-video palette and lighting shifts, camera jitter, distractors (small moving
  objects), an occluding band that sweeps across (partial occlusion).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoworld_cli.world.presets import DifficultyParams
from geoworld_cli.world.world import (
    COLOURS,
    COVERED,
    EMPTY,
    Effect,
    State,
    is_shape,
    slot_grid,
)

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
HOLLOW_TINT = 0.3  # how much of its colour an outline shape shows inside


@dataclass(frozen=True)
class Span:
    """A step over frames ``[start, end)`` (end exclusive, at least 2 frames)."""

    start: int
    end: int
    effect: Effect
    pre: State
    post: State


@dataclass(frozen=True)
class Timeline:
    """What a video shows: ``initial`` state, steps sorted by start, not overlapping."""

    n_frames: int
    initial: State
    spans: tuple[Span, ...]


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


# ---------------------------------------------------------------------------------------------
# Drawing primitives: soft-edged shapes blended into a float image, limited to a bounding box.


def _box(img: np.ndarray, cx: float, cy: float, reach: float):
    h, w = img.shape[:2]
    x0, x1 = max(int(cx - reach), 0), min(int(cx + reach) + 2, w)
    y0, y1 = max(int(cy - reach), 0), min(int(cy + reach) + 2, h)
    if x0 >= x1 or y0 >= y1:
        return None
    xx = np.arange(x0, x1, dtype=np.float32)[None, :] + 0.5 - cx
    yy = np.arange(y0, y1, dtype=np.float32)[:, None] + 0.5 - cy
    return (slice(y0, y1), slice(x0, x1)), xx, yy


def _shape_distance(kind: int, xx: np.ndarray, yy: np.ndarray, r: float) -> np.ndarray:
    """Approximate signed distance (pixels) to the boundary of a shape of radius ``r``."""
    if kind == 1:  # circle
        return np.sqrt(xx * xx + yy * yy) - r
    if kind == 2:  # square
        return np.maximum(np.abs(xx), np.abs(yy)) - 0.86 * r
    if kind == 3:  # triangle pointing up
        rho = 0.55 * r
        y2 = yy - 0.1 * r
        return np.maximum(y2 - rho, 0.866 * np.abs(xx) - 0.5 * y2 - rho)
    return (np.abs(xx) + np.abs(yy) - 1.2 * r) * 0.7071  # diamond


def _blend(img: np.ndarray, where, alpha: np.ndarray, colour: np.ndarray) -> None:
    region = img[where]
    a = alpha[..., None]
    region += (colour - region) * a


def draw_object(
    img: np.ndarray,
    kind: int,
    cx: float,
    cy: float,
    r: float,
    colour: np.ndarray,
    fill: float,
    scale: float = 1.0,
    new_colour: np.ndarray | None = None,
    sweep: float = 0.0,
) -> None:
    """A shape at (cx, cy): ``fill`` 0 outline .. 1 solid (rising from the bottom in between);
    ``new_colour`` covers the part left of ``sweep`` (pixels from the centre)."""
    if scale <= 0.02:
        return
    rr = r * scale
    box = _box(img, cx, cy, 1.25 * rr + 1)
    if box is None:
        return
    where, xx, yy = box
    d = _shape_distance(kind, xx, yy, rr)
    outer = np.clip(0.5 - d, 0.0, 1.0)
    thick = max(1.0, 0.24 * rr)
    inner = np.clip(0.5 - d - thick, 0.0, 1.0)
    if fill >= 1.0:
        solid = 1.0
    elif fill <= 0.0:
        solid = 0.0
    else:
        level = 1.05 * rr - fill * 2.2 * rr  # the fill line rises from the bottom
        solid = np.clip(yy - level + 0.5, 0.0, 1.0)
    alpha = (outer - inner) + inner * (solid + (1.0 - solid) * HOLLOW_TINT)
    if new_colour is None:
        _blend(img, where, alpha, colour)
    else:
        m = np.clip(sweep - xx + 0.5, 0.0, 1.0)[..., None]
        _blend(img, where, alpha, new_colour * m + colour * (1.0 - m))


def draw_shadow(img: np.ndarray, cx: float, cy: float, r: float, strength: float) -> None:
    if strength <= 0.01:
        return
    box = _box(img, cx, cy, 1.1 * r + 1)
    if box is None:
        return
    where, xx, yy = box
    q = np.sqrt((xx / r) ** 2 + (yy / (0.32 * r)) ** 2)
    alpha = np.clip((1.0 - q) * 3.0, 0.0, 1.0) * (0.45 * strength)
    _blend(img, where, alpha, np.zeros(3, np.float32))


def draw_lid(img: np.ndarray, cx: float, cy: float, r: float, look: Look, alpha: float) -> None:
    if alpha <= 0.01:
        return
    hw, hh = 1.2 * r, 1.1 * r
    box = _box(img, cx, cy, 1.5 * r + 1)
    if box is None:
        return
    where, xx, yy = box
    d = np.maximum(np.abs(xx) - hw, np.abs(yy) - hh)
    body = np.clip(0.5 - d, 0.0, 1.0)
    band = body * np.clip(-(yy + 0.45 * hh) + 0.5, 0.0, 1.0)  # darker top band
    knob = np.clip(0.5 - (np.sqrt(xx * xx + (yy + hh + 0.1 * r) ** 2) - 0.28 * r), 0.0, 1.0)
    _blend(img, where, body * alpha, look.lid)
    _blend(img, where, np.maximum(band, knob) * alpha, look.lid_dark)


def draw_disc(img: np.ndarray, cx: float, cy: float, r: float, colour: np.ndarray) -> None:
    box = _box(img, cx, cy, r + 1)
    if box is None:
        return
    where, xx, yy = box
    alpha = np.clip(0.5 - (np.sqrt(xx * xx + yy * yy) - r), 0.0, 1.0)
    _blend(img, where, alpha, colour)


# ---------------------------------------------------------------------------------------------
# Slots: a static attribute tuple, or one step's animation at progress p.


def _draw_static(img, geo: Geometry, look: Look, slot, cx, cy, raise_amount=None) -> None:
    kind, colour, fill, raised = slot
    if kind == EMPTY:
        return
    if kind == COVERED:
        draw_lid(img, cx, cy, geo.radius, look, 1.0)
        return
    a = float(raised) if raise_amount is None else raise_amount
    draw_shadow(img, cx, cy + 0.95 * geo.radius, geo.radius, a)
    draw_object(img, kind, cx, cy - a * geo.lift, geo.radius, look.palette[colour], float(fill))


def _ease(p: float) -> float:
    return 0.5 - 0.5 * math.cos(math.pi * min(max(p, 0.0), 1.0))


def _draw_active(img, geo: Geometry, look: Look, span: Span, p: float, offset) -> None:
    """Draw the slots a step changes at progress ``p`` (0 = pre state, 1 = post state)."""
    e = span.effect
    ox, oy = offset
    cx, cy = geo.centres[e.slot] - (ox, oy)
    kind, colour, fill, raised = span.pre[0][e.slot]
    post = span.post[0][e.slot]
    q = _ease(p)
    r = geo.radius
    base_y = cy + 0.95 * r  # where the shadow of a lifted object falls
    lift_y = cy - raised * geo.lift
    pal = look.palette
    if e.op == "move":
        tx, ty = geo.centres[e.dest] - (ox, oy)
        gx, gy = cx + (tx - cx) * q, cy + (ty - cy) * q
        arc = math.sin(math.pi * q) * 0.8 * r
        draw_shadow(img, gx, gy + 0.95 * r, r, raised + (1 - raised) * 0.5 * arc / (0.8 * r))
        draw_object(img, kind, gx, gy - arc - raised * geo.lift, r, pal[colour], float(fill))
        return
    if e.op == "place":
        draw_object(img, post[0], cx, cy, r, pal[post[1]], float(post[2]), scale=q)
    elif e.op == "paint":
        sweep = -1.4 * r + q * 2.8 * r
        draw_shadow(img, cx, base_y, r, float(raised))
        draw_object(img, kind, cx, lift_y, r, pal[colour], float(fill), 1.0, pal[post[1]], sweep)
    elif e.op == "fill":
        draw_shadow(img, cx, base_y, r, float(raised))
        draw_object(img, kind, cx, lift_y, r, pal[colour], q)
    elif e.op in ("lift", "lower") or (e.op == "glyph" and post[:3] == (kind, colour, fill)):
        a = q if post[3] > raised else 1.0 - q
        _draw_static(img, geo, look, (kind, colour, fill, raised), cx, cy, a)
    elif e.op == "remove":
        draw_shadow(img, cx, base_y, r, float(raised) * (1 - q))
        draw_object(img, kind, cx, lift_y, r, pal[colour], float(fill), scale=1 - q)
    elif e.op == "cover":
        _draw_static(img, geo, look, (kind, colour, fill, raised), cx, cy)
        draw_lid(img, cx, cy - (1.0 - q) * 1.6 * r, r, look, min(1.0, 0.2 + q))
    elif e.op == "glyph":  # a different glyph: the old one shrinks away, the new one grows
        if q < 0.5:
            shrink = 1.0 - 2.0 * q
            if is_shape(kind):
                draw_shadow(img, cx, base_y, r, float(raised) * shrink)
                draw_object(img, kind, cx, lift_y, r, pal[colour], float(fill), scale=shrink)
            elif kind == COVERED:
                draw_lid(img, cx, cy, r, look, shrink)
        else:
            draw_object(img, post[0], cx, cy, r, pal[post[1]], float(post[2]), scale=2 * q - 1)
    else:
        raise ValueError(f"unknown op {e.op!r}")


# ---------------------------------------------------------------------------------------------
# Nuisance tracks precomputed for all frames.


def _camera(n: int, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) integer offsets: a smoothed random walk scaled to ``amplitude`` pixels."""
    if amplitude <= 0 or n == 0:
        return np.zeros((n, 2), dtype=int)
    walk = np.cumsum(rng.standard_normal((n + 8, 2)), axis=0)
    kernel = np.ones(5) / 5
    smooth = np.stack([np.convolve(walk[:, i], kernel, mode="same") for i in range(2)], 1)[
        4 : 4 + n
    ]
    smooth -= smooth.mean(axis=0)
    peak = np.abs(smooth).max() or 1.0
    return np.rint(smooth / peak * amplitude).astype(int)


def _hand_track(tl: Timeline, geo: Geometry, fps: int) -> np.ndarray:
    """(n, 2) hand position per frame.

    The hand rests beside the slot it last worked on (off-frame bottom right before the first
    step), as the state says; during a step it travels to the step's slot in the first third,
    works there (a small wiggle) and, for a move, follows the object to its destination.
    """
    n = tl.n_frames
    rest = np.array((0.92 * geo.size, 1.02 * geo.size), np.float32)
    off = np.array((0.8, 0.75), np.float32) * geo.radius

    def anchor(slot: int) -> np.ndarray:
        return rest if slot < 0 else geo.centres[slot] + off

    keys_t: list[float] = [0.0]
    keys_p: list[np.ndarray] = [anchor(tl.initial[1])]
    for sp in tl.spans:
        length = sp.end - 1 - sp.start
        keys_t += [sp.start, sp.start + 0.35 * length, sp.end - 1]
        keys_p += [anchor(sp.pre[1]), anchor(sp.effect.slot), anchor(sp.post[1])]
    keys_t.append(float(max(n - 1, keys_t[-1])))
    keys_p.append(keys_p[-1])
    t = np.arange(n, dtype=np.float32)
    kt = np.array(keys_t, np.float32)
    kp = np.stack(keys_p)
    track = np.stack([np.interp(t, kt, kp[:, i]) for i in range(2)], 1)
    for sp in tl.spans:
        f = np.arange(sp.start, sp.end)
        phase = (f - sp.start) / fps * 2 * math.pi * 2.0
        envelope = np.sin(math.pi * (f - sp.start) / max(1, sp.end - 1 - sp.start))
        track[sp.start : sp.end, 0] += 0.22 * geo.radius * np.sin(phase) * envelope
        track[sp.start : sp.end, 1] += 0.15 * geo.radius * np.sin(2 * phase) * envelope
    return track


def _distractors(n: int, count: int, geo: Geometry, fps: int, rng: np.random.Generator):
    """Positions (count, n, 2), radii and colours of small objects bouncing around."""
    size = geo.size
    pos0 = rng.uniform(0, size, (count, 1, 2))
    speed = rng.uniform(0.15, 0.4, (count, 1, 1)) * size / fps
    angle = rng.uniform(0, 2 * math.pi, (count, 1))
    vel = np.stack([np.cos(angle), np.sin(angle)], -1) * speed
    raw = pos0 + vel * np.arange(n)[None, :, None]
    pos = size - np.abs(np.mod(raw, 2 * size) - size)  # reflect at the borders
    radii = rng.uniform(0.22, 0.35, count) * geo.radius
    colours = rng.uniform(0.1, 1.0, (count, 3)).astype(np.float32)
    return pos, radii, colours


def _occluders(n: int, params: DifficultyParams, size: int, fps: int, rng: np.random.Generator):
    """(start frame, frames, width, colour) of occluding bands that sweep left to right."""
    bands = []
    if params.occluder_prob <= 0 or rng.random() >= params.occluder_prob:
        return bands
    count = max(1, int(round(n / fps / 8.0)))
    for _ in range(count):
        length = max(2, int(round(rng.uniform(1.0, 2.0) * fps)))
        start = int(rng.integers(0, max(1, n - length // 2)))
        width = rng.uniform(0.12, 0.2) * size
        shade = np.full(3, rng.uniform(0.1, 0.35), np.float32)
        bands.append((start, length, width, shade))
    return bands


def render_video(
    tl: Timeline,
    geo: Geometry,
    look: Look,
    params: DifficultyParams,
    fps: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """The frames of a timeline: (n_frames, size, size, 3) uint8 RGB."""
    n, size, m = tl.n_frames, geo.size, geo.margin
    cam = _camera(n, params.jitter * size / 64.0, rng)
    hand = _hand_track(tl, geo, fps)
    d_pos, d_rad, d_col = _distractors(n, params.distractors, geo, fps, rng)
    bands = _occluders(n, params, size, fps, rng)
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    hand_r = 0.38 * geo.radius
    dark = np.array((0.12, 0.1, 0.1), np.float32)
    k = 0
    state = tl.initial
    for f in range(n):
        while k < len(tl.spans) and f >= tl.spans[k].end:
            state = tl.spans[k].post
            k += 1
        dx, dy = int(cam[f, 0]), int(cam[f, 1])
        img = look.background[m + dy : m + dy + size, m + dx : m + dx + size].copy()
        active = tl.spans[k] if k < len(tl.spans) and f >= tl.spans[k].start else None
        busy = set(active.effect.slots()) if active is not None else set()
        for i, slot in enumerate(state[0]):
            if i not in busy:
                cx, cy = geo.centres[i]
                _draw_static(img, geo, look, slot, cx - dx, cy - dy)
        if active is not None:  # drawn last: a moving object or a falling lid is on top
            p = (f - active.start) / max(1, active.end - active.start - 1)
            _draw_active(img, geo, look, active, p, (dx, dy))
        for j in range(len(d_rad)):
            x, y = d_pos[j, f]
            draw_disc(img, x - dx, y - dy, float(d_rad[j]), d_col[j])
        hx, hy = hand[f]
        draw_disc(img, hx - dx, hy - dy, hand_r + 1.0, dark)
        draw_disc(img, hx - dx, hy - dy, hand_r, look.hand)
        for start, length, width, shade in bands:
            if start <= f < start + length:
                centre = -width + (f - start) / max(1, length - 1) * (size + 2 * width)
                xs = np.arange(size, dtype=np.float32) + 0.5
                a = np.clip(width / 2 - np.abs(xs - centre) + 0.5, 0, 1) * params.occluder_alpha
                img += (shade - img) * a[None, :, None]
        np.multiply(img, look.brightness * 255.0, out=img)
        np.clip(img, 0, 255, out=img)
        out[f] = np.rint(img)
    return out


def schedule(
    n_steps: int,
    fps: int,
    step_seconds: Sequence[float],
    gap_seconds: Sequence[float],
    rng: np.random.Generator,
) -> tuple[list[tuple[int, int]], int]:
    """Frame spans of ``n_steps`` steps separated by idle gaps; and the number of frames.

    Step lengths are uniform in ``step_seconds`` (at least 2 frames), gaps (also before the
    first and after the last step) uniform in ``gap_seconds`` (at least 1 frame).
    """
    t = max(1, int(round(rng.uniform(*gap_seconds) * fps)))
    spans = []
    for _ in range(n_steps):
        length = max(2, int(round(rng.uniform(*step_seconds) * fps)))
        spans.append((t, t + length))
        t += length + max(1, int(round(rng.uniform(*gap_seconds) * fps)))
    return spans, t
