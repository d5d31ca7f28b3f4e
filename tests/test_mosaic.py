"""The orthomosaic (reeffield.mosaic): views of a known textured seabed, projected back onto its
height model, give back the texture, north up, at the pixel size asked for."""

from __future__ import annotations

import numpy as np

from reeffield.mosaic import MosaicBuilder, footprint_tiles, mosaic_grid
from reeffield.ortho import OrthoGrid


def texture(x, y):
    """A seabed pattern (RGB in 0-255) that tells north from south and east from west."""
    x, y = np.broadcast_arrays(x, y)
    r = 128 + 100 * np.sin(2 * np.pi * x / 0.37)
    g = 128 + 100 * np.sin(2 * np.pi * y / 0.23)
    b = 60 + 150 * (x > 1.5)
    return np.stack([r, g, b], -1)


def looking_down(cx, cy, height):
    """T_world_cam of a camera at (cx, cy, height) looking straight down (+z up; image x east)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]])  # camera x, y, z in the world
    T[:3, 3] = (cx, cy, height)
    return T


def render(K, T, size, z_of=lambda x, y: 0.0 * x):
    """The pinhole image of the seabed z = 0: each pixel's ray met with the plane."""
    W, H = size
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    s = -T[2, 3] / rays[..., 2]
    x, y = T[0, 3] + s * rays[..., 0], T[1, 3] + s * rays[..., 1]
    return np.clip(texture(x, y), 0, 255).astype(np.uint8)


def test_views_of_a_known_seabed_give_back_its_texture_north_up():
    cell, (W, H) = 0.05, (320, 240)
    grid = OrthoGrid(origin=(0.0, 0.0), cell=cell, label=np.full((40, 60), 5, np.uint8),
                     rgb=np.zeros((40, 60, 3), np.uint8), height=np.zeros((40, 60), np.float32),
                     count=np.ones((40, 60), np.int32))  # a flat 3 m x 2 m seabed
    K = np.array([[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]])
    mg = mosaic_grid(grid, 0.004, 32767)
    poses = [looking_down(x, 1.0, 1.2) for x in np.linspace(0.4, 2.6, 8)]
    tiles = [footprint_tiles(mg, grid.height, K, T, (W, H)) for T in poses]
    last = {}
    for k, ts in enumerate(tiles):
        for t in ts:
            last[t] = k
    out = np.zeros((*mg.shape, 4), np.uint8)
    builder = MosaicBuilder(mg, grid, grid.height, out, last)
    for k, T in enumerate(poses):
        builder.add(k, render(K, T, (W, H)), K, T, tiles[k])
    builder.close()
    assert not builder.live  # every tile was finished and left memory
    rows, cols = mg.shape
    # north up: row 0 is the highest y
    y = mg.origin[1] + (rows - np.arange(rows) - 0.5) * mg.px
    x = mg.origin[0] + (np.arange(cols) + 0.5) * mg.px
    truth = texture(x[None, :], y[:, None])
    seen = out[..., 3] > 0
    assert seen.mean() > 0.5
    err = np.abs(out[..., :3].astype(float) - np.clip(truth, 0, 255))[seen]
    assert np.median(err) < 4 and np.mean(err) < 8, (np.median(err), np.mean(err))
    # the pixel size asked for, grown only where a side would pass the limit
    assert mg.px == 0.004 and mosaic_grid(grid, 0.004, 100).px == 3.0 / 100


def test_a_view_of_elsewhere_touches_no_tile():
    grid = OrthoGrid(origin=(0.0, 0.0), cell=0.05, label=np.full((20, 20), 5, np.uint8),
                     rgb=np.zeros((20, 20, 3), np.uint8), height=np.zeros((20, 20), np.float32),
                     count=np.ones((20, 20), np.int32))
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    mg = mosaic_grid(grid, 0.002, 32767)
    assert footprint_tiles(mg, grid.height, K, looking_down(50.0, 50.0, 1.0), (320, 240)) == []
    assert footprint_tiles(mg, grid.height, K, looking_down(0.5, 0.5, 1.0), (320, 240))
