"""Procedural albedo textures for the synthetic scenes, made from nothing but a random generator.

Every generator takes ``(height_px, width_px, rng)`` and returns an ``(H, W, 3)`` float32 RGB
albedo in [0, 1]. Texture pixels are laid out at :data:`TEXELS_PER_METRE` on every surface, so
features have the same metric size everywhere (a brick is always 21.5 cm long). Image row ``y``
runs along the surface's ``v`` axis and column ``x`` along ``u`` (see :mod:`slam.synth.scenes`).

The generators aim at what SIFT and place recognition need: structure at several scales
(multi-octave value noise), corners (tile grout, brick mortar, book spines, poster shapes) and
content that differs from one surface to the next (colours, layouts, text-like marks), all
drawn deterministically from the generator handed in.
"""

from __future__ import annotations

import colorsys
from typing import Callable

import cv2
import numpy as np

TEXELS_PER_METRE = 200.0
"""Texture resolution on every surface: 5 mm per texel (about one image pixel at 2 m, 640x480)."""

_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"
_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN)


def px(metres: float) -> int:
    """Texels spanning ``metres`` on a surface (at least 1)."""
    return max(1, int(round(metres * TEXELS_PER_METRE)))


# -- noise ---------------------------------------------------------------------------------------
def value_noise(h: int, w: int, cell: float, rng: np.random.Generator) -> np.ndarray:
    """(h, w) float32 smooth noise in about [0, 1] with features ``cell`` texels across."""
    cell = max(float(cell), 1.0)
    gh, gw = int(np.ceil(h / cell)) + 3, int(np.ceil(w / cell)) + 3
    grid = rng.random((gh, gw), dtype=np.float32)
    big = cv2.resize(grid, (int(np.ceil(gw * cell)), int(np.ceil(gh * cell))),
                     interpolation=cv2.INTER_CUBIC)
    off = int(cell)
    return big[off : off + h, off : off + w]


def fbm(h: int, w: int, rng: np.random.Generator, cell: float, octaves: int = 4,
        persistence: float = 0.55, min_cell: float = 1.5) -> np.ndarray:
    """(h, w) float32 multi-octave value noise, zero mean, roughly in [-1, 1].

    The coarsest octave has features ``cell`` texels across; each next one is half as big and
    ``persistence`` times as strong.
    """
    total = np.zeros((h, w), np.float32)
    amp, norm = 1.0, 0.0
    for _ in range(octaves):
        if cell < min_cell:
            break
        total += amp * (value_noise(h, w, cell, rng) - 0.5)
        norm += amp
        amp *= persistence
        cell /= 2.0
    return total * (2.0 / max(norm, 1e-6)) * 1.6


def _stretched_noise(h: int, w: int, rng: np.random.Generator, cell_x: float, cell_y: float) -> np.ndarray:
    """Value noise with different feature sizes along x and y (wood grain streaks)."""
    gh, gw = int(np.ceil(h / cell_y)) + 3, int(np.ceil(w / cell_x)) + 3
    grid = rng.random((gh, gw), dtype=np.float32)
    big = cv2.resize(grid, (int(np.ceil(gw * cell_x)), int(np.ceil(gh * cell_y))),
                     interpolation=cv2.INTER_CUBIC)
    return big[int(cell_y) : int(cell_y) + h, int(cell_x) : int(cell_x) + w] - 0.5


# -- colours -------------------------------------------------------------------------------------
def hsv(h: float, s: float, v: float) -> np.ndarray:
    """An RGB float32 colour from hue/saturation/value in [0, 1]."""
    return np.array(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))),
                    np.float32)


def random_colour(rng: np.random.Generator, s: tuple[float, float] = (0.3, 0.9),
                  v: tuple[float, float] = (0.3, 0.95)) -> np.ndarray:
    return hsv(rng.random(), rng.uniform(*s), rng.uniform(*v))


def _bgr255(colour: np.ndarray) -> tuple[float, float, float]:
    """A cv2 drawing colour for float RGB images (drawing happens in RGB order, 0..1)."""
    c = np.clip(colour, 0, 1)
    return float(c[0]), float(c[1]), float(c[2])


