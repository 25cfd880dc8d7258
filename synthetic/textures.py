"""Procedural textures of the synthetic world, evaluated at 3D world points.

A texture is a pure function of the 3D surface point (plus the face normal, to pick the surface
plane, and a texture seed), never of the pixel, so the left and right cameras see the same pattern at
the same 3D point: that is what makes the background matchable by stereo.

Every texture returns a multiplicative albedo factor of shape (N, 3) with a mean near 1; the renderer
multiplies it onto the material's base colour (so lane paint and asphalt can share one grain pattern).

Anti-aliasing: an optional per-point ``footprint`` (metres covered by one pixel at that point) fades
out the octaves and line details too fine to be represented (wavelength below two footprints), which
is what a real pixel does by integrating over its area. The renderer computes it from the point and
the normal only, so it is identical for both cameras.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _mix(h: np.ndarray) -> np.ndarray:
    """32-bit avalanche finaliser (murmur3 fmix32 constants); uint32 arithmetic wraps as intended."""
    return _mix_inplace(h.copy())


def _mix_inplace(h: np.ndarray) -> np.ndarray:
    """``_mix`` overwriting ``h`` (a uint32 array the caller owns): half the temporaries, which is
    what the noise spends its time on."""
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h


def _seed_word(seed: int) -> np.uint32:
    return _mix(np.array([seed & 0xFFFFFFFF], dtype=np.uint32) ^ np.uint32(0x9E3779B9))[0]


def lattice_word(cells: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic uint32 per integer lattice cell; ``cells`` is (N, D) integer, D <= 3."""
    cells = np.asarray(cells, dtype=np.int64)
    h = np.full(len(cells), _seed_word(seed), dtype=np.uint32)
    for a in range(cells.shape[1]):
        # int64 -> uint32 wraps negatives modulo 2^32, which keeps the hash defined everywhere.
        h = _mix_inplace(h ^ (cells[:, a].astype(np.uint32) * _PRIMES[a]))
    return h


