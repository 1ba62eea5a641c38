"""The holder model the acquisition stages align against."""

import numpy as np

from tvbtf.footage import Holder
from tvbtf.holder import HolderScene, HolderTemplate


def test_albedo_grid_paints_what_albedo_gives_point_by_point():
    """HolderTemplate paints squares over rows and columns; it must give exactly the albedo
    the simulator evaluates per point, at any scale and offset (edges included)."""
    scene = HolderScene(Holder())
    rng = np.random.default_rng(4)
    for step in (0.11, 0.5, 1.0, 2.0):  # 2 mm: on-edge samples (x = +-46 exactly)
        xs = np.arange(-50.0, 50.0 + step / 2, step) + (0.0 if step == 2.0 else rng.uniform(-0.05, 0.05))
        ys = xs[::-1].copy()
        grid, window = scene.albedo_grid(xs, ys)
        X, Y = np.meshgrid(xs, ys)
        points, points_window = scene.albedo(np.stack([X.ravel(), Y.ravel()], 1))
        np.testing.assert_array_equal(grid.ravel(), points)
        np.testing.assert_array_equal(window.ravel(), points_window)
    # the template is the box average of the point-wise albedo over 3 x 3 sub-pixels
    template = HolderTemplate(Holder(), 0.5, supersample=3)
    n = template.size[0]
    u = (np.arange(n)[:, None] + (np.arange(3) + 0.5)[None, :] / 3).ravel()
    X, Y = np.meshgrid(template.origin[0] + u * 0.5, template.origin[1] - u * 0.5)
    points, _ = scene.albedo(np.stack([X.ravel(), Y.ravel()], 1))
    np.testing.assert_array_equal(template.image, points.reshape(n, 3, n, 3).mean(axis=(1, 3)).astype(np.float32))


def test_frame_tiles_are_bare_frame():
    """The tiles the exposure levels are compared on lie on the frame alone: every point of them
    has the frame's albedo, at least the margin away from the window, markers and targets."""
    holder = Holder()
    scene = HolderScene(holder)
    tiles = holder.frame_tiles_mm()
    assert len(tiles) == 48  # about 20 times the targets' area at the default layout
    for x0, y0, x1, y1 in tiles:
        assert x1 - x0 >= 3.0 and y1 - y0 >= 3.0
        # grown by the margin less a hair, still bare frame
        X, Y = np.meshgrid(np.linspace(x0 - 1.45, x1 + 1.45, 25), np.linspace(y0 - 1.45, y1 + 1.45, 25))
        albedo, window = scene.albedo(np.stack([X.ravel(), Y.ravel()], 1))
        assert not window.any() and np.all(albedo == holder.frame_albedo)
