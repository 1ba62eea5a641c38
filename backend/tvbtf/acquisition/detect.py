"""Finding the calibration LEDs and the holder's ArUco markers in images (OpenCV).

The LED grid is symmetric, so its order is fixed with a hint: where the nominal dome
geometry predicts the board's corners. The prediction may be far off in scale and shape
(the board is tilted), but not in the angular order of the corners around the centre.
"""

from __future__ import annotations

import cv2
import numpy as np


def led_centroids(grey: np.ndarray, min_area: float = 2.0) -> np.ndarray:
    """(N, 2) intensity-weighted sub-pixel centres of bright blobs on a dark background."""
    grey = np.asarray(grey, dtype=np.float32)
    background = float(np.median(grey))
    peak = float(np.percentile(grey, 99.9))
    if peak <= background:
        return np.zeros((0, 2))
    signal = np.clip(grey - background, 0, None)
    mask = (signal > 0.25 * (peak - background)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    if n <= 1:
        return np.zeros((0, 2))
    # A blob touching the border is cut: its centre would be wrong, so it is not an LED we can use.
    x0, y0 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    x1, y1 = x0 + stats[1:, cv2.CC_STAT_WIDTH], y0 + stats[1:, cv2.CC_STAT_HEIGHT]
    inside = (x0 > 0) & (y0 > 0) & (x1 < grey.shape[1]) & (y1 < grey.shape[0])
    keep = np.flatnonzero((areas >= max(min_area, 0.25 * np.median(areas))) & inside) + 1
    # Weighted centroids over a slightly dilated blob, so the faint rim counts too.
    grown = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    label_img = np.where(labels > 0, labels, grown)
    ys, xs = np.mgrid[0:grey.shape[0], 0:grey.shape[1]]
    flat = label_img.ravel()
    w = signal.ravel()
    total = np.bincount(flat, weights=w, minlength=n)
    cx = np.bincount(flat, weights=w * xs.ravel(), minlength=n) / np.maximum(total, 1e-12)
    cy = np.bincount(flat, weights=w * ys.ravel(), minlength=n) / np.maximum(total, 1e-12)
    return np.stack([cx[keep], cy[keep]], axis=1)


def _quad_corners(points: np.ndarray) -> np.ndarray | None:
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2)
    perimeter = cv2.arcLength(hull.reshape(-1, 1, 2), True)
    for frac in (0.01, 0.02, 0.03, 0.05, 0.08, 0.12):
        quad = cv2.approxPolyDP(hull.reshape(-1, 1, 2), frac * perimeter, True).reshape(-1, 2)
        if len(quad) == 4:
            return quad.astype(np.float64)
    return None


def _angles(corners: np.ndarray) -> np.ndarray:
    c = corners - corners.mean(axis=0)
    return np.arctan2(c[:, 1], c[:, 0])


def order_grid(points: np.ndarray, rows: int, cols: int, hint_corners: np.ndarray) -> np.ndarray | None:
    """Order detected LED centres row-major like the board, or None.

    `hint_corners` (4, 2): predicted image positions of LEDs (0, 0), (0, cols-1),
    (rows-1, cols-1), (rows-1, 0).
    """
    if len(points) != rows * cols:
        return None
    quad = _quad_corners(points)
    if quad is None:
        return None
    # Same cyclic direction as the hint (both are views of the same face of the board).
    def signed_area(q):
        return 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
    if np.sign(signed_area(quad)) != np.sign(signed_area(hint_corners)):
        quad = quad[::-1]
    hint_a = _angles(hint_corners)
    quad_a = _angles(quad)
    best, best_cost = None, np.inf
    for shift in range(4):
        q = np.roll(quad, -shift, axis=0)
        a = np.roll(quad_a, -shift)
        cost = np.sum(np.abs(np.angle(np.exp(1j * (a - hint_a)))))
        if cost < best_cost:
            best, best_cost = q, cost
    grid = np.array([[0, 0], [cols - 1, 0], [cols - 1, rows - 1], [0, rows - 1]], dtype=np.float64)
    H, _ = cv2.findHomography(grid, best)
    if H is None:
        return None
    gc, gr = np.meshgrid(np.arange(cols), np.arange(rows))
    model = np.stack([gc.ravel(), gr.ravel()], axis=1).astype(np.float64)
    for _ in range(3):
        predicted = cv2.perspectiveTransform(model.reshape(-1, 1, 2), H).reshape(-1, 2)
        d = np.linalg.norm(predicted[:, None, :] - points[None, :, :], axis=2)
        match = np.argmin(d, axis=1)
        if len(np.unique(match)) != len(model):
            return None
        ordered = points[match]
        H, _ = cv2.findHomography(model, ordered)
        if H is None:
            return None
    spacing = np.median(np.linalg.norm(np.diff(ordered.reshape(rows, cols, 2), axis=1), axis=2))
    if np.max(d[np.arange(len(model)), match]) > 0.45 * spacing:
        return None
    return ordered


def detect_led_grid(grey: np.ndarray, rows: int, cols: int, hint_corners: np.ndarray) -> np.ndarray | None:
    """(rows * cols, 2) LED centres in board order, or None if the grid is not fully visible."""
    return order_grid(led_centroids(grey), rows, cols, hint_corners)


def aruco_detector(dictionary_name: str) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary_name))
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_markers(grey8: np.ndarray, detector: cv2.aruco.ArucoDetector, upsample: int = 2) -> dict[int, np.ndarray]:
    """{marker id: (4, 2) corners (top-left, top-right, bottom-right, bottom-left)} found in an 8-bit image.

    The image is upsampled first: dome shots see the markers small and oblique (modules of 4-5
    pixels), where ArUco's thresholding and bit sampling fail at the native resolution."""
    big = cv2.resize(grey8, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_CUBIC) if upsample > 1 else grey8
    corners, ids, _ = detector.detectMarkers(big)
    if ids is None:
        return {}
    # pixel centres: x_big = (x + 0.5) * upsample - 0.5
    return {int(i): (c.reshape(4, 2).astype(np.float64) + 0.5) / upsample - 0.5 for i, c in zip(ids.ravel(), corners)}


def facing_board_hint(camera, led_target, zoom_factor: float = 1.0) -> np.ndarray:
    """(4, 2) predicted image positions of the LED board's corners (0, 0), (0, cols-1),
    (rows-1, cols-1), (rows-1, 0), for the board at the sample position turned to face the
    camera (as the calibration procedure holds it), through the nominal camera.

    `camera` is a footage Camera; only the corners' angular order around the centre is relied on."""
    from .geometry import rotation_about

    position = np.asarray(camera.position_m, dtype=np.float64)
    view = position / np.linalg.norm(position)
    axis = np.cross([0.0, 0.0, 1.0], view)
    R_board = np.eye(3)
    if np.linalg.norm(axis) > 1e-9:
        R_board = rotation_about(axis, float(np.arccos(np.clip(view[2], -1, 1))))
    pts = led_target.points_mm() / 1000.0
    r, c = led_target.rows, led_target.cols
    corners = pts[[0, c - 1, r * c - 1, (r - 1) * c]] @ R_board.T
    R = np.asarray(camera.rotation, dtype=np.float64)
    t = -R @ position
    K = np.array([[camera.focal_px * zoom_factor, 0, camera.principal_px[0]],
                  [0, camera.focal_px * zoom_factor, camera.principal_px[1]], [0, 0, 1.0]])
    cam_pts = corners @ R.T + t
    uv = cam_pts[:, :2] / cam_pts[:, 2:3]
    return uv * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