def lattice_hash(cells: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic value in [0, 1) per integer lattice cell; ``cells`` is (N, D) integer, D <= 3."""
    return lattice_word(cells, seed).astype(np.float64) * (1.0 / 2.0**32)


def value_noise(coords: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on the unit integer lattice; ``coords`` is (N, D), D in 1..3.

    A lattice value is fmix32 of ``seed + sum_a cell_a * prime_a`` (one mix per corner, the corners
    differ by constants), blended with a smoothstep weight, so the result is C1-continuous.
    Interpolation runs in float32 (the values only need 8-bit accuracy), returned as float32.
    """
    coords = np.asarray(coords, dtype=np.float64)
    n, dim = coords.shape
    base = np.floor(coords)
    frac = (coords - base).astype(np.float32)
    weight = frac * frac * (np.float32(3.0) - np.float32(2.0) * frac)
    # float -> int32 -> uint32 view: wraps negative cells, exact for |cell| < 2^31.
    cell = base.astype(np.int32).view(np.uint32)
    h = np.full(n, _seed_word(seed), dtype=np.uint32)
    for a in range(dim):
        h += cell[:, a] * _PRIMES[a]
    scale = np.float32(1.0 / 2.0**32)
    values = np.empty((2**dim, n), dtype=np.float32)
    for c, bits in enumerate(np.ndindex(*(2,) * dim)):  # first axis most significant, as the lerp below
        off = np.uint32(sum(int(_PRIMES[a]) * b for a, b in enumerate(bits)) & 0xFFFFFFFF)
        values[c] = _mix_inplace(h + off)
        values[c] *= scale
    values = values.reshape((2,) * dim + (n,))
    for a in range(dim):  # collapse the leading (axis a) corner dimension each time
        values = values[0] + (values[1] - values[0]) * weight[:, a]
    return values


def octave_weight(wavelength: float, footprint: np.ndarray | None) -> np.ndarray | float:
    """1 where a detail of this wavelength is resolved, fading to 0 at two pixel footprints."""
    if footprint is None:
        return 1.0
    return np.clip(wavelength / (2.0 * footprint) - 1.0, 0.0, 1.0)


def fractal_noise(
    coords: np.ndarray,
    wavelengths: tuple[float, ...],
    amplitudes: tuple[float, ...],
    seed: int,
    footprint: np.ndarray | None = None,
) -> np.ndarray:
    """Sum of value-noise octaves, zero-mean, within [-1, 1] (amplitudes are normalised by their sum).

    Each octave gets its own seed, offset and (in 2D) rotation so that the lattices do not line up.
    Octaves unresolved at a point (see ``octave_weight``) are skipped there, which also saves time.
    """
    coords = np.asarray(coords, dtype=np.float64)
    out = np.zeros(len(coords), dtype=np.float32)
    total = float(sum(amplitudes))
    for k, (lam, amp) in enumerate(zip(wavelengths, amplitudes)):
        w = octave_weight(lam, footprint)
        sel: slice | np.ndarray = slice(None)
        if not np.isscalar(w):
            if w.max() <= 0.0:
                continue
            if w.min() <= 0.0:  # only some points resolve this octave: evaluate those
                sel = np.flatnonzero(w > 0.0)
            w = None if w.min() >= 1.0 else w[sel].astype(np.float32)
        # Scale, rotate (in 2D) and offset the octave's lattice in one affine map.
        if coords.shape[1] == 2:
            ang = 0.7 + 1.3 * k
            m = np.array([[np.cos(ang), np.sin(ang)], [-np.sin(ang), np.cos(ang)]]) / lam
        else:
            m = np.eye(coords.shape[1]) / lam
        c = (coords if isinstance(sel, slice) else np.take(coords, sel, axis=0)) @ m + 17.31 * (k + 1)
        contrib = value_noise(c, seed * 131 + k) * np.float32(2.0 * amp / total) - np.float32(amp / total)
        if w is not None:
            contrib *= w
        out[sel] += contrib
    return out


def plane_coords(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """2D coordinates in the axis plane most perpendicular to each normal (ground -> (x, z)).

    Planar projection keeps the 2D noise cheap and exactly the same for every camera.
    """
    axis = np.argmax(np.abs(normals), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    return np.take_along_axis(points, keep, axis=1)


def _grey(f: np.ndarray) -> np.ndarray:
    return np.repeat(f[:, None], 3, axis=1)


def _line_darkness(dist: np.ndarray, width: float, footprint: np.ndarray | None) -> np.ndarray:
    """Box-filtered thin line: 1 on a resolved line, lower contrast but wider when under a pixel."""
    if footprint is None:
        return (dist < 0.5 * width).astype(np.float64)
    w_eff = np.maximum(width, footprint)
    return (dist < 0.5 * w_eff) * (width / w_eff)


def asphalt(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Grey road surface: fine grain (3-12 cm, low amplitude), mid-scale mottling, darker patches."""
    q = plane_coords(points, normals)
    # Most energy at 6-50 cm: the scales a 5-11 px matching window sees at 10-60 m.
    wavelengths = (0.03, 0.06, 0.12, 0.25, 0.5, 1.0, 2.0)
    noise = fractal_noise(q, wavelengths, (0.3, 0.7, 1.0, 1.0, 0.8, 0.6, 0.5), seed * 7 + 1, footprint)
    patch = value_noise(q / 3.0 + 5.5, seed * 7 + 3)
    patch = np.clip((patch - 0.55) / 0.15, 0.0, 1.0)  # sparse repaired/oily patches
    f = (1.0 + 1.2 * noise) * (1.0 - 0.3 * patch)
    return _grey(f)


def paving(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
    slab: float = 0.5,
    joint: float = 0.02,
) -> np.ndarray:
    """Sidewalk slabs (``slab`` m squares, per-slab brightness) with dark joints and surface noise."""
    q = plane_coords(points, normals)
    cell = np.floor(q / slab)
    local = q - cell * slab
    dist = np.min(np.minimum(local, slab - local), axis=1)
    slab_b = 1.0 + 0.25 * (2.0 * lattice_hash(cell.astype(np.int64), seed * 11 + 5) - 1.0)
    noise = fractal_noise(q, (0.03, 0.08, 0.2, 0.6), (0.5, 0.8, 1.0, 0.8), seed * 11 + 6, footprint)
    line = _line_darkness(dist, joint, footprint)
    return _grey(slab_b * (1.0 + 0.3 * noise) * (1.0 - 0.5 * line))


def facade(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Building walls: 3 m floors with 1.2 m x 1.5 m framed windows, plaster or brick, tinted blocks.

    The horizontal wall coordinate runs along the wall (perpendicular to the horizontal part of the
    normal); faces that are not walls (roofs, soffits) get plaster noise only. Every ~12 m block of
    wall ("building") gets its own tint, brightness, window spacing and plaster/brick finish.
    """
    height = ground_y - points[:, 1]  # metres above the ground, y points down
    nh = normals[:, [0, 2]]
    nh_len = np.linalg.norm(nh, axis=1)
    wall = nh_len > 0.7
    nh = nh / np.maximum(nh_len, 1e-12)[:, None]
    along = np.where(wall, points[:, 0] * -nh[:, 1] + points[:, 2] * nh[:, 0], points[:, 0])
    # Buildings: blocks of ~12 m along the wall with a hashed phase, keyed also by the wall plane.
    # The odd offset keeps walls at round positions (x = 8.5 m) away from a rounding boundary.
    plane_key = np.round(np.where(wall, points[:, 0] * nh[:, 0] + points[:, 2] * nh[:, 1], 0.0) + 0.2371)
    block = np.floor(along / 12.0).astype(np.int64)
    key = np.stack([block, plane_key.astype(np.int64)], axis=1)
    word = lattice_word(key, seed * 13 + 1)  # three independent 10-11 bit values from one hash
    h1 = (word & np.uint32(0x7FF)) * (1.0 / 2048.0)
    h2 = ((word >> np.uint32(11)) & np.uint32(0x7FF)) * (1.0 / 2048.0)
    h3 = (word >> np.uint32(22)) * (1.0 / 1024.0)
    tint = np.stack([1.0 + 0.25 * (h1 - 0.5), 1.0 + 0.2 * (h2 - 0.5), 1.0 + 0.25 * (h3 - 0.5)], axis=1)
    tint *= (0.8 + 0.45 * h2)[:, None]
    brick = h3 < 0.4

    q = np.stack([along, height], axis=1)
    plaster = fractal_noise(q, (0.04, 0.12, 0.4, 1.5), (0.4, 0.7, 1.0, 1.0), seed * 13 + 4, footprint)
    f = 1.0 + 0.22 * plaster
    bi = np.flatnonzero(brick)
    if bi.size:
        # Bricks: 25 x 7.5 cm, running bond, per-brick shade and mortar lines, faded when unresolved.
        hb, ab = height[bi], along[bi]
        row = np.floor(hb / 0.075)
        x = ab / 0.25 + 0.5 * (row % 2)
        cells = np.stack([np.floor(x), row], axis=1).astype(np.int64)
        shade = 2.0 * lattice_hash(cells, seed * 13 + 5) - 1.0
        to_bed = np.minimum(hb - row * 0.075, (row + 1) * 0.075 - hb)
        mortar_d = np.minimum(to_bed, 0.25 * np.abs(x - np.round(x)))
        fb = None if footprint is None else footprint[bi]
        mortar = 1.0 - 0.35 * _line_darkness(mortar_d, 0.012, fb)
        f[bi] *= 0.85 * (1.0 + 0.25 * octave_weight(0.075, fb) * shade) * mortar
    color = tint * f[:, None]

    # Windows on a per-building grid: spacing 2.2-3.0 m, windows 1.2 m wide, 1.5 m tall, sill at 0.9 m.
    spacing = 2.2 + 0.8 * h1
    wcol = np.floor(along / spacing)
    u = along - wcol * spacing - 0.5 * (spacing - 1.2)
    floor_idx = np.floor(height / 3.0)
    v = height - floor_idx * 3.0 - 0.9
    in_frame = wall & (u > -0.08) & (u < 1.28) & (v > -0.08) & (v < 1.58) & (height > 0.5)
    color[in_frame] = np.where((h2[in_frame] < 0.5)[:, None], 1.45, 0.35)
    gi = np.flatnonzero(in_frame & (u > 0.0) & (u < 1.2) & (v > 0.0) & (v < 1.5))
    if gi.size:
        wkey = np.stack([wcol[gi], floor_idx[gi], block[gi]], axis=1).astype(np.int64)
        wshade = lattice_hash(wkey, seed * 13 + 6)
        # Curtains / interior: coarse noise inside the pane so windows are not flat.
        fg = None if footprint is None else footprint[gi]
        inner = 1.0 + 0.4 * fractal_noise(q[gi], (0.1, 0.3), (0.6, 1.0), seed * 13 + 7, fg)
        base = np.stack([0.18 + 0.3 * wshade, 0.2 + 0.3 * wshade, 0.25 + 0.35 * wshade], axis=1)
        color[gi] = base * inner[:, None]
    return color


def tyre(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Dark rubber: moderate 3D noise (no planar seams on the round tyre)."""
    f = fractal_noise(points, (0.02, 0.05, 0.12), (0.5, 1.0, 0.8), seed * 17 + 1, footprint)
    return _grey(1.0 + 0.35 * f)


def car_paint(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Car paint as a street sees it: road dust and grime, denser towards the sills, fine speckle and
    thin dark seam-like streaks; glossy reflections come on top from the material.

    Without it a painted panel is one flat colour plus reflections that move between the views, which
    makes synthetic cars far harder for stereo than real ones (real cars carry dirt, seams, badges).
    Evaluated in 3D (a car body has no single plane), so it is the same for both cameras.
    """
    height = ground_y - points[:, 1]
    speckle = fractal_noise(points, (0.02, 0.05, 0.12, 0.3), (0.7, 1.0, 1.0, 0.7), seed * 19 + 1, footprint)
    # Grime: patchy, strongest near the ground (splash from the wheels), fading by 0.9 m.
    patches = value_noise(points / 0.35 + 3.3, seed * 19 + 2)
    low = np.clip((0.9 - height) / 0.6, 0.0, 1.0)
    grime = np.clip(0.35 * low + 0.6 * (patches - 0.45), 0.0, 0.8)
    streak = value_noise(points / np.array([0.9, 0.05, 0.9]) + 11.7, seed * 19 + 3)
    seam = _line_darkness(np.abs(streak - 0.5), 0.04, None if footprint is None else footprint / 0.05)
    f = (1.0 + 1.1 * speckle) * (1.0 - 0.45 * grime) * (1.0 - 0.5 * seam)
    # Grime pulls the factor towards a road-dust tint (it multiplies the paint colour: light paint
    # turns browner and darker, dark paint changes little). Speckle troughs may go below 0: the
    # renderer clips the colour.
    dust = np.array([0.42, 0.38, 0.32])
    return (f[:, None] * (1.0 - 0.5 * grime[:, None]) + grime[:, None] * 0.5 * dust / 0.2)


def car_glass(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Tinted glass showing a cluttered interior (seats, headrests, a dashboard) behind it, as 3D
    noise of strong contrast at 6-40 cm; the mirror image still comes from the material."""
    inner = fractal_noise(points, (0.06, 0.15, 0.4), (0.6, 1.0, 0.8), seed * 23 + 1, footprint)
    return _grey(np.clip(1.0 + 1.6 * inner, 0.1, 3.0))


def cloth(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Clothing: folds and weave as 3D noise at 2-30 cm."""
    f = fractal_noise(points, (0.02, 0.05, 0.12, 0.3), (0.4, 0.8, 1.0, 0.8), seed * 29 + 1, footprint)
    return _grey(1.0 + 0.6 * f)


TextureFn = Callable[..., np.ndarray]

TEXTURES: dict[str, TextureFn] = {"asphalt": asphalt, "paving": paving, "facade": facade, "tyre": tyre,
                                  "car_paint": car_paint, "car_glass": car_glass,
                                  "cloth": cloth}
"""Texture functions by the names ``Material.texture`` uses."""


def evaluate(
    name: str,
    points: np.ndarray,
    normals: np.ndarray,
    *,
    footprint: np.ndarray | None = None,
    seed: int = 0,
    ground_y: float = 1.65,
) -> np.ndarray:
    """Albedo factor (N, 3) of texture ``name`` at world points with their face normals."""
    try:
        fn = TEXTURES[name]
    except KeyError:
        raise ValueError(f"unknown texture {name!r}; known: {sorted(TEXTURES)}") from None
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 3))
    return fn(points, normals, footprint=footprint, seed=seed, ground_y=ground_y)
