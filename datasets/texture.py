"""The summer look's ground texture: tiled value noise, a function of the world point.

``world_texture(rays, t, cell_m, seed)`` gives a ray-cast frame's texture gain (H, W) from
its rays and hit distances: the hit point's coordinates in ``cell_m`` cells index one
wrapping tile of value noise (``texture_tile``: two octaves in one lookup), so the texture
sticks to the world as the camera moves. Used by ``datasets/render.py``'s colour shading.
"""

from __future__ import annotations

import functools

import numpy as np

_TILE = 1024  # texture tile side [cells]; power of two so indices wrap with a bit mask
_TILE_BITS = 10
_CELL_BIAS = 65536.0  # [cells] added before truncating (a multiple of _TILE; float32 keeps
# 1/128 cell there); texture coordinates below -_CELL_BIAS (-2.6 km) would mirror


@functools.cache
def texture_tile(seed: int) -> np.ndarray:
    """(_TILE * _TILE,) float32 flat (row-major) wrapping value noise, std ~0.7: fine grain
    (blur 1 cell) plus patches (blur 20 cells, ~1 m at the default cell), both made
    periodic by filtering in the Fourier domain. One lookup a pixel gives both octaves.
    Cached per seed and shared: treat as read-only."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(_TILE)[:, None] ** 2 + np.fft.rfftfreq(_TILE)[None, :] ** 2
    tile = np.zeros((_TILE, _TILE))
    for sigma, weight in ((1.0, 0.45), (20.0, 0.55)):
        spectrum = np.fft.rfft2(rng.standard_normal((_TILE, _TILE)))
        t = np.fft.irfft2(spectrum * np.exp(-2.0 * (np.pi * sigma) ** 2 * f), s=(_TILE, _TILE))
        tile += weight * (t - t.mean()) / t.std()
    return tile.astype(np.float32).reshape(-1)


def world_texture(rays: np.ndarray, t: np.ndarray, cell_m: float, seed: int) -> np.ndarray:
    """Tiled value noise (both octaves in one tile) of the hit points -> (H, W) float32.

    rays: (H, W, 6) origin and direction, t: (H, W) hit distance (direction units);
    ``cell_m`` [m] the noise cell, ``seed`` the tile's."""
    inv = np.float32(1.0 / cell_m)
    o = rays[0, 0, :3]  # pinhole: one origin
    d = rays[..., 3:]
    # texture coordinates [cells] of p = o + t d; mixing z in gives walls and trunks
    # texture too, and it stays a function of the world point
    a = (o[0] + 0.37 * o[2]) * inv + t * ((d[..., 0] + np.float32(0.37) * d[..., 2]) * inv)
    b = (o[1] + 0.61 * o[2]) * inv + t * ((d[..., 1] + np.float32(0.61) * d[..., 2]) * inv)
    m = _TILE - 1
    bias = np.float32(_CELL_BIAS)  # keeps coordinates positive: truncation = floor
    ix = (a + bias).astype(np.int32) & m
    iy = (b + bias).astype(np.int32) & m
    # the tile at its first use (0.13 s): depth-only and winter renderers never need it
    return np.take(texture_tile(seed), (ix << _TILE_BITS) | iy)
