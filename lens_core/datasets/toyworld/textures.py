"""Procedural textures: deterministic colours as functions of the surface, face and hit point.

Every pattern is driven by an integer hash of (surface key, cell indices), so it never
repeats with a period: each block, face and window looks different, which lets a pose
regressor tell views apart. Fine lines (grout, mortar, seams) fade out when a pixel
covers more than a fraction of them, a cheap stand-in for mip-mapping.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Pattern(IntEnum):
    """Which texture a surface carries."""

    FACADE = 0
    """Building walls: floors of windows (some lit), a shop-front ground floor."""
    BRICKS = 1
    """Offset rows of bricks, each its own shade."""
    BANDS = 2
    """Horizontal bands of hashed colours."""
    PANELS = 3
    """Vertical panels of hashed colours with seams."""
    PAVING = 4
    """Ground: paving tiles inside a region, asphalt outside, large-scale stains."""
    PLANKS = 5
    """Floor boards of varying length and shade with grain."""
    POSTERS = 6
    """Painted wall with a skirting board and randomly placed framed posters."""
    CEILING = 7
    """Ceiling tiles with some light panels."""
    PLAIN = 8
    """Base colour with soft noise (roofs, furniture tops)."""


@dataclass(frozen=True, eq=False)
class Materials:
    """Texture parameters of S surfaces (indexed by surface id)."""

    pattern: np.ndarray
    """(S,) int Pattern of each surface."""
    base: np.ndarray
    """(S, 3) main RGB colour in [0, 1]."""
    accent: np.ndarray
    """(S, 3) second RGB colour (shop fronts, poster frames, band mix)."""
    cell: np.ndarray
    """(S, 2) pattern cell size (u, v) in metres: window bay and storey, brick, tile, plank width."""
    key: np.ndarray
    """(S,) uint32 hash key that makes each surface's pattern unique."""
    region: np.ndarray
    """(S, 2) half extents of the paved area (PAVING only), metres."""

    def __len__(self) -> int:
        return self.pattern.shape[0]


def _constant(values) -> np.ndarray:
    """A read-only float64 array (module constants must not be mutable)."""
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


HORIZON_COLOUR = _constant([0.82, 0.87, 0.93])
"""Sky colour at the horizon; distant outdoor surfaces fade to it (aerial perspective)."""
ZENITH_COLOUR = _constant([0.3, 0.5, 0.85])
"""Sky colour straight up."""
_LIT_WINDOW = _constant([0.95, 0.85, 0.5])
_GLASS = _constant([0.55, 0.65, 0.8])
_SUN_GLOW = _constant([1.0, 0.9, 0.7])
_CLOUD = _constant([0.97, 0.97, 0.98])
_ASPHALT = _constant([1.0, 1.0, 1.05])
_LAMP = _constant([1.0, 1.0, 0.97])


def _as_u32(values: np.ndarray | int) -> np.ndarray:
    return (np.asarray(values).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)


def _mix(h: np.ndarray) -> np.ndarray:
    """An avalanching 32-bit integer mixer (xor-shift-multiply, "lowbias32" constants); wraps mod 2^32."""
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint32(16))
        h = h * np.uint32(0x7FEB352D)
        h = h ^ (h >> np.uint32(15))
        h = h * np.uint32(0x846CA68B)
        return h ^ (h >> np.uint32(16))


def hash_unit(*keys: np.ndarray | int) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) from integer keys (broadcast together)."""
    h = np.asarray(np.uint32(0x9E3779B9))
    with np.errstate(over="ignore"):
        for k in keys:
            h = _mix(h ^ (_as_u32(k) + np.uint32(0x632BE5AB)))
    return h.astype(np.float64) / 4294967296.0


def value_noise(x: np.ndarray, y: np.ndarray, key: np.ndarray | int) -> np.ndarray:
    """Smooth 2D value noise in [0, 1] with unit lattice spacing."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    c00, c10 = hash_unit(key, ix, iy), hash_unit(key, ix + 1, iy)
    c01, c11 = hash_unit(key, ix, iy + 1), hash_unit(key, ix + 1, iy + 1)
    return (c00 * (1 - sx) + c10 * sx) * (1 - sy) + (c01 * (1 - sx) + c11 * sx) * sy


