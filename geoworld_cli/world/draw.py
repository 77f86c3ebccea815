"""Drawing into a float image (H, W, 3) in [0, 1]: soft-edged primitives (shapes, shadows,
lids, discs) and the slots, static or in the middle of a step.

Coordinates are pixels of the frame; every primitive only touches its bounding box.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from geoworld_cli.world.scene import Geometry, Look
from geoworld_cli.world.timeline import Span
from geoworld_cli.world.world import COVERED, EMPTY, OPS, is_shape

HOLLOW_TINT = 0.3  # how much of its colour an outline shape shows inside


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


def draw_slot(img, geo: Geometry, look: Look, slot, cx, cy, raise_amount=None) -> None:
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


def draw_step(img, geo: Geometry, look: Look, span: Span, p: float, offset) -> None:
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
        draw_slot(img, geo, look, (kind, colour, fill, raised), cx, cy, a)
    elif e.op == "remove":
        draw_shadow(img, cx, base_y, r, float(raised) * (1 - q))
        draw_object(img, kind, cx, lift_y, r, pal[colour], float(fill), scale=1 - q)
    elif e.op == "cover":
        draw_slot(img, geo, look, (kind, colour, fill, raised), cx, cy)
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
# The order-mark board (order-visible worlds): one cell per mark along the top of the frame.


def _hues(n: int, offset: float, value: float) -> np.ndarray:
    """(n, 3) saturated colours of evenly spaced hues (HSV, saturation 0.9)."""
    rgb = [colorsys.hsv_to_rgb((i / n + offset) % 1.0, 0.9, value) for i in range(n)]
    return np.array(rgb, dtype=np.float32)


#: Upper half of a mark: the operation (index in ``world.OPS``); lower half: the slot.
MARK_OP_COLOURS = _hues(len(OPS), 0.0, 1.0)
MARK_SLOT_COLOURS = _hues(9, 1.0 / 18.0, 0.75)
MARK_EMPTY = np.array((0.18, 0.18, 0.2), np.float32)
#: The board's band of the frame (fractions of the size; the slots start at 0.14).
BOARD_TOP, BOARD_BOTTOM, BOARD_LEFT, BOARD_RIGHT = 0.015, 0.125, 0.05, 0.95


def draw_marks(img: np.ndarray, marks, size: int, offset) -> None:
    """Draw the board of ``marks`` ((op, slot) pairs, oldest left; (-1, -1) = unmarked)."""
    if not marks:
        return
    ox, oy = offset
    h, w = img.shape[:2]
    width = (BOARD_RIGHT - BOARD_LEFT) * size / len(marks)
    gap = max(1.0, 0.12 * width)
    y0, y1 = BOARD_TOP * size - oy, BOARD_BOTTOM * size - oy
    ym = 0.5 * (y0 + y1)
    for j, (op, slot) in enumerate(marks):
        x0 = BOARD_LEFT * size + j * width + 0.5 * gap - ox
        x1 = x0 + width - gap
        xa, xb = max(int(round(x0)), 0), min(int(round(x1)), w)
        top = (max(int(round(y0)), 0), min(int(round(ym)), h))
        bottom = (max(int(round(ym)), 0), min(int(round(y1)), h))
        upper = MARK_EMPTY if op < 0 else MARK_OP_COLOURS[op]
        lower = MARK_EMPTY if slot < 0 else MARK_SLOT_COLOURS[slot]
        img[top[0] : top[1], xa:xb] = upper
        img[bottom[0] : bottom[1], xa:xb] = lower
