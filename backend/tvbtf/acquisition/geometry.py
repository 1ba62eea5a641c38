"""Camera and pose geometry shared by the simulator and the acquisition stages (OpenCV conventions).

World (dome) frame: origin at the nominal sample centre, z up along the nominal sample
normal, x and y along the holder's nominal u and v axes; metres. A camera maps a world point
X to x_cam = R X + t, then pixels by K and OpenCV's (k1, k2, p1, p2, k3) distortion.
"""

from __future__ import annotations

import cv2
import numpy as np


def look_at(position: np.ndarray, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World->camera rotation (3, 3) for a camera at `position` looking at `target`.

    Camera z points at the target and camera x along world +x made perpendicular to the view,
    so every camera of the dome sees the square holder upright (its +y up in the image),
    foreshortened along one image axis or along a diagonal, and it fits the frame.
    """
    position = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.array([1.0, 0.0, 0.0]) - forward[0] * forward
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * angle_rad)[0]


def small_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    """A random rotation of about `sigma_rad` around a random axis."""
    return cv2.Rodrigues(rng.normal(0.0, sigma_rad, 3))[0]


def intrinsics(focal_px: float, principal_px) -> np.ndarray:
    cx, cy = principal_px
    return np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of world points (N, 3)."""
    rvec = cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0]
    px, _ = cv2.projectPoints(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3), rvec,
                              np.asarray(t, dtype=np.float64).reshape(3, 1), K, np.asarray(dist, dtype=np.float64))
    return px.reshape(-1, 2)


def distort_pixels(undistorted_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Map undistorted pixel positions to raw (distorted) pixel positions of the same camera."""
    n = (np.asarray(undistorted_px, dtype=np.float64) - K[:2, 2]) / [K[0, 0], K[1, 1]]
    pts = np.concatenate([n, np.ones((len(n), 1))], 1)
    out, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(dist, float))
    return out.reshape(-1, 2)


def undistort_pixels(raw_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Map raw (distorted) pixel positions to undistorted ones: iterated to convergence, since
    OpenCV's default 5 iterations fall short near the corners of a strongly barrelled lens."""
    out = cv2.undistortPointsIter(np.asarray(raw_px, dtype=np.float64).reshape(-1, 1, 2), K,
                                  np.asarray(dist, dtype=np.float64), None, K,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12))
    return out.reshape(-1, 2)


def pixel_rays(pixels: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, dist: np.ndarray):
    """Ray origins (3,) and unit world directions (N, 3) through pixel positions (N, 2)."""
    norm = cv2.undistortPointsIter(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2), K,
                                   np.asarray(dist, dtype=np.float64), None, None,
                                   (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)).reshape(-1, 2)
    d_cam = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
    d_world = d_cam @ R  # R^T d for row vectors
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    origin = -R.T @ np.asarray(t, dtype=np.float64).reshape(3)
    return origin, d_world


def intersect_plane(origin: np.ndarray, dirs: np.ndarray, plane_point: np.ndarray, plane_normal: np.ndarray):
    """Points (N, 3) where rays meet a plane, and a mask of rays that hit it in front."""
    denom = dirs @ plane_normal
    s = ((plane_point - origin) @ plane_normal) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
    hit = np.isfinite(s) & (s > 0)
    return origin + dirs * np.where(hit, s, 0.0)[:, None], hit


def camera_centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -np.asarray(R).T @ np.asarray(t).reshape(3)