def _tint(base: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """base colour (3,) times a per-texel brightness map (h, w) -> (h, w, 3)."""
    return shade[..., None] * base[None, None, :]


# -- drawing helpers -----------------------------------------------------------------------------
def _random_word(rng: np.random.Generator, lo: int = 2, hi: int = 8) -> str:
    return "".join(rng.choice(list(_LETTERS), size=int(rng.integers(lo, hi + 1))))


def put_text(img: np.ndarray, text: str, org: tuple[int, int], font: int, scale: float,
             colour: np.ndarray, thickness: int) -> None:
    """cv2.putText onto a float image (OpenCV only draws text into 8-bit images): the text is
    drawn into an 8-bit coverage mask of its own box and blended in with anti-aliasing."""
    (tw, th), base = cv2.getTextSize(text, font, scale, thickness)
    pad = thickness + 2
    x0, y0 = org[0] - pad, org[1] - th - pad
    x1, y1 = org[0] + tw + pad, org[1] + base + pad
    h, w = img.shape[:2]
    xa, ya, xb, yb = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if xb <= xa or yb <= ya:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(mask, text, (pad, th + pad), font, scale, 255, thickness, cv2.LINE_AA)
    alpha = (mask[ya - y0 : yb - y0, xa - x0 : xb - x0].astype(np.float32) / 255.0)[..., None]
    region = img[ya:yb, xa:xb]
    region[:] = region * (1 - alpha) + alpha * np.asarray(colour, np.float32)[None, None, :]


def draw_text_lines(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, rng: np.random.Generator,
                    colour: np.ndarray, real_text: bool | None = None) -> None:
    """Fill a box with lines of text: real Hershey letters or word-like bars."""
    bw, bh = x1 - x0, y1 - y0
    if bw < 8 or bh < 6:
        return
    line_h = int(np.clip(rng.uniform(0.06, 0.16) * bh, 4, 60))
    if real_text is None:
        real_text = line_h >= 9 and rng.random() < 0.6
    y = y0 + line_h
    while y <= y1:
        x = x0 + int(rng.integers(0, max(1, bw // 10)))
        end = x0 + int(bw * rng.uniform(0.5, 1.0))
        if real_text:
            font = _FONTS[int(rng.integers(len(_FONTS)))]
            scale = line_h / 30.0
            thick = max(1, int(round(line_h / 12)))
            while x < end:
                word = _random_word(rng)
                (tw, _), _ = cv2.getTextSize(word, font, scale, thick)
                if x + tw > x1:
                    break
                put_text(img, word, (x, y), font, scale, colour, thick)
                x += tw + int(line_h * 0.6)
        else:
            while x < end:
                ww = int(line_h * rng.uniform(1.0, 5.0))
                if x + ww > x1:
                    break
                cv2.rectangle(img, (x, y - int(line_h * 0.7)), (x + ww, y), _bgr255(colour), -1)
                x += ww + int(line_h * 0.5)
        y += int(line_h * rng.uniform(1.3, 1.9))


def _random_shape(img: np.ndarray, rng: np.random.Generator, colour: np.ndarray, size: float) -> None:
    h, w = img.shape[:2]
    cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
    r = max(2, int(size * rng.uniform(0.3, 1.0)))
    kind = rng.integers(5)
    col = _bgr255(colour)
    if kind == 0:
        cv2.circle(img, (cx, cy), r, col, -1, cv2.LINE_AA)
    elif kind == 1:
        cv2.rectangle(img, (cx - r, cy - int(r * rng.uniform(0.3, 1.5))), (cx + r, cy + r), col, -1)
    elif kind == 2:
        pts = np.array([[cx + r * np.cos(a), cy + r * np.sin(a)]
                        for a in rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, int(rng.integers(3, 7)),
                                                                         endpoint=False)], np.int32)
        cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
    elif kind == 3:
        cv2.ellipse(img, (cx, cy), (r, max(1, int(r * rng.uniform(0.2, 0.8)))), float(rng.uniform(0, 180)),
                    0, 360, col, -1, cv2.LINE_AA)
    else:
        p2 = (cx + int(rng.integers(-3 * r, 3 * r)), cy + int(rng.integers(-3 * r, 3 * r)))
        cv2.line(img, (cx, cy), p2, col, max(1, r // 4), cv2.LINE_AA)


def _scatter_speckles(img: np.ndarray, rng: np.random.Generator, density: float, strength: float) -> None:
    """Darken/lighten random single texels-to-small dots (pores, dirt)."""
    h, w = img.shape[:2]
    n = int(h * w * density)
    if n == 0:
        return
    ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
    img[ys, xs] *= (1.0 + strength * rng.uniform(-1, 1, (n, 1))).astype(np.float32)


# -- materials -----------------------------------------------------------------------------------
def plaster(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Painted plaster: pastel colour, strong stucco relief at several scales, a few stains."""
    base = hsv(rng.random(), rng.uniform(0.08, 0.35), rng.uniform(0.72, 0.92))
    shade = 1.0 + 0.16 * fbm(h, w, rng, px(0.35), 3) + 0.16 * fbm(h, w, rng, px(0.03), 3)
    img = _tint(base, shade)
    for _ in range(int(rng.integers(2, 6))):
        _random_shape(img, rng, base * rng.uniform(0.75, 0.92), px(rng.uniform(0.03, 0.12)))
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    _scatter_speckles(img, rng, 0.004, 0.35)
    return img


def wallpaper(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Stripes plus a jittered motif grid (flowers, diamonds, dots) in two colours."""
    hue = rng.random()
    base = hsv(hue, rng.uniform(0.1, 0.4), rng.uniform(0.65, 0.9))
    accent = hsv(hue + rng.uniform(0.3, 0.7), rng.uniform(0.4, 0.8), rng.uniform(0.35, 0.75))
    img = _tint(base, 1.0 + 0.06 * fbm(h, w, rng, px(0.2), 3))
    stripe = px(rng.uniform(0.05, 0.15))
    xs = np.arange(w)
    band = ((xs // stripe) % 2 == 0).astype(np.float32)
    img *= (1.0 - 0.12 * band)[None, :, None]
    spacing = px(rng.uniform(0.1, 0.2))
    for gy in range(0, h + spacing, spacing):
        for gx in range(0, w + spacing, spacing):
            x = gx + int(rng.integers(-spacing // 4, spacing // 4 + 1)) + (spacing // 2 if (gy // spacing) % 2 else 0)
            y = gy + int(rng.integers(-spacing // 4, spacing // 4 + 1))
            r = max(2, int(spacing * rng.uniform(0.12, 0.3)))
            col = _bgr255(accent * rng.uniform(0.7, 1.2))
            kind = rng.integers(3)
            if kind == 0:
                for k in range(5):
                    a = 2 * np.pi * k / 5
                    cv2.circle(img, (int(x + r * np.cos(a)), int(y + r * np.sin(a))), max(1, r // 2), col, -1,
                               cv2.LINE_AA)
            elif kind == 1:
                pts = np.array([[x, y - r], [x + r, y], [x, y + r], [x - r, y]], np.int32)
                cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
            else:
                cv2.circle(img, (x, y), r, col, -1, cv2.LINE_AA)
    return img


def brick(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Running-bond brick wall with per-brick colour, mortar joints and surface grit."""
    bl, bh, m = px(0.215), px(0.065), max(1, px(0.01))
    hue = rng.uniform(0.0, 0.08)
    base = hsv(hue, rng.uniform(0.45, 0.75), rng.uniform(0.45, 0.7))
    mortar = hsv(0.1, 0.1, rng.uniform(0.6, 0.8))
    ys, xs = np.mgrid[0:h, 0:w]
    row = ys // (bh + m)
    xo = xs + (row % 2) * (bl // 2) + int(rng.integers(0, bl))
    col = xo // (bl + m)
    in_mortar = ((ys % (bh + m)) < m) | ((xo % (bl + m)) < m)
    tones = rng.uniform(0.7, 1.25, (int(row.max()) + 2, int(col.max()) + 2)).astype(np.float32)
    hues = rng.uniform(-0.03, 0.03, tones.shape).astype(np.float32)
    shade = tones[row, col] * (1.0 + 0.18 * fbm(h, w, rng, px(0.04), 3))
    img = _tint(base, shade)
    img[..., 1] *= 1.0 + hues[row, col] * 4
    img[in_mortar] = mortar * (1.0 + 0.1 * rng.standard_normal((int(in_mortar.sum()), 1))).astype(np.float32)
    _scatter_speckles(img, rng, 0.01, 0.4)
    return img


def tiles(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Square tiles with grout lines, per-tile tone and marble-like veins."""
    size = px(rng.choice([0.15, 0.2, 0.3, 0.4]))
    g = max(1, px(rng.uniform(0.003, 0.007)))
    c1 = random_colour(rng, (0.05, 0.5), (0.55, 0.95))
    c2 = c1 * rng.uniform(0.6, 0.9) if rng.random() < 0.5 else random_colour(rng, (0.05, 0.5), (0.4, 0.9))
    grout = hsv(0.1, 0.05, rng.uniform(0.3, 0.8))
    ys, xs = np.mgrid[0:h, 0:w]
    ty, tx = ys // size, xs // size
    tones = rng.uniform(0.85, 1.15, (int(ty.max()) + 1, int(tx.max()) + 1)).astype(np.float32)
    pick = rng.random(tones.shape) < 0.5 if rng.random() < 0.5 else ((np.add.outer(np.arange(tones.shape[0]),
                                                                                 np.arange(tones.shape[1]))) % 2 == 0)
    veins = np.abs(np.sin(xs * (6.0 / size) + 7.0 * fbm(h, w, rng, size * 0.8, 4)))
    shade = tones[ty, tx] * (0.8 + 0.2 * veins ** 0.3) * (1.0 + 0.05 * fbm(h, w, rng, px(0.02), 2))
    img = np.where(pick[ty, tx][..., None], _tint(c1, shade), _tint(c2, shade))
    in_grout = ((ys % size) < g) | ((xs % size) < g)
    img[in_grout] = grout
    return img.astype(np.float32)


def wood(h: int, w: int, rng: np.random.Generator, plank_m: tuple[float, float] = (0.1, 0.2),
         planks: bool = True) -> np.ndarray:
    """Wood planks along x with grain streaks, knots, per-plank tone and dark joints."""
    base = hsv(rng.uniform(0.05, 0.11), rng.uniform(0.4, 0.75), rng.uniform(0.35, 0.8))
    pw = px(rng.uniform(*plank_m)) if planks else h + 1
    ys, xs = np.mgrid[0:h, 0:w]
    prow = ys // pw
    n_rows = int(prow.max()) + 1
    grain = np.zeros((h, w), np.float32)
    shade = np.ones((h, w), np.float32)
    joint = np.zeros((h, w), bool)
    for r in range(n_rows):
        y0, y1 = r * pw, min(h, (r + 1) * pw)
        rows = slice(y0, y1)
        hh = y1 - y0
        streak = _stretched_noise(hh, w, rng, px(0.4), max(2.0, px(0.004)))
        rings = np.sin((np.arange(hh)[:, None] * rng.uniform(0.2, 0.5)) + 9.0 * streak
                       + 3.0 * _stretched_noise(hh, w, rng, px(0.15), px(0.03)))
        grain[rows] = 0.55 * rings + 1.4 * streak
        if planks:
            joint[y0 : y0 + 1] = True
            x = -int(rng.integers(0, px(1.5)))
            while x < w:
                length = px(rng.uniform(0.6, 1.8))
                seg = slice(max(0, x), max(0, min(w, x + length)))
                shade[rows, seg] *= rng.uniform(0.75, 1.2)
                if 0 <= x + length < w:
                    joint[rows, x + length] = True
                x += length
    for _ in range(int(h * w / px(0.5) ** 2 * rng.uniform(0.3, 1.0)) + 1):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.ellipse(shade, (cx, cy), (int(px(0.02) * rng.uniform(0.5, 1.5)), max(1, px(0.008))), 0, 0, 360,
                    0.55, -1, cv2.LINE_AA)
    img = _tint(base, shade * (1.0 + 0.16 * grain))
    img[joint] *= 0.35
    return img


def carpet(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Fine fibre noise with a rug pattern: border bands and scattered geometric shapes."""
    c1 = random_colour(rng, (0.2, 0.7), (0.3, 0.7))
    c2 = random_colour(rng, (0.3, 0.9), (0.3, 0.9))
    img = _tint(c1, 1.0 + 0.25 * fbm(h, w, rng, 3.0, 2) + 0.1 * fbm(h, w, rng, px(0.2), 3))
    for k in range(int(rng.integers(2, 5))):
        inset = px(0.08 + 0.1 * k + rng.uniform(0, 0.05))
        cv2.rectangle(img, (inset, inset), (w - inset, h - inset), _bgr255(c2 * rng.uniform(0.6, 1.2)),
                      max(1, px(rng.uniform(0.01, 0.04))))
    for _ in range(int(w * h / px(0.35) ** 2) + 2):
        _random_shape(img, rng, c2 * rng.uniform(0.5, 1.3), px(rng.uniform(0.03, 0.1)))
    return img


def concrete(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Grey cast concrete: blotches at several scales, pores, formwork seams and tie holes."""
    base = hsv(rng.uniform(0.05, 0.6), rng.uniform(0.0, 0.08), rng.uniform(0.5, 0.75))
    img = _tint(base, 1.0 + 0.2 * fbm(h, w, rng, px(0.5), 5))
    _scatter_speckles(img, rng, 0.02, 0.6)
    step_x, step_y = px(rng.uniform(0.5, 1.2)), px(rng.uniform(0.4, 0.9))
    off = int(rng.integers(0, step_x))
    for x in range(off, w, step_x):
        cv2.line(img, (x, 0), (x, h), _bgr255(base * 0.7), 1)
        for y in range(step_y // 2, h, step_y):
            cv2.circle(img, (x + step_x // 2, y), max(2, px(0.012)), _bgr255(base * 0.45), -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def painted_metal(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Painted sheet metal with scratches, a panel seam and a small printed label."""
    base = random_colour(rng, (0.1, 0.6), (0.35, 0.85))
    img = _tint(base, 1.0 + 0.08 * fbm(h, w, rng, px(0.2), 4))
    for _ in range(int(rng.integers(5, 25))):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        ang, ln = rng.uniform(0, np.pi), px(rng.uniform(0.02, 0.15))
        cv2.line(img, (x, y), (int(x + ln * np.cos(ang)), int(y + ln * np.sin(ang))),
                 _bgr255(base * rng.uniform(0.6, 1.4)), 1, cv2.LINE_AA)
    if w > px(0.15) and h > px(0.1):
        lw, lh = min(w - 2, px(rng.uniform(0.08, 0.2))), min(h - 2, px(rng.uniform(0.04, 0.1)))
        x0, y0 = int(rng.integers(0, w - lw)), int(rng.integers(0, h - lh))
        cv2.rectangle(img, (x0, y0), (x0 + lw, y0 + lh), (0.95, 0.95, 0.9), -1)
        draw_text_lines(img, x0 + 2, y0 + 2, x0 + lw - 2, y0 + lh - 2, rng, np.array([0.1, 0.1, 0.1]))
    return img


def cabinet_front(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Cabinet front: doors or drawers with gaps, handles and a label; wood or painted."""
    img = wood(h, w, rng, planks=False) if rng.random() < 0.5 else painted_metal(h, w, rng)
    n_cols = int(max(1, round(w / px(rng.uniform(0.35, 0.5)))))
    drawers = rng.random() < 0.5
    n_rows = int(max(1, round(h / px(rng.uniform(0.2, 0.35))))) if drawers else 1
    gap = max(1, px(0.004))
    dark = _bgr255(np.array([0.08, 0.08, 0.08]))
    handle = _bgr255(hsv(0, 0, rng.uniform(0.2, 0.9)))
    for i in range(1, n_cols):
        x = i * w // n_cols
        cv2.line(img, (x, 0), (x, h), dark, gap)
    for j in range(1, n_rows):
        y = j * h // n_rows
        cv2.line(img, (0, y), (w, y), dark, gap)
    for i in range(n_cols):
        for j in range(n_rows):
            if drawers:  # a handle in the middle of each drawer
                cx = (i * w // n_cols + (i + 1) * w // n_cols) // 2
            else:  # door handles near the meeting edges of a pair of doors
                cx = (i + 1) * w // n_cols - px(0.05) if i % 2 == 0 else i * w // n_cols + px(0.05)
            cy = (j * h // n_rows + (j + 1) * h // n_rows) // 2 if drawers else px(0.25)
            hw, hh = (px(0.06), px(0.008)) if drawers else (px(0.008), px(0.06))
            cv2.rectangle(img, (cx - hw, cy - hh), (cx + hw, cy + hh), handle, -1)
    return img


def cardboard(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Brown corrugated board with packing tape and printed marks."""
    base = hsv(rng.uniform(0.07, 0.1), rng.uniform(0.35, 0.55), rng.uniform(0.5, 0.75))
    img = _tint(base, 1.0 + 0.12 * fbm(h, w, rng, px(0.1), 4))
    img *= (1.0 + 0.03 * np.sin(np.arange(w) * 2 * np.pi / max(2, px(0.008))))[None, :, None].astype(np.float32)
    ty = int(rng.integers(0, max(1, h)))
    cv2.rectangle(img, (0, ty - px(0.025)), (w, ty + px(0.025)), _bgr255(base * 1.15), -1)
    ink = random_colour(rng, (0.0, 0.8), (0.05, 0.3))
    for _ in range(int(rng.integers(1, 4))):
        bw, bh = int(w * rng.uniform(0.2, 0.6)), int(h * rng.uniform(0.1, 0.3))
        x0, y0 = int(rng.integers(0, max(1, w - bw))), int(rng.integers(0, max(1, h - bh)))
        draw_text_lines(img, x0, y0, x0 + bw, y0 + bh, rng, ink)
    if rng.random() < 0.7:
        _random_shape(img, rng, ink, px(0.04))
    return img


def fabric(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Woven fabric: weave ripple, plaid or stripes, soft folds."""
    c1 = random_colour(rng, (0.2, 0.8), (0.3, 0.8))
    c2 = random_colour(rng, (0.2, 0.8), (0.2, 0.9))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    weave = 0.06 * np.sin(xs * np.pi / 2.0) * np.sin(ys * np.pi / 2.0)
    img = _tint(c1, 1.0 + weave + 0.15 * fbm(h, w, rng, px(0.25), 3))
    period = px(rng.uniform(0.05, 0.15))
    mask = ((xs // period) % 3 == 0) | (((ys // period) % 3 == 0) & (rng.random() < 0.6))
    img[mask] = 0.6 * img[mask] + 0.4 * c2
    return img


def books(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A bookshelf seen from the front: wooden boards and rows of coloured spines with titles."""
    board = hsv(rng.uniform(0.05, 0.1), rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.7))
    img = _tint(board * 0.35, 1.0 + 0.1 * fbm(h, w, rng, px(0.1), 3))  # dark back of the shelf
    row_h, bt = px(rng.uniform(0.3, 0.4)), px(0.025)
    for y_top in range(0, h, row_h):
        cv2.rectangle(img, (0, y_top), (w, y_top + bt), _bgr255(board), -1)
        x = px(rng.uniform(0.0, 0.05))
        while x < w:
            bw = px(rng.uniform(0.015, 0.06))
            if rng.random() < 0.08:
                x += px(rng.uniform(0.05, 0.2))  # a gap on the shelf
                continue
            bh = int((row_h - bt) * rng.uniform(0.6, 0.95))
            col = random_colour(rng, (0.2, 0.9), (0.2, 0.95))
            y0 = y_top + row_h - bh
            cv2.rectangle(img, (x, y0), (min(w, x + bw), y_top + row_h), _bgr255(col), -1)
            for _ in range(int(rng.integers(0, 3))):
                yb = int(rng.integers(y0, y_top + row_h - 2))
                cv2.line(img, (x, yb), (x + bw, yb), _bgr255(col * 0.5 + 0.4), 1)
            if bw > 6:
                ink = np.array([0.95, 0.9, 0.7]) if col.mean() < 0.5 else np.array([0.05, 0.05, 0.05])
                yt = y0 + int(bh * rng.uniform(0.1, 0.3))
                for _ in range(int(rng.integers(1, 4))):
                    th = int(rng.integers(4, max(6, bh // 5)))
                    if yt + th >= y_top + row_h:
                        break
                    cv2.rectangle(img, (x + bw // 4, yt), (x + 3 * bw // 4, yt + th), _bgr255(ink), -1)
                    yt += th + 3
            x += bw + 1
    return img


def foliage(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Leafy plant: high-contrast green blotches with dark gaps."""
    base = hsv(rng.uniform(0.22, 0.38), rng.uniform(0.5, 0.85), rng.uniform(0.3, 0.6))
    n = fbm(h, w, rng, px(0.08), 3)
    img = _tint(base, np.clip(1.0 + 0.7 * n, 0.2, 1.8))
    for _ in range(int(w * h / px(0.05) ** 2)):
        _random_shape(img, rng, base * rng.uniform(0.5, 1.6), px(0.025))
    return img


def ceiling(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Ceiling: white plaster or a suspended tile grid, with perforations."""
    if rng.random() < 0.5:
        img = plaster(h, w, rng)
        return 0.4 * img + 0.55
    base = hsv(0.1, rng.uniform(0.0, 0.08), rng.uniform(0.82, 0.95))
    img = _tint(base, 1.0 + 0.08 * fbm(h, w, rng, px(0.1), 4))
    _scatter_speckles(img, rng, 0.03, 0.4)
    step = px(0.6)
    for x in range(int(rng.integers(0, step)), w, step):
        cv2.line(img, (x, 0), (x, h), _bgr255(base * 0.6), max(1, px(0.012)))
    for y in range(int(rng.integers(0, step)), h, step):
        cv2.line(img, (0, y), (w, y), _bgr255(base * 0.6), max(1, px(0.012)))
    return img


def screen(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A monitor showing windows, text and a picture: plenty of corners."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = random_colour(rng, (0.2, 0.8), (0.1, 0.5))
    bezel = max(1, px(0.012))
    for _ in range(int(rng.integers(2, 5))):
        x0, y0 = int(rng.integers(0, max(1, w * 2 // 3))), int(rng.integers(0, max(1, h * 2 // 3)))
        x1, y1 = min(w, x0 + int(w * rng.uniform(0.3, 0.7))), min(h, y0 + int(h * rng.uniform(0.3, 0.7)))
        cv2.rectangle(img, (x0, y0), (x1, y1), _bgr255(hsv(0, 0, rng.uniform(0.8, 1.0))), -1)
        cv2.rectangle(img, (x0, y0), (x1, y0 + max(2, (y1 - y0) // 8)), _bgr255(random_colour(rng)), -1)
        draw_text_lines(img, x0 + 3, y0 + (y1 - y0) // 6, x1 - 3, y1 - 3, rng, np.array([0.1, 0.1, 0.15]))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0.05, 0.05, 0.05), bezel)
    return img


# -- decals (painted onto a surface's texture) -----------------------------------------------------
def poster(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A poster: coloured background, bold shapes, a title and text columns, a thin frame."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = random_colour(rng, (0.1, 0.9), (0.3, 1.0))
    if rng.random() < 0.5:  # gradient background
        t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
        img[:] = (1 - t) * img + t * random_colour(rng)
    for _ in range(int(rng.integers(4, 14))):
        _random_shape(img, rng, random_colour(rng, (0.0, 1.0), (0.0, 1.0)), min(h, w) * rng.uniform(0.05, 0.3))
    ink = np.array([0.05, 0.05, 0.05]) if img.mean() > 0.5 else np.array([0.97, 0.97, 0.95])
    title = _random_word(rng, 3, 9)
    font = _FONTS[int(rng.integers(len(_FONTS)))]
    scale = w / 60.0 / max(3, len(title)) * 2.0
    (tw, th), _ = cv2.getTextSize(title, font, scale, max(1, int(scale * 2)))
    put_text(img, title, (max(0, (w - tw) // 2), int(h * 0.12) + th // 2), font, scale, ink, max(1, int(scale * 2)))
    draw_text_lines(img, int(w * 0.08), int(h * 0.65), int(w * 0.92), int(h * 0.95), rng, ink)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0.1, 0.1, 0.1), max(1, px(0.01)))
    return img


def painting(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A framed landscape: sky gradient, sun, layered hills, a wide wooden frame."""
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    img = np.broadcast_to((1 - t) * random_colour(rng, (0.3, 0.8), (0.6, 1.0)) + t * random_colour(rng),
                          (h, w, 3)).copy()
    cv2.circle(img, (int(rng.integers(0, w)), int(h * rng.uniform(0.1, 0.4))), int(min(h, w) * 0.08),
               _bgr255(hsv(rng.uniform(0.05, 0.15), 0.8, 1.0)), -1, cv2.LINE_AA)
    for k in range(int(rng.integers(2, 5))):
        y_base = h * (0.45 + 0.13 * k)
        xs = np.linspace(0, w, 12)
        ys = y_base + (rng.random(12) - 0.5) * h * 0.25
        pts = np.concatenate([np.stack([xs, ys], 1), [[w, h], [0, h]]]).astype(np.int32)
        cv2.fillPoly(img, [pts], _bgr255(random_colour(rng, (0.3, 0.9), (0.2, 0.8))), cv2.LINE_AA)
    frame = max(2, px(rng.uniform(0.02, 0.05)))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), _bgr255(hsv(0.08, 0.6, rng.uniform(0.2, 0.6))), frame)
    return img


def notice_board(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Cork board with pinned sheets of text."""
    base = hsv(0.08, 0.55, 0.6)
    img = _tint(base, 1.0 + 0.3 * fbm(h, w, rng, 4.0, 3))
    for _ in range(int(rng.integers(4, 10))):
        sw, sh = int(w * rng.uniform(0.15, 0.35)), int(h * rng.uniform(0.2, 0.45))
        x0, y0 = int(rng.integers(0, max(1, w - sw))), int(rng.integers(0, max(1, h - sh)))
        cv2.rectangle(img, (x0, y0), (x0 + sw, y0 + sh), _bgr255(hsv(rng.random(), rng.uniform(0, 0.3), 0.95)), -1)
        draw_text_lines(img, x0 + 3, y0 + 3, x0 + sw - 3, y0 + sh - 3, rng, np.array([0.1, 0.1, 0.2]))
        cv2.circle(img, (x0 + sw // 2, y0 + 4), 3, _bgr255(random_colour(rng)), -1)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), _bgr255(hsv(0.08, 0.5, 0.3)), max(2, px(0.02)))
    return img


def door(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A closed door with its frame: panels, handle and a name plate."""
    img = wood(h, w, rng, planks=False) if rng.random() < 0.6 else painted_metal(h, w, rng)
    frame = max(2, px(0.05))
    fc = _bgr255(hsv(0.1, 0.1, rng.uniform(0.3, 0.9)))
    cv2.rectangle(img, (0, 0), (w - 1, h + frame), fc, frame)
    for y0, y1 in ((0.1, 0.45), (0.55, 0.92)):
        cv2.rectangle(img, (int(w * 0.2), int(h * y0)), (int(w * 0.8), int(h * y1)),
                      _bgr255(np.array(img[h // 2, w // 2]) * 0.7), max(1, px(0.01)))
    cv2.rectangle(img, (int(w * 0.8), int(h * 0.5)), (int(w * 0.9), int(h * 0.52)), (0.85, 0.85, 0.8), -1)
    pw, ph = px(0.12), px(0.05)
    x0, y0 = w // 2 - pw // 2, int(h * 0.05)
    cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), (0.9, 0.9, 0.85), -1)
    draw_text_lines(img, x0 + 2, y0 + 2, x0 + pw - 2, y0 + ph - 2, rng, np.array([0.1, 0.1, 0.1]), True)
    return img


def window(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A window as a flat picture: bright sky, distant buildings, frame and mullions."""
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    img = np.broadcast_to((1 - t) * hsv(0.58, 0.35, 1.0) + t * hsv(0.58, 0.15, 0.95), (h, w, 3)).copy()
    x = 0
    while x < w:
        bw, bh = px(rng.uniform(0.1, 0.3)), int(h * rng.uniform(0.2, 0.7))
        col = hsv(rng.random(), rng.uniform(0, 0.3), rng.uniform(0.4, 0.85))
        cv2.rectangle(img, (x, h - bh), (x + bw, h), _bgr255(col), -1)
        for wy in range(h - bh + 4, h - 4, 10):
            for wx in range(x + 3, x + bw - 4, 9):
                if rng.random() < 0.6:
                    cv2.rectangle(img, (wx, wy), (wx + 4, wy + 5), _bgr255(col * 0.6), -1)
        x += bw + int(rng.integers(0, 6))
    fc = _bgr255(hsv(0, 0, rng.uniform(0.85, 1.0)))
    thick = max(2, px(0.04))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), fc, thick)
    cv2.line(img, (w // 2, 0), (w // 2, h), fc, thick // 2 + 1)
    cv2.line(img, (0, h // 2), (w, h // 2), fc, thick // 2 + 1)
    return img


def switch_plate(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A light switch or socket: small plate with a rocker or two holes."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = hsv(0.1, 0.05, rng.uniform(0.85, 0.98))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0.6, 0.6, 0.6), 1)
    if rng.random() < 0.5:
        cv2.rectangle(img, (w // 3, h // 4), (2 * w // 3, 3 * h // 4), (0.75, 0.75, 0.72), -1)
    else:
        for dx in (-1, 1):
            cv2.circle(img, (w // 2 + dx * w // 6, h // 2), max(1, w // 14), (0.15, 0.15, 0.15), -1)
    return img


def light_fixture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A bright ceiling lamp panel with a rim."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = (1.0, 1.0, 0.97)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0.55, 0.55, 0.55), max(1, px(0.015)))
    return img


DECALS: dict[str, Callable[[int, int, np.random.Generator], np.ndarray]] = {
    "poster": poster,
    "painting": painting,
    "notice_board": notice_board,
    "door": door,
    "window": window,
    "switch": switch_plate,
    "light": light_fixture,
}
"""Things painted flat onto a surface: ``(h_px, w_px, rng) -> (h, w, 3) float32``."""

EMISSIVE_DECALS = frozenset({"light", "window"})
"""Decals that are light sources themselves: baked lighting leaves them unshaded."""


MATERIALS: dict[str, Callable[[int, int, np.random.Generator], np.ndarray]] = {
    "plaster": plaster,
    "wallpaper": wallpaper,
    "brick": brick,
    "tiles": tiles,
    "wood": lambda h, w, rng: wood(h, w, rng, planks=False),
    "wood_floor": wood,
    "carpet": carpet,
    "concrete": concrete,
    "metal": painted_metal,
    "cabinet_front": cabinet_front,
    "cardboard": cardboard,
    "fabric": fabric,
    "books": books,
    "foliage": foliage,
    "ceiling": ceiling,
    "screen": screen,
    "poster": poster,
}
"""Surface materials by name: ``(h_px, w_px, rng) -> (h, w, 3) float32 albedo in [0, 1]``."""