def fractal_noise(x: np.ndarray, y: np.ndarray, key: np.ndarray | int, octaves: int = 3) -> np.ndarray:
    """Sum of value-noise octaves (each twice finer, half as strong), in [0, 1]."""
    total, weight, norm = np.zeros_like(x), 1.0, 0.0
    for octave in range(octaves):
        scale = 2.0**octave
        total = total + weight * value_noise(x * scale, y * scale, _as_u32(key) + np.uint32(7919 * octave))
        norm += weight
        weight *= 0.5
    return total / norm


def hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(...,) hue in [0, 1), saturation, value -> (..., 3) RGB."""
    h, s, v = np.broadcast_arrays(np.asarray(h, dtype=np.float64), s, v)
    k = (np.array([5.0, 3.0, 1.0]) + h[..., None] * 6.0) % 6.0
    return v[..., None] - v[..., None] * s[..., None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _line_mask(frac: np.ndarray, width: float, footprint_cells: np.ndarray) -> np.ndarray:
    """Weight in [0, 1] of a thin line at cell borders, faded where a pixel spans much of a cell."""
    on_line = (frac < width) | (frac > 1.0 - width)
    fade = np.clip(1.0 - footprint_cells / (4.0 * width), 0.0, 1.0)
    return on_line * fade


def _cells(u: np.ndarray, v: np.ndarray, cell: np.ndarray):
    su, sv = u / cell[:, 0], v / cell[:, 1]
    iu, iv = np.floor(su), np.floor(sv)
    return iu.astype(np.int64), iv.astype(np.int64), su - iu, sv - iv


def _facade(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    iu, iv, fu, fv = _cells(u, v, m.cell)
    wall_noise = 0.85 + 0.3 * fractal_noise(u / 3.0, v / 3.0, m.key + 11)
    storey_tint = 0.9 + 0.2 * hash_unit(m.key, face, iv)[:, None]
    wall = m.base * storey_tint * wall_noise[:, None]
    shop = iv == 0
    shop_window = (fu > 0.08) & (fu < 0.92) & (fv > 0.1) & (fv < 0.75)
    window = np.where(shop, shop_window, (fu > 0.22) & (fu < 0.78) & (fv > 0.3) & (fv < 0.8))
    glass_level = 0.12 + 0.3 * hash_unit(m.key, face, iu, iv)
    lit = hash_unit(m.key + 3, face, iu, iv) < 0.12
    glass = np.where(lit[:, None], _LIT_WINDOW, _GLASS * glass_level[:, None])
    shop_wall = m.accent * (0.8 + 0.3 * hash_unit(m.key, face, iu, 99))[:, None]
    wall = np.where(shop[:, None], shop_wall, wall)
    return np.where(window[:, None], glass, wall)


def _bricks(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    row = np.floor(v / m.cell[:, 1]).astype(np.int64)
    su = u / m.cell[:, 0] + 0.5 * (row % 2)
    col = np.floor(su).astype(np.int64)
    shade = 0.7 + 0.45 * hash_unit(m.key, face, col, row)
    large = 0.85 + 0.3 * value_noise(u / 2.5, v / 2.5, m.key + 5)
    brick = m.base * (shade * large)[:, None]
    mortar_u = _line_mask(su - col, 0.04, footprint / m.cell[:, 0])
    mortar_v = _line_mask(v / m.cell[:, 1] - row, 0.08, footprint / m.cell[:, 1])
    mortar = np.maximum(mortar_u, mortar_v)[:, None]
    return brick * (1 - mortar) + m.accent * mortar


def _bands(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    band = np.floor(v / m.cell[:, 1]).astype(np.int64)
    mix = hash_unit(m.key, face, band)[:, None]
    noise = 0.85 + 0.3 * fractal_noise(u / 1.5, v / 1.5, m.key + 17)
    return (m.base * (1 - mix) + m.accent * mix) * noise[:, None]


def _panels(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    su = u / m.cell[:, 0]
    col = np.floor(su).astype(np.int64)
    mix = hash_unit(m.key, face, col)[:, None] ** 2
    noise = 0.9 + 0.2 * value_noise(u / 0.7, v / 0.7, m.key + 23)
    seam = _line_mask(su - col, 0.03, footprint / m.cell[:, 0])[:, None]
    panel = (m.base * (1 - mix) + m.accent * mix) * noise[:, None]
    return panel * (1 - 0.6 * seam)


def _paving(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    iu, iv, fu, fv = _cells(u, v, m.cell)
    tile_shade = 0.8 + 0.3 * hash_unit(m.key, iu, iv)
    district = np.floor(u / 6.0).astype(np.int64), np.floor(v / 6.0).astype(np.int64)
    tint = hash_unit(m.key + 1, *district)[:, None]
    tiles = (m.base * (1 - 0.5 * tint) + m.accent * 0.5 * tint) * tile_shade[:, None]
    grout = np.maximum(_line_mask(fu, 0.04, footprint / m.cell[:, 0]), _line_mask(fv, 0.04, footprint / m.cell[:, 1]))
    tiles = tiles * (1 - 0.45 * grout[:, None])
    stains = 0.75 + 0.35 * fractal_noise(u / 7.0, v / 7.0, m.key + 2)
    asphalt_level = 0.22 + 0.1 * fractal_noise(u / 3.0, v / 3.0, m.key + 4)
    asphalt = _ASPHALT * asphalt_level[:, None]
    paved = (np.abs(u) < m.region[:, 0]) & (np.abs(v) < m.region[:, 1])
    return np.where(paved[:, None], tiles, asphalt) * stains[:, None]


def _planks(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    row = np.floor(v / m.cell[:, 1]).astype(np.int64)
    su = u / m.cell[:, 0] + hash_unit(m.key + 1, row)
    col = np.floor(su).astype(np.int64)
    shade = 0.7 + 0.45 * hash_unit(m.key, row, col)
    grain = 0.85 + 0.3 * value_noise(u * 3.0, v * 25.0, m.key + 7)
    seam_u = _line_mask(su - col, 0.01, footprint / m.cell[:, 0])
    seam = np.maximum(seam_u, _line_mask(v / m.cell[:, 1] - row, 0.04, footprint / m.cell[:, 1]))
    return m.base * (shade * grain * (1 - 0.5 * seam))[:, None]


def _posters(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    iu, iv, fu, fv = _cells(u, v, m.cell)
    wall = m.base * (0.9 + 0.15 * fractal_noise(u / 1.2, v / 1.2, m.key + 3))[:, None]
    centre_height = (iv + 0.5) * m.cell[:, 1]
    has_poster = (hash_unit(m.key, face, iu, iv) < 0.5) & (centre_height > 0.7) & (centre_height < 2.5)
    margin_u = 0.1 + 0.2 * hash_unit(m.key + 1, face, iu, iv)
    margin_v = 0.1 + 0.2 * hash_unit(m.key + 2, face, iu, iv)
    inside = (np.abs(fu - 0.5) < 0.5 - margin_u) & (np.abs(fv - 0.5) < 0.5 - margin_v)
    hue = hash_unit(m.key + 4, face, iu, iv)
    art_a = hsv_to_rgb(hue, 0.65, 0.85)
    art_b = hsv_to_rgb((hue + 0.4) % 1.0, 0.55, 0.6)
    split = fu + 0.6 * fv < 0.4 + 0.8 * hash_unit(m.key + 5, face, iu, iv)
    art = np.where(split[:, None], art_a, art_b)
    frame = (np.abs(fu - 0.5) < 0.53 - margin_u) & (np.abs(fv - 0.5) < 0.53 - margin_v)
    out = np.where((has_poster & frame)[:, None], m.accent, wall)
    out = np.where((has_poster & inside)[:, None], art, out)
    skirting = v < 0.12
    return np.where(skirting[:, None], m.accent * 0.8, out)


def _ceiling(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    iu, iv, fu, fv = _cells(u, v, m.cell)
    panel_on = hash_unit(m.key, iu, iv) < 0.5
    light = panel_on & (np.abs(fu - 0.5) < 0.3) & (np.abs(fv - 0.5) < 0.2)
    tile = m.base * (0.9 + 0.1 * hash_unit(m.key + 1, iu, iv))[:, None]
    grid = np.maximum(_line_mask(fu, 0.02, footprint / m.cell[:, 0]), _line_mask(fv, 0.02, footprint / m.cell[:, 1]))
    tile = tile * (1 - 0.3 * grid[:, None])
    return np.where(light[:, None], _LAMP, tile)


def _plain(u, v, face, m: _Gathered, footprint) -> np.ndarray:
    noise = 0.85 + 0.3 * fractal_noise(u / 1.5, v / 1.5, m.key + face)
    return m.base * noise[:, None]


@dataclass(frozen=True, eq=False)
class _Gathered:
    """Material parameters gathered per hit point."""

    base: np.ndarray
    accent: np.ndarray
    cell: np.ndarray
    key: np.ndarray
    region: np.ndarray


_SHADERS = (_facade, _bricks, _bands, _panels, _paving, _planks, _posters, _ceiling, _plain)


def surface_colour(
    materials: Materials, surface: np.ndarray, face: np.ndarray, uv: np.ndarray, footprint: np.ndarray
) -> np.ndarray:
    """(N, 3) albedo at N hit points: surface ids (N,), faces (N,), uv (N, 2) metres, footprint (N,) metres/pixel.

    Faces of a block each get their own tint; horizontal faces of a block (face 4 bottom, 5 top)
    of a wall pattern are drawn PLAIN (roofs, table tops).
    """
    out = np.zeros((surface.shape[0], 3))
    pattern = materials.pattern[surface]
    wall_patterns = np.isin(pattern, [Pattern.FACADE, Pattern.BRICKS, Pattern.BANDS, Pattern.PANELS, Pattern.POSTERS])
    pattern = np.where(wall_patterns & (face >= 4), Pattern.PLAIN, pattern)
    for kind in np.unique(pattern):
        sel = pattern == kind
        s = surface[sel]
        tint = 0.88 + 0.24 * hash_unit(materials.key[s], face[sel] + 1000)
        gathered = _Gathered(
            base=materials.base[s] * tint[:, None],
            accent=materials.accent[s],
            cell=materials.cell[s],
            key=materials.key[s],
            region=materials.region[s],
        )
        out[sel] = _SHADERS[kind](uv[sel, 0], uv[sel, 1], face[sel], gathered, footprint[sel])
    return np.clip(out, 0.0, 1.0)


def sky_colour(directions: np.ndarray, sun: np.ndarray, key: int) -> np.ndarray:
    """(N, 3) sky radiance along unit directions: horizon-to-zenith gradient, sun glow, soft clouds."""
    up = np.clip(directions[:, 2], 0.0, 1.0)
    grad = np.sqrt(up)[:, None]
    colour = HORIZON_COLOUR * (1 - grad) + ZENITH_COLOUR * grad
    glow = np.clip(directions @ sun, 0.0, 1.0) ** 48
    colour = colour + 0.5 * glow[:, None] * _SUN_GLOW
    # Clouds on a virtual plane above the camera: direction (x, y) / z.
    lift = np.maximum(directions[:, 2], 0.05)
    cx, cy = directions[:, 0] / lift, directions[:, 1] / lift
    cover = fractal_noise(cx * 1.5, cy * 1.5, key, octaves=4)
    cloud = np.clip((cover - 0.5) / 0.2, 0.0, 1.0) * np.clip(directions[:, 2] * 6.0, 0.0, 1.0)
    colour = colour * (1 - 0.8 * cloud[:, None]) + 0.8 * cloud[:, None] * _CLOUD
    return np.clip(colour, 0.0, 1.0)

