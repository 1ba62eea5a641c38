"""The holder model the acquisition stages align against."""

import numpy as np

from tvbtf.acquisition.footage import Holder
from tvbtf.acquisition.holder import HolderScene, HolderTemplate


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


def _rendered_holder(R, t_m, K, dist, gain=(900.0, 1000.0, 700.0), seed=0):
    """The holder as a camera records it: albedo integrated over each raw pixel (the simulator's
    integrate_pixels), one gain per Bayer channel, shot noise of a few hundred electrons."""
    from tvbtf.acquisition.geometry import intersect_plane, pixel_rays
    from tvbtf.simulation.simulate import integrate_pixels, pixel_corner_grid

    w, h = 320, 240
    scene = HolderScene(Holder())
    origin, dirs = pixel_rays(pixel_corner_grid(w, h), R, t_m, K, dist)
    points, hit = intersect_plane(origin, dirs, np.zeros(3), np.array([0, 0, 1.0]))
    corners_mm = np.nan_to_num(points[:, :2] * 1000.0, nan=1e6)
    rng = np.random.default_rng(seed)
    albedo = integrate_pixels(corners_mm, hit, lambda p: scene.albedo(p)[0], w, h, rng).reshape(h, w)
    channel = np.zeros((h, w), int)
    channel[0::2, 1::2] = channel[1::2, 0::2] = 1
    channel[1::2, 1::2] = 2
    mosaic = albedo * np.asarray(gain)[channel]
    return mosaic + rng.normal(0, 1, mosaic.shape) * np.sqrt(np.maximum(mosaic, 0) * 0.4 + 4.0)


def test_marker_fit_finds_the_markers_in_the_raw_mosaic():
    """From a start 0.6 px off, the fit puts the marker corners within 0.05 px of the truth
    (measured 0.008 and 0.029 px), at a frontal view with strong barrel distortion and at a
    grazing (70 degree) view."""
    import cv2

    from tvbtf.acquisition.geometry import look_at, project
    from tvbtf.acquisition.holder import MarkerModel, holder_homography

    holder = Holder()
    K = np.array([[1526.0, 0, 161.3], [0, 1526.0, 118.2], [0, 0, 1]])
    corners_mm = np.concatenate([holder.marker_corners_mm(m) for m in holder.markers])
    for theta, dist in ((0.0, np.array([-0.35, 0.1, 2e-4, -1e-4, 0.0])), (70.0, np.array([-0.2, 0.0, 0, 0, 0.0]))):
        a = np.radians(theta)
        pos = 0.65 * np.array([np.sin(a) * np.cos(0.7), np.sin(a) * np.sin(0.7), np.cos(a)])
        R = look_at(pos)
        t = -R @ pos
        mosaic = _rendered_holder(R, t, K, dist)
        truth_px = project(np.concatenate([corners_mm / 1000.0, np.zeros((16, 1))], 1), R, t, K, dist)
        H_true = holder_homography(K, R, t)
        H_start = np.array([[1, 0, 0.5], [0, 1, -0.35], [0, 0, 1.0]]) @ H_true
        model = MarkerModel(mosaic, np.ones_like(mosaic), H_start, K, dist, holder)
        H, info = model.fit()
        assert info["refined"], info
        und = cv2.perspectiveTransform(corners_mm.reshape(-1, 1, 2), H).reshape(-1, 2)
        n = (und - K[:2, 2]) / K[0, 0]
        found, _ = cv2.projectPoints(np.concatenate([n, np.ones((16, 1))], 1).reshape(-1, 1, 3), np.zeros(3),
                                     np.zeros(3), K, dist)
        err = np.linalg.norm(found.reshape(-1, 2) - truth_px, axis=1).max()
        assert err < 0.05, (theta, err)


def test_markers_are_found_wherever_the_holder_lies():
    """ArUco finds the holder where the prediction is off by the holder's own size, and ECC
    from there lands on the marker corners; a translation search alone cannot reach it (beyond
    its radius, and rolled). A view too grazing to read the markers returns None, and there the
    translation search takes a prediction 40 px off to within ECC's reach."""
    import cv2

    from tvbtf.acquisition.geometry import look_at
    from tvbtf.acquisition.holder import align_holder, detect_markers, holder_homography, translation_search

    holder = Holder()
    K = np.array([[1526.0, 0, 161.3], [0, 1526.0, 118.2], [0, 0, 1]])
    corners_mm = np.concatenate([holder.marker_corners_mm(m) for m in holder.markers])

    def corner_error(H, H_true):
        a = cv2.perspectiveTransform(corners_mm.reshape(-1, 1, 2), H).reshape(-1, 2)
        b = cv2.perspectiveTransform(corners_mm.reshape(-1, 1, 2), H_true).reshape(-1, 2)
        return float(np.linalg.norm(a - b, axis=1).max())

    for theta, roll in ((0.0, 0.0), (35.0, 0.5)):
        a = np.radians(theta)
        pos = 0.65 * np.array([np.sin(a) * np.cos(0.7), np.sin(a) * np.sin(0.7), np.cos(a)])
        R = look_at(pos)
        t = -R @ pos
        mosaic = _rendered_holder(R, t, K, np.zeros(5))
        image = (mosaic / 866.7).astype(np.float32)  # the raw mosaic as a grey image: gains differ by 30 % at most
        H_true = holder_homography(K, R, t)
        c, s = np.cos(roll), np.sin(roll)
        # the prediction: the holder moved by its own width (92 mm, ~190 px here) in the image
        # (at 35 degrees also rolled by 29 degrees), or moved by 40 px only
        for H_off in (np.array([[c, -s, 190.0], [s, c, 20.0], [0, 0, 1]]), np.array([[1, 0, 40.0], [0, 1, -25], [0, 0, 1.0]])):
            H_guess = H_off @ H_true
            H = detect_markers(image, holder)
            assert H is not None and corner_error(H, H_true) < 2.5, theta
            H, rho = align_holder(image, H_guess, holder)
            assert rho > 0.95 and corner_error(H, H_true) < 0.3, (theta, rho, corner_error(H, H_true))
        far = np.array([[c, -s, 190.0], [s, c, 20.0], [0, 0, 1]]) @ H_true
        assert corner_error(translation_search(image, far, holder), H_true) > 20
    pos = 0.65 * np.array([np.sin(np.radians(78.0)), 0.0, np.cos(np.radians(78.0))])
    R = look_at(pos)
    image = (_rendered_holder(R, -R @ pos, K, np.zeros(5)) / 866.7).astype(np.float32)
    assert detect_markers(image, holder) is None
    H_true = holder_homography(K, R, -R @ pos)
    for shift in ((40.0, -25.0), (-30.0, 35.0)):
        guess = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]) @ H_true
        assert corner_error(translation_search(image, guess, holder), H_true) < 4.0, shift
        H, rho = align_holder(image, guess, holder)
        assert rho > 0.9 and corner_error(H, H_true) < 0.3, (shift, rho, corner_error(H, H_true))
